"""Batched reorientation drops: one object released above a table plane, settled, final pose returned.

ReorientBot labels need tens of thousands of drops: an object of a known class is released at a sampled
pose above a table, simulated until it comes to rest (at most ``max_time`` seconds), and its resting
pose is recorded. This module does that on two backends with the same semantics:

* ``mjx``    -- MuJoCo MJX (JAX). **One free body per environment**; the environment's object class is a
  batched *model* (per-class inertia, hull geometry, geom frames gathered by class index and vmapped
  with ``in_axes``), so one compiled function runs a batch of mixed classes with no recompilation.
  Collision geometry (``DropConfig.collision``): by default ONE convex hull of all the class's hull
  vertices -- exact for a rigid object on a plane, which can only touch it at points of its convex
  hull -- so every class has one geom and no padding. With ``collision="hulls"`` every class is padded
  to the same number of hull geoms (padding hulls are a tiny tetrahedron at the centre of mass whose
  contact margin is -1e3 m, so they are never active). Each hull slot is padded to the same vertex
  count (repeating vertex 0, which the plane-convex manifold never selects twice).
  Settle detection runs in chunks: ``lax.while_loop`` over ``lax.scan`` chunks of ``chunk_steps``
  steps; a drop whose max speeds over a chunk fall below tolerance is settled and frozen from then on
  (so its result does not depend on its batch mates), and the batch stops once ``stop_fraction`` of it
  is settled (or non-finite) or at ``max_time``.
  :func:`drop_mjx_stream` (``drop(..., slots=S)``) streams N drops through S environments instead:
  a finished drop's environment is refilled with the next queued drop on the device (``lax.while_loop``),
  so no environment waits for the slowest drop of a batch; per-drop results are identical.
* ``mjx`` with ``DropConfig.impl="warp"`` -- MuJoCo Warp through MJX (needs ``warp-lang``). Warp cannot
  batch a per-class model, so the drops are grouped by class: one Warp model per class (real hulls, as
  native) and one batch per class, each running the same chunked settle loop (settle test, freezing,
  ``stop_fraction`` per class group); results are scattered back to the request order. Each class group is
  padded to a bucket size (:func:`_warp_bucket`, or ``pad_to``) and its compiled loop is cached on the
  scene per (class, bucket). Streaming (:func:`drop_mjx_stream`) is not wired for Warp.
* ``mujoco`` -- native MuJoCo on all CPU cores through ``mujoco.rollout`` (C++ thread pool), with the
  same chunking, freezing and stop rule; settled drops leave the active set.

Why one body per environment rather than one body per class in each environment (K drops per env):
any class mix packs into a batch with no dummy drops (a K-slot env wastes slots when the request mix is
uneven), the per-drop cost does not grow with the number of classes (MJX-JAX builds a dense
nefc x nv Jacobian and nv x nv Newton system per environment, nv = 6K), and compile time stays that
of a single body (CPU smoke run: 59 s vs 126 s for 14 classes). Measured in
``experiments/bench_drops.py`` (levers ``layout_single`` / ``layout_multi``).

Frames and units: the body frame *is* the object (CAD/mesh) frame; poses are (quat wxyz, pos m) of the
object frame in the world; the table is the plane z = ``table_z`` with +z up; speeds in m/s and rad/s.

    scene = make_drop_scene(load_object_set("primitives").classes, DropConfig())
    quat, pos = sample_release_poses(key, scene, class_ids)
    res = drop(scene, class_ids, quat, pos)   # DropResult, numpy arrays (B, ...); backend "auto": MJX on a GPU
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from scipy.spatial import ConvexHull

from sim._warp import batch_data, check_buffer_overflows, quiet_solver_limits, require_warp, warp_memory_errors
from sim.scene import hull_mass_properties

__all__ = [
    "DropConfig",
    "DropScene",
    "DropResult",
    "make_drop_scene",
    "drop",
    "drop_mjx",
    "drop_native",
    "drop_mjx_stream",
    "sample_release_poses",
    "min_vertex_height",
    "class_mjcf",
    "collision_hulls",
    "mjx_batched_model",
    "chunk_motion",
]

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
_PAD_MARGIN = -1.0e3  # contact margin of padding hulls (m): dist - margin < 0 never holds
_PAD_SIZE = 1.0e-3  # half size of padding tetrahedra (m)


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
    "displacement" (native YCB, 512 drops: 98.8 % settled vs 94.5 % with "speed").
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
    ls_iterations: int = 2  # 2 vs 4: same quality on 2048 H100 drops (pen p99 0.27 vs 0.26 mm), fewer line-search steps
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


# ----------------------------------------------------------------------------------------------------
# Model building
# ----------------------------------------------------------------------------------------------------


def _fmt(a) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.asarray(a).ravel())


def _check_class(obj) -> None:
    hulls = getattr(obj, "hulls", None)
    if not hulls:
        raise ValueError(f"object class {getattr(obj, 'name', obj)!r} has no collision hulls")
    for i, h in enumerate(hulls):
        h = np.asarray(h)
        if h.ndim != 2 or h.shape[1] != 3 or h.shape[0] < 4:
            raise ValueError(f"class {obj.name!r} hull {i}: expected (V>=4, 3) vertices, got {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError(f"class {obj.name!r} hull {i} has non-finite vertices")
    if not obj.mass > 0:
        raise ValueError(f"class {obj.name!r}: mass must be > 0 kg, got {obj.mass}")


def collision_hulls(obj, cfg: DropConfig) -> tuple[np.ndarray, ...]:
    """Collision geometry of a class for drops on a plane: (V, 3) float64 hull vertices, object frame."""
    _check_class(obj)
    if cfg.collision == "hulls":
        return tuple(np.asarray(h, np.float64) for h in obj.hulls)
    from sim.objects import cap_hull_vertices

    pts = np.concatenate([np.asarray(h, np.float64) for h in obj.hulls])
    return (cap_hull_vertices(pts, cfg.union_max_vertices if cfg.union_max_vertices else len(pts)),)


def class_mjcf(obj, cfg: DropConfig, n_slots: int | None = None) -> str:
    """MJCF of one object class on the table plane (collision geometry from :func:`collision_hulls`).

    ``n_slots`` (>= number of hulls) pads with inert tetrahedra at the centre of mass (for the MJX
    batched model; they get a -1e3 m margin after compilation). ``None``: real hulls only (native).
    Inertia: uniform density over the union of ``obj.hulls``.
    """
    hulls = list(collision_hulls(obj, cfg))
    n = len(hulls) if n_slots is None else n_slots
    if n < len(hulls):
        raise ValueError(f"n_slots={n} < {len(hulls)} hulls of class {obj.name!r}")
    com, inertia = hull_mass_properties(obj.hulls, float(obj.mass))
    tet = com + _PAD_SIZE * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)
    meshes = hulls + [tet] * (n - len(hulls))
    flags = " ".join(f'{f}="disable"' for f in cfg.disable)
    fr = _fmt(cfg.friction)
    assets = "\n".join(f'    <mesh name="hull{i}" vertex="{_fmt(v)}"/>' for i, v in enumerate(meshes))
    geoms = "\n".join(
        f'      <geom name="hull{i}" type="mesh" mesh="hull{i}" condim="{cfg.condim}" friction="{fr}"/>'
        for i in range(n)
    )
    full = _fmt([inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]])
    return f"""<mujoco model="drop_{obj.name}">
  <compiler inertiafromgeom="false" autolimits="true"/>
  <option timestep="{cfg.timestep}" iterations="{cfg.iterations}" ls_iterations="{cfg.ls_iterations}"
          solver="{'Newton' if cfg.solver == 'newton' else 'CG'}" cone="{cfg.cone}" jacobian="{cfg.jacobian}"
          integrator="{'Euler' if cfg.integrator == 'euler' else 'implicitfast'}">
    <flag {flags}/>
  </option>
  <custom>
    <numeric name="max_contact_points" data="{cfg.max_contact_points}"/>
  </custom>
  <asset>
{assets}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0 0 1" pos="0 0 {cfg.table_z}" condim="{cfg.condim}" friction="{fr}"/>
    <body name="object" pos="0 0 {cfg.table_z + 1.0}">
      <freejoint name="object"/>
      <inertial pos="{_fmt(com)}" mass="{float(obj.mass):.9g}" fullinertia="{full}"/>
{geoms}
    </body>
  </worldbody>
