"""Schema of ``experiments/bench_geo.py`` (defaults and meanings: ``bench_geo.yaml``)."""

from __future__ import annotations

import dataclasses

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    icp_batch: list[int]
    icp_points: int
    icp_iters: int
    adds_batch: list[int]
    adds_points: int
    rot_batch: int
    depth_hw: list[int]
    repeats: int
    seed: int
    out: str
