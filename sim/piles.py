"""Batched pile generation: drop objects into a temporary bin, settle, remove the bin, settle again.

Pipeline (MoreFusion thesis data generation)
--------------------------------------------
1. :func:`sample_pile_specs` (host numpy, backend independent): pile ``i`` of a job with ``seed`` uses
   ``np.random.default_rng([seed, i])``: ``objects_per_pile`` DISTINCT classes of the set (like
   YCB-Video scenes) and, for each, an orientation uniform on SO(3) and a drop position. Objects are
   stacked in vertical layers (layer height = 2 x the object's bounding radius, gap ``drop_gap``) so no
   two start interpenetrating; their centres are uniform in ``drop_xy_fraction`` of the bin's inner
   footprint (minus their radius). So a seed gives the same PileSpec whichever backend runs it, and
   pile ``i`` does not depend on how piles are batched or sharded.
2. :func:`generate_piles`: drop phase with the bin (mocap walls) present, then the bin is moved away
   (``scene.BIN_AWAY``) and the pile settles again. Each phase runs in chunks of ``chunk_steps``; after
   each chunk of the drop phase a pile whose max object speed is below ``speed_threshold`` has its bin
   removed. In the settle phase that speed criterion starts an *at-rest check* (:func:`rest_motion`): the
   state is recorded and the pile simulated ``rest_seconds`` further; if every object moved less than
   ``rest_translation`` and turned less than ``rest_rotation_deg``, the pile is *settled* at the recorded
   state and frozen (no longer stepped), else it keeps settling and checks again (a speed bound seen once
   let slowly tipping or creeping piles through). A phase stops when all piles are settled or ``drop_steps``
   / ``settle_steps`` (checks included) are reached. Speed of an object = ``|v_origin| + |omega| * r`` with
   ``r`` the largest distance of a hull vertex from the body origin: an upper bound of the speed of any
   point of the object.
3. Region check: an object is *inside* when its centre (hull bounding-box centre) lies within the bin
   footprint + ``region_margin`` in x and y and above the floor. Piles with outside objects get those
   objects re-sampled (``np.random.default_rng([seed, i, retry])``, same layer height, new xy and
   rotation) and the WHOLE pile is re-simulated from the drop (objects are never re-dropped into a
   spread pile, where re-inserting the bin walls would cut through objects). At most ``max_retries``
   retries; ``replaced`` counts re-sampled objects.
4. Outputs (:class:`PileResult`): class ids, world poses, top-down visibility (visible pixels / pixels
   when rendered alone, ``mujoco.Renderer`` segmentation from camera ``top``), stable flag (the
   at-rest check of the last settle phase passed) and diagnostics.

Model design (measured choice, see ``experiments/bench_piles.py``)
------------------------------------------------------------------
MJX needs one model for the whole batch. Default (``composition="per_pile"`` in the CLIs): the physics
model has ONE SLOT PER CLASS of the object set (``sim.scene.build_scene(object_set.classes,
visual=False)``); a pile uses ``objects_per_pile`` distinct classes and the unused slots are parked
upright on the floor far from the bin, 1 m apart (``PARK_ORIGIN``), touching nothing but the floor.
Both backends step the very same ``MjModel`` (MJX via ``mjx.put_model``), so their difference is the
solver implementation only. Cost: MJX-JAX has no dynamic broadphase and allocates constraint rows for
every candidate pair; its own collision driver compiles one collision function per distinct (mesh,
mesh) pair, so compile time grew with the square of the number of hulls (8 convex objects: 45 functions,
CPU trace 25 s + compile 127 s). The default ``mjx_collision="grouped"`` (:class:`_GroupedCollision`)
groups pairs by padded mesh shape instead (8 convex primitives: 7 functions with the default vertex-count
buckets, 10 with exact shapes, 3 with ``mjx_pad="max"``; YCB: 3), with the same contacts (``tests/test_piles.py``), and applies ``SceneOptions.max_contact_points``
/ ``max_geom_pairs`` to those groups. Lever measurements: ``experiments/README.md`` ("Lever table").
Lever ``composition="per_batch"`` (:func:`batch_composition`): one class combination per batch, model
with only those N objects (no parked slots), one compile per combination. Native MuJoCo has a real
broadphase and sparse solver, so parked slots cost it little.
Rendering uses a second model with the visual meshes and the same qpos layout.

Backend agreement, measured (dev CPU, ``experiments.bench_piles batches=[32] classes=[2,3,7]
objects_per_pile=2``): 32 piles, both backends 100 % stable and inside, max penetration 0.47 / 0.38 mm,
mean object height 4.85 / 4.84 cm (difference 0.01 cm); native 16.8k env-steps/s on 2 shared cores,
MJX on CPU (XLA -O0) 145 raw env-steps/s after a 125 s compile: MJX is for the GPU.

Backends (same function, ``backend=``)
-------------------------------------
* ``"mujoco"``: native MuJoCo, ``mujoco.rollout.Rollout`` with ``nthread`` threads (default all CPU
  cores, one MjData per thread); only unsettled piles are stepped.
* ``"mjx"``: ``mjx.put_model`` + ``jit(vmap(lax.scan(mjx.step)))`` over the whole batch; settled piles
  are frozen with ``where`` (fixed shapes), so a pile's result does not depend on its batch mates.
  ``PileParams.mjx_collision="warp"`` runs the same loop on MJX's MuJoCo Warp implementation
  (``impl="warp"``: MuJoCo's own algorithms with a dynamic broadphase; needs ``warp-lang``). On the
  dev CPU it reproduced the native piles (same settle steps, heights within 1e-7 m), where MJX-JAX differs.
  Warp has fixed buffers: ``PileParams.warp_contacts`` contacts per world (default 12 per object slot); a pile that
  overflows them raises. Warp is fast only in large batches (:func:`default_batch`).
* ``"auto"`` (:func:`resolve_backend`, the CLIs' default): the measured faster of the two here. On one H100
  host with 16 cores, MJX on Warp in batch mode ran 1.27x native at 1024 piles, 2.5x at 4096 and 3.0x at
  6144-7168 (YCB piles: 5x); MJX-JAX ran 0.27x. On an H200 host whose CPU runs native 2.6x faster, Warp streamed
  (below) ran 2.8x native (YCB 2.9x) and batch mode 1.35x.
* ``slots=S`` (:meth:`PileGenerator.simulate_stream`, either backend): the piles stream through S worlds, each
  pile through its own phases, with the same per-pile results. In batch mode MJX computed 2.75x the env-steps
  the piles needed (frozen piles, phase boundaries that wait for the slowest pile); streaming 8 piles per world
  computed 1.2x, and ran 2.05x batch mode's piles/s on Warp (:func:`default_slots`, :func:`default_batch`).
* Measuring (penetration, visibility renders: 1 + N per pile, one thread each) and pile sampling run in
  spawned processes: :class:`PileWorkers`.

Units: metres, seconds, radians; quaternions (w, x, y, z), poses ``T_world_obj`` of the object frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing as mp
import os
import time
from typing import Any, Sequence

import mujoco
import numpy as np

from sim import scene as scn
from sim._warp import batch_data, check_buffer_overflows, quiet_solver_limits, require_warp, warp_available, warp_memory_errors

log = logging.getLogger(__name__)  # compile times of the MJX programs (INFO)

# per-pile diagnostics of PileGenerator.simulate (each (B,)): what PileGenerator.measure reads
DIAG_KEYS = ("steps", "replaced", "retries", "max_speed", "at_rest", "rest_checks", "rest_translation", "rest_rotation")
PARK_ORIGIN = np.array([3.0, 3.0])  # xy of the first parked slot (m); slot s at +s m in x
MJX_COLLISION_MODES = ("grouped", "mjx", "warp")
PAD_MODES = ("exact", "ebucket", "bucket", "max")  # padding of meshes for the grouped MJX collision
# MuJoCo Warp's fixed contact buffer per pile object. Native MuJoCo peaks at 44 contacts / 176 constraint rows per
# 8-object pile (128 piles each of the primitives and the YCB set, sampled every 5 steps): 96 per pile leaves 2.2x.
# Smaller buffers let a batch grow: on an 80 GB H100, 4096 piles ran out of memory at 256 contacts and ran at 96.
# A pile that overflows the buffer raises (sim._warp.check_buffer_overflows), it is never silently wrong.
WARP_CONTACTS_PER_OBJECT = 12
# How MuJoCo Warp runs inside JAX (MJX's graph_mode): "warp" (MJX's GPU default: Warp captures a CUDA graph and
# replays it for matching buffer addresses) | "warp_staged" / "warp_staged_ex" (one graph on staging buffers, copies
# inside / outside it) | "none" (no graph, kernels launched one by one) | "default" (MJX's choice: "warp" on a GPU,
# JAX's capture on a CPU). A lever to measure on the GPU (experiments/README.md, session 6).
WARP_GRAPH_MODES = ("default", "warp", "warp_staged", "warp_staged_ex", "none")
# Segmentation renders label pixels with an mjtObj; compare against a plain int: numpy compares an array with the
# pybind enum object element by element in Python (30 ms for a 128 x 128 image, 0.02 ms with the int)
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)


def _pose_for_render(m: mujoco.MjModel, d: mujoco.MjData) -> None:
    """Geom, camera and light poses of d.qpos / d.mocap_pos: all that ``Renderer.update_scene`` reads. Unlike
    ``mj_forward`` it skips collision detection and the constraint solver (which a pile's contacts make costly)."""
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)


