"""Schema of ``experiments/eval_safepicking.py`` (defaults and meanings: ``eval_safepicking.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from configs.train_safepicking import Piles  # the same pile keys as training
from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    methods: list[str]
    with_errors: bool
    max_steps: int
    n_resamples: int
    table_piles: int
    gif_episodes: int
    gif_size: list[int]
    gif_frames: int
    workers: int
    piles: Piles
    compile_cache: Optional[str]
