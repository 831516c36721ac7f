"""Schema of ``experiments/train_safepicking.py`` (defaults and meanings: ``train_safepicking.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Piles(config.Config):
    """The episodes' piles: a folder (``gen_safepicking_piles`` output) or tiny ones generated into ``out``."""

    folder: Optional[str]
    ids: list[int]
    generate: int
    objects_per_pile: int
    objects: Literal["primitives", "ycb"]


@dataclasses.dataclass(frozen=True)
class DQN(config.Config):
    """Every field of ``skills.safepicking.dqn.DQNConfig``."""

    gamma: float
    learning_rate: float
    tau: float
    huber_delta: float
    batch_size: int
    replay_capacity: int
    replay_ratio: float
    warmup_transitions: int
    priority_eps: float
    epsilon_start: float
    epsilon_end: float
    epsilon_decay_iterations: int
    explore_terminate_prob: float
    max_episode_steps: int
    max_iterations: int
    mask_target: bool


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    variant: Literal["fusion_net", "openloop_pose_net", "conv_net"]
    noise: bool
    n_transitions: int
    max_rounds: int
    max_minutes: float
    actors: int
    actor_backend: Literal["native", "batched"]
    actor_impl: Literal["warp", "jax"]
    seed: int
    ckpt_every: int
    keep: int
    devices: int
    progress: bool
    piles: Piles
    dqn: DQN
    compile_cache: Optional[str]
