"""Schema of ``experiments/eval_reorientbot.py`` (defaults and meanings: ``eval_reorientbot.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    piles: str
    pile_ids: list[int]
    objects: Literal["primitives", "ycb"]
    objects_dir: Optional[str]
    tools: list[str]
    methods: list[str]
    scorers_i: Optional[str]
    scorers_l: Optional[str]
    n_tasks: int
    first_seed: int
    max_seeds: int
    faces: list[str]
    max_plans: int
    rrt_timeout: float
    gif_tasks: int
    gif_size: list[int]
    gif_frames: int
    workers: int
    n_resamples: int
    bootstrap_seed: int
    compile_cache: Optional[str]