</mujoco>
"""


@dataclasses.dataclass(frozen=True, eq=False)
class DropScene:
    """Everything a batch of drops needs; build with :func:`make_drop_scene`.

    class_ids (C,): object-set class ids in table order. n_hulls (C,): collision geoms per class.
    hull_verts (C, Vt, 3) float64: vertices of the convex hull of all of a class's hulls (same lowest
    point as the parts in any pose), object frame, padded by repeating the class's first vertex.
    native_models: per-class MjModel with real hulls only. mjx_template / mjx_tables: template MJX model and the (C, ...) tables of
    every model leaf that differs between classes (``mjx_leaf_index`` says which flattened leaf); None / ()
    with impl="warp". warp_models (C,): per-class MJX models with impl="warp" (of ``native_models``); () unless
    impl="warp".
    """

    config: DropConfig
    class_ids: tuple[int, ...]
    names: tuple[str, ...]
    n_hulls: tuple[int, ...]
    hull_verts: np.ndarray
    native_models: tuple[mujoco.MjModel, ...]
    mjx_template: Any
    mjx_leaf_index: tuple[int, ...]
    mjx_tables: tuple[jax.Array, ...]
    mjx_batched_paths: tuple[str, ...]
    warp_models: tuple[Any, ...] = ()

    @property
    def n_classes(self) -> int:
        return len(self.class_ids)

    def class_index(self, class_ids) -> np.ndarray:
        """Map object-set class ids (B,) to table rows (B,); raises ValueError on unknown ids."""
        ids = np.asarray(class_ids)
        if ids.ndim != 1:
            raise ValueError(f"class_ids must have shape (B,), got {ids.shape}")
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"class_ids must be integers, got dtype {ids.dtype}")
        known = np.asarray(self.class_ids)
        lut = np.full(int(known.max()) + 1, -1, np.int32)
        lut[known] = np.arange(len(known), dtype=np.int32)
        ok = (ids >= 0) & (ids < len(lut))
        rows = np.where(ok, lut[np.where(ok, ids, 0)], -1).astype(np.int32)
        if np.any(rows < 0):
            unknown = sorted({int(c) for c in ids[rows < 0]})
            raise ValueError(f"unknown class ids {unknown}; this drop scene has {list(self.class_ids)}")
        return rows

    @functools.cached_property
    def _mjx_fn(self):
        return _build_mjx_fn(self)

    @functools.cached_property
    def _warp_fns(self) -> dict:
        """impl="warp": {(class row, bucket): (jitted settle loop, batched Data template)}, filled on first use."""
        return {}

    @functools.cached_property
    def _stream(self):
        return _stream_fn(self, "slim")

    @functools.cached_property
    def _stream_full(self):
        return _stream_fn(self, "full")


def _outer_vertices(hulls) -> np.ndarray:
    pts = np.concatenate([np.asarray(h, np.float64) for h in hulls])
    return pts[ConvexHull(pts).vertices]


def _pad_rows(a: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([a, np.repeat(a[:1], n - len(a), axis=0)]) if len(a) < n else a


def make_drop_scene(classes: Sequence[Any], config: DropConfig = DropConfig(), mjx_backend: bool = True) -> DropScene:
    """Compile per-class drop models and the batched MJX tables.

    classes: object classes (``sim.objects.ObjectClass``: class_id, name, hulls, mass). mjx_backend=False
    skips the MJX tables (native-only scene). ``config.impl="warp"``: no tables; one MuJoCo Warp model per
    class instead (RuntimeError if warp-lang is missing).
    """
    classes = list(classes)
    if not classes:
        raise ValueError("make_drop_scene needs at least one object class")
    ids = [int(c.class_id) for c in classes]
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate class ids {ids}")
    for c in classes:
        _check_class(c)
    n_coll = [len(collision_hulls(c, config)) for c in classes]
    n_slots = max(n_coll)

    native = tuple(mujoco.MjModel.from_xml_string(class_mjcf(c, config)) for c in classes)
    # vertices of the convex hull of all parts: same lowest point as the parts for any pose
    outer = [_outer_vertices(c.hulls) for c in classes]
    vt = max(len(v) for v in outer)
    hull_verts = np.stack([_pad_rows(v, vt) for v in outer])

    template, leaf_index, tables, paths, warp_models = None, (), (), (), ()
    if mjx_backend and config.impl == "warp":
        warp_models = tuple(_warp_model(m) for m in native)
    elif mjx_backend:
        template, leaf_index, tables, paths = _mjx_tables(classes, config, n_slots)
    return DropScene(
        config=config,
        class_ids=tuple(ids),
        names=tuple(c.name for c in classes),
        n_hulls=tuple(n_coll),
        hull_verts=hull_verts,
        native_models=native,
        mjx_template=template,
        mjx_leaf_index=leaf_index,
        mjx_tables=tables,
        mjx_batched_paths=paths,
        warp_models=warp_models,
    )


# Leaves that may differ in shape between classes and are not used by MJX dynamics of a convex body on
# a plane (convex-convex face/edge data); they keep the template's value.
_SHAPE_FREE = ("mesh_convex", "_sizes")


def _mjx_tables(classes, cfg: DropConfig, n_slots: int):
    models = []
    for c in classes:
        models.append(mujoco.MjModel.from_xml_string(class_mjcf(c, cfg, n_slots=n_slots)))
    put = [mjx.put_model(m, impl=cfg.impl) for m in models]
    # padding hulls: margin -1e3 m so their contacts are never active (set after put_model, which
    # rejects non-zero plane-mesh margins; MJX reads geom_margin only to form includemargin)
    for i, (c, m) in enumerate(zip(classes, models)):
        pad = [m.geom(f"hull{g}").id for g in range(len(collision_hulls(c, cfg)), n_slots)]
        if pad:
            put[i] = put[i].replace(geom_margin=put[i].geom_margin.at[np.array(pad)].set(_PAD_MARGIN))
    # pad every hull slot's convex vertices to the slot's max count (repeat vertex 0)
    for s in range(n_slots):
        nmax = max(p._impl.mesh_convex[s].vert.shape[0] for p in put)
        for i, p in enumerate(put):
            cm = p._impl.mesh_convex[s]
            v = np.asarray(cm.vert)
            if v.shape[0] < nmax:
                v = np.concatenate([v, np.repeat(v[:1], nmax - v.shape[0], axis=0)])
                convex = list(p._impl.mesh_convex)
                convex[s] = cm.replace(vert=jnp.asarray(v))
                put[i] = p.tree_replace({"_impl.mesh_convex": tuple(convex)})
    flat = [jax.tree_util.tree_flatten_with_path(p) for p in put]
    leaves0 = flat[0][0]
    index, tables, paths = [], [], []
    for j, (path, leaf0) in enumerate(leaves0):
        name = jax.tree_util.keystr(path)
        vals = [np.asarray(f[0][j][1]) for f in flat]
        is_vert = "mesh_convex" in name and name.endswith(".vert")
        if any(v.shape != vals[0].shape for v in vals):
            if any(s in name for s in _SHAPE_FREE) and not is_vert:
                continue
            raise ValueError(f"MJX model leaf {name} differs in shape between classes: {[v.shape for v in vals]}")
        if all(np.array_equal(v, vals[0]) for v in vals[1:]):
            continue  # same for every class (always so with one class): stays unbatched
        if name == "._sizes":
            continue  # size bookkeeping for the C/Warp implementations; JAX dynamics never read it
        index.append(j)
        tables.append(jnp.asarray(np.stack(vals)))
        paths.append(name)
    return put[0], tuple(index), tuple(tables), tuple(paths)


# ----------------------------------------------------------------------------------------------------
# MJX backend
# ----------------------------------------------------------------------------------------------------


def chunk_motion(qpos0, qpos1, chunk_time: float, xp=np):
    """Net motion rates over a chunk: (|p1 - p0| / T m/s, rotation angle(q0 -> q1) / T rad/s).

    qpos0, qpos1 (B, 7) = (pos, quat wxyz). Angle from the chord |q1 -/+ q0| = 2 sin(angle / 4), accurate
    for small angles in float32. ``xp``: numpy or jax.numpy.
    """
    lin = xp.linalg.norm(qpos1[:, :3] - qpos0[:, :3], axis=1) / chunk_time
    dq = xp.minimum(xp.linalg.norm(qpos1[:, 3:] - qpos0[:, 3:], axis=1), xp.linalg.norm(qpos1[:, 3:] + qpos0[:, 3:], axis=1))
    ang = 4 * xp.arcsin(xp.clip(dq / 2, 0.0, 1.0)) / chunk_time
    return lin, ang


def mjx_batched_model(scene: DropScene):
    """Return ``gather(tables, cidx) -> Model`` (leaves batched (B, ...) by class row) and the vmap
    ``in_axes`` tree for that model (0 on batched leaves, None elsewhere)."""
    if scene.mjx_template is None:
        if scene.warp_models:
            raise ValueError("this drop scene uses impl='warp' (per-class Warp models, no class-batched MJX model)")
        raise ValueError("this drop scene was built with mjx_backend=False")
    leaves, treedef = jax.tree_util.tree_flatten(scene.mjx_template)
    index = scene.mjx_leaf_index
    axes = [None] * len(leaves)
    for j in index:
        axes[j] = 0
    in_axes = jax.tree_util.tree_unflatten(treedef, axes)

    def gather(tables, cidx):
        lv = list(leaves)
        for j, t in zip(index, tables):
            lv[j] = t[cidx]
        return jax.tree_util.tree_unflatten(treedef, lv)

    return gather, in_axes


def _mjx_setup(scene: DropScene):
    """What both MJX drop loops need: (config, Data template, model gather, chunks per drop, steps per chunk,
    chunk time s, step vmapped over environments with a batched model)."""
    cfg = scene.config
    gather, in_axes = mjx_batched_model(scene)
    vstep = jax.vmap(mjx.step, in_axes=(in_axes, 0))
    return cfg, scene.mjx_template, gather, cfg.n_chunks, cfg.chunk_steps, cfg.chunk_steps * cfg.timestep, vstep


def _settle_loop(cfg: DropConfig, d, advance, freeze, real=None, extra=None):
    """Chunked settle loop of a batch of B drops (inside jit), shared by the MJX-JAX and the Warp paths.

    d: batched MJX Data (qpos (B, 7)). advance(d) -> (d after one chunk, None or (lin, ang) (B,) max speeds over
    the chunk for settle_test="speed"). freeze(settled (B,), new, old) -> Data keeping old on settled rows.
    real (B,) bool: rows counted by ``stop_fraction`` (None: all). Stops after ``n_chunks`` chunks or once the
    fraction of settled or non-finite real drops reaches ``stop_fraction``. Returns (qpos (B, 7), settled (B,),
    settle time (B,) s (NaN if never), lin (B,) m/s, ang (B,) rad/s of the last simulated chunk, finite (B,),
    simulated time s), plus ``extra(final Data)`` when given."""
    b = d.qpos.shape[0]
    chunk_time = cfg.chunk_steps * cfg.timestep
    real = jnp.ones((b,), bool) if real is None else real
    n_real = jnp.maximum(jnp.sum(real.astype(jnp.float32)), 1.0)

    def body(carry):
        d, settled, t_settle, k, lin_prev, ang_prev = carry
        d_new, speeds = advance(d)
        lin, ang = chunk_motion(d.qpos, d_new.qpos, chunk_time, jnp) if speeds is None else speeds
        finite = jnp.all(jnp.isfinite(d_new.qpos), axis=1) & jnp.all(jnp.isfinite(d_new.qvel), axis=1)
        now = (lin < cfg.lin_tol) & (ang < cfg.ang_tol) & finite
        d = freeze(settled, d_new, d)  # settled drops are frozen: keep their state and last-chunk speeds
        lin, ang = jnp.where(settled, lin_prev, lin), jnp.where(settled, ang_prev, ang)
        t_now = (k + 1).astype(jnp.float32) * chunk_time
        t_settle = jnp.where(now & ~settled, t_now, t_settle)
        return d, settled | now, t_settle, k + 1, lin, ang

    def cond(carry):
        d, settled, _, k, _, _ = carry
        done = (settled | ~jnp.all(jnp.isfinite(d.qpos), axis=1)) & real
        return (k < cfg.n_chunks) & (jnp.sum(done.astype(jnp.float32)) / n_real < cfg.stop_fraction)

    z = jnp.zeros((b,), jnp.float32)
    init = (d, jnp.zeros((b,), bool), jnp.full((b,), jnp.nan, jnp.float32), jnp.int32(0), z, z)
    d, settled, t_settle, k, lin, ang = jax.lax.while_loop(cond, body, init)
    finite = jnp.all(jnp.isfinite(d.qpos), axis=1) & jnp.all(jnp.isfinite(d.qvel), axis=1)
    out = (d.qpos, settled, t_settle, lin, ang, finite, k.astype(jnp.float32) * chunk_time)
    return out if extra is None else out + (extra(d),)


def _build_mjx_fn(scene: DropScene):
    cfg, template, gather, _, chunk, _, vstep = _mjx_setup(scene)

    def run(tables, cidx, quat, pos):
        # cidx (B,) int32 rows; quat (B,4); pos (B,3)
        b = cidx.shape[0]
        mb = gather(tables, cidx)
        d0 = mjx.make_data(template, impl=cfg.impl)
        d = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), d0)
        d = d.replace(qpos=jnp.concatenate([pos, quat], axis=1).astype(d0.qpos.dtype))

        def one_step(d, _):
            d = vstep(mb, d)
            if cfg.settle_test == "displacement":
                return d, None
            return d, (jnp.linalg.norm(d.qvel[:, :3], axis=1), jnp.linalg.norm(d.qvel[:, 3:6], axis=1))

        def advance(d):  # one chunk; speeds (B,) each, max over the chunk (settle_test="speed"), else None
            d_new, speeds = jax.lax.scan(one_step, d, None, length=chunk)
            return d_new, None if speeds is None else (speeds[0].max(0), speeds[1].max(0))

        return _settle_loop(cfg, d, advance, lambda settled, new, old: jax.tree_util.tree_map(
            lambda a, o: jnp.where(settled.reshape((b,) + (1,) * (a.ndim - 1)), o, a), new, old))

    return jax.jit(run)


def drop_mjx(scene: DropScene, class_ids, quat, pos, pad_to: int | None = None) -> DropResult:
    """Settle B drops with MJX (see :func:`drop` for arguments). ``pad_to``: pad the batch to this size
    with copies of the first drop (results stripped) so varying batch sizes share one compile.
    impl="warp" (:func:`_drop_warp`): one batch per class; ``pad_to`` pads every class group to that size."""
    cidx, quat, pos = _check_inputs(scene, class_ids, quat, pos)
    b = len(cidx)
    if pad_to is not None and pad_to < b:
        raise ValueError(f"pad_to={pad_to} is smaller than the batch ({b})")
    if scene.config.impl == "warp":
        return _drop_warp(scene, cidx, quat, pos, pad_to)
    if pad_to is not None:
        extra = pad_to - b
        cidx = np.concatenate([cidx, np.repeat(cidx[:1], extra)])
        quat = np.concatenate([quat, np.repeat(quat[:1], extra, axis=0)])
        pos = np.concatenate([pos, np.repeat(pos[:1], extra, axis=0)])
    out = scene._mjx_fn(scene.mjx_tables, jnp.asarray(cidx), jnp.asarray(quat, jnp.float32),
                        jnp.asarray(pos, jnp.float32))
    qpos, settled, t_settle, lin, ang, finite, sim_time = (np.asarray(x) for x in jax.block_until_ready(out))
    qpos = qpos[:b].astype(np.float64)
    return _result(scene, cidx[:b], qpos, settled[:b], t_settle[:b], lin[:b], ang[:b], finite[:b], sim_time)


# ----------------------------------------------------------------------------------------------------
# MJX-Warp backend (impl="warp"): one Warp model and one batch per class
# ----------------------------------------------------------------------------------------------------


def _warp_model(model: mujoco.MjModel):
    """MJX model of one class with impl="warp". Solver-limit overflow prints are off (iterations /
    ls_iterations are meant to be small and hit their limit every step); buffer overflows still print."""
    require_warp("DropConfig.impl='warp'")
    return quiet_solver_limits(mjx.put_model(model, impl="warp"))


def _warp_bucket(n: int) -> int:
    """Batch size a class group of n drops is padded to: next power of two up to 16, then the next multiple
    of 1/8 of the power of two below n (< 12.5 % padding; class groups of a mixed batch differ by a few %
    and mostly share a bucket, so a new class split rarely recompiles)."""
    if n < 1:
        raise ValueError(f"class group size must be >= 1, got {n}")
    if n <= 16:
        return 1 << (n - 1).bit_length()
    step = 1 << (n.bit_length() - 4)
    return -(-n // step) * step


def _warp_fn(scene: DropScene, c: int, bp: int):
    """(jitted settle loop, batched Data template) of class row ``c`` at batch size ``bp``, cached on the scene."""
    key = (int(c), int(bp))
    if key not in scene._warp_fns:
        scene._warp_fns[key] = _build_warp_fn(scene, *key)
    return scene._warp_fns[key]


def _build_warp_fn(scene: DropScene, c: int, bp: int):
    require_warp("DropConfig.impl='warp'")
    cfg = scene.config
    chunk, wc = cfg.chunk_steps, cfg.warp_contacts
    d0 = mjx.make_data(scene.native_models[c], impl="warp", naconmax=bp * wc, njmax=cfg.efc_rows_per_contact * wc)
    d_b, batched = batch_data(d0, bp)  # only per-world leaves are batched, and only those may be frozen

    def chunk_env(mx, d):  # one environment (under vmap): chunk steps, per-step speeds for settle_test="speed"
        def one_step(d, _):
            d = mjx.step(mx, d)
            if cfg.settle_test == "displacement":
                return d, None
            return d, (jnp.linalg.norm(d.qvel[:3]), jnp.linalg.norm(d.qvel[3:6]))

        return jax.lax.scan(one_step, d, None, length=chunk)

    vchunk = jax.vmap(chunk_env, in_axes=(None, 0))

    def run(mx, d, qpos, real):
        # qpos (Bp, 7) = (pos, quat wxyz); real (Bp,) bool: False on padding rows (not counted by stop_fraction)
        d = d.replace(qpos=qpos.astype(d.qpos.dtype))

        def advance(d):  # speeds: (Bp, chunk) each -> max over the chunk
            d_new, speeds = vchunk(mx, d)
            return d_new, None if speeds is None else (speeds[0].max(1), speeds[1].max(1))

        def freeze(settled, new, old):  # per-world leaves only; the shared contact buffer is the new one
            return jax.tree.map(lambda a, o, bt: jnp.where(settled.reshape((bp,) + (1,) * (a.ndim - 1)), o, a)
                                if bt else a, new, old, batched)

        return _settle_loop(cfg, d, advance, freeze, real, extra=lambda d: d._impl.overflow)  # + Warp's overflow bits

    return jax.jit(run), d_b


def _drop_warp(scene: DropScene, cidx: np.ndarray, quat: np.ndarray, pos: np.ndarray, pad_to: int | None) -> DropResult:
    """impl="warp": settle checked drops (cidx (B,) rows, quat (B,4), pos (B,3)) one class group at a time.

    Each group is padded (copies of its first drop) to ``pad_to`` or :func:`_warp_bucket`; ``stop_fraction``
    applies per group; ``sim_time`` is the longest group's simulated time."""
    if not scene.warp_models:
        raise ValueError("this drop scene has no Warp models (built with mjx_backend=False or impl='jax')")
    b = len(cidx)
    qpos = np.concatenate([pos, quat], axis=1)  # (B, 7)
    out_q = np.full((b, 7), np.nan)
    settled, finite = np.zeros(b, bool), np.zeros(b, bool)
    t_settle, lin, ang = np.full(b, np.nan), np.zeros(b), np.zeros(b)
    sim_time = 0.0
    for c in np.unique(cidx):
        rows = np.flatnonzero(cidx == c)  # (n,) original order
        n = rows.size
        bp = pad_to if pad_to is not None else _warp_bucket(n)
        take = np.concatenate([rows, np.repeat(rows[:1], bp - n)])  # (bp,)
        fn, d = _warp_fn(scene, c, bp)
        real = np.arange(bp) < n
        with warp_memory_errors(f"{bp} drops of class row {c}"):
            res = jax.block_until_ready(fn(scene.warp_models[c], d, jnp.asarray(qpos[take], jnp.float32), jnp.asarray(real)))
        q, st, ts, ln, an, fin, t, ov = (np.asarray(x) for x in res)
        check_buffer_overflows(ov[:n], f"drops of class row {c}",
                               f"DropConfig.warp_contacts (now {scene.config.warp_contacts} per drop)")
        out_q[rows] = q[:n]
        settled[rows], t_settle[rows], lin[rows], ang[rows], finite[rows] = st[:n], ts[:n], ln[:n], an[:n], fin[:n]
        sim_time = max(sim_time, float(t))
    return _result(scene, cidx, out_q, settled, t_settle, lin, ang, finite, np.float32(sim_time))


