"""Schema of ``experiments/bench_mfcore.py`` (defaults and meanings: ``bench_mfcore.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    workloads: list[str]
    objects: str
    objects_dir: Optional[str]
    n_objects: int
    max_objects: int
    dim: int
    width: int
    height: int
    bg_dim: int
    fuse_variants: list[str]
    ray_samples: int
    ray_stride: int
    ray_window: int
    render_stride: int
    n_points: int
    icc_iters: int
    icc_batch: list[int]
    repeats: int