@dataclasses.dataclass(frozen=True)
class PileParams:
    """Static pile-generation settings (SI units)."""

    objects_per_pile: int = 5
    bin: scn.BinSpec = scn.BinSpec(half_size=(0.15, 0.15))
    region_margin: float = 0.05  # m beyond the bin footprint that still counts as inside
    drop_xy_fraction: float = 0.7  # object centres uniform in this fraction of the free footprint
    drop_gap: float = 0.01  # m between stacked drop layers (and above the floor)
    chunk_steps: int = 50  # steps between settle checks
    drop_steps: int = 1000  # max steps with the bin
    settle_steps: int = 1500  # max steps after the bin is removed
    speed_threshold: float = 1e-2  # m/s, below this a pile's at-rest check starts (settled below this if rest_seconds=0)
    rest_seconds: float = 1.0  # s simulated further by the at-rest check (rounded up to chunks; 0: no check)
    rest_translation: float = 0.002  # m, an object at rest moves less than this over rest_seconds
    rest_rotation_deg: float = 2.0  # deg, an object at rest turns less than this over rest_seconds
    stop_fraction: float = 1.0  # a phase ends once this fraction of its piles is settled (rest: unstable / not settled)
    max_retries: int = 5  # re-samplings of objects that end outside the region
    fill_fraction: float = 0.5  # max (sum of object bbox volumes) / (bin volume)
    collision: str = "hulls"  # "hulls" (all ObjectClass.hulls) | "convex" (one hull per object)
    options: scn.SceneOptions = scn.SceneOptions()
    render_size: int = 128  # px, square top-down visibility renders
    mjx_collision: str = "grouped"  # MJX backend: "grouped" (pairs grouped by padded mesh shape) | "mjx" (MJX's driver)
    # | "warp" (MuJoCo Warp through MJX, impl="warp": its own broadphase / collision / solver; needs warp-lang)
    warp_contacts: int = 0  # "warp": contacts per world (the batch shares naconmax = B x this), njmax = 4 x this rows;
    # 0: WARP_CONTACTS_PER_OBJECT x the objects in a world, parked slots included (see warp_contacts_per_world)
    warp_graph_mode: str = "default"  # "warp": one of WARP_GRAPH_MODES
    mjx_donate: bool = True  # MJX: donate the batch state to each chunk program (XLA reuses its buffers in place, so
    # Warp's default graph mode sees the same buffer addresses again and replays its graphs instead of capturing more;
    # H200, Warp, 24576 piles through 6144 worlds: 251.5 piles/s donated against 239.4 not)
    mjx_pad: str = "bucket"  # grouped MJX collision: "exact" shapes | "ebucket" (edge-count buckets 12/24/48/96/..) |
    # "bucket" (vertex-count buckets 8/16/32/..) | "max" (one shape for all meshes)

    @property
    def rest_steps(self) -> int:
        """Physics steps of the at-rest check: ``rest_seconds`` rounded up to whole chunks (0: no check)."""
        n = int(np.ceil(self.rest_seconds / self.options.timestep - 1e-6))
        return -(-n // self.chunk_steps) * self.chunk_steps

    def warp_contacts_per_world(self, n_slots: int) -> int:
        """Contacts per world in MuJoCo Warp's buffer, for a model of ``n_slots`` object slots: ``warp_contacts`` or,
        if 0, WARP_CONTACTS_PER_OBJECT per slot. Parked slots (per-pile composition: a slot for every class) rest on
        the floor and have contacts too; with a slot per pile object (per-batch composition) this is 12 per object."""
        if n_slots < self.objects_per_pile:
            raise ValueError(f"n_slots={n_slots} is fewer than objects_per_pile={self.objects_per_pile}")
        return self.warp_contacts or WARP_CONTACTS_PER_OBJECT * int(n_slots)

    def __post_init__(self):
        if self.objects_per_pile < 1:
            raise ValueError(f"objects_per_pile must be >= 1, got {self.objects_per_pile}")
        if self.chunk_steps < 1 or self.drop_steps < 1 or self.settle_steps < 1:
            raise ValueError("chunk_steps, drop_steps and settle_steps must be >= 1")
        if not self.speed_threshold > 0:
            raise ValueError(f"speed_threshold must be > 0 m/s, got {self.speed_threshold}")
        if not (self.rest_seconds >= 0 and self.rest_translation > 0 and self.rest_rotation_deg > 0):
            raise ValueError(f"rest_seconds must be >= 0 s (0: no at-rest check), rest_translation > 0 m and "
                             f"rest_rotation_deg > 0 deg; got {self.rest_seconds}, {self.rest_translation}, "
                             f"{self.rest_rotation_deg}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if not 0 < self.stop_fraction <= 1:
            raise ValueError(f"stop_fraction must be in (0, 1], got {self.stop_fraction}")
        if not 0 < self.drop_xy_fraction <= 1:
            raise ValueError(f"drop_xy_fraction must be in (0, 1], got {self.drop_xy_fraction}")
        if self.collision not in ("hulls", "convex"):
            raise ValueError(f"collision must be 'hulls' or 'convex', got {self.collision!r}")
        if self.mjx_collision not in MJX_COLLISION_MODES:
            raise ValueError(f"mjx_collision must be one of {MJX_COLLISION_MODES}, got {self.mjx_collision!r}")
        if self.warp_contacts < 0:
            raise ValueError(f"warp_contacts must be >= 1 (or 0: {WARP_CONTACTS_PER_OBJECT} per object), got {self.warp_contacts}")
        if self.warp_graph_mode not in WARP_GRAPH_MODES:
            raise ValueError(f"warp_graph_mode must be one of {WARP_GRAPH_MODES}, got {self.warp_graph_mode!r}")
        if self.mjx_pad not in PAD_MODES:
            raise ValueError(f"mjx_pad must be one of {PAD_MODES}, got {self.mjx_pad!r}")


@dataclasses.dataclass(frozen=True)
class PileSpec:
    """Initial (drop) configuration of B piles of N objects (host numpy).

    index (B,) int64: pile index within the job (seeds its RNG). class_ids (B, N) int32.
    quat (B, N, 4) wxyz and pos (B, N, 3) m: world pose of each object frame at the drop.
    layer_z (B, N) m: height of each object's centre at the drop (kept when it is re-sampled).
    """

    seed: int
    index: np.ndarray
    class_ids: np.ndarray
    quat: np.ndarray
    pos: np.ndarray
    layer_z: np.ndarray

    def __len__(self) -> int:
        return int(self.class_ids.shape[0])

    def take(self, rows) -> "PileSpec":
        rows = np.asarray(rows)
        return PileSpec(self.seed, self.index[rows], self.class_ids[rows], self.quat[rows], self.pos[rows], self.layer_z[rows])

    @staticmethod
    def concat(specs: Sequence["PileSpec"]) -> "PileSpec":
        """One spec of the piles of ``specs`` in order (same seed and objects per pile)."""
        if not specs:
            raise ValueError("PileSpec.concat needs at least one spec")
        if len({s.seed for s in specs}) != 1 or len({s.class_ids.shape[1] for s in specs}) != 1:
            raise ValueError(f"PileSpec.concat: specs differ in seed or objects per pile: "
                             f"{[(s.seed, s.class_ids.shape[1]) for s in specs]}")
        return PileSpec(specs[0].seed, *(np.concatenate([getattr(s, f) for s in specs])
                                         for f in ("index", "class_ids", "quat", "pos", "layer_z")))


@dataclasses.dataclass(frozen=True)
class PileResult:
    """Settled piles (host numpy). B piles, N objects each.

    class_ids (B, N) int32; quat (B, N, 4) wxyz; pos (B, N, 3) m: world pose ``T_world_obj``.
    visibility (B, N) float32 in [0, 1] (NaN if not rendered); inside (B, N) bool; stable (B,) bool: settled and
    at rest (the at-rest check passed: simulated ``rest_seconds`` further, every object moved less than
    ``rest_translation`` and turned less than ``rest_rotation_deg``; with ``rest_seconds=0``: below the speed
    threshold). replaced (B,) int32 objects re-sampled; retries (B,) int32; steps (B,) int32 physics steps simulated
    for the pile (all attempts, at-rest checks included); max_speed (B,) m/s at the end; max_penetration (B,) m
    (>= 0, deepest contact involving a pile object at the end); height (B, N) m: z of each object's centre.
    rest_checks (B,) int32 at-rest checks run (all attempts); rest_translation (B,) m and rest_rotation (B,) deg
    float32: largest object motion in the pile's last check (NaN: none ran).
    """

    index: np.ndarray
    class_ids: np.ndarray
    quat: np.ndarray
    pos: np.ndarray
    visibility: np.ndarray
    inside: np.ndarray
    stable: np.ndarray
    replaced: np.ndarray
    retries: np.ndarray
    steps: np.ndarray
    max_speed: np.ndarray
    max_penetration: np.ndarray
    height: np.ndarray
    rest_checks: np.ndarray
    rest_translation: np.ndarray
    rest_rotation: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @staticmethod
    def concat(results: Sequence["PileResult"]) -> "PileResult":
        """One result of the piles of ``results`` in order."""
        if not results:
            raise ValueError("PileResult.concat needs at least one result")
        return PileResult(**{f.name: np.concatenate([getattr(r, f.name) for r in results]) for f in dataclasses.fields(PileResult)})


# ----------------------------------------------------------------------------------------------- geometry


def _random_quat(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) wxyz uniform on SO(3) (normalised Gaussian), w >= 0."""
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz -> (..., 3, 3)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rest_motion(quat0: np.ndarray, pos0: np.ndarray, quat1: np.ndarray, pos1: np.ndarray, max_translation: float,
                max_rotation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How far each object moved between two poses, and whether all of a pile's objects stayed put.

    quat0, quat1 (..., N, 4) wxyz (need not be unit); pos0, pos1 (..., N, 3) m: the object poses before and after.
    Returns translation (..., N) m of the object origin, rotation (..., N) deg: angle of the relative rotation
    (q and -q are the same rotation: 0 deg), and at_rest (...) bool: every object moved < ``max_translation`` m and
    turned < ``max_rotation_deg`` deg. The angle is 2 atan2(|v|, |w|) of q0* q1 = (w, v), exact near 0 where
    arccos(|q0 . q1|) loses float32 precision (scipy's Rotation takes 1-D batches of unit quaternions only)."""
    quat0, quat1, pos0, pos1 = (np.asarray(a, np.float64) for a in (quat0, quat1, pos0, pos1))
    if quat0.shape != quat1.shape or pos0.shape != pos1.shape or quat0.shape[-1:] != (4,) or pos0.shape != quat0.shape[:-1] + (3,):
        raise ValueError(f"rest_motion expects quat (..., N, 4) and pos (..., N, 3) before and after, got quat "
                         f"{quat0.shape} / {quat1.shape}, pos {pos0.shape} / {pos1.shape}")
    w0, v0, w1, v1 = quat0[..., :1], quat0[..., 1:], quat1[..., :1], quat1[..., 1:]
    w = np.sum(quat0 * quat1, -1)  # real part of q0* q1
    v = w0 * v1 - w1 * v0 - np.cross(v0, v1)  # its vector part
    rotation = np.degrees(2 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w)))
    translation = np.linalg.norm(pos1 - pos0, axis=-1)
    at_rest = np.all((translation < max_translation) & (rotation < max_rotation_deg), axis=-1)
    return translation, rotation, at_rest


@dataclasses.dataclass(frozen=True)
class _ClassGeom:
    center: np.ndarray  # (C, 3) hull bbox centre, object frame
    radius: np.ndarray  # (C,) max distance of a hull vertex from the centre
    origin_radius: np.ndarray  # (C,) max distance of a hull vertex from the object origin
    bbox_volume: np.ndarray  # (C,)
    min_z: np.ndarray  # (C,) lowest hull vertex z (object frame, identity pose)


def _class_geometry(object_set) -> _ClassGeom:
    c, r, ro, vol, mz = [], [], [], [], []
    for cls in object_set.classes:
        v = np.concatenate([np.asarray(h, np.float64) for h in cls.hulls], 0)
        lo, hi = v.min(0), v.max(0)
        ctr = (lo + hi) / 2
        c.append(ctr)
        r.append(np.linalg.norm(v - ctr, axis=1).max())
        ro.append(np.linalg.norm(v, axis=1).max())
        vol.append(float(np.prod(hi - lo)))
        mz.append(lo[2])
    return _ClassGeom(np.stack(c), np.asarray(r), np.asarray(ro), np.asarray(vol), np.asarray(mz))


def check_object_set(object_set, params: PileParams) -> None:
    """Raise ValueError if ``params.objects_per_pile`` objects of the set cannot fit in the bin."""
    if object_set is None or len(object_set.classes) == 0:
        raise ValueError("object set is empty: no classes to build piles from")
    n, C = params.objects_per_pile, len(object_set.classes)
    if n > C:
        raise ValueError(
            f"objects_per_pile={n} is more than the {C} classes of object set {object_set.name!r} "
            "(a pile holds distinct classes)"
        )
    g = _class_geometry(object_set)
    hx, hy = params.bin.half_size
    largest = np.sort(g.bbox_volume)[::-1][:n].sum()
    capacity = params.fill_fraction * 4 * hx * hy * params.bin.height
    if largest > capacity:
        raise ValueError(
            f"objects_per_pile={n} does not fit: the {n} largest objects have bounding-box volume "
            f"{largest * 1e3:.2f} L > {params.fill_fraction:.0%} of the bin's {4 * hx * hy * params.bin.height * 1e3:.2f} L "
            "(use fewer objects or a bigger bin)"
        )
    too_big = [cls.name for cls, rad in zip(object_set.classes, g.radius) if rad > min(hx, hy)]
    if too_big:
        raise ValueError(f"objects {too_big} are wider than the bin (half size {params.bin.half_size} m)")


def _drop_xy(rng: np.random.Generator, radius: np.ndarray, params: PileParams) -> np.ndarray:
    half = np.asarray(params.bin.half_size)[None, :]
    free = np.maximum(half - radius[:, None], 0.005) * params.drop_xy_fraction
    return np.asarray(params.bin.center)[None, :] + rng.uniform(-1.0, 1.0, (len(radius), 2)) * free


def _pose_from_center(quat: np.ndarray, center_world: np.ndarray, center_obj: np.ndarray) -> np.ndarray:
    """Object-frame origin such that the object's centre (object frame ``center_obj``) is at ``center_world``."""
    return center_world - np.einsum("...ij,...j->...i", _quat_to_mat(quat), center_obj)


def sample_pile_specs(object_set, n: int, seed: int, params: PileParams, start: int = 0) -> PileSpec:
    """Piles ``start .. start+n-1`` of the job ``seed`` (numpy; same on every backend)."""
    check_object_set(object_set, params)
    if n < 1:
        raise ValueError(f"number of piles must be >= 1, got {n}")
    g = _class_geometry(object_set)
    ids = np.asarray([c.class_id for c in object_set.classes], np.int32)
    N = params.objects_per_pile
    cls_idx = np.zeros((n, N), np.int64)
    quat = np.zeros((n, N, 4))
    pos = np.zeros((n, N, 3))
    layer_z = np.zeros((n, N))
    for b in range(n):
        rng = np.random.default_rng([int(seed), int(start + b)])
        ci = rng.choice(len(ids), size=N, replace=False)
        q = _random_quat(rng, N)
        rad = g.radius[ci]
        z = params.drop_gap + np.cumsum(2 * rad + params.drop_gap) - rad
        xy = _drop_xy(rng, rad, params)
        cls_idx[b], quat[b], layer_z[b] = ci, q, z
        pos[b] = _pose_from_center(q, np.concatenate([xy, z[:, None]], 1), g.center[ci])
    return PileSpec(int(seed), np.arange(start, start + n, dtype=np.int64), ids[cls_idx], quat, pos, layer_z)


