"""Drop settings and results (:class:`DropConfig`, :class:`DropResult`) and the settle measure of a chunk."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import mujoco
import numpy as np

_DISABLE_FLAGS = {
    "equality": mujoco.mjtDisableBit.mjDSBL_EQUALITY,
    "frictionloss": mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS,
    "limit": mujoco.mjtDisableBit.mjDSBL_LIMIT,
    "spring": mujoco.mjtDisableBit.mjDSBL_SPRING,
    "damper": mujoco.mjtDisableBit.mjDSBL_DAMPER,
    "actuation": mujoco.mjtDisableBit.mjDSBL_ACTUATION,
    "warmstart": mujoco.mjtDisableBit.mjDSBL_WARMSTART,
    "filterparent": mujoco.mjtDisableBit.mjDSBL_FILTERPARENT,
    "refsafe": mujoco.mjtDisableBit.mjDSBL_REFSAFE,
    "sensor": mujoco.mjtDisableBit.mjDSBL_SENSOR,
    "midphase": mujoco.mjtDisableBit.mjDSBL_MIDPHASE,
    "eulerdamp": mujoco.mjtDisableBit.mjDSBL_EULERDAMP,
    "clampctrl": mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL,
}


@dataclasses.dataclass(frozen=True)
class DropConfig:
    """Static drop settings (hashable; a new value means a new compile).

    collision: on a plane an object can only touch at points of the convex hull of its shape, so
    "union" (one convex hull of all ``ObjectClass.hulls`` vertices, capped to ``union_max_vertices``)
    gives the same contacts as the per-part hulls with one geom per class (no padding slots);
    "hulls" keeps one geom per part (padded to the largest part count in MJX).
    timestep: s. max_time: longest simulated time per drop (s). chunk_steps: steps between settle checks.
    lin_tol / ang_tol: a drop is settled when its motion over a chunk is below these (m/s, rad/s):
    by default (settle_test="displacement") the net change of position and orientation over the chunk
    divided by the chunk time, with settle_test="speed" the max instantaneous speeds. A settled drop is
    frozen (no longer changes), so its result does not depend on its batch mates. Contact chatter
    (instantaneous speed, no net motion: light bricks, rounded YCB boxes) counts as settled with
    "displacement" (more YCB drops settle than with "speed": experiments/README.md).
    stop_fraction: the batch stops once this fraction of its drops is settled or non-finite (< 1 lets
    a few cans that roll for seconds on their side come back unsettled).
    max_contact_points: MJX cap on contacts per model (-1: none).
    impl: "jax" (MJX-JAX, class-batched model) or "warp" (MuJoCo Warp, per-class batches; needs warp-lang).
    warp_contacts: Warp contact buffer per drop: naconmax = (class batch) x warp_contacts contacts shared by
    the batch, njmax = warp_contacts x (constraint rows per contact) rows per drop.
    disable: MuJoCo disable-flag names (see ``_DISABLE_FLAGS``). friction: (slide, torsion, roll).
    """

    timestep: float = 0.005
    max_time: float = 2.0
    chunk_steps: int = 20
    lin_tol: float = 0.01
    ang_tol: float = 0.1
    settle_test: str = "displacement"  # net pose change / chunk time | speed: max |v|, |w| over the chunk
    solver: str = "newton"  # newton | cg
    iterations: int = 4  # 2 under-converges in float32 MJX: drops jitter and sink 3.5 mm (bench lever)
    ls_iterations: int = 2  # 2 vs 4: the same quality in bench_drops' check, fewer line-search steps
    cone: str = "pyramidal"  # pyramidal | elliptic
    integrator: str = "euler"  # euler | implicitfast
    jacobian: str = "dense"  # dense | sparse | auto
    condim: int = 3
    collision: str = "union"  # union: ONE convex hull of all hull vertices (exact on a plane) | hulls
    union_max_vertices: int = 0  # vertex cap of the union hull (farthest-point subset; 0: no cap = exact)
    friction: tuple[float, float, float] = (0.8, 0.005, 0.0001)
    max_contact_points: int = -1
    disable: tuple[str, ...] = ("equality", "frictionloss", "limit", "actuation", "spring", "damper")
    table_z: float = 0.0
    stop_fraction: float = 1.0  # stop the batch once this fraction of drops is settled (or non-finite)
    impl: str = "jax"  # MJX implementation: jax (class-batched model) | warp (MuJoCo Warp, one batch per class)
    warp_contacts: int = 8  # impl="warp": contact rows per drop (naconmax = batch x this; one convex body on a plane)

    def __post_init__(self):
        if not self.timestep > 0:
            raise ValueError(f"DropConfig.timestep must be > 0 s, got {self.timestep}")
        if not self.max_time >= self.timestep:
            raise ValueError(f"DropConfig.max_time ({self.max_time} s) must be >= timestep ({self.timestep} s)")
        if not (self.lin_tol >= 0 and self.ang_tol >= 0):
            raise ValueError(f"DropConfig.lin_tol/ang_tol must be >= 0 (0: never settle), got {self.lin_tol}/{self.ang_tol}")
        if self.settle_test not in ("speed", "displacement"):
            raise ValueError(f"DropConfig.settle_test must be 'speed' or 'displacement', got {self.settle_test!r}")
        if not 0 < self.stop_fraction <= 1:
            raise ValueError(f"DropConfig.stop_fraction must be in (0, 1], got {self.stop_fraction}")
        if self.chunk_steps < 1:
            raise ValueError(f"DropConfig.chunk_steps must be >= 1, got {self.chunk_steps}")
        if self.solver not in ("newton", "cg"):
            raise ValueError(f"DropConfig.solver must be 'newton' or 'cg', got {self.solver!r}")
        if self.cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"DropConfig.cone must be 'pyramidal' or 'elliptic', got {self.cone!r}")
        if self.integrator not in ("euler", "implicitfast"):
            raise ValueError(f"DropConfig.integrator must be 'euler' or 'implicitfast', got {self.integrator!r}")
        if self.jacobian not in ("dense", "sparse", "auto"):
            raise ValueError(f"DropConfig.jacobian must be dense|sparse|auto, got {self.jacobian!r}")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError(f"DropConfig.iterations/ls_iterations must be >= 1, got {self.iterations}/{self.ls_iterations}")
        if self.collision not in ("union", "hulls"):
            raise ValueError(f"DropConfig.collision must be 'union' or 'hulls', got {self.collision!r}")
        if self.union_max_vertices != 0 and self.union_max_vertices < 4:
            raise ValueError(f"DropConfig.union_max_vertices must be 0 (no cap) or >= 4, got {self.union_max_vertices}")
        if self.condim not in (1, 3, 4, 6):
            raise ValueError(f"DropConfig.condim must be 1, 3, 4 or 6, got {self.condim}")
        if len(self.friction) != 3:
            raise ValueError(f"DropConfig.friction must be (slide, torsion, roll), got {self.friction}")
        bad = [f for f in self.disable if f not in _DISABLE_FLAGS]
        if bad:
            raise ValueError(f"DropConfig.disable: unknown flags {bad}; valid: {sorted(_DISABLE_FLAGS)}")
        if self.impl not in ("jax", "warp"):
            raise ValueError(f"DropConfig.impl must be 'jax' or 'warp', got {self.impl!r}")
        if self.warp_contacts < 1:
            raise ValueError(f"DropConfig.warp_contacts must be >= 1, got {self.warp_contacts}")

    @property
    def efc_rows_per_contact(self) -> int:
        """Constraint rows of one contact: condim for elliptic cones (or condim 1), 2 (condim - 1) pyramidal."""
        return self.condim if self.cone == "elliptic" or self.condim == 1 else 2 * (self.condim - 1)

    @property
    def n_chunks(self) -> int:
        """Number of settle-check chunks covering ``max_time``."""
        return max(1, int(np.ceil(round(self.max_time / (self.timestep * self.chunk_steps), 6))))

    @staticmethod
    def from_mapping(d: Mapping[str, Any]) -> "DropConfig":
        """Build from a (config) mapping; lists become tuples, unknown keys raise ValueError."""
        names = {f.name for f in dataclasses.fields(DropConfig)}
        bad = sorted(set(d) - names)
        if bad:
            raise ValueError(f"unknown DropConfig keys {bad}; valid: {sorted(names)}")
        return DropConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DropResult:
    """Outcome of a batch of B drops (numpy arrays on the host).

    class_id (B,) int: object-set class ids. quat (B,4) wxyz, pos (B,3) m: final object-frame pose.
    settled (B,) bool: the settle measure of one chunk fell below tolerance (then the drop was frozen).
    settle_time (B,) s: simulated time of the first settled chunk end (NaN if never).
    lin_speed (B,) m/s, ang_speed (B,) rad/s: settle measure of the drop's last simulated chunk (net
    motion rates with settle_test="displacement", max speeds with "speed").
    penetration (B,) m: depth of the lowest hull vertex below the table (>= 0).
    finite (B,) bool: final state has no NaN/inf. sim_time: simulated seconds of the batch (scalar).
    """

    class_id: np.ndarray
    quat: np.ndarray
    pos: np.ndarray
    settled: np.ndarray
    settle_time: np.ndarray
    lin_speed: np.ndarray
    ang_speed: np.ndarray
    penetration: np.ndarray
    finite: np.ndarray
    sim_time: np.ndarray

    def __len__(self) -> int:
        return int(self.class_id.shape[0])

    def take(self, idx) -> "DropResult":
        """Rows ``idx`` of every per-drop field."""
        return DropResult(**{f.name: (getattr(self, f.name) if f.name == "sim_time" else getattr(self, f.name)[idx])
                             for f in dataclasses.fields(self)})


def chunk_motion(qpos0, qpos1, chunk_time: float, xp=np):
    """Net motion rates over a chunk: (|p1 - p0| / T m/s, rotation angle(q0 -> q1) / T rad/s).

    qpos0, qpos1 (B, 7) = (pos, quat wxyz). Angle from the chord |q1 -/+ q0| = 2 sin(angle / 4), accurate
    for small angles in float32. ``xp``: numpy or jax.numpy.
    """
    lin = xp.linalg.norm(qpos1[:, :3] - qpos0[:, :3], axis=1) / chunk_time
    dq = xp.minimum(xp.linalg.norm(qpos1[:, 3:] - qpos0[:, 3:], axis=1), xp.linalg.norm(qpos1[:, 3:] + qpos0[:, 3:], axis=1))
    ang = 4 * xp.arcsin(xp.clip(dq / 2, 0.0, 1.0)) / chunk_time
    return lin, ang
