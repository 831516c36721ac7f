"""Schema of ``experiments/bench_piles.py`` (defaults and meanings: ``bench_piles.yaml``)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from configs.gen_piles import PileSettings


@dataclasses.dataclass(frozen=True)
class Config(PileSettings):
    out: str
    objects: str
    objects_dir: Optional[str]
    cache_dir: Optional[str]
    classes: list[int | str]
    objects_per_pile: int
    composition: Literal["per_pile", "per_batch"]
    backends: list[str]
    batches: list[int]
    seed: int
    compile_cache: Optional[str]
    nthread: int
    native_piles: int
    time_budget_s: int
    xla_fast_compile: bool
    height_tolerance: float
    rest_baseline: bool
    verify_piles: int
    verify_seconds: float
    iterations: int
    ls_iterations: int
    stop_fraction: float
    mjx_slots: int
    mjx_collision: Literal["grouped", "mjx", "warp"]
    warp_contacts: int
    warp_graph_mode: str
    mjx_donate: bool
    count_contacts: int
    mjx_pad: Literal["exact", "ebucket", "bucket", "max"]
    max_contact_points: int
    max_geom_pairs: int