def batch_composition(object_set, n_objects: int, seed: int, batch_index: int):
    """Object set of ``n_objects`` classes for batch ``batch_index`` of job ``seed`` (composition
    ``per_batch``): ``np.random.default_rng([seed, batch_index, 7919])`` picks them, ids sorted.

    A PileGenerator on this subset with ``objects_per_pile = n_objects`` has no parked slots, so MJX
    steps only the pile's own objects (cost independent of the set size) at the price of one model
    (and one MJX compilation) per composition and one class combination per batch.
    """
    C = len(object_set.classes)
    if n_objects > C:
        raise ValueError(f"objects_per_pile={n_objects} is more than the {C} classes of object set {object_set.name!r}")
    rng = np.random.default_rng([int(seed), int(batch_index), 7919])
    idx = np.sort(rng.choice(C, size=n_objects, replace=False))
    classes = tuple(object_set.classes[i] for i in idx)
    cls_type = type(object_set)
    return cls_type(f"{object_set.name}[{','.join(str(c.class_id) for c in classes)}]", classes)


def _resample(spec: PileSpec, rows: np.ndarray, mask: np.ndarray, retry: int, object_set, params: PileParams) -> PileSpec:
    """New xy + rotation (same layer height) for objects ``mask`` (B, N) of piles ``rows``."""
    g = _class_geometry(object_set)
    id_to_idx = {c.class_id: k for k, c in enumerate(object_set.classes)}
    quat, pos = spec.quat.copy(), spec.pos.copy()
    for b in rows:
        js = np.nonzero(mask[b])[0]
        if len(js) == 0:
            continue
        rng = np.random.default_rng([int(spec.seed), int(spec.index[b]), int(retry)])
        ci = np.array([id_to_idx[int(c)] for c in spec.class_ids[b, js]])
        q = _random_quat(rng, len(js))
        xy = _drop_xy(rng, g.radius[ci], params)
        quat[b, js] = q
        pos[b, js] = _pose_from_center(q, np.concatenate([xy, spec.layer_z[b, js, None]], 1), g.center[ci])
    return dataclasses.replace(spec, quat=quat, pos=pos)


# ------------------------------------------------------------------------------------------------ backends


class _MujocoSim:
    """Native MuJoCo batch: states kept on the host, stepped with mujoco.rollout on all cores.

    ``contacts_every`` > 0 also records, per pile, the largest number of contacts (``peak_contacts`` (B,)) and
    constraint rows (``peak_rows`` (B,)) seen at every ``contacts_every``-th step (one ``mj_forward`` each on the
    host; slow): the numbers that size MuJoCo Warp's fixed buffers (``PileParams.warp_contacts``)."""

    def __init__(self, model: mujoco.MjModel, B: int, nthread: int | None = None, max_rollout: int = 256,
                 contacts_every: int = 0):
        import mujoco.rollout as mjr

        if contacts_every < 0:
            raise ValueError(f"contacts_every must be >= 0, got {contacts_every}")
        self.contacts_every = contacts_every
        self.peak_contacts, self.peak_rows = np.zeros(B, np.int64), np.zeros(B, np.int64)
        self.m, self.B = model, B
        self.nthread = int(nthread or os.cpu_count() or 1)
        self.datas = [mujoco.MjData(model) for _ in range(self.nthread)]
        self.roll = mjr.Rollout(nthread=self.nthread)
        self.max_rollout = max_rollout
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
        self.nstate = mujoco.mj_stateSize(model, self.spec)
        d = mujoco.MjData(model)
        self.state = np.zeros((B, self.nstate))
        mujoco.mj_getState(model, d, self.state[0], self.spec)
        self.state[:] = self.state[0]
        # offsets of components inside the FULLPHYSICS state vector (components are in bit order)
        self._off = {}
        for bit in (mujoco.mjtState.mjSTATE_QPOS, mujoco.mjtState.mjSTATE_QVEL):
            lower = self.spec & (bit.value - 1)
            self._off[bit.name] = (mujoco.mj_stateSize(model, lower), mujoco.mj_stateSize(model, bit.value))
        # mocap poses are not part of the physics state: rollout takes them as a (constant) "control"
        self.ctrl_spec = mujoco.mjtState.mjSTATE_MOCAP_POS.value
        self.mocap = np.tile(np.asarray(d.mocap_pos).reshape(1, -1), (B, 1))
        self.raw_steps = 0

    def _sl(self, name):
        o, n = self._off[name]
        return slice(o, o + n)

    def set_state(self, rows, qpos, qvel, mocap_pos):
        self.state[rows, self._sl("mjSTATE_QPOS")] = qpos
        self.state[rows, self._sl("mjSTATE_QVEL")] = qvel
        self.mocap[rows] = np.asarray(mocap_pos).reshape(len(qpos), -1)

    def advance(self, nsteps: int, active: np.ndarray):
        rows = np.nonzero(active)[0]
        for k in range(0, len(rows), self.max_rollout):
            r = rows[k : k + self.max_rollout]
            out, _ = self.roll.rollout(
                self.m, self.datas, self.state[r], self.mocap[r][:, None, :], control_spec=self.ctrl_spec, nstep=nsteps
            )
            self.state[r] = out[:, -1]
            self.raw_steps += len(r) * nsteps
            if self.contacts_every:
                self._count_contacts(r, out)

    def _count_contacts(self, rows: np.ndarray, traj: np.ndarray):
        """Peak contacts / rows of piles ``rows`` over states ``traj`` (len(rows), nsteps, nstate)."""
        d = self.datas[0]
        for i, b in enumerate(rows):
            for t in range(self.contacts_every - 1, traj.shape[1], self.contacts_every):
                mujoco.mj_setState(self.m, d, traj[i, t], self.spec)
                d.mocap_pos[:] = self.mocap[b].reshape(-1, 3)
                mujoco.mj_forward(self.m, d)
                self.peak_contacts[b] = max(self.peak_contacts[b], d.ncon)
                self.peak_rows[b] = max(self.peak_rows[b], d.nefc)

    def get(self):
        return self.state[:, self._sl("mjSTATE_QPOS")].copy(), self.state[:, self._sl("mjSTATE_QVEL")].copy()

    def close(self):
        self.roll.close()


BACKENDS = ("auto", "mujoco", "mjx")


def resolve_backend(backend: str, mjx_collision: str = "auto") -> tuple[str, str, str]:
    """(backend, mjx_collision, reason): the pile backend to run, with "auto" resolved to the measured faster one.

    backend: "auto" | "mujoco" | "mjx"; mjx_collision: "auto" | one of ``MJX_COLLISION_MODES``.
    Measured on one H100 host, 16 Xeon cores, 8 objects per pile, same piles (experiments/README.md, sessions 5-6):
    MJX on MuJoCo Warp (96 contacts per pile) 114-118 piles/s at 6144-7168 piles against native MuJoCo's 37-40 on
    all 16 cores (3.0-3.1x) for primitives, and 98-105 against 20 (4.9-5.1x) for the YCB set; MJX-JAX (grouped
    collision, best levers) 9.8 against 36.6 (0.27x). On an H200 host (session 7) Warp streamed through 6144 worlds
    ran 279 against native's 100 piles/s (2.8x; YCB 155 against 54). So "auto" is MJX on Warp when JAX has a GPU and warp-lang
    imports, else native MuJoCo (MJX-JAX is slower than native on every device measured). An "auto" collision under
    an explicit backend="mjx" is "warp" when warp-lang imports, else "grouped". Raises ValueError for an unknown
    name. Warp needs large batches to be fast (1.3x native at 1024 piles): see :func:`default_batch`."""
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} unknown; valid: {', '.join(BACKENDS)}")
    if mjx_collision not in ("auto",) + MJX_COLLISION_MODES:
        raise ValueError(f"mjx_collision={mjx_collision!r} unknown; valid: auto, {', '.join(MJX_COLLISION_MODES)}")
    coll = mjx_collision if mjx_collision != "auto" else ("warp" if warp_available() else "grouped")
    if backend == "mujoco":
        return "mujoco", coll, "requested"
    if backend == "mjx":
        return "mjx", coll, "requested"
    try:
        import jax

        platform = jax.default_backend()
    except Exception as e:  # noqa: BLE001 - no working JAX: native
        return "mujoco", coll, f"auto: no working JAX ({type(e).__name__})"
    if platform != "gpu":
        return "mujoco", coll, f"auto: JAX runs on {platform}, native MuJoCo is faster there"
    if mjx_collision not in ("auto", "warp") or not warp_available():
        why = "warp-lang is not installed" if mjx_collision == "auto" else f"mjx_collision={mjx_collision}"
        return "mujoco", coll, f"auto: GPU but {why}; MJX-JAX piles ran at 0.27x native on the H100"
    return "mjx", "warp", "auto: GPU + warp-lang (MJX on MuJoCo Warp, streamed: 7.1-7.5x native on an H100 host, 2.8-2.9x on an H200 host)"


WARP_STREAM_WORLDS = 6144  # worlds that MJX on Warp streams its piles through on a GPU (default_slots)
WARP_STREAM_FACTOR = 8  # piles per world in one Warp call (default_batch = this x WARP_STREAM_WORLDS)


def default_batch(backend: str, mjx_collision: str, platform: str = "gpu", composition: str = "per_batch") -> int:
    """Piles per backend call (gen_piles: per shard) that the measurements favour (resolved backend names, see
    :func:`resolve_backend`; ``platform``: JAX's device platform for MJX, e.g. ``jax.default_backend()``;
    ``composition``: "per_batch" (a model per shard, so each shard is its own stream) or "per_pile" (one model for
    the job, which gen_piles streams as a whole, across shard boundaries).

    MuJoCo Warp (8 objects per pile), batch mode on the H100: 44.7 piles/s at 1024, 103 at 4096, 114 at 6144, 117 at
    7168 (flat from 6144; 8192 failed to allocate). On the H200 host (session 7) batch mode ran 136 piles/s at 6144;
    streamed through 6144 worlds (:func:`default_slots`), 4 piles per world ran 239-251 piles/s and 8 per world 279,
    while 12288 worlds streaming 4 each ran 214. So Warp's calls take WARP_STREAM_FACTOR x WARP_STREAM_WORLDS piles
    (49152; about 3 minutes on the H200) when each shard is its own stream. A per-pile job streams as a whole, so its
    shard size does not change the rate: WARP_STREAM_WORLDS piles per shard, measured and written while the stream
    goes on (the H100 label job of session 8 ran 69 piles/s: a 49152-pile shard would be 12 minutes of work that a
    crash loses, and its measuring would wait for the end). Native MuJoCo's rate does not depend on the batch (it
    runs rollouts of at most 256 piles over its threads), so its shards stay small (finished work is saved often);
    MJX-JAX's rate was flat from 1024 on the H100 (session 1). MJX on a CPU runs hundreds of times slower than
    native: small shards."""
    if backend not in ("mujoco", "mjx"):
        raise ValueError(f"backend={backend!r}: expected a resolved backend, 'mujoco' or 'mjx'")
    if composition not in ("per_batch", "per_pile"):
        raise ValueError(f"composition={composition!r} unknown; valid: per_batch, per_pile")
    if backend == "mujoco" or platform != "gpu":
        return 32
    if mjx_collision != "warp":
        return 1024
    return WARP_STREAM_WORLDS if composition == "per_pile" else WARP_STREAM_FACTOR * WARP_STREAM_WORLDS


def steady_piles_per_s(timeline: np.ndarray, slots: int) -> float | None:
    """Piles/s of a stream that does not end, from ``PileGenerator.stats["timeline"]`` (K, 3) of a streamed run
    (seconds, piles finished, piles started) through ``slots`` worlds.

    A finite stream starts with every world on a fresh pile (nothing finishes for a while) and ends with worlds
    emptying as the piles run out. From the first chunk after which ``slots`` piles have finished (the worlds hold
    piles of every age) to the chunk after which the final pile started (no world was idle before it) it runs as a
    long job does, e.g. gen_piles streaming a whole job. Returns finished piles / seconds over that window, None when
    the run is too short to have one (fewer than about 2 x slots piles)."""
    tl = np.asarray(timeline, np.float64)
    if tl.ndim != 2 or tl.shape[1] != 3 or len(tl) < 2:
        raise ValueError(f"timeline must be (K >= 2, 3) (seconds, finished, started), got {tl.shape}")
    t, fin, started = tl.T
    if np.any(np.diff(t) < 0) or np.any(np.diff(fin) < 0) or np.any(np.diff(started) < 0):
        raise ValueError("timeline columns must be non-decreasing")
    full = np.flatnonzero(fin >= slots)
    if not full.size or started[0] >= started[-1]:  # never filled, or nothing started after the first wave
        return None
    i1, i2 = full[0], int(np.argmax(started >= started[-1]))
    if i2 <= i1 or t[i2] <= t[i1]:
        return None
    return float((fin[i2] - fin[i1]) / (t[i2] - t[i1]))


