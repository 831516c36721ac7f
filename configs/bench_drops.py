"""Schema of ``experiments/bench_drops.py`` (defaults and meanings: ``bench_drops.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from experiments import config
from sim import drops



@dataclasses.dataclass(frozen=True)
class Reference(config.Config):
    timestep: float
    iterations: int
    ls_iterations: int


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    objects: str
    objects_dir: Optional[str]
    cache_dir: Optional[str]
    classes: list[int]
    batch: int
    batch_sweep: list[int]
    repeats: int
    stream_factor: int
    native_drops: int
    nthread: int
    quality_drops: int
    clearance: list[float]
    seed: int
    drift_limit: float
    levers: list[str]
    layout_drops: int
    layout_steps: int
    xla_flags: str
    compile_cache: Optional[str]
    out: str
    drop: drops.DropConfig
    reference: Reference
