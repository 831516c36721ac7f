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
  The loops are fused into one jit each (:mod:`sim.drops.mjx_loops`), built from the step primitives of
  :mod:`sim.backends` (``select_rows``; Warp: ``put_warp_model``, ``make_warp_data``).
* ``mjx`` with ``DropConfig.impl="warp"`` -- MuJoCo Warp through MJX (needs ``warp-lang``). Warp cannot
  batch a per-class model, so the drops are grouped by class: one Warp model per class (real hulls, as
  native) and one batch per class, each running the same chunked settle loop (settle test, freezing,
  ``stop_fraction`` per class group); results are scattered back to the request order. Each class group is
  padded to a bucket size (:func:`_warp_bucket`, or ``pad_to``) and its compiled loop is cached on the
  scene per (class, bucket) (:mod:`sim.drops.warp_loops`). Streaming (:func:`drop_mjx_stream`) is not wired for Warp.
* ``mujoco`` -- native MuJoCo on all CPU cores through ``mujoco.rollout`` (``sim.backends.native.RolloutPool``),
  with the same chunking, freezing and stop rule; settled drops leave the active set (:mod:`sim.drops.native`).

Modules: :mod:`sim.drops.config` (DropConfig, DropResult), :mod:`sim.drops.model` (per-class models, DropScene),
:mod:`sim.drops.common` (input checks, results) and the three loop modules above.

Why one body per environment rather than one body per class in each environment (K drops per env):
any class mix packs into a batch with no dummy drops (a K-slot env wastes slots when the request mix is
uneven), the per-drop cost does not grow with the number of classes (MJX-JAX builds a dense
nefc x nv Jacobian and nv x nv Newton system per environment, nv = 6K), and compile time stays that
of a single body. Measured in ``experiments/bench_drops.py`` (levers ``layout_single`` / ``layout_multi``).

Frames and units: the body frame *is* the object (CAD/mesh) frame; poses are (quat wxyz, pos m) of the
object frame in the world; the table is the plane z = ``table_z`` with +z up; speeds in m/s and rad/s.

    scene = make_drop_scene(load_object_set("primitives").classes, DropConfig())
    quat, pos = sample_release_poses(key, scene, class_ids)
    res = drop(scene, class_ids, quat, pos)   # DropResult, numpy arrays (B, ...); backend "auto": MJX on a GPU
"""

from __future__ import annotations

import jax
import numpy as np

from sim import backends
from sim.drops.common import _check_inputs, _result, min_vertex_height
from sim.drops.config import DropConfig, DropResult, chunk_motion
from sim.drops.mjx_loops import drop_mjx, drop_mjx_stream
from sim.drops.model import DropScene, class_mjcf, collision_hulls, make_drop_scene, mjx_batched_model
from sim.drops.native import drop_native

__all__ = [
    "DropConfig",
    "DropScene",
    "DropResult",
    "GPU_FASTER",
    "backend_for",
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
_ = (_check_inputs, _result)  # re-exported for scripts that build their own loops


GPU_FASTER = ("jax", "warp")  # MJX implementations measured faster than native for drops on a GPU, in order
# (experiments/README.md, bench_drops)


def backend_for(scene: DropScene, backend: str = "auto") -> backends.Resolved:
    """:func:`sim.backends.resolve` for ``scene``: its ``DropConfig.impl``, "auto" native without MJX models."""
    has_mjx = scene.mjx_template is not None or bool(scene.warp_models)
    return backends.resolve(backend, scene.config.impl, gpu_faster=GPU_FASTER, mjx_ready=has_mjx)


def drop(scene: DropScene, class_ids, quat, pos, backend: str = "auto", **kw) -> DropResult:
    """Release B objects and settle them on the table.

    class_ids (B,) int: object-set class ids (mixed classes allowed). quat (B,4) wxyz unit, pos (B,3) m:
    release pose of the object frame in the world (must not penetrate the table). backend: "auto" (the
    measured faster one here, :func:`backend_for`) | "mjx" | "mujoco". ``slots=S`` (mjx): stream the
    drops through S refilled environments (:func:`drop_mjx_stream`; the fastest measured, experiments/README.md); ignored by
    native. ``devices=N`` (mjx, batched): the batch split over N local devices (0: all; :func:`drop_mjx`); ignored by
    native. ``nthread`` (native): threads. Returns a :class:`DropResult`. Raises ValueError on bad shapes,
    NaN poses, unknown ids.
    """
    slots, nthread = kw.pop("slots", None), kw.pop("nthread", None)  # one backend's options, ignored by the other
    if backend_for(scene, backend).impl is backends.Impl.NATIVE:
        for k in ("pad_to", "carry", "devices"):  # MJX options
            kw.pop(k, None)
        return drop_native(scene, class_ids, quat, pos, nthread=nthread, **kw)
    if slots is not None:
        if kw.get("devices", 1) != 1:
            raise ValueError("devices= splits the batched MJX drop loop over devices; the streaming loop (slots=) runs "
                             "on one device: leave out one of them")
        kw.pop("devices", None)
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