def _stream_fn(scene: DropScene, carry: str = "slim"):
    """jit of the streaming drop loop (see :func:`drop_mjx_stream`); shapes (N drops, S slots) are static.

    carry="slim": the loops carry only the state MJX reads from the previous step (qpos, qvel, qacc_warmstart,
    time) and rebuild the rest of ``Data`` from a constant template each step (everything else is recomputed
    by ``mjx.step``), so far less memory moves per step; "full" carries the whole ``Data``."""
    if carry not in ("slim", "full"):
        raise ValueError(f"carry must be 'slim' or 'full', got {carry!r}")
    cfg, template, gather, n_chunks, chunk, chunk_time, vstep = _mjx_setup(scene)
    slim = carry == "slim"

    def run(tables, cidx_all, qpos_all, n_slots):
        n = cidx_all.shape[0]
        s = n_slots
        d0 = mjx.make_data(template, impl=cfg.impl)
        fresh = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (s,) + x.shape), d0)

        def pack(d):
            return (d.qpos, d.qvel, d.qacc_warmstart, d.time) if slim else d

        def unpack(st):
            return fresh.replace(qpos=st[0], qvel=st[1], qacc_warmstart=st[2], time=st[3]) if slim else st

        def qpos_qvel(st):
            return (st[0], st[1]) if slim else (st.qpos, st.qvel)

        first = jnp.arange(s, dtype=jnp.int32)
        slot_drop = jnp.where(first < n, first, -1)
        st = pack(fresh.replace(qpos=qpos_all[jnp.clip(first, 0, n - 1)].astype(d0.qpos.dtype)))
        z = jnp.zeros((n,), jnp.float32)
        out = dict(qpos=jnp.zeros((n, qpos_all.shape[1]), d0.qpos.dtype), settled=jnp.zeros((n,), bool),
                   t_settle=jnp.full((n,), jnp.nan, jnp.float32), lin=z, ang=z, finite=jnp.zeros((n,), bool), t_sim=z)

        def body(carry):
            st, slot_drop, k, nxt, out, n_steps = carry
            live = slot_drop >= 0
            mb = gather(tables, cidx_all[jnp.clip(slot_drop, 0, n - 1)])

            def one_step(sst, _):
                dd = vstep(mb, unpack(sst))
                if cfg.settle_test == "displacement":
                    return pack(dd), None
                return pack(dd), (jnp.linalg.norm(dd.qvel[:, :3], axis=1), jnp.linalg.norm(dd.qvel[:, 3:6], axis=1))

            st_new, speeds = jax.lax.scan(one_step, st, None, length=chunk)
            (qpos0, _), (qpos1, qvel1) = qpos_qvel(st), qpos_qvel(st_new)
            if cfg.settle_test == "displacement":
                lin, ang = chunk_motion(qpos0, qpos1, chunk_time, jnp)
            else:
                lin, ang = speeds[0].max(0), speeds[1].max(0)
            finite = jnp.all(jnp.isfinite(qpos1), axis=1) & jnp.all(jnp.isfinite(qvel1), axis=1)
            k = k + 1
            settled = (lin < cfg.lin_tol) & (ang < cfg.ang_tol) & finite
            done = live & (settled | ~finite | (k >= n_chunks))
            # finished drops: write their result (slots without a drop write out of bounds: dropped)
            idx = jnp.where(done, slot_drop, n)
            t_now = k.astype(jnp.float32) * chunk_time
            out = dict(
                qpos=out["qpos"].at[idx].set(qpos1, mode="drop"),
                settled=out["settled"].at[idx].set(settled, mode="drop"),
                t_settle=out["t_settle"].at[idx].set(jnp.where(settled, t_now, jnp.nan), mode="drop"),
                lin=out["lin"].at[idx].set(lin, mode="drop"), ang=out["ang"].at[idx].set(ang, mode="drop"),
                finite=out["finite"].at[idx].set(finite, mode="drop"), t_sim=out["t_sim"].at[idx].set(t_now, mode="drop"))
            # refill finished slots with the next drops of the queue
            new = nxt + jnp.cumsum(done.astype(jnp.int32)) - 1
            refill = done & (new < n)
            slot_drop = jnp.where(refill, new, jnp.where(done, -1, slot_drop))
            nxt = jnp.minimum(nxt + jnp.sum(done.astype(jnp.int32)), n)
            init = pack(fresh.replace(qpos=qpos_all[jnp.clip(new, 0, n - 1)].astype(d0.qpos.dtype)))
            st = jax.tree_util.tree_map(
                lambda a, b: jnp.where(refill.reshape((s,) + (1,) * (a.ndim - 1)), a, b), init, st_new)
            k = jnp.where(done, 0, k)
            return st, slot_drop, k, nxt, out, n_steps + chunk

        def cond(carry):
            return jnp.any(carry[1] >= 0)

        init = (st, slot_drop, jnp.zeros((s,), jnp.int32), jnp.int32(min(s, n)), out, jnp.int32(0))
        _, _, _, _, out, n_steps = jax.lax.while_loop(cond, body, init)
        return out, n_steps

    return jax.jit(run, static_argnums=(3,))


