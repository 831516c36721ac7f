"""Schema of ``experiments/bench_robot.py`` (defaults and meanings: ``bench_robot.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    tool: Literal["i", "l"]
    seed: int
    kinematics: bool
    ik_batch: list[int]
    n_restarts: int
    first_restarts: int
    n_iters: int
    repeats: int
    n_spheres: int
    n_boxes: int
    planning: bool
    plan_scenes: int
    plan_queries: int
    n_objects: int
    plan_timeout: float