def default_slots(backend: str, mjx_collision: str, platform: str = "gpu") -> int | None:
    """Worlds to stream a call's piles through (``slots`` of :meth:`PileGenerator.simulate`), None for batch mode.

    MJX on Warp on a GPU: WARP_STREAM_WORLDS (streaming ran 2.05x batch mode's piles/s on the H200 at 8 piles per
    world, same pile quality). Native MuJoCo steps only unsettled piles, so streaming gains it nothing; MJX-JAX's
    streaming is not measured: batch mode."""
    if backend not in ("mujoco", "mjx"):
        raise ValueError(f"backend={backend!r}: expected a resolved backend, 'mujoco' or 'mjx'")
    return WARP_STREAM_WORLDS if backend == "mjx" and mjx_collision == "warp" and platform == "gpu" else None


def _require_mjx():
    try:
        import jax
        from mujoco import mjx

        jax.devices()
    except Exception as e:  # ImportError, RuntimeError from a broken jaxlib, ...
        raise RuntimeError(f"backend='mjx' needs a working JAX and mujoco-mjx install ({type(e).__name__}: {e})") from e
    return jax, mjx


def enable_jax_compilation_cache(path: str | os.PathLike) -> None:
    """Persist compiled XLA programs under ``path`` so a later process with the same model, batch size
    and chunk length skips MJX compilation (JAX's persistent compilation cache)."""
    jax, _ = _require_mjx()
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# ------------------------------------------------------------------------------------ MJX grouped collision
#
# MJX's collision driver (mujoco/mjx/_src/collision_driver.py, 3.17) groups candidate geom pairs by
# FunctionKey(geom types, geom *data ids*, condim): every distinct (mesh, mesh) pair is its own vmapped
# collision function, because the convex routines need static vertex / face / edge counts. A pile of 8
# convex objects has 28 distinct object-object mesh pairs + 8 plane-mesh + 8 box-mesh = 45 functions; a
# multi-hull set hundreds. Each is traced and compiled separately (CPU: 25 s trace + 127 s compile for 8
# objects). ``_GroupedCollision`` groups pairs by *padded shape* instead: every mesh is padded to the
# shape of its bucket (vertices: repeat vertex 0; faces: repeat face 0; face polygons: repeat their last
# vertex, as MJX itself does; edges: repeat edge 0 -- support functions, SAT axes and the plane manifold
# are unchanged by duplicates, which argmax/argmin never pick before the original), and the per-pair mesh
# data are gathered into (P, ...) tables, so one vmapped function serves all pairs of a bucket pair.
# It also drops pairs between two bodies without degrees of freedom (floor vs bin walls: their rows have a
# zero Jacobian) and applies ``max_geom_pairs`` (bounding-sphere top-k per group, as MJX does per group)
# and ``max_contact_points`` (deepest contacts per condim) on the new, larger groups. It replaces
# ``collision_driver.collision`` only while our chunk program is traced (and ``make_condim`` while its
# Data is allocated), so other MJX users in the process are unaffected.

_VERT_BUCKETS = (8, 16, 32, 64, 128, 256)
_EDGE_BUCKETS = (12, 24, 48, 96, 192, 384, 768)


def _pad_rows(a: np.ndarray, n: int) -> np.ndarray:
    """Pad axis 0 of ``a`` to ``n`` rows by repeating row 0."""
    a = np.asarray(a)
    if a.shape[0] >= n:
        return a
    return np.concatenate([a, np.repeat(a[:1], n - a.shape[0], axis=0)], 0)


def _pad_convex(c: dict, sig: tuple[int, int, int, int]) -> dict:
    nv, nf, nfv, ne = sig
    face = np.asarray(c["face"])
    if face.shape[1] < nfv:  # polygon vertices: repeat the last one (MJX's own 'edge' padding)
        face = np.pad(face, ((0, 0), (0, nfv - face.shape[1]), (0, 0)), mode="edge")
    return {
        "vert": _pad_rows(c["vert"], nv),
        "face": _pad_rows(face, nf),
        "face_normal": _pad_rows(c["face_normal"], nf),
        "edge": _pad_rows(c["edge"], ne),
        "edge_face_normal": _pad_rows(c["edge_face_normal"], ne),
    }


def _shape(c: dict) -> tuple[int, int, int, int]:
    return (int(c["vert"].shape[0]), int(c["face"].shape[0]), int(c["face"].shape[1]), int(c["edge"].shape[0]))


class _GroupedCollision:
    """Static collision plan of one model + the traced collision function (see the comment above)."""

    def __init__(self, m: mujoco.MjModel, mx, pad: str = "bucket"):
        from mujoco.mjx._src import collision_driver as cd

        if pad not in PAD_MODES:
            raise ValueError(f"mjx_pad={pad!r} unknown; valid: {PAD_MODES}")
        G = mujoco.mjtGeom
        self.pad = pad
        self.max_geom_pairs = cd._numeric(m, "max_geom_pairs")
        self.max_contact_points = cd._numeric(m, "max_contact_points")
        # convex data of each mesh (as MJX computes it in put_model) and its padded signature
        conv = {}
        for i, cm in enumerate(mx._impl.mesh_convex):
            if cm is not None:
                conv[i] = {k: np.asarray(getattr(cm, k)) for k in ("vert", "face", "face_normal", "edge", "edge_face_normal")}
        shapes = {i: _shape(c) for i, c in conv.items()}
        if pad == "exact":
            sig = dict(shapes)
        elif pad == "max":
            top = tuple(int(max(s[k] for s in shapes.values())) for k in range(4)) if shapes else (0, 0, 0, 0)
            sig = {i: top for i in shapes}
        else:
            dim, edges = (3, _EDGE_BUCKETS) if pad == "ebucket" else (0, _VERT_BUCKETS)
            bucket = {i: next((b for b in edges if b >= s[dim]), s[dim]) for i, s in shapes.items()}
            top = {}
            for i, s in shapes.items():
                t = top.get(bucket[i], (0, 0, 0, 0))
                top[bucket[i]] = tuple(max(a, b) for a, b in zip(t, s))
            sig = {i: top[bucket[i]] for i in shapes}
        self.mesh_sig = sig

        def movable(b):
            while b > 0:
                if m.body_dofnum[b] > 0:
                    return True
                b = m.body_parentid[b]
            return False

        groups: dict = {}
        self.dropped_static = 0
        for g1, g2, ip in cd.geom_pairs(m):
            if ip >= 0:
                raise NotImplementedError("explicit <pair> contacts are not supported by the grouped MJX collision")
            if not (movable(m.geom_bodyid[g1]) or movable(m.geom_bodyid[g2])):
                self.dropped_static += 1
                continue
            t1, t2 = int(m.geom_type[g1]), int(m.geom_type[g2])
            p1, p2 = m.geom_priority[g1], m.geom_priority[g2]
            condim = int(m.geom_condim[g1] if p1 > p2 else m.geom_condim[g2] if p1 < p2 else max(m.geom_condim[g1], m.geom_condim[g2]))

            def side(g, t):
                if t == G.mjGEOM_BOX:
                    return ("box", 8, 6, 4, 12)
                if t == G.mjGEOM_MESH:
                    return ("mesh",) + sig[int(m.geom_dataid[g])]
                raise NotImplementedError(f"geom type {t} is not supported by the grouped MJX collision")

            if t1 == G.mjGEOM_PLANE:
                s2 = side(g2, t2)
                key = ("plane", s2[0], s2[1], condim)  # plane_convex uses vertices only
            else:
                s1, s2 = side(g1, t1), side(g2, t2)
                if s1 > s2:  # canonical order: (A, B) and (B, A) share a group (normal flips with the geoms)
                    g1, g2, s1, s2 = g2, g1, s2, s1
                key = ("convex", s1, s2, condim)
            groups.setdefault(key, []).append((int(g1), int(g2)))
        self.groups = []
        for key, pairs in sorted(groups.items(), key=lambda kv: (kv[0][-1], str(kv[0]))):
            geom = np.asarray(pairs, np.int64)
            k = len(pairs) if self.max_geom_pairs < 0 else min(len(pairs), self.max_geom_pairs)
            kinds = [None, key[1]] if key[0] == "plane" else [key[1][0], key[2][0]]
            tables = []
            for j, kind in enumerate(kinds):
                if kind != "mesh":  # plane / box: built from the geom size at run time
                    tables.append(None)
                    continue
                rows = []
                for g in geom[:, j]:
                    c = conv[int(m.geom_dataid[g])]
                    rows.append({"vert": _pad_rows(c["vert"], key[2])} if key[0] == "plane" else _pad_convex(c, key[1 + j][1:]))
                tables.append({f: np.stack([r[f] for r in rows]) for f in rows[0]})
            self.groups.append({"key": key, "geom": geom, "k": k, "tables": tables})
        # contacts per condim (static): 4 per kept pair, capped by max_contact_points
        per = {}
        for grp in self.groups:
            per[grp["key"][-1]] = per.get(grp["key"][-1], 0) + 4 * grp["k"]
        if self.max_contact_points >= 0:
            per = {c: min(n, self.max_contact_points) for c, n in per.items()}
        self.condim_counts = dict(sorted(per.items()))
        self.dims = np.array(sum(([c] * n for c, n in self.condim_counts.items()), []), dtype=int)
        self.n_pairs = int(sum(len(g["geom"]) for g in self.groups))
        self.n_groups = len(self.groups)

    def summary(self) -> dict:
        return {"groups": self.n_groups, "pairs": self.n_pairs, "pairs_kept": int(sum(g["k"] for g in self.groups)),
                "ncon": int(self.dims.size), "static_pairs_dropped": self.dropped_static, "pad": self.pad}

    # ---- traced part
    def collide(self, m, d):
        import jax
        import jax.numpy as jnp
        from mujoco.mjx._src import collision_convex as cc
        from mujoco.mjx._src import math as mmath
        from mujoco.mjx._src import mesh as mmesh
        from mujoco.mjx._src.collision_types import ConvexInfo, GeomInfo
        from mujoco.mjx._src.types import Contact

        if not self.groups:  # nothing can collide
            return d
        eps = mujoco.mjMINVAL
        by_condim: dict = {}
        for grp in self.groups:
            key, geom, k = grp["key"], grp["geom"], grp["k"]
            sel = None
            gj = jnp.asarray(geom)
            if k < len(geom):  # broadphase: the k pairs with the smallest bounding-sphere gap
                gap = jnp.linalg.norm(d.geom_xpos[geom[:, 1]] - d.geom_xpos[geom[:, 0]], axis=-1) - (
                    m.geom_rbound[geom[:, 0]] + m.geom_rbound[geom[:, 1]])
                _, sel = jax.lax.top_k(-gap, k)
                gj = gj[sel]
            tab = [None if t is None else {f: (jnp.asarray(v) if sel is None else jnp.asarray(v)[sel]) for f, v in t.items()}
                   for t in grp["tables"]]
            g1, g2 = (geom[:, 0], geom[:, 1]) if sel is None else (gj[:, 0], gj[:, 1])  # static gathers when possible

            def convex_info(j, g):
                info = GeomInfo(d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g])
                if tab[j] is None:  # box: MJX's box hull scaled by the geom size
                    b = mmesh.box(info)
                    bc = lambda x: jnp.broadcast_to(x, g.shape + x.shape)
                    return ConvexInfo(b.pos, b.mat, b.size, b.vert, b.face, bc(b.face_normal), bc(b.edge),
                                      bc(b.edge_face_normal))
                t = tab[j]
                return ConvexInfo(info.pos, info.mat, info.size, t["vert"], t["face"], t["face_normal"], t["edge"],
                                  t["edge_face_normal"])

            if key[0] == "plane":
                if tab[1] is None:
                    b = mmesh.box(GeomInfo(d.geom_xpos[g2], d.geom_xmat[g2], m.geom_size[g2]))
                    vert = b.vert
                else:
                    vert = tab[1]["vert"]
                dist, pos, frame = jax.vmap(_plane_convex)(d.geom_xpos[g1], d.geom_xmat[g1], d.geom_xpos[g2],
                                                           d.geom_xmat[g2], vert)
            else:
                c1, c2 = convex_info(0, g1), convex_info(1, g2)

                def cc_one(a, b):
                    dist, pos, n = cc._convex_convex(a, b)
                    return dist, pos, jax.vmap(mmath.make_frame)(n)

                dist, pos, frame = jax.vmap(cc_one)(c1, c2)
            ncon = dist.shape[1]
            dist, pos, frame = dist.reshape(-1), pos.reshape(-1, 3), frame.reshape(-1, 3, 3)
            # contact parameters (collision_driver._contact_groups, geom pairs), from the static pair list
            s1, s2 = geom[:, 0], geom[:, 1]
            margin = m.geom_margin[s1] + m.geom_margin[s2]
            sm1, sm2 = m.geom_solmix[s1], m.geom_solmix[s2]
            mix = sm1 / (sm1 + sm2)
            mix = jnp.where((sm1 < eps) & (sm2 < eps), 0.5, mix)
            mix = jnp.where((sm1 < eps) & (sm2 >= eps), 0.0, mix)
            mix = jnp.where((sm1 >= eps) & (sm2 < eps), 1.0, mix)[:, None]
            friction = jnp.maximum(m.geom_friction[s1], m.geom_friction[s2])
            sr1, sr2 = m.geom_solref[s1], m.geom_solref[s2]
            solref = jnp.where((sr1[:, [0, 0]] > 0) & (sr2[:, [0, 0]] > 0), mix * sr1 + (1 - mix) * sr2, jnp.minimum(sr1, sr2))
            solimp = mix * m.geom_solimp[s1] + (1 - mix) * m.geom_solimp[s2]
            pr1, pr2 = np.asarray(m.geom_priority)[s1], np.asarray(m.geom_priority)[s2]
            pri = pr1 != pr2
            if pri.any():  # the geom with the higher priority gives its parameters
                hi = np.where(pr1 > pr2, s1, s2)[pri]
                friction = friction.at[pri].set(m.geom_friction[hi])
                solref = solref.at[pri].set(m.geom_solref[hi])
                solimp = solimp.at[pri].set(m.geom_solimp[hi])
            friction = friction[:, [0, 0, 1, 2, 2]]
            if sel is not None:
                margin, friction, solref, solimp = (x[sel] for x in (margin, friction, solref, solimp))
            rep = lambda x: jnp.repeat(x, ncon, axis=0)
            by_condim.setdefault(key[-1], []).append(dict(
                dist=dist, pos=pos, frame=frame, includemargin=rep(margin), friction=rep(friction), solref=rep(solref),
                solreffriction=jnp.zeros((dist.shape[0], mujoco.mjNREF), dist.dtype), solimp=rep(solimp), geom=rep(gj)))
        parts = []
        for c, n in self.condim_counts.items():
            cat = {f: jnp.concatenate([p[f] for p in by_condim[c]]) for f in by_condim[c][0]}
            if cat["dist"].shape[0] > n:  # max_contact_points: the n deepest contacts
                _, idx = jax.lax.top_k(-cat["dist"], n)
                cat = {f: v[idx] for f, v in cat.items()}
            parts.append(cat)
        cat = {f: jnp.concatenate([p[f] for p in parts]) for f in parts[0]}
        geom = cat.pop("geom")
        old = d._impl.contact
        contact = Contact(**cat, dim=old.dim, geom1=geom[:, 0], geom2=geom[:, 1], geom=geom, efc_address=old.efc_address)
        return d.tree_replace({"_impl.contact": contact})


