"""Schema of ``experiments/train_reorientbot.py`` (defaults and meanings: ``train_reorientbot.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    labels: str
    tool: str
    models: list[str]
    objects_dir: Optional[str]
    train_seeds: list[int]
    val_seeds: list[int]
    batch: int
    steps: int
    lr: float
    val_every: int
    val_max: int
    ckpt_every: int
    log_every: int
    seed: int
    progress: bool
    compile_cache: Optional[str]
