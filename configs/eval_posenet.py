"""Schema of ``experiments/eval_posenet.py`` (defaults and meanings: ``eval_posenet.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Icp(config.Config):
    max_iters: int
    max_corr_dist: float
    n_scene_points: int
    n_model_points: int


@dataclasses.dataclass(frozen=True)
class Icc(config.Config):
    n_iters: int
    n_points: int
    max_inside: int
    max_surface: int
    frames_per_batch: int


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    out: str
    params_dir: Optional[str]
    dataset: str
    split: Literal["train", "val", "all"]
    objects: str
    objects_dir: Optional[str]
    variants: list[str]
    n_boot: int
    levels: list[str]
    main_level: str
    refine: list[str]
    refine_variant: str
    vis_threshold: float
    n_points: int
    min_visible_pixels: int
    max_objects: int
    max_frames: int
    threads: int
    n_model_points: int
    batch_size: int
    compute_dtype: Optional[str]  # checked by the script (null, float32 or bfloat16)
    seed: int
    icp: Icp
    icc: Icc
    overlays: int
    progress: bool
    compile_cache: Optional[str]
