"""Schema of ``experiments/gen_reorient_labels.py`` (defaults and meanings: ``gen_reorient_labels.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from configs.gen_piles import Distributed
from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    piles: str
    objects: Literal["primitives", "ycb"]
    objects_dir: Optional[str]
    tool: str
    kinds: list[str]
    seeds: list[int]
    samples_per_seed: int
    faces: list[str]
    backend: Literal["auto", "mujoco", "mjx"]
    mjx_devices: int
    seeds_per_shard: int
    workers: int
    ik_batch: int
    rrt_timeout: float
    simplify_time: float
    drop_time: float
    compile_cache: Optional[str]
    distributed: Distributed
