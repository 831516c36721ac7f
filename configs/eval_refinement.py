"""Schema of ``experiments/eval_refinement.py`` (defaults and meanings: ``eval_refinement.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class Config(config.Config):
    dataset: str
    objects: Optional[str]
    objects_dir: Optional[str]
    split: Literal["train", "val", "all"]
    scenes: int
    frames: int
    out: str
    n_png: int
    seed: int
    progress: bool
    methods: list[str]
    visibility_bins: list[float]
    noise_rot_deg: float
    noise_trans: float
    dim: int
    max_objects: int
    bg_dim: int
    bg_extent: float
    free_space: Literal["raymarch", "projective"]
    ray_samples: int
    ray_stride: int
    ray_window: int
    render_stride: int
    icc_points: int
    icc_iters: int
    icc_lr_quat: float
    icc_lr_trans: float
    icc_pad: int
    icp_model_points: int
    icp_scene_points: int
    icp_voxel: float
    icp_pixel_stride: int
    icp_iters: int
    icp_max_corr_dist: float
    eval_points: int
