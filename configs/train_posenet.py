"""Schema of ``experiments/train_posenet.py`` (defaults and meanings: ``train_posenet.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from configs.gen_piles import Distributed
from experiments import config


@dataclasses.dataclass(frozen=True)
class Gen(config.Config):
    enabled: bool
    scenes: int
    frames: int
    workers: int
    width: int
    height: int
    objects_per_pile: list[int]
    args: list[str]


@dataclasses.dataclass(frozen=True)
class Model(config.Config):
    """Network size keys shared by train_posenet and bench_posenet (mf.posenet.NetworkConfig)."""

    image_size: int
    grid_size: int
    width_mult: float
    trunk_blocks: list[int]
    compute_dtype: Literal["float32", "bfloat16"]


@dataclasses.dataclass(frozen=True)
class Data(config.Config):
    n_points: int
    min_visible_pixels: int
    n_model_points: int
    occupancy: str
    max_frames: int
    threads: int
    cache_threads: int
    max_objects: int


@dataclasses.dataclass(frozen=True)
class Train(config.Config):
    batch_size: int
    lr: float
    grad_clip: float
    warmup_steps: int
    schedule: Literal["constant", "warmup_cosine"]
    decay_steps: int
    max_steps: int
    max_minutes: float
    adds_warmup_epochs: float
    log_every: int
    ckpt_minutes: float
    init_params: Optional[str]
    val_every: int
    val_frames: int
    patience: int
    min_delta: float


@dataclasses.dataclass(frozen=True)
class Augment(config.Config):
    enabled: bool
    brightness: float
    contrast: float
    saturation: float
    blur_prob: float
    blur_sigma_max: float
    point_noise: float
    point_dropout: float
    truncate_prob: float
    truncate_max: float


@dataclasses.dataclass(frozen=True)
class Export(config.Config):
    enabled: bool
    max_part_mib: float
    pack: bool


@dataclasses.dataclass(frozen=True)
class Eval(config.Config):
    enabled: bool
    args: list[str]


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    dataset: str
    objects: str
    objects_dir: Optional[str]
    variants: list[str]
    seed: int
    progress: bool
    gen: Gen
    model: Model
    data: Data
    train: Train
    augment: Augment
    export: Export
    eval: Eval
    compile_cache: Optional[str]
    distributed: Distributed
