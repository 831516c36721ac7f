"""Schema of ``experiments/bench_posenet.py`` (defaults and meanings: ``bench_posenet.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from configs.train_posenet import Model
from experiments import config


@dataclasses.dataclass(frozen=True)
class E2e(config.Config):
    enabled: bool
    dataset: Optional[str]
    width: int
    height: int
    frames: int
    reps: int
    icp_iters: int
    icc_iters: int


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    objects: str
    objects_dir: Optional[str]
    variants: list[str]
    model: Model
    params_dir: Optional[str]
    batch_size: int
    n_points: int
    n_model_points: int
    train_steps: int
    augment: bool
    infer_objects: int
    infer_reps: int
    e2e: E2e
    seed: int
    compile_cache: Optional[str]