def drop_mjx_stream(scene: DropScene, class_ids, quat, pos, slots: int, carry: str = "slim") -> DropResult:
    """Settle N drops with MJX through ``slots`` parallel environments, refilling each environment with the
    next queued drop as soon as its drop is done (settled, non-finite or at ``max_time``), all on the device.

    Same per-drop semantics as :func:`drop_mjx` with ``stop_fraction=1`` (settle test per chunk, a drop ends at
    its first settled chunk or after ``max_time``), but the device never waits for the slowest drop of a batch:
    every simulated step belongs to a drop that is still moving (until the queue runs dry at the end).
    ``stop_fraction`` does not apply. ``sim_time`` is the simulated time of the whole stream (s). ``carry``:
    "slim" (loops carry qpos, qvel, qacc_warmstart, time only) or "full" (the whole MJX ``Data``); same results."""
    if scene.config.impl == "warp":
        raise NotImplementedError(
            "drop_mjx_stream is not wired for DropConfig.impl='warp' (Warp needs one model per class, the stream refills "
            "environments with any class); use the batched drop_mjx / drop(..., slots=None)")
    cidx, quat, pos = _check_inputs(scene, class_ids, quat, pos)
    if slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    if carry not in ("slim", "full"):
        raise ValueError(f"carry must be 'slim' or 'full', got {carry!r}")
    n = len(cidx)
    qpos = np.concatenate([pos, quat], axis=1)
    fn = scene._stream if carry == "slim" else scene._stream_full
    out, n_steps = fn(scene.mjx_tables, jnp.asarray(cidx), jnp.asarray(qpos, jnp.float32), int(min(slots, n)))
    out = {k: np.asarray(v) for k, v in jax.block_until_ready(out).items()}
    sim_time = np.float32(int(n_steps) * scene.config.timestep)
    res = _result(scene, cidx, out["qpos"].astype(np.float64), out["settled"], out["t_settle"], out["lin"], out["ang"],
                  out["finite"], sim_time)
    return res


