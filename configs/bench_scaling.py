"""Schema of ``experiments/bench_scaling.py`` (defaults and meanings: ``bench_scaling.yaml``)."""

from __future__ import annotations

import dataclasses

from experiments import config


@dataclasses.dataclass(frozen=True)
class Piles(config.Config):
    per_device: int
    batch: int
    backend: str
    objects_per_pile: int
    extra: list[str]
    sharded_extra: list[str]


@dataclasses.dataclass(frozen=True)
class Train(config.Config):
    batch_per_device: int
    warmup: int
    steps: int


@dataclasses.dataclass(frozen=True)
class PoseNet(config.Config):
    variant: str
    classes: int
    image_size: int
    grid_size: int
    width_mult: float
    trunk_blocks: list[int]
    n_points: int


@dataclasses.dataclass(frozen=True)
class Dqn(config.Config):
    model: str


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    devices: list[int]
    tasks: list[str]
    xla_flags: str
    piles: Piles
    train: Train
    posenet: PoseNet
    dqn: Dqn