def _plane_convex(plane_pos, plane_mat, pos, mat, vert):
    """MJX's plane_convex (collision_convex.py) for one pair, convex vertices given explicitly."""
    import jax.numpy as jnp
    from mujoco.mjx._src import collision_convex as cc
    from mujoco.mjx._src import math as mmath

    plane_local = mat.T @ (plane_pos - pos)
    n = mat.T @ plane_mat[:, 2]
    support = (plane_local - vert) @ n
    idx = cc._manifold_points(vert, support > jnp.maximum(0, support.max() - 1e-3), n)
    p = pos + vert[idx] @ mat.T
    n = plane_mat[:, 2]
    frame = jnp.stack([mmath.make_frame(n)] * 4, axis=0)
    unique = jnp.tril(idx == idx[:, None]).sum(axis=1) == 1
    dist = jnp.where(unique, -support[idx], 1)
    p = p - 0.5 * dist[:, None] * n
    return dist, p, frame


_MJX_PROGRAMS: dict = {}  # ((model sha1, collision, pad), B, nsteps, compiler options) -> (mjx.Model, program, plan)


def _model_key(model: mujoco.MjModel) -> str:
    import hashlib

    buf = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return hashlib.sha1(buf.tobytes()).hexdigest()


def _cost_per_env(compiled, B: int) -> dict:
    """XLA's cost estimate of a compiled chunk program per environment: MFLOP and MB accessed of ONE pass
    (XLA counts every loop body once: one physics step, one solver and one line-search iteration)."""
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return {"xla_mflop_per_env": float(ca.get("flops", 0.0)) / 1e6 / B,
                "xla_mb_per_env": float(ca.get("bytes accessed", 0.0)) / 1e6 / B}
    except Exception:  # noqa: BLE001 - optional diagnostics
        return {}


@contextlib.contextmanager
def _patched_collision(plan: "_GroupedCollision | None"):
    """While active (and ``plan`` is given), MJX's ``collision_driver.collision`` / ``make_condim`` use ``plan``."""
    if plan is None:
        yield
        return
    from mujoco.mjx._src import collision_driver as cd

    orig = cd.collision, cd.make_condim
    cd.collision = plan.collide
    cd.make_condim = lambda m, impl=None: plan.dims.copy()
    try:
        yield
    finally:
        cd.collision, cd.make_condim = orig


def _sim_stats(sim, t0: float) -> dict:
    """Timing / cost record of a finished simulation (``PileGenerator.stats``)."""
    st = {"sim_s": time.perf_counter() - t0, "raw_steps": float(sim.raw_steps), "compile_s": float(getattr(sim, "compile_s", 0.0)),
          "trace_s": float(getattr(sim, "trace_s", 0.0))}
    if getattr(sim, "plan", None) is not None:
        st["collision_plan"] = sim.plan.summary()
    st.update(getattr(sim, "cost", {}) or {})
    return st


class _MjxSim:
    """MJX batch: ``jit(vmap(chunk))`` with ``chunk = lax.scan(mjx.step, nsteps)`` over the whole batch.

    Compiled programs are cached per (model, B, nsteps, compiler options, collision mode) in this process,
    so a second generator on the same object set and batch size does not compile again. ``compile_s`` is
    the time spent tracing + compiling by this instance (``trace_s`` of it tracing). ``compiler_options``
    go to XLA (e.g. ``{"xla_backend_optimization_level": 0}`` halves CPU compile time, for tests).
    ``collision``: ``"grouped"`` (:class:`_GroupedCollision`, padding ``pad``) or ``"mjx"`` (MJX's own
    collision driver: one collision function per distinct mesh pair) or ``"warp"`` (MuJoCo Warp, ``warp_contacts``
    contacts per pile in its fixed buffers; a pile that overflows them raises instead of running on without contacts).
    """

    def __init__(self, model: mujoco.MjModel, B: int, compiler_options: dict | None = None, collision: str = "grouped",
                 pad: str = "bucket", warp_contacts: int = WARP_CONTACTS_PER_OBJECT * 8, warp_graph_mode: str = "default",
                 donate: bool = False):
        jax, mjx = _require_mjx()
        import jax.numpy as jnp

        if collision not in MJX_COLLISION_MODES:
            raise ValueError(f"mjx_collision={collision!r} unknown; valid: {MJX_COLLISION_MODES}")
        self.jax, self.jnp, self.mjx, self.B = jax, jnp, mjx, B
        self.warp, self.donate = collision == "warp", bool(donate)
        self.key = (_model_key(model), collision, pad if collision == "grouped" else "",
                    (B * warp_contacts, warp_graph_mode) if self.warp else 0, self.donate)
        self.copts = dict(compiler_options or {})
        hit = next((v for k, v in _MJX_PROGRAMS.items() if k[0] == self.key), None)
        if hit is not None:
            self.mx, self.plan = hit[0], hit[2]
        elif collision == "warp":  # MuJoCo Warp through MJX; its own collision and broadphase
            require_warp("mjx_collision='warp'")
            gm = None
            if warp_graph_mode != "default":
                from mujoco.mjx.warp import types as wtypes

                gm = getattr(wtypes.GraphMode, warp_graph_mode.upper())
            self.mx = quiet_solver_limits(mjx.put_model(model, impl="warp", graph_mode=gm))
            self.plan = None
        else:
            self.mx = mjx.put_model(model)
            self.plan = _GroupedCollision(model, self.mx, pad) if collision == "grouped" else None
        if collision == "warp":  # only per-world leaves get the batch axis (sim/_warp.py)
            d0 = mjx.make_data(model, impl="warp", naconmax=B * warp_contacts, njmax=4 * warp_contacts)
            self.d, self.batched = batch_data(d0, B)
        else:
            with _patched_collision(self.plan):
                d0 = mjx.make_data(self.mx)
            self.d = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), d0)
            self.batched = jax.tree.map(lambda x: True, d0)
        self.warp_contacts = warp_contacts
        self.raw_steps = 0
        self.compile_s = 0.0
        self.trace_s = 0.0
        self.cost: dict = {}
        self._set = None

    def _program(self, nsteps: int):
        key = (self.key, self.B, nsteps, tuple(sorted(self.copts.items())))
        if key not in _MJX_PROGRAMS:
            jax, jnp, mjx = self.jax, self.jnp, self.mjx

            batched = self.batched

            def chunk(mx, d, active):
                def body(d, _):
                    return mjx.step(mx, d), None

                d_new, _ = jax.lax.scan(body, d, None, length=nsteps)
                return jax.tree.map(lambda a, b, bt: jnp.where(active, a, b) if bt else a, d_new, d, batched)

            t = time.perf_counter()
            fn = jax.jit(jax.vmap(chunk, in_axes=(None, 0, 0)), donate_argnums=(1,) if self.donate else ())
            with _patched_collision(self.plan):
                lowered = fn.lower(self.mx, self.d, jnp.ones(self.B, bool))
            self.trace_s += time.perf_counter() - t
            compiled = lowered.compile(compiler_options=self.copts or None)
            self.compile_s += time.perf_counter() - t
            if self.warp:  # Warp builds (or loads from its disk cache) its CUDA kernels on the first run:
                # 177 s on a fresh machine for the pile kernels; part of compiling, not of the first timed chunk
                tw = time.perf_counter()
                with warp_memory_errors(f"{self.B} piles"):
                    d_copy = jax.tree.map(jnp.copy, self.d) if self.donate else self.d  # a donated state is consumed
                    jax.block_until_ready(compiled(self.mx, d_copy, jnp.zeros(self.B, bool)).qpos)
                self.compile_s += time.perf_counter() - tw
            log.info("MJX program for %d piles x %d steps (%s collision): traced + compiled in %.1f s", self.B, nsteps,
                     self.key[1], time.perf_counter() - t)
            _MJX_PROGRAMS[key] = (self.mx, compiled, self.plan)
            self.cost = _cost_per_env(compiled, self.B)
        return _MJX_PROGRAMS[key][1]

    def set_state(self, rows, qpos, qvel, mocap_pos):
        """Restart worlds ``rows`` (n,) at qpos (n, nq), qvel (n, nv), mocap_pos (n, nmocap, 3), at rest in time.

        One full-batch masked update, compiled once: a scatter per row count would compile again for every new
        count (streaming refills a different number of worlds each chunk)."""
        jax, jnp, d = self.jax, self.jnp, self.d
        rows = np.asarray(rows, np.int64).reshape(-1)
        mask = np.zeros(self.B, bool)
        mask[rows] = True
        new = []
        for x, v in ((d.qpos, qpos), (d.qvel, qvel), (d.mocap_pos, mocap_pos)):
            a = np.zeros(x.shape, x.dtype)
            a[rows] = np.asarray(v, np.float64).reshape((len(rows),) + tuple(x.shape[1:]))
            new.append(a)
        if self._set is None:  # only these five fields go through it (a whole-Data program copies every buffer)
            def put(mask, new, qpos, qvel, mocap_pos, warm, t):
                def sel(n, o):
                    return jnp.where(mask.reshape((-1,) + (1,) * (o.ndim - 1)), n, o)

                return (*(sel(n, o) for n, o in zip(new, (qpos, qvel, mocap_pos))), sel(jnp.zeros_like(warm), warm),
                        sel(jnp.zeros_like(t), t))

            self._set = jax.jit(put)
        qpos, qvel, mocap_pos, warm, t = self._set(mask, tuple(new), d.qpos, d.qvel, d.mocap_pos, d.qacc_warmstart, d.time)
        self.d = d.replace(qpos=qpos, qvel=qvel, mocap_pos=mocap_pos, qacc_warmstart=warm, time=t)

    def advance(self, nsteps: int, active: np.ndarray):
        with warp_memory_errors(f"{self.B} piles") if self.warp else contextlib.nullcontext():
            self.d = self._program(nsteps)(self.mx, self.d, self.jnp.asarray(active))
            if self.warp:  # Warp's allocation failures surface here, with the fix, not at the next read
                self.jax.block_until_ready(self.d.qpos)
        if self.warp:
            check_buffer_overflows(self.d._impl.overflow, "piles", f"PileParams.warp_contacts (now {self.warp_contacts} "
                                   "contacts per world; config key warp_contacts of gen_piles / bench_piles)")
        self.raw_steps += self.B * nsteps

    def get(self):
        qpos, qvel = self.jax.device_get((self.d.qpos, self.d.qvel))
        return np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)

    def close(self):
        pass


