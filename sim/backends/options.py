"""Backend-only options: how a backend computes, never what is simulated.

Physics and workload settings (``sim.piles.PileParams``, ``sim.drops.DropConfig``, ``sim.scene.SceneOptions``) stay
free of these knobs; a caller hands one :class:`Options` (or the one of its backend) to :func:`sim.backends.make`.
All types are frozen and hashable (a compiled program is cached per option value).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

MJX_COLLISIONS = ("grouped", "mjx")  # MJX-JAX collision: pairs grouped by padded mesh shape | MJX's own driver
PAD_MODES = ("exact", "ebucket", "bucket", "max")  # padding of meshes for the grouped MJX collision
# How MuJoCo Warp runs inside JAX (MJX's graph_mode): "warp" (MJX's GPU default: Warp captures a CUDA graph and
# replays it for matching buffer addresses) | "warp_staged" / "warp_staged_ex" (one graph on staging buffers, copies
# inside / outside it) | "none" (no graph, kernels launched one by one) | "default" (MJX's choice: "warp" on a GPU,
# JAX's capture on a CPU).
WARP_GRAPH_MODES = ("default", "warp", "warp_staged", "warp_staged_ex", "none")
# MuJoCo Warp's fixed contact buffer per free body. Native MuJoCo peaks at 44 contacts / 176 constraint rows per
# 8-object pile (128 piles each of the primitives and the YCB set, sampled every 5 steps): 12 per object leaves 2.2x.
# A world that overflows the buffer raises (sim.backends.warp.check_buffer_overflows), it is never silently wrong.
WARP_CONTACTS_PER_OBJECT = 12


def _frozen_items(d: Mapping[str, Any] | tuple | None) -> tuple:
    """Hashable form of a compiler-option mapping: sorted (key, value) pairs."""
    if not d:
        return ()
    return tuple(sorted(dict(d).items()))


@dataclasses.dataclass(frozen=True)
class NativeOptions:
    """Native MuJoCo (``mujoco.rollout``). nthread: threads, 0 = all CPU cores (one MjData each). max_rollout: worlds
    per rollout call. contacts_every > 0: record each world's peak contacts (``peak_contacts``) and constraint rows
    (``peak_rows``) every that many steps (one ``mj_forward`` each on the host; slow): the numbers that size
    MuJoCo Warp's fixed buffers (:class:`WarpOptions`)."""

    nthread: int = 0
    max_rollout: int = 256
    contacts_every: int = 0

    def __post_init__(self):
        if self.nthread < 0 or self.max_rollout < 1 or self.contacts_every < 0:
            raise ValueError(f"NativeOptions: nthread must be >= 0 (0: all cores), max_rollout >= 1 and contacts_every "
                             f">= 0; got {self.nthread}, {self.max_rollout}, {self.contacts_every}")


@dataclasses.dataclass(frozen=True)
class _XlaOptions:
    """What both MJX implementations share. donate: donate the batch state to each chunk program (XLA reuses its
    buffers in place, so Warp's default graph mode sees the same buffer addresses again and replays its graphs).
    compiler_options: XLA options, e.g. ``{"xla_backend_optimization_level": 0}`` (halves CPU compile time, for
    tests); a mapping is stored as sorted (key, value) pairs."""

    donate: bool = True
    compiler_options: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "compiler_options", _frozen_items(self.compiler_options))

    @property
    def compiler_dict(self) -> dict:
        return dict(self.compiler_options)


@dataclasses.dataclass(frozen=True)
class MjxOptions(_XlaOptions):
    """MJX-JAX. collision: "grouped" (``sim.backends.grouped_collision``: pairs grouped by padded mesh shape, few
    collision functions) | "mjx" (MJX's driver: one function per distinct mesh pair). pad (grouped only): "exact"
    shapes | "ebucket" (edge-count buckets 12/24/48/..) | "bucket" (vertex-count buckets 8/16/32/..) | "max" (one
    shape for all meshes). devices: local devices the batch is split over (``jax.sharding.NamedSharding`` on the
    world axis: XLA runs one slice of the worlds per device; the batch is padded with idle worlds to a multiple of
    the count); 0: all of this process's devices, N: the first N."""

    collision: str = "grouped"
    pad: str = "bucket"
    devices: int = 0

    def __post_init__(self):
        super().__post_init__()
        if self.devices < 0:
            raise ValueError(f"mjx_devices must be >= 0 (0: all local devices, N: the first N), got {self.devices}")
        if self.collision not in MJX_COLLISIONS:
            raise ValueError(f"mjx_collision={self.collision!r} unknown for MJX-JAX; valid: {', '.join(MJX_COLLISIONS)}")
        if self.pad not in PAD_MODES:
            raise ValueError(f"mjx_pad={self.pad!r} unknown; valid: {', '.join(PAD_MODES)}")


@dataclasses.dataclass(frozen=True)
class WarpOptions(_XlaOptions):
    """MuJoCo Warp through MJX (``impl="warp"``), whose buffers are fixed. contacts: contacts per world (the batch
    shares naconmax = batch x this); 0: ``contacts_per_object`` per free body of the model. rows_per_contact:
    constraint rows per world = this x contacts (njmax). graph_mode: one of ``WARP_GRAPH_MODES``."""

    contacts: int = 0
    contacts_per_object: int = WARP_CONTACTS_PER_OBJECT
    rows_per_contact: int = 4
    graph_mode: str = "default"

    def __post_init__(self):
        super().__post_init__()
        if self.contacts < 0:
            raise ValueError(f"warp_contacts must be >= 1 (or 0: {self.contacts_per_object} per object), got {self.contacts}")
        if self.contacts_per_object < 1 or self.rows_per_contact < 1:
            raise ValueError(f"WarpOptions: contacts_per_object and rows_per_contact must be >= 1, got "
                             f"{self.contacts_per_object}, {self.rows_per_contact}")
        if self.graph_mode not in WARP_GRAPH_MODES:
            raise ValueError(f"warp_graph_mode must be one of {WARP_GRAPH_MODES}, got {self.graph_mode!r}")

    def contacts_per_world(self, n_objects: int) -> int:
        """Contacts per world for a model of ``n_objects`` free bodies: ``contacts`` or, if 0, contacts_per_object
        per body (parked pile slots rest on the floor and have contacts too, so they count)."""
        return self.contacts or self.contacts_per_object * max(1, int(n_objects))


@dataclasses.dataclass(frozen=True)
class Options:
    """One option set per implementation; :func:`sim.backends.make` uses the one of the implementation it builds."""

    native: NativeOptions = NativeOptions()
    mjx: MjxOptions = MjxOptions()
    warp: WarpOptions = WarpOptions()
