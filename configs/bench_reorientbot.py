"""Schema of ``experiments/bench_reorientbot.py`` (defaults and meanings: ``bench_reorientbot.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from configs.train_safepicking import Piles  # the same pile keys as SafePicking training
from experiments import config


@dataclasses.dataclass(frozen=True)
class Scoring(config.Config):
    poses: int
    grasps: int
    chunk: int
    waypoint_grasps: int
    waypoint_poses: int
    waypoint_chunk: int
    repeats: int
    target_ms: float


@dataclasses.dataclass(frozen=True)
class Planning(config.Config):
    methods: list[str]
    tasks: int
    first_seed: int
    max_seeds: int
    max_plans: int
    max_poses: int
    rrt_timeout: float
    scorers: str | None


@dataclasses.dataclass(frozen=True)
class Labels(config.Config):
    kinds: list[str]
    backends: list[str]
    seeds: int
    samples_per_seed: int
    workers: int
    ik_batch: int
    drop_time: float
    rrt_timeout: float
    timeout_s: float


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    tasks: list[str]
    tool: str
    piles: Piles
    scoring: Scoring
    planning: Planning
    labels: Labels
    compile_cache: Optional[str]