# ------------------------------------------------------------------------------------------------ worker processes

_WORKER: dict = {}  # state of one spawned PileWorkers process: its object set, params, generators per subset


def _worker_init(object_set, params) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER.update(object_set=object_set, params=params, gens={})


def _worker_gen(ids: tuple) -> "PileGenerator":
    """This worker's generator on the classes ``ids`` of its object set (built once per subset)."""
    gens = _WORKER["gens"]
    if ids not in gens:
        full = _WORKER["object_set"]
        sub = full if tuple(full.ids) == ids else type(full)(f"{full.name}{list(ids)}", tuple(full.by_id(i) for i in ids))
        gens[ids] = PileGenerator(sub, _WORKER["params"])
    return gens[ids]


def _visibility_job(job: tuple) -> np.ndarray:
    """job = (class ids of the generator's set, qpos (n, nq), class_ids (n, N)) -> (n, N) visibility."""
    ids, qpos, class_ids = job
    return _worker_gen(ids).visibility(qpos, class_ids)


def _measure_job(job: tuple) -> "PileResult":
    """job = (class ids of the generator's set, spec (n piles), qpos (n, nq), diag (n,) arrays, render) -> PileResult."""
    ids, spec, qpos, diag, render = job
    return _worker_gen(ids).measure(spec, qpos, diag, render=render)


def _sample_job(job: tuple) -> PileSpec:
    """job = (class ids of the generator's set, n, seed, start) -> PileSpec of piles start .. start+n-1."""
    ids, n, seed, start = job
    g = _worker_gen(ids)
    return sample_pile_specs(g.object_set, n, seed, g.params, start=start)


class WorkerJob:
    """Work on one batch of piles running in :class:`PileWorkers`; :meth:`get` waits for it and joins the parts."""

    def __init__(self, parts: list, combine):
        self._parts, self._combine = parts, combine

    def ready(self) -> bool:
        return all(p.ready() for p in self._parts)

    def get(self):
        """The result for all submitted piles, in their order; re-raises a worker's exception."""
        return self._combine([p.get() for p in self._parts])


