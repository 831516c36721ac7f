"""Schema of ``experiments/gen_dataset.py`` (defaults and meanings: ``gen_dataset.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from configs.gen_piles import Distributed
from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    scenes: int
    frames: int
    top_down: bool
    objects: str
    objects_dir: Optional[str]
    objects_per_pile: list[int]
    seed: int
    scene_range: Optional[list[int]]
    workers: int
    val_ratio: float
    width: int
    height: int
    fovy_deg: float
    distance: float
    elevation_deg: list[float]
    n_keyframes: int
    max_azimuth_step_deg: float
    znear: float
    zfar: float
    shadows: bool
    visibility: bool
    compress_level: int
    manifest_flush_s: float
    pile_backend: Literal["mujoco", "mjx", "auto"]
    pile_threads: int
    pile_collision: Literal["hulls", "convex"]
    progress: bool
    distributed: Distributed