# ----------------------------------------------------------------------------------------------------
# Native backend
# ----------------------------------------------------------------------------------------------------


def drop_native(scene: DropScene, class_ids, quat, pos, nthread: int | None = None) -> DropResult:
    """Settle B drops with native MuJoCo on ``nthread`` threads (default: all cores) via mujoco.rollout.

    Same chunked settle test, freezing and stop rule as MJX; a settled drop stops being simulated.
    """
    cidx, quat, pos = _check_inputs(scene, class_ids, quat, pos)
    cfg = scene.config
    b = len(cidx)
    nthread = nthread or os.cpu_count() or 1
    qpos = np.concatenate([pos, quat], axis=1)
    qvel = np.zeros((b, 6))
    settled = np.zeros(b, bool)
    t_settle = np.full(b, np.nan)
    lin = np.zeros(b)
    ang = np.zeros(b)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    k_max = 0
    models = scene.native_models
    nstate = [mujoco.mj_stateSize(m, spec) for m in models]
    active = np.ones(b, bool)
    k = 0
    with _rollout_pool(nthread) as pool:
        datas = {}
        while k < cfg.n_chunks and active.any() and np.mean(~active) < cfg.stop_fraction:
            for c in np.unique(cidx[active]):
                rows = np.flatnonzero(active & (cidx == c))
                m = models[c]
                if c not in datas:
                    datas[c] = [mujoco.MjData(m) for _ in range(nthread)]
                nq, nv = m.nq, m.nv
                state0 = np.zeros((rows.size, nstate[c]))
                state0[:, 0] = k * cfg.chunk_steps * cfg.timestep
                state0[:, 1:1 + nq] = qpos[rows]
                state0[:, 1 + nq:1 + nq + nv] = qvel[rows]
                traj, _ = pool.rollout(m, datas[c], state0, nstep=cfg.chunk_steps)
                if cfg.settle_test == "displacement":
                    lin[rows], ang[rows] = chunk_motion(qpos[rows], traj[:, -1, 1:1 + nq], cfg.chunk_steps * cfg.timestep)
                else:
                    v = traj[:, :, 1 + nq:1 + nq + nv]
                    lin[rows] = np.linalg.norm(v[:, :, :3], axis=2).max(1)
                    ang[rows] = np.linalg.norm(v[:, :, 3:6], axis=2).max(1)
                qpos[rows] = traj[:, -1, 1:1 + nq]
                qvel[rows] = traj[:, -1, 1 + nq:1 + nq + nv]
            k += 1
            rows = np.flatnonzero(active)
            fin = np.all(np.isfinite(qpos[rows]), 1) & np.all(np.isfinite(qvel[rows]), 1)
            ok = (lin[rows] < cfg.lin_tol) & (ang[rows] < cfg.ang_tol) & fin
            settled[rows[ok]] = True
            t_settle[rows[ok]] = k * cfg.chunk_steps * cfg.timestep
            active[rows[ok | ~fin]] = False
    k_max = k
    finite = np.all(np.isfinite(qpos), 1) & np.all(np.isfinite(qvel), 1)
    return _result(scene, cidx, qpos, settled, t_settle, lin, ang, finite,
                   np.float32(k_max * cfg.chunk_steps * cfg.timestep))


