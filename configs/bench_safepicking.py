"""Schema of ``experiments/bench_safepicking.py`` (defaults and meanings: ``bench_safepicking.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from configs.train_safepicking import Piles  # the same pile keys as training
from experiments import config


@dataclasses.dataclass(frozen=True)
class Env(config.Config):
    episodes: int
    max_steps: int
    workers: int
    seed: int
    timeout_s: float


@dataclasses.dataclass(frozen=True)
class Batched(config.Config):
    module: str
    impl: Literal["warp", "jax"]
    batch: int


@dataclasses.dataclass(frozen=True)
class Learner(config.Config):
    variants: list[str]
    batch_size: int
    replay_capacity: int
    warmup: int
    steps: int
    online: list[str]


@dataclasses.dataclass(frozen=True)
class Eval(config.Config):
    methods: list[str]
    piles: int
    table_piles: int


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    tasks: list[str]
    piles: Piles
    env: Env
    batched: Batched
    learner: Learner
    eval: Eval
    compile_cache: Optional[str]
