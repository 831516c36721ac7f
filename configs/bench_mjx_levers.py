"""Schema of ``experiments/bench_mjx_levers.py`` (defaults and meanings: ``bench_mjx_levers.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    objects: str
    objects_dir: Optional[str]
    cache_dir: Optional[str]
    classes: list[int]
    objects_per_pile: int
    composition: Literal["per_pile", "per_batch"]
    batch: int
    native_piles: int
    quality_piles: int
    nthread: int
    second_run: bool
    seed: int
    timestep: float
    chunk_steps: int
    drop_steps: int
    settle_steps: int
    max_retries: int
    collision: Literal["hulls", "convex"]
    bin_half_size: list[float]
    levers: list[str]
    xla_flags: str
    compile_cache: Optional[str]
    out: str