class _rollout_pool:
    def __init__(self, nthread):
        from mujoco import rollout

        self.r = rollout.Rollout(nthread=nthread) if nthread > 1 else None
        self._rollout = rollout.rollout

    def __enter__(self):
        return self

    def rollout(self, m, datas, state0, nstep):
        if self.r is None:
            return self._rollout(m, datas[:1], state0, nstep=nstep)
        return self.r.rollout(m, datas, state0, nstep=nstep)

    def __exit__(self, *exc):
        if self.r is not None:
            self.r.close()


# ----------------------------------------------------------------------------------------------------
# Shared
# ----------------------------------------------------------------------------------------------------


def _check_inputs(scene: DropScene, class_ids, quat, pos):
    cidx = scene.class_index(class_ids)
    b = len(cidx)
    if b == 0:
        raise ValueError("empty batch: class_ids has no drops")
    quat = np.asarray(quat, dtype=np.float64)
    pos = np.asarray(pos, dtype=np.float64)
    if quat.shape != (b, 4):
        raise ValueError(f"quat must have shape (B, 4) = ({b}, 4) (wxyz), got {quat.shape}")
    if pos.shape != (b, 3):
        raise ValueError(f"pos must have shape (B, 3) = ({b}, 3) (m), got {pos.shape}")
    if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(pos))):
        bad = np.flatnonzero(~(np.isfinite(quat).all(1) & np.isfinite(pos).all(1)))
        raise ValueError(f"release pose is NaN/inf for drops {bad[:10].tolist()}")
    norm = np.linalg.norm(quat, axis=1)
    if np.any(np.abs(norm - 1) > 1e-3):
        bad = np.flatnonzero(np.abs(norm - 1) > 1e-3)
        raise ValueError(f"release quaternions must be unit (wxyz); drops {bad[:10].tolist()} have norms {norm[bad[:10]]}")
    quat = quat / norm[:, None]
    low = min_vertex_height(scene, cidx, quat, pos) - scene.config.table_z
    if np.any(low < -1e-4):
        bad = np.flatnonzero(low < -1e-4)
        raise ValueError(
            f"release pose penetrates the table for drops {bad[:10].tolist()} (lowest vertex {low[bad[:10]]} m "
            f"below z={scene.config.table_z}); release above the table"
        )
    return cidx, quat, pos


