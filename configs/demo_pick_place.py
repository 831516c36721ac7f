"""Schema of ``experiments/demo_pick_place.py`` (defaults and meanings: ``demo_pick_place.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from experiments import config
from skills.grasping import GraspConfig


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    objects: str
    n_piles: int
    seed: int
    n_objects: int
    target: str
    tool: Literal["i", "l"]
    pile_x: float
    pile_y: float
    side_x: float
    side_y: float
    side_half_size: list[float]
    box_x: float
    box_y: float
    box_half_size: list[float]
    spare_x: float
    spare_y: float
    spare_half_size: list[float]
    max_blocker_moves: int
    plan_timeout: float
    speed: float
    n_candidates: int
    grasp: GraspConfig
    video: bool
    width: int
    height: int
    fps: float
    max_frames: int
