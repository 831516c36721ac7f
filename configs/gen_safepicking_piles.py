"""Schema of ``experiments/gen_safepicking_piles.py`` (defaults and meanings: ``gen_safepicking_piles.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    n: int
    first: int
    objects: Literal["primitives", "ycb"]
    objects_dir: Optional[str]
    seed: int
    batch: int
    objects_per_pile: int
    bin_half_size: list[float]
    bin_height: float
    speed_threshold: float
    nthread: int
    backend: Literal["auto", "mujoco", "mjx"]
    mjx_collision: Literal["auto", "grouped", "mjx", "warp"]