def min_vertex_height(scene: DropScene, cidx: np.ndarray, quat: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """World z (m) of the lowest hull vertex of each drop; cidx (B,) table rows, quat (B,4) wxyz, pos (B,3)."""
    quat = np.asarray(quat, np.float64)
    if quat.ndim != 2 or quat.shape[1] != 4:
        raise ValueError(f"quat must have shape (B, 4), got {quat.shape}")
    cidx = np.asarray(cidx)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    w, x, y, z = q.T
    r3 = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1)  # third row of R (B,3)
    low = np.full(len(cidx), np.nan)
    for c in np.unique(cidx):  # one small matmul per class
        rows = cidx == c
        r, v = r3[rows], scene.hull_verts[c]  # broadcasting, not BLAS: small, and BLAS threads contend
        low[rows] = (r[:, 0:1] * v[:, 0] + r[:, 1:2] * v[:, 1] + r[:, 2:3] * v[:, 2]).min(1)
    return low + np.asarray(pos, np.float64)[:, 2]


def _result(scene, cidx, qpos, settled, t_settle, lin, ang, finite, sim_time) -> DropResult:
    quat = qpos[:, 3:7]
    n = np.linalg.norm(quat, axis=1, keepdims=True)
    quat = np.where(np.isfinite(n) & (n > 0), quat / np.where(n > 0, n, 1), np.nan)
    low = min_vertex_height(scene, cidx, quat, qpos[:, :3])
    pen = np.where(finite, np.maximum(0.0, scene.config.table_z - low), np.nan)
    return DropResult(
        class_id=np.asarray(scene.class_ids, np.int64)[cidx],
        quat=quat,
        pos=qpos[:, :3].copy(),
        settled=np.asarray(settled, bool) & np.asarray(finite, bool),
        settle_time=np.asarray(t_settle, np.float64),
        lin_speed=np.asarray(lin, np.float64),
        ang_speed=np.asarray(ang, np.float64),
        penetration=pen,
        finite=np.asarray(finite, bool),
        sim_time=np.asarray(sim_time, np.float64),
    )