class PileWorkers:
    """The host-side work of a pile job in ``workers`` spawned processes: measuring (penetration, visibility renders)
    and pile sampling, while the simulating process goes on.

    * :meth:`measure` / :meth:`visibility`: :meth:`PileGenerator.visibility` renders each pile 1 + N times on one
      thread (0.09 s per 8-object pile at 128 px on the 2-core dev CPU with software GL, nearly all of it the
      renders themselves; on the H100 host 16 workers measured 6144 piles in 72.6 s before the visibility fix of
      session 8), and the rest of :meth:`PileGenerator.measure` costs 0.64 ms per pile (31 s for a 49152-pile shard,
      which stalled the stream).
    * :meth:`sample_specs`: :func:`sample_pile_specs` costs 0.46 ms per 8-object pile on the dev CPU (23 s for a
      49152-pile Warp shard); pile i depends only on (seed, i), so chunks sampled apart concatenate exactly.

    ``object_set``: the job's whole set (sent to each worker once); every method takes the generator of any subset
    of it (per-batch compositions), with the pool's params. Same functions on the same inputs, so the results equal
    the in-process calls. Workers are spawned (not forked: the parent may hold a CUDA context); MUJOCO_GL defaults
    to egl in them. Use as a context manager or call :meth:`close`."""

    def __init__(self, object_set, params: PileParams, workers: int, chunk: int = 32):
        if workers < 1 or chunk < 1:
            raise ValueError(f"workers and chunk must be >= 1, got workers={workers}, chunk={chunk}")
        self.object_set, self.params, self.workers, self.chunk = object_set, params, int(workers), int(chunk)
        self._pool = mp.get_context("spawn").Pool(self.workers, initializer=_worker_init, initargs=(object_set, params))

    def _ids(self, gen: "PileGenerator") -> tuple:
        unknown = sorted(set(gen.object_set.ids) - set(self.object_set.ids))
        if unknown:
            raise ValueError(f"generator classes {unknown} are not in this pool's object set {self.object_set.name!r}")
        if gen.params != self.params:
            raise ValueError("the generator's PileParams differ from this pool's (render size, bin, ...): its "
                             "piles would be made or rendered with the wrong scene")
        if self._pool is None:
            raise RuntimeError("PileWorkers is closed")
        return tuple(int(i) for i in gen.object_set.ids)

    def _submit(self, fn, gen: "PileGenerator", n: int, args, combine, chunk: int | None = None) -> WorkerJob:
        """``fn((ids, *args(a, e)))`` for row chunks [a, e) of n piles, in the workers."""
        ids, step = self._ids(gen), chunk or self.chunk
        return WorkerJob([self._pool.apply_async(fn, ((ids, *args(a, min(a + step, n))),)) for a in range(0, n, step)],
                         combine)

    def _check_qpos(self, gen: "PileGenerator", qpos: np.ndarray, class_ids: np.ndarray) -> None:
        if qpos.ndim != 2 or qpos.shape[1] != gen.physics.nq or class_ids.ndim != 2 or len(class_ids) != len(qpos):
            raise ValueError(f"qpos must be (B, {gen.physics.nq}) and class_ids (B, N), got {qpos.shape} and {class_ids.shape}")

    def visibility(self, gen: "PileGenerator", qpos: np.ndarray, class_ids: np.ndarray) -> WorkerJob:
        """Start :meth:`PileGenerator.visibility` of piles qpos (B, gen.physics.nq) with class_ids (B, N) of ``gen``;
        returns at once. ``.get()``: (B, N) float32."""
        qpos, class_ids = np.asarray(qpos, np.float64), np.asarray(class_ids)
        self._check_qpos(gen, qpos, class_ids)
        B, N = class_ids.shape
        return self._submit(_visibility_job, gen, B, lambda a, e: (qpos[a:e], class_ids[a:e]),
                            lambda parts: np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, N), np.float32))

    def measure(self, gen: "PileGenerator", spec: PileSpec, qpos: np.ndarray, diag: dict, render: bool = True) -> WorkerJob:
        """Start :meth:`PileGenerator.measure` (spec, qpos, diag, render) of ``gen``'s piles, the output of
        :meth:`PileGenerator.simulate`; returns at once. ``.get()``: the PileResult."""
        qpos = np.asarray(qpos, np.float64)
        self._check_qpos(gen, qpos, spec.class_ids)
        B = len(spec)
        if set(diag) != set(DIAG_KEYS) or any(len(v) != B for v in diag.values()):
            raise ValueError(f"diag must map {' / '.join(DIAG_KEYS)} to ({B},) arrays, got "
                             f"{ {k: np.shape(v) for k, v in diag.items()} }")
        return self._submit(_measure_job, gen, B, lambda a, e: (spec.take(np.arange(a, e)), qpos[a:e],
                                                                {k: np.asarray(v)[a:e] for k, v in diag.items()}, render),
                            PileResult.concat)

    def sample_specs(self, gen: "PileGenerator", n: int, seed: int, start: int = 0) -> PileSpec:
        """:func:`sample_pile_specs` (gen.object_set, n, seed, gen.params, start) in parallel; waits for it."""
        if n < 1 or start < 0:
            raise ValueError(f"n must be >= 1 and start >= 0, got n={n}, start={start}")
        job = self._submit(_sample_job, gen, n, lambda a, e: (e - a, int(seed), int(start) + a), PileSpec.concat,
                           chunk=max(1, -(-n // (4 * self.workers))))  # ~4 chunks per worker
        return job.get()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> "PileWorkers":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is not None and self._pool is not None:
            self._pool.terminate()  # an error in the job: do not wait for work nobody will read
            self._pool = None
        self.close()


# ------------------------------------------------------------------------------------------------ pipeline


class _RestCheck:
    """At-rest check of the settle phase (``PileParams.rest_*``) for ``n_worlds`` simulated worlds holding piles of a
    spec of ``n_piles``; ``mocap`` (nmocap, 3): the settle phase's mocap positions (bin away).

    Once a world's pile is below ``speed_threshold`` (with steps left in its phase for a whole check), its state is
    recorded and the world restarted from it AT REST (zero velocity, like a user loading the pile's poses);
    ``rest_steps`` later the object poses are compared with :func:`rest_motion`. At rest: the pile is settled and its
    result is the recorded state, so the check is the experiment "load the result, simulate ``rest_seconds``". Else it
    keeps settling from where it is and checks again the next time the speed criterion holds. ``rest_seconds=0``:
    settled once below the speed threshold (no check, no restart). Per pile (the diagnostics): ``at_rest`` (B,) bool
    (its last attempt settled at rest), ``checks`` (B,) int32 (checks run, all attempts), ``translation`` (B,) m and
    ``rotation`` (B,) deg: largest object motion in the pile's last check (NaN: none ran)."""

    def __init__(self, gen: "PileGenerator", n_worlds: int, n_piles: int, mocap: np.ndarray):
        p = gen.params
        self.gen, self.mocap = gen, np.asarray(mocap)
        self.window = np.full(n_worlds, -1, np.int64)  # steps into the world's check, -1: none running
        self.qpos, self.qvel = np.zeros((n_worlds, gen.physics.nq)), np.zeros((n_worlds, gen.physics.nv))
        self.at_rest, self.checks = np.zeros(n_piles, bool), np.zeros(n_piles, np.int32)
        self.translation, self.rotation = np.full(n_piles, np.nan), np.full(n_piles, np.nan)
        self.steps, self.max_t, self.max_r, self.thr = p.rest_steps, p.rest_translation, p.rest_rotation_deg, p.speed_threshold

    def reset(self, worlds: np.ndarray, piles_: np.ndarray) -> None:
        """Worlds (re)start the settle phase of piles ``piles_`` (a new attempt): no check running, not at rest."""
        self.window[worlds], self.at_rest[piles_] = -1, False

    def update(self, worlds, piles_, qpos, qvel, speed, class_ids, steps_left) -> tuple[np.ndarray, tuple | None]:
        """After a chunk of the settle phase: worlds (K,) holding piles_ (K,), their qpos (K, nq), qvel (K, nv), max
        object speed (K,) m/s, class_ids (K, N) and steps left in their phase (K,). Returns settled (K,) bool (at rest
        now) and the ``set_state`` arguments (worlds, qpos, qvel, mocap) that start checks at rest, or None."""
        settled = np.zeros(len(worlds), bool)
        if not self.steps:  # no check: settled below the speed threshold, at this state
            settled = speed < self.thr
            w = worlds[settled]
            self.qpos[w], self.qvel[w] = qpos[settled], qvel[settled]
            self.at_rest[piles_[settled]] = True
            return settled, None
        running = self.window[worlds] >= 0
        self.window[worlds[running]] += self.gen.params.chunk_steps
        due = np.flatnonzero(self.window[worlds] >= self.steps)
        if due.size:
            w, pl, c = worlds[due], piles_[due], class_ids[due]
            t, r, ok = rest_motion(*self.gen.object_poses(self.qpos[w], c), *self.gen.object_poses(qpos[due], c),
                                   self.max_t, self.max_r)
            self.checks[pl] += 1
            self.translation[pl], self.rotation[pl] = t.max(-1), r.max(-1)
            settled[due], self.window[w] = ok, -1
            self.at_rest[pl[ok]] = True
        start = ~settled & (self.window[worlds] < 0) & (speed < self.thr) & (steps_left >= self.steps)
        if not start.any():
            return settled, None
        w = worlds[start]
        self.window[w], self.qpos[w], self.qvel[w] = 0, qpos[start], qvel[start]  # qvel: the speed diagnostic
        return settled, (w, qpos[start], np.zeros_like(qvel[start]), np.repeat(self.mocap[None], len(w), 0))

    def final(self, worlds, piles_, qpos, qvel) -> tuple[np.ndarray, np.ndarray]:
        """qpos (K, nq), qvel (K, nv) of piles_ in worlds (K,) whose phase ended: the recorded state where at rest."""
        rest = self.at_rest[piles_][:, None]
        return np.where(rest, self.qpos[worlds], qpos), np.where(rest, self.qvel[worlds], qvel)

    def diag(self) -> dict[str, np.ndarray]:
        return {"at_rest": self.at_rest, "rest_checks": self.checks, "rest_translation": self.translation,
                "rest_rotation": self.rotation}


@dataclasses.dataclass
class PileGenerator:
    """Holds the models of one object set + params; call :meth:`run` on PileSpecs.

    ``physics`` (MjModel, no visuals, one slot per class, with bin) is what both backends step;
    ``render`` (with visuals) shares its qpos layout.
    """

    object_set: Any
    params: PileParams = PileParams()

    def __post_init__(self):
        check_object_set(self.object_set, self.params)
        p = self.params
        classes = self.object_set.classes
        self.physics, self.info = scn.build_scene(classes, bin=p.bin, options=p.options, visual=False, collision=p.collision)
        self._render_model = None
        self.geom = _class_geometry(self.object_set)
        self.slot_of_class = {int(c.class_id): s for s, c in enumerate(classes)}
        self._slot_lut = np.full(max(self.slot_of_class) + 1, -1, np.int64)
        for cid, s in self.slot_of_class.items():
            self._slot_lut[cid] = s
        S = len(classes)
        self.park_qpos = np.zeros((S, 7))
        self.park_qpos[:, 0] = PARK_ORIGIN[0] + np.arange(S)
        self.park_qpos[:, 1] = PARK_ORIGIN[1]
        self.park_qpos[:, 2] = -self.geom.min_z + 1e-3
        self.park_qpos[:, 3] = 1.0
        self.stats: dict[str, float] = {}

    @property
    def render_model(self) -> tuple[mujoco.MjModel, scn.SceneInfo]:
        if self._render_model is None:
            p = self.params
            self._render_model = scn.build_scene(self.object_set.classes, bin=p.bin, options=p.options, visual=True, collision=p.collision)
        return self._render_model

    # -- state helpers
    def full_qpos(self, class_ids: np.ndarray, quat: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """(B, nq) qpos: pile objects (class_ids (B,N)) at (quat (B,N,4) wxyz, pos (B,N,3) m), others parked."""
        class_ids = np.asarray(class_ids)
        if class_ids.ndim != 2 or quat.shape != class_ids.shape + (4,) or pos.shape != class_ids.shape + (3,):
            raise ValueError(f"expected class_ids (B,N), quat (B,N,4), pos (B,N,3); got {class_ids.shape}, {quat.shape}, {pos.shape}")
        B, N = class_ids.shape
        q = np.tile(self.park_qpos, (B, 1, 1))
        slots = self._slots(class_ids)
        bi = np.repeat(np.arange(B), N)
        q[bi, slots.ravel(), :3] = pos.reshape(-1, 3)
        q[bi, slots.ravel(), 3:] = quat.reshape(-1, 4) / np.linalg.norm(quat.reshape(-1, 4), axis=1, keepdims=True)
        out = np.zeros((B, self.physics.nq))
        for s in range(self.info.n_slots):
            a = self.info.qpos_adr[s]
            out[:, a : a + 7] = q[:, s]
        return out

    def _slots(self, class_ids: np.ndarray) -> np.ndarray:
        """Model slot of each class id (same shape); ValueError naming unknown ids."""
        c = np.asarray(class_ids, dtype=np.int64)
        lut = self._slot_lut
        ok = (c >= 0) & (c < len(lut))
        slots = np.where(ok, lut[np.clip(c, 0, len(lut) - 1)], -1)
        if np.any(slots < 0):
            bad = sorted(set(c[slots < 0].tolist()))
            raise ValueError(f"class id(s) {bad} not in object set {self.object_set.name!r} (ids {list(self.object_set.ids)})")
        return slots

    def object_poses(self, qpos: np.ndarray, class_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """quat (B,N,4), pos (B,N,3) of the pile objects from (B, nq) qpos."""
        slots = self._slots(class_ids)
        adr = self.info.qpos_adr[slots]  # (B, N)
        idx = adr[..., None] + np.arange(7)
        q7 = np.take_along_axis(qpos[:, None, :], idx.reshape(len(qpos), -1)[:, None, :], 2).reshape(*adr.shape, 7)
        return q7[..., 3:], q7[..., :3]

    def object_speeds(self, qvel: np.ndarray, class_ids: np.ndarray) -> np.ndarray:
        """(B, N) speed bound |v| + |w| r (m/s) of the pile objects."""
        slots = self._slots(class_ids)
        adr = self.info.dof_adr[slots]
        idx = (adr[..., None] + np.arange(6)).reshape(len(qvel), -1)
        v6 = np.take_along_axis(qvel, idx, 1).reshape(*adr.shape, 6)
        r = self.geom.origin_radius[slots]
        return np.linalg.norm(v6[..., :3], axis=-1) + np.linalg.norm(v6[..., 3:], axis=-1) * r

    def centers(self, quat: np.ndarray, pos: np.ndarray, class_ids: np.ndarray) -> np.ndarray:
        """(B, N, 3) world position of each object's centre."""
        c = self.geom.center[self._slots(class_ids)]
        return pos + np.einsum("...ij,...j->...i", _quat_to_mat(quat), c)

    def inside(self, centers: np.ndarray) -> np.ndarray:
        p = self.params
        lim = np.asarray(p.bin.half_size) + p.region_margin
        rel = np.abs(centers[..., :2] - np.asarray(p.bin.center))
        return np.all(rel <= lim, axis=-1) & (centers[..., 2] > -0.01) & np.all(np.isfinite(centers), -1)

    # -- simulation
    def make_sim(self, backend: str, B: int, nthread: int | None = None, compiler_options: dict | None = None,
                 contacts_every: int = 0):
        """Batch simulator of B piles: ``mujoco`` (``nthread`` threads, default all cores; ``contacts_every``: see
        :class:`_MujocoSim`) or ``mjx``."""
        if backend == "mujoco":
            return _MujocoSim(self.physics, B, nthread=nthread, contacts_every=contacts_every)
        if contacts_every:
            raise ValueError("contacts_every is a native-backend (mujoco) option")
        if backend == "mjx":
            return _MjxSim(self.physics, B, compiler_options=compiler_options, collision=self.params.mjx_collision,
                           pad=self.params.mjx_pad, warp_contacts=self.params.warp_contacts_per_world(self.info.n_slots),
                           warp_graph_mode=self.params.warp_graph_mode, donate=self.params.mjx_donate)
        raise ValueError(f"unknown backend {backend!r}; valid: 'mujoco', 'mjx'")

    def _phase(self, sim, active: np.ndarray, class_ids, max_steps: int, steps: np.ndarray, rest: _RestCheck | None = None):
        """One phase of the ``active`` piles; a pile is done below the speed threshold or, with ``rest`` (the settle
        phase), once its at-rest check passes. Returns (B,) max object speed after each pile's last chunk."""
        p = self.params
        active = active.copy()
        if rest is not None:
            rest.reset(np.flatnonzero(active), np.flatnonzero(active))
        n0 = int(active.sum())
        done = 0
        speed = np.zeros(len(active))
        while active.any() and done < max_steps:
            n = p.chunk_steps  # always whole chunks (one compiled MJX program); caps round up to chunks
            sim.advance(n, active)
            steps[active] += n
            done += n
            qpos, qvel = sim.get()
            sp = self.object_speeds(qvel, class_ids).max(1)
            speed = np.where(active, sp, speed)
            if rest is None:
                active &= ~(sp < p.speed_threshold)
            else:
                w = np.flatnonzero(active)
                settled, restart = rest.update(w, w, qpos[w], qvel[w], sp[w], class_ids[w], np.full(len(w), max_steps - done))
                active[w[settled]] = False
                if restart is not None:
                    sim.set_state(*restart)
            if n0 - active.sum() >= p.stop_fraction * n0:  # stop_fraction < 1: do not wait for the last piles
                break
        return speed

    def _sim_for(self, sim, n: int, backend: str, nthread, compiler_options, need: str):
        """(simulator for ``n`` worlds, whether it is ours to close): ``sim`` checked, or a new one."""
        if sim is None:
            return self.make_sim(backend, n, nthread, compiler_options), True
        if sim.B != n:
            raise ValueError(f"simulator was made for {sim.B} worlds, {need}")
        return sim, False

    def _check_spec(self, spec: PileSpec) -> tuple[int, int]:
        """(B, N) of ``spec``; ValueError for a wrong object count or NaN/inf poses."""
        B, N = spec.class_ids.shape
        if N != self.params.objects_per_pile:
            raise ValueError(f"spec has {N} objects per pile, params say {self.params.objects_per_pile}")
        if not (np.all(np.isfinite(spec.quat)) and np.all(np.isfinite(spec.pos))):
            raise ValueError("pile spec has NaN/inf poses")
        return B, N

    def simulate(
        self, spec: PileSpec, backend: str = "mujoco", nthread: int | None = None, sim=None, compiler_options: dict | None = None,
        slots: int | None = None, on_chunk=None,
    ):
        """Drop + settle + region retries. Returns (spec_final, qpos (B,nq), dict of per-pile diagnostics).

        ``sim``: a simulator from :meth:`make_sim` for ``len(spec)`` piles to reuse (else one is made).
        ``slots``: stream the piles through that many worlds instead (:meth:`simulate_stream`, same results;
        ``on_chunk`` is its progress callback)."""
        if slots is not None:
            return self.simulate_stream(spec, slots, backend, nthread, compiler_options, sim=sim, on_chunk=on_chunk)
        if on_chunk is not None:
            raise ValueError("on_chunk needs slots (streaming): batch mode finishes all piles at once")
        p = self.params
        B, N = self._check_spec(spec)
        sim, own = self._sim_for(sim, B, backend, nthread, compiler_options, f"spec has {B} piles")
        t0 = time.perf_counter()
        steps = np.zeros(B, np.int64)
        replaced = np.zeros(B, np.int32)
        retries = np.zeros(B, np.int32)
        need = np.ones(B, bool)
        nv, nm = self.physics.nv, self.physics.nmocap
        bin_in = np.zeros((B, nm, 3))
        bin_in[:, self.info.bin_mocap_id, :2] = p.bin.center
        bin_out = np.zeros((B, nm, 3))
        bin_out[:, self.info.bin_mocap_id] = scn.BIN_AWAY
        speed = np.zeros(B)
        rest = _RestCheck(self, B, B, bin_out[0])
        try:
            for attempt in range(p.max_retries + 1):
                rows = np.nonzero(need)[0]
                sim.set_state(rows, self.full_qpos(spec.class_ids[rows], spec.quat[rows], spec.pos[rows]), np.zeros((len(rows), nv)), bin_in[rows])
                self._phase(sim, need, spec.class_ids, p.drop_steps, steps)
                qpos, qvel = sim.get()
                sim.set_state(rows, qpos[rows], qvel[rows], bin_out[rows])
                sp = self._phase(sim, need, spec.class_ids, p.settle_steps, steps, rest)
                speed = np.where(need, sp, speed)
                qpos, _ = rest.final(np.arange(B), np.arange(B), *sim.get())
                quat, pos = self.object_poses(qpos, spec.class_ids)
                outside = ~self.inside(self.centers(quat, pos, spec.class_ids))
                need = outside.any(1)
                if not need.any() or attempt == p.max_retries:
                    break
                retries += need
                replaced += outside.sum(1).astype(np.int32)
                spec = _resample(spec, np.nonzero(need)[0], outside, attempt + 1, self.object_set, p)
            qpos, qvel = rest.final(np.arange(B), np.arange(B), *sim.get())
            speed = self.object_speeds(qvel, spec.class_ids).max(1)
            self.stats = _sim_stats(sim, t0)
        finally:
            if own:
                sim.close()
        return spec, qpos, {"steps": steps, "replaced": replaced, "retries": retries, "max_speed": speed, **rest.diag()}

    def simulate_stream(self, spec: PileSpec, slots: int, backend: str = "mujoco", nthread: int | None = None,
                        compiler_options: dict | None = None, sim=None, on_chunk=None):
        """:meth:`simulate` with the piles streamed through ``slots`` simulated worlds; same returns.

        A world whose pile has finished (settled or out of steps after its last retry) takes the next pile of
        ``spec`` at the next chunk, and each pile moves through its own phases (drop with the bin, bin removed,
        settle, region retry) instead of waiting for the whole batch at every phase boundary. MJX steps every world
        of its batch each chunk (settled ones frozen), so in batch mode it computes up to all ``drop_steps +
        settle_steps`` per attempt for every pile; streaming keeps its worlds busy with unfinished piles.
        Per pile this is the same computation as :meth:`simulate` (same chunks, phase limits, retries and
        resampling; worlds are independent), so the results equal batch mode's (test: native, bit for bit).
        ``stop_fraction`` does not apply (nothing waits for the slowest pile). ``sim``: a simulator from
        :meth:`make_sim` for ``min(slots, len(spec))`` worlds to reuse (else one is made and closed).

        ``self.stats["timeline"]`` (chunks, 3): seconds since the start, piles finished and piles started after each
        chunk (:func:`steady_piles_per_s` reads the rate of an endless stream from it).

        ``on_chunk(spec, qpos, diag, finished)``, if given, is called after every chunk in which piles finished:
        the current spec (objects re-sampled so far), qpos (B, nq) of the finished piles, the diagnostics dict of the
        return value so far and ``finished`` (B,) bool. Rows where ``finished`` is set are final, so a long job can
        write its results in parts while the stream goes on (``experiments.gen_piles`` streams a whole job)."""
        p = self.params
        B, N = self._check_spec(spec)
        if slots < 1:
            raise ValueError(f"slots must be >= 1, got {slots}")
        S = min(int(slots), B)
        sim, own = self._sim_for(sim, S, backend, nthread, compiler_options, f"streaming {B} piles through {slots} slots needs {S}")
        t0 = time.perf_counter()
        nv, nm = self.physics.nv, self.physics.nmocap
        bin_in = np.zeros((nm, 3))
        bin_in[self.info.bin_mocap_id, :2] = p.bin.center
        bin_out = np.zeros((nm, 3))
        bin_out[self.info.bin_mocap_id] = scn.BIN_AWAY
        steps, replaced, retries = np.zeros(B, np.int64), np.zeros(B, np.int32), np.zeros(B, np.int32)
        final_q, final_speed = np.zeros((B, self.physics.nq)), np.zeros(B)
        finished = np.zeros(B, bool)
        rest = _RestCheck(self, S, B, bin_out)
        diag = {"steps": steps, "replaced": replaced, "retries": retries, "max_speed": final_speed, **rest.diag()}  # in place
        pile = np.full(S, -1)  # pile of each world (-1: idle)
        phase = np.zeros(S, np.int8)  # 0: drop with the bin, 1: settle without it
        done_steps = np.zeros(S, np.int64)  # steps of the current phase

        updates: list[tuple] = []  # this chunk's world restarts, sent to the simulator as one set_state

        def start(worlds: np.ndarray, piles_: np.ndarray):  # (re)drop piles_ in worlds
            updates.append((worlds, self.full_qpos(spec.class_ids[piles_], spec.quat[piles_], spec.pos[piles_]),
                            np.zeros((len(worlds), nv)), np.repeat(bin_in[None], len(worlds), 0)))
            pile[worlds], phase[worlds], done_steps[worlds] = piles_, 0, 0
            rest.reset(worlds, piles_)

        def flush():  # the worlds of one chunk's updates are distinct (each world ends one phase per chunk)
            if updates:
                sim.set_state(*(np.concatenate(x) for x in zip(*updates)))
                updates.clear()

        advance_s, n_fin, timeline = 0.0, 0, []  # timeline: (s since start, piles finished, piles started) per chunk
        chunks = 0
        try:
            start(np.arange(S), np.arange(S))
            nxt = S  # next pile of spec to start
            while (pile >= 0).any():
                if chunks:  # the previous chunk, after its finished piles were refilled
                    timeline.append((time.perf_counter() - t0, n_fin, nxt))
                chunks += 1
                flush()
                active = pile >= 0
                ta = time.perf_counter()
                sim.advance(p.chunk_steps, active)
                advance_s += time.perf_counter() - ta
                w = np.flatnonzero(active)
                steps[pile[w]] += p.chunk_steps
                done_steps[w] += p.chunk_steps
                qpos, qvel = sim.get()
                sp = self.object_speeds(qvel[w], spec.class_ids[pile[w]]).max(1)
                limit = np.where(phase[w] == 0, p.drop_steps, p.settle_steps)
                calm = sp < p.speed_threshold  # drop phase: bin away; settle phase: at rest (the at-rest check)
                s1 = np.flatnonzero(phase[w] == 1)
                calm[s1], restart = rest.update(w[s1], pile[w[s1]], qpos[w[s1]], qvel[w[s1]], sp[s1],
                                                spec.class_ids[pile[w[s1]]], limit[s1] - done_steps[w[s1]])
                if restart is not None:  # worlds that go on (steps left for a whole check): distinct from the refills
                    updates.append(restart)
                ended = w[calm | (done_steps[w] >= limit)]
                in_drop = phase[ended] == 0
                dropped, settled = ended[in_drop], ended[~in_drop]
                if dropped.size:  # bin away, keep the velocities
                    updates.append((dropped, qpos[dropped], qvel[dropped], np.repeat(bin_out[None], dropped.size, 0)))
                    phase[dropped], done_steps[dropped] = 1, 0
                if not settled.size:
                    continue
                pl = pile[settled]
                qs, vs = rest.final(settled, pl, qpos[settled], qvel[settled])
                quat, pos = self.object_poses(qs, spec.class_ids[pl])
                outside = ~self.inside(self.centers(quat, pos, spec.class_ids[pl]))
                again = outside.any(1) & (retries[pl] < p.max_retries)
                if again.any():  # resample the outside objects and drop the whole pile again in the same world
                    ra = pl[again]
                    mask = np.zeros(spec.class_ids.shape, bool)
                    mask[ra] = outside[again]
                    replaced[ra] += outside[again].sum(1).astype(np.int32)
                    retries[ra] += 1
                    for r in np.unique(retries[ra]):  # resampling is seeded by (seed, pile, retry)
                        rows = ra[retries[ra] == r]
                        spec = _resample(spec, rows, mask, int(r), self.object_set, p)
                    start(settled[again], ra)
                fin, fw = pl[~again], settled[~again]
                if not fin.size:
                    continue
                final_q[fin] = qs[~again]
                final_speed[fin] = self.object_speeds(vs[~again], spec.class_ids[fin]).max(1)
                finished[fin] = True
                n_fin += fin.size
                pile[fw] = -1
                k = min(len(fw), B - nxt)
                if k:
                    start(fw[:k], np.arange(nxt, nxt + k))
                    nxt += k
                if on_chunk is not None:
                    on_chunk(spec, final_q, diag, finished)
            st = _sim_stats(sim, t0)  # host_s: the loop's own work (reads, settle checks, refills), not stepping
            timeline.append((st["sim_s"], n_fin, nxt))
            self.stats = {**st, "slots": S, "advance_s": advance_s, "host_s": st["sim_s"] - advance_s,
                          "timeline": np.asarray(timeline, np.float64)}
        finally:
            if own:
                sim.close()
        return spec, final_q, diag

    def penetration(self, qpos: np.ndarray, class_ids: np.ndarray) -> np.ndarray:
        """(B,) deepest penetration (m, >= 0) of contacts touching a pile object, bin removed."""
        m = self.physics
        d = mujoco.MjData(m)
        out = np.zeros(len(qpos))
        for b in range(len(qpos)):
            d.qpos[:] = qpos[b]
            d.qvel[:] = 0
            d.mocap_pos[self.info.bin_mocap_id] = scn.BIN_AWAY
            mujoco.mj_forward(m, d)
            slots = set(self._slots(class_ids[b]).tolist())
            deepest = 0.0
            for c in d.contact[: d.ncon]:
                s1, s2 = self.info.geom_slot[c.geom1], self.info.geom_slot[c.geom2]
                if s1 in slots or s2 in slots:
                    deepest = max(deepest, -float(c.dist))
            out[b] = deepest
        return out

    def visibility(self, qpos: np.ndarray, class_ids: np.ndarray, renderer: mujoco.Renderer | None = None) -> np.ndarray:
        """(B, N) visible / alone pixel ratio of each object seen by camera ``top`` (0 when fully hidden)."""
        m, info = self.render_model
        size = self.params.render_size
        own = renderer is None
        r = renderer or mujoco.Renderer(m, size, size)
        d = mujoco.MjData(m)
        out = np.zeros(class_ids.shape, np.float32)
        try:
            r.enable_segmentation_rendering()
            for b in range(len(qpos)):
                slots = self._slots(class_ids[b])
                d.qpos[:] = qpos[b]
                d.mocap_pos[info.bin_mocap_id] = scn.BIN_AWAY
                _pose_for_render(m, d)
                r.update_scene(d, camera="top")
                seg = r.render()
                pix_slot = np.where(seg[..., 1] == _GEOM, info.geom_slot[np.clip(seg[..., 0], 0, m.ngeom - 1)], -1)
                for j, s in enumerate(slots):
                    d.qpos[:] = qpos[b]
                    for s2 in slots:
                        if s2 != s:
                            a = info.qpos_adr[s2]
                            d.qpos[a : a + 7] = self.park_qpos[s2]
                    _pose_for_render(m, d)
                    r.update_scene(d, camera="top")
                    seg1 = r.render()
                    alone = np.sum((seg1[..., 1] == _GEOM) & (info.geom_slot[np.clip(seg1[..., 0], 0, m.ngeom - 1)] == s))
                    vis = np.sum(pix_slot == s)
                    out[b, j] = vis / alone if alone > 0 else 0.0
        finally:
            r.disable_segmentation_rendering()
            if own:
                r.close()
        return out

    def run(
        self,
        spec: PileSpec,
        backend: str = "mujoco",
        render: bool = True,
        nthread: int | None = None,
        sim=None,
        compiler_options: dict | None = None,
        slots: int | None = None,
    ) -> PileResult:
        """Simulate the piles of ``spec`` and measure them (see :meth:`simulate` for the arguments)."""
        spec, qpos, diag = self.simulate(spec, backend=backend, nthread=nthread, sim=sim, compiler_options=compiler_options,
                                         slots=slots)
        return self.measure(spec, qpos, diag, render=render)

    def measure(self, spec: PileSpec, qpos: np.ndarray, diag: dict, render: bool = True) -> PileResult:
        """PileResult from the output of :meth:`simulate` (poses, region, penetration, visibility)."""
        quat, pos = self.object_poses(qpos, spec.class_ids)
        ctr = self.centers(quat, pos, spec.class_ids)
        vis = self.visibility(qpos, spec.class_ids) if render else np.full(spec.class_ids.shape, np.nan, np.float32)
        return PileResult(
            index=spec.index.copy(),
            class_ids=spec.class_ids.astype(np.int32),
            quat=quat.astype(np.float32),
            pos=pos.astype(np.float32),
            visibility=vis.astype(np.float32),
            inside=self.inside(ctr),
            stable=np.asarray(diag["at_rest"], bool).copy(),
            replaced=diag["replaced"],
            retries=diag["retries"],
            steps=diag["steps"].astype(np.int32),
            max_speed=diag["max_speed"].astype(np.float32),
            max_penetration=self.penetration(qpos, spec.class_ids).astype(np.float32),
            height=ctr[..., 2].astype(np.float32),
            rest_checks=np.asarray(diag["rest_checks"], np.int32).copy(),
            rest_translation=np.asarray(diag["rest_translation"], np.float32),
            rest_rotation=np.asarray(diag["rest_rotation"], np.float32),
        )

    def render_rgb(self, result: PileResult, rows: Sequence[int], size: int = 256) -> np.ndarray:
        """(len(rows), size, size, 3) uint8 top-down RGB renders of settled piles (bin removed)."""
        m, info = self.render_model
        d = mujoco.MjData(m)
        r = mujoco.Renderer(m, size, size)
        imgs = []
        try:
            for b in rows:
                d.qpos[:] = self.full_qpos(result.class_ids[b : b + 1], result.quat[b : b + 1].astype(np.float64), result.pos[b : b + 1].astype(np.float64))[0]
                d.mocap_pos[info.bin_mocap_id] = scn.BIN_AWAY
                mujoco.mj_forward(m, d)
                r.update_scene(d, camera="top")
                imgs.append(r.render().copy())
        finally:
            r.close()
        return np.stack(imgs) if imgs else np.zeros((0, size, size, 3), np.uint8)


def generate_piles(
    object_set,
    n: int,
    seed: int,
    params: PileParams = PileParams(),
    backend: str = "mujoco",
    start: int = 0,
    render: bool = True,
    nthread: int | None = None,
) -> PileResult:
    """Piles ``start..start+n-1`` of job ``seed``: sample specs, settle on ``backend``, measure.

    backend: "mujoco" | "mjx" (with ``params.mjx_collision``) | "auto" (:func:`resolve_backend`: the measured
    faster one here; then MJX runs on MuJoCo Warp)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(repr(b) for b in BACKENDS)}")
    if backend == "auto":
        backend, coll, _ = resolve_backend("auto")
        params = dataclasses.replace(params, mjx_collision=coll) if backend == "mjx" else params
    if backend == "mjx":
        _require_mjx()
    gen = PileGenerator(object_set, params)
    return gen.run(sample_pile_specs(object_set, n, seed, params, start=start), backend=backend, render=render, nthread=nthread)
