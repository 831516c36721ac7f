"""Schema of ``experiments/show_dataset.py`` (defaults and meanings: ``show_dataset.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    dataset: str
    out: Optional[str]
    frames: list[int]
    scene: int
    frustum_depth: float
    cloud_points: int
    sheet_width: int
    bench_batches: int
    bench_batch_size: int
    bench_threads: list[int]
    bench_step_s: float
    crop_size: int
    n_points: int
    min_visible_pixels: int
