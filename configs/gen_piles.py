"""Schema of ``experiments/gen_piles.py`` (defaults and meanings: ``gen_piles.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from experiments import config


@dataclasses.dataclass(frozen=True)
class PileSettings(config.Config):
    """Pile physics keys shared by gen_piles and bench_piles (sim.piles.PileParams)."""

    collision: Literal["hulls", "convex"]
    bin_half_size: list[float]
    bin_height: float
    region_margin: float
    chunk_steps: int
    drop_steps: int
    settle_steps: int
    speed_threshold: float
    rest_seconds: float
    rest_translation: float
    rest_rotation_deg: float
    max_retries: int
    timestep: float
    cone: Literal["pyramidal", "elliptic"]
    render_size: int


@dataclasses.dataclass(frozen=True)
class Distributed(config.Config):
    """Keys of ``sim.distributed.DistSettings`` (the job split over processes / GPUs / hosts)."""

    enabled: bool
    coordinator: Optional[str]
    num_processes: int
    process_id: int
    timeout_s: float


@dataclasses.dataclass(frozen=True)
class Config(PileSettings):
    out: str
    n: int
    objects: str
    objects_dir: Optional[str]
    cache_dir: Optional[str]
    classes: list[int | str]
    backend: Literal["auto", "mujoco", "mjx"]
    mjx_collision: Literal["auto", "grouped", "mjx", "warp"]
    warp_contacts: int
    mjx_devices: int
    seed: int
    objects_per_pile: int
    composition: Literal["per_pile", "per_batch"]
    batch: int
    slots: int
    workers: int
    compile_cache: Optional[str]
    nthread: int
    render: bool
    contact_sheet: int
    sheet_tile: int
    distributed: Distributed