def resolve_backend(scene: DropScene, backend: str = "auto") -> str:
    """The drop backend to run: ``backend`` itself, or for "auto" the measured faster one for ``scene`` here.

    Measured on one H100 host with 16 Xeon cores (experiments/README.md): MJX-JAX streaming 90.9k-103.5k drops/s
    (9.8-11.1x native on all 16 cores), MJX on MuJoCo Warp 34.5k-44.5k (4.6-6.3x); on a CPU-only JAX native
    MuJoCo is hundreds of times faster than MJX. So "auto" is "mjx" when JAX has a GPU and the scene has MJX
    tables or Warp models (``make_drop_scene(mjx_backend=True)``), else "mujoco"."""
    if backend not in ("auto", "mjx", "mujoco"):
        raise ValueError(f"backend must be 'auto', 'mjx' or 'mujoco', got {backend!r}")
    if backend != "auto":
        return backend
    has_mjx = scene.mjx_template is not None or bool(scene.warp_models)
    return "mjx" if has_mjx and jax.default_backend() == "gpu" else "mujoco"


def drop(scene: DropScene, class_ids, quat, pos, backend: str = "auto", **kw) -> DropResult:
    """Release B objects and settle them on the table.

    class_ids (B,) int: object-set class ids (mixed classes allowed). quat (B,4) wxyz unit, pos (B,3) m:
    release pose of the object frame in the world (must not penetrate the table). backend: "auto" (the
    measured faster one here, :func:`resolve_backend`) | "mjx" | "mujoco". ``slots=S`` (mjx): stream the
    drops through S refilled environments (:func:`drop_mjx_stream`; the fastest on the H100); ignored by
    native. ``nthread`` (native): threads. Returns a :class:`DropResult`. Raises ValueError on bad shapes,
    NaN poses, unknown ids.
    """
    slots, nthread = kw.pop("slots", None), kw.pop("nthread", None)  # one backend's options, ignored by the other
    if resolve_backend(scene, backend) == "mujoco":
        for k in ("pad_to", "carry"):  # MJX options
            kw.pop(k, None)
        return drop_native(scene, class_ids, quat, pos, nthread=nthread, **kw)
    if slots is not None:
        return drop_mjx_stream(scene, class_ids, quat, pos, slots=slots, **kw)
    return drop_mjx(scene, class_ids, quat, pos, **kw)


def sample_release_poses(key: jax.Array, scene: DropScene, class_ids, clearance: tuple[float, float] = (0.02, 0.10),
                         xy_half_range: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform random orientations, lowest vertex ``clearance`` (m, uniform in [lo, hi]) above the table.

    Returns quat (B,4) wxyz and pos (B,3) m (x, y uniform in +-xy_half_range).
    """
    from mf import geometry as geo

    lo, hi = clearance
    if not 0 <= lo <= hi:
        raise ValueError(f"clearance must satisfy 0 <= lo <= hi, got {clearance}")
    cidx = scene.class_index(class_ids)
    b = len(cidx)
    if b == 0:
        raise ValueError("empty batch: class_ids has no drops")
    kq, kz, kxy = jax.random.split(key, 3)
    quat = np.asarray(geo.random_quat(kq, (b,)), np.float64)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    gap = np.asarray(jax.random.uniform(kz, (b,), minval=lo, maxval=hi), np.float64)
    xy = np.asarray(jax.random.uniform(kxy, (b, 2), minval=-xy_half_range, maxval=xy_half_range), np.float64)
    low = min_vertex_height(scene, cidx, quat, np.zeros((b, 3)))
    pos = np.concatenate([xy, (scene.config.table_z + gap - low)[:, None]], axis=1)
    return quat, pos
