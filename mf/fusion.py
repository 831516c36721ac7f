"""Object-level volumetric fusion (MoreFusion sec. "Object-level volumetric fusion").

The map holds up to ``max_objects`` object grids (``dim``^3 voxels, log-odds occupancy of "this object"), each with
its own world-frame ``origin`` (centre of voxel 0, see ``mf.voxel``) and ``pitch`` = class bbox diagonal / dim, centred
on the object's first observation, plus one background grid (table, bin, unknown things) with a fixed frame.

Per frame (:func:`fuse_frame`), with depth (H, W) metres (NaN = missing), a slot label image (H, W) (object slot
``k >= 0``, ``-1`` background, ``<= -2`` ignore), intrinsics K and ``T_world_cam``:

* endpoints: the back-projected point of a pixel of slot k is a hit in grid k (background pixels: in the
  background grid);
* free space: the valid pixels' rays are marched through every grid with a fixed number of samples
  (``ray_samples`` over the ray's in-box segment, spacing <= sqrt(3) dim / ray_samples voxels), stopping
  ``free_margin`` voxels before the endpoint; sampled voxels are misses (``free_space="raymarch"``). With
  ``ray_window = n > 0`` only the rays of an n x n pixel lattice over each grid's image footprint (the bounding
  rectangle of its projected box) are marched: every pixel while the footprint is at most n pixels wide, evenly
  subsampled rays beyond (``ray_window=0``: all pixels for every grid). The cheaper
  ``free_space="projective"`` marks a voxel free when its centre projects onto a pixel whose depth is beyond it.
* log-odds update once per voxel per frame (a hit wins over a miss, like OctoMap): hit 0.7, miss 0.4, clamped to
  [0.12, 0.97]. Objects whose grid was replaced by the CAD model (``cad_aligned``) are frozen.

Each voxel of a target grid is then self (occupied in its grid), other (occupied in another object's grid or in the
background grid), free, or unknown (never observed) -- :func:`target_grids` returns them as the network / ICC input.

Instance tracking (:func:`associate`): masks rendered from the mapped grids (ray casting the occupied voxels) are
matched to the detected masks by IoU (Hungarian); IoU < 0.4 makes a new instance. Masks can be ground truth from
the simulator or a detector's, through the same (instance_label, class_label) images.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from mf import geometry as geo
from mf import voxel
from mf.voxel import check_finite, check_shape

__all__ = [
    "FusionParams",
    "FusionState",
    "TargetGrids",
    "logit",
    "init_state",
    "add_object",
    "add_objects",
    "fuse_frame",
    "classify_points",
    "target_grids",
    "target_grids_in_frame",
    "render_slot_labels",
    "associate",
    "set_object_occupancy",
    "occupancy_probability",
]

BACKGROUND = -1
IGNORE = -2


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclasses.dataclass(frozen=True)
class FusionParams:
    """Static fusion settings (hashable; pass as a static argument)."""

    dim: int = 32  # voxels per side of an object grid
    max_objects: int = 16  # K, fixed so everything jits
    bg_dim: int = 64  # voxels per side of the background grid
    p_hit: float = 0.7
    p_miss: float = 0.4
    p_min: float = 0.12
    p_max: float = 0.97
    free_space: str = "raymarch"  # "raymarch" | "projective"
    ray_samples: int = 64  # samples per ray per object grid (raymarch)
    ray_stride: int = 1  # use every ray_stride-th pixel row/column for free space
    ray_window: int = 160  # > 0: march only a ray_window^2 pixel lattice over each grid's image footprint
    free_margin: float = 1.0  # voxels before the endpoint where free space stops
    bg_ray_samples: int = 0  # free-space samples per ray for the background grid (0: hits only)
    render_stride: int = 4  # pixel stride of masks rendered for tracking
    render_samples: int = 64  # samples per ray per grid when rendering masks
    iou_threshold: float = 0.4  # below: new instance
    min_mask_pixels: int = 20  # detections with fewer valid-depth pixels are ignored

    def __post_init__(self):
        if self.dim < 2 or self.max_objects < 1 or self.bg_dim < 2:
            raise ValueError(f"FusionParams: dim, bg_dim >= 2 and max_objects >= 1 required, got {self}")
        if not (0 < self.p_min < self.p_miss < 0.5 < self.p_hit < self.p_max < 1):
            raise ValueError("FusionParams: need 0 < p_min < p_miss < 0.5 < p_hit < p_max < 1")
        if self.free_space not in ("raymarch", "projective"):
            raise ValueError(f"FusionParams.free_space must be 'raymarch' or 'projective', got {self.free_space!r}")
        if self.ray_samples < 1 or self.ray_stride < 1 or self.render_stride < 1 or self.render_samples < 1 or (
            self.ray_window < 0
        ):
            raise ValueError("FusionParams: ray_samples, ray_stride, render_stride, render_samples must be >= 1")

    @property
    def l_hit(self) -> float:
        return logit(self.p_hit)

    @property
    def l_miss(self) -> float:
        return logit(self.p_miss)

    @property
    def l_min(self) -> float:
        return logit(self.p_min)

    @property
    def l_max(self) -> float:
        return logit(self.p_max)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FusionState:
    """The map. K = max_objects, D = dim, B = bg_dim. World frame, metres."""

    grids: jax.Array  # (K, D, D, D) float32 log-odds of "occupied by object k" (0 = unknown)
    origins: jax.Array  # (K, 3) centre of voxel 0 of each object grid
    pitches: jax.Array  # (K,) voxel size
    active: jax.Array  # (K,) bool, slot in use
    class_ids: jax.Array  # (K,) int32, 0 for free slots
    cad_aligned: jax.Array  # (K,) bool, grid replaced by the CAD model (no more updates)
    n_frames: jax.Array  # (K,) int32, frames fused into each grid
    bg_grid: jax.Array  # (B, B, B) float32 log-odds of the background grid
    bg_origin: jax.Array  # (3,)
    bg_pitch: jax.Array  # ()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TargetGrids:
    """Grids of one target in one voxel frame; each (D, D, D) float32 in {0, 1}."""

    target: jax.Array  # occupied by the target ("self")
    nontarget: jax.Array  # occupied by another object or the background ("other")
    free: jax.Array  # observed free
    unknown: jax.Array  # never observed
    origin: jax.Array  # (3,)
    pitch: jax.Array  # ()

    @property
    def no_entry(self) -> jax.Array:
        """Non-target occupied or free, without the target's own voxels (D, D, D)."""
        return jnp.maximum(self.nontarget, self.free) * (1.0 - self.target)


def init_state(params: FusionParams, bg_origin, bg_pitch: float) -> FusionState:
    """Empty map. bg_origin (3,) m: centre of voxel 0 of the background grid; bg_pitch m."""
    bg_origin = jnp.asarray(bg_origin, jnp.float32)
    check_shape("bg_origin", bg_origin, (3,))
    check_finite("bg_origin", bg_origin)
    voxel.check_positive("bg_pitch", bg_pitch)
    K, D = params.max_objects, params.dim
    return FusionState(
        grids=jnp.zeros((K, D, D, D), jnp.float32),
        origins=jnp.zeros((K, 3), jnp.float32),
        pitches=jnp.ones((K,), jnp.float32),
        active=jnp.zeros((K,), bool),
        class_ids=jnp.zeros((K,), jnp.int32),
        cad_aligned=jnp.zeros((K,), bool),
        n_frames=jnp.zeros((K,), jnp.int32),
        bg_grid=jnp.zeros((params.bg_dim,) * 3, jnp.float32),
        bg_origin=bg_origin,
        bg_pitch=jnp.asarray(bg_pitch, jnp.float32),
    )


def add_object(params: FusionParams, state: FusionState, slot: int, class_id: int, center, pitch) -> FusionState:
    """Start object ``slot`` with an empty grid centred at ``center`` (3,) m (grid centre, not voxel 0)."""
    center = jnp.asarray(center, jnp.float32)
    check_shape("center", center, (3,))
    check_finite("center", center)
    voxel.check_positive("pitch", pitch)
    if isinstance(slot, (int, np.integer)) and not 0 <= slot < params.max_objects:
        raise ValueError(f"slot {slot} out of range [0, {params.max_objects})")
    pitch = jnp.asarray(pitch, jnp.float32)
    return _start_slots(params, state, slot, class_id, center, pitch)


def _start_slots(params: FusionParams, state: FusionState, slot, class_id, center, pitch) -> FusionState:
    """Empty, active grids at ``slot`` (one index or (N,)) centred at ``center`` ((3,) or (N, 3)) m."""
    origin = center - pitch[..., None] * (params.dim - 1) / 2.0
    return dataclasses.replace(
        state,
        grids=state.grids.at[slot].set(0.0),
        origins=state.origins.at[slot].set(origin),
        pitches=state.pitches.at[slot].set(pitch),
        active=state.active.at[slot].set(True),
        class_ids=state.class_ids.at[slot].set(class_id),
        cad_aligned=state.cad_aligned.at[slot].set(False),
        n_frames=state.n_frames.at[slot].set(0),
    )


def add_objects(params: FusionParams, state: FusionState, slots, class_ids, centers, pitches) -> FusionState:
    """Start several objects at once: slots (N,) int distinct, class_ids (N,) int, centers (N, 3) m (grid centres),
    pitches (N,) m. Same result as N calls of :func:`add_object`, with one scatter per field instead of N."""
    slots = np.asarray(slots)
    centers = jnp.asarray(centers, jnp.float32)
    check_shape("slots", slots, (None,))
    n = slots.shape[0]
    check_shape("centers", centers, (n, 3))
    check_finite("centers", centers)
    pitches = np.asarray(pitches, np.float32)
    class_ids = np.asarray(class_ids, np.int32)
    check_shape("pitches", pitches, (n,))
    check_shape("class_ids", class_ids, (n,))
    if n == 0:
        return state
    if not np.all(pitches > 0) or not np.all(np.isfinite(pitches)):
        raise ValueError(f"pitches must be positive and finite, got {pitches}")
    if slots.min() < 0 or slots.max() >= params.max_objects:
        raise ValueError(f"slots {slots} out of range [0, {params.max_objects})")
    if len(np.unique(slots)) != n:
        raise ValueError(f"slots must be distinct, got {slots}")
    return _start_slots(params, state, jnp.asarray(slots, jnp.int32), jnp.asarray(class_ids), centers,
                        jnp.asarray(pitches))


def occupancy_probability(log_odds: jax.Array) -> jax.Array:
    return jax.nn.sigmoid(log_odds)


# --------------------------------------------------------------------------------------------------------------
# ray marching


def _ray_box(o, u, lo, hi):
    """Slab test: ray o + s u (u unit, (R, 3)) vs box [lo, hi] -> (s_in, s_out) (R,)."""
    u = jnp.where(jnp.abs(u) < 1e-12, 1e-12, u)
    inv = 1.0 / u
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    s_in = jnp.max(jnp.minimum(t1, t2), axis=-1)
    s_out = jnp.min(jnp.maximum(t1, t2), axis=-1)
    return s_in, s_out


def _march_indices(o, u, length, valid, origin, pitch, dim, n_samples, stop_before):
    """Flat voxel indices (R, S) of fixed samples along rays within one grid; dim**3 (out of range) = none.

    o (3,), u (R, 3) unit directions, length (R,) distance to the endpoint, stop_before () metres.
    """
    lo = origin - 0.5 * pitch
    hi = origin + (dim - 0.5) * pitch
    s_in, s_out = _ray_box(o, u, lo, hi)
    s0 = jnp.maximum(s_in, 0.0)
    s1 = jnp.minimum(s_out, length - stop_before)
    ok = valid & (s1 > s0)
    frac = (jnp.arange(n_samples, dtype=jnp.float32) + 0.5) / n_samples
    s = s0[:, None] + frac[None] * (s1 - s0)[:, None]  # (R, S)
    pts = o + s[..., None] * u[:, None, :]
    ijk = jnp.floor((pts - origin) / pitch + 0.5).astype(jnp.int32)
    inside = jnp.all((ijk >= 0) & (ijk < dim), axis=-1) & ok[:, None]
    flat = (ijk[..., 0] * dim + ijk[..., 1]) * dim + ijk[..., 2]
    return jnp.where(inside, flat, dim**3)


def _mark(flat, size):
    """Boolean grid (size,) with True at the given flat indices (out-of-range indices are dropped)."""
    # int32 buffer: plain stores on every backend (duplicates all write the same value)
    return jnp.zeros((size,), jnp.int32).at[flat.reshape(-1)].set(1, mode="drop") > 0


def _update_log_odds(grid, hit, miss, params: FusionParams, frozen):
    delta = jnp.where(hit, params.l_hit, jnp.where(miss, params.l_miss, 0.0))
    new = jnp.clip(grid + delta, params.l_min, params.l_max)
    # voxels never touched stay exactly 0 (unknown)
    new = jnp.where(hit | miss, new, grid)
    return jnp.where(frozen, grid, new)


def _check_frame(depth, slot_label, K, T_world_cam):
    check_shape("depth", depth, (None, None))
    if tuple(slot_label.shape) != tuple(depth.shape):
        raise ValueError(f"slot_label shape {tuple(slot_label.shape)} does not match depth shape {tuple(depth.shape)}")
    check_shape("K", K, (3, 3))
    check_shape("T_world_cam", T_world_cam, (4, 4))
    check_finite("K", K)
    check_finite("T_world_cam", T_world_cam)


def fuse_frame(
    params: FusionParams,
    state: FusionState,
    depth: jax.Array,  # (H, W) m, NaN = missing
    slot_label: jax.Array,  # (H, W) int32: slot k >= 0, -1 background, <= -2 ignored
    K: jax.Array,  # (3, 3)
    T_world_cam: jax.Array,  # (4, 4)
) -> FusionState:
    """Integrate one frame into all active grids (see module docstring). Jitted; params static."""
    depth = jnp.asarray(depth, jnp.float32)
    slot_label = jnp.asarray(slot_label, jnp.int32)
    K = jnp.asarray(K, jnp.float32)
    T_world_cam = jnp.asarray(T_world_cam, jnp.float32)
    _check_frame(depth, slot_label, K, T_world_cam)
    return _fuse_frame_jit(params, state, depth, slot_label, K, T_world_cam)


@jax.jit(static_argnums=0)
def _fuse_frame_jit(params, state, depth, slot_label, K, T_world_cam):
    return _fuse_frame_impl(params, state, depth, slot_label, K, T_world_cam)


def _fuse_frame_impl(params: FusionParams, state: FusionState, depth, slot_label, K, T_world_cam) -> FusionState:
    D, Kmax = params.dim, params.max_objects
    n_vox = D**3
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    pts_cam = geo.depth_to_points(depth, K)  # (H, W, 3), NaN where missing
    valid = jnp.all(jnp.isfinite(pts_cam), axis=-1)
    pts_w = jnp.where(valid[..., None], pts_cam @ R.T + t, 0.0)
    frozen = state.cad_aligned | ~state.active  # (K,)

    # ---- hits: one scatter over all pixels into the grid of their slot
    lab = slot_label
    is_obj = valid & (lab >= 0) & (lab < Kmax)
    slot = jnp.clip(lab, 0, Kmax - 1)
    ijk = jnp.floor((pts_w - state.origins[slot]) / state.pitches[slot][..., None] + 0.5).astype(jnp.int32)
    inb = jnp.all((ijk >= 0) & (ijk < D), axis=-1) & is_obj & state.active[slot]
    flat = slot * n_vox + (ijk[..., 0] * D + ijk[..., 1]) * D + ijk[..., 2]
    hit = _mark(jnp.where(inb, flat, Kmax * n_vox), Kmax * n_vox).reshape(Kmax, n_vox)

    B = params.bg_dim
    is_bg = valid & (lab == BACKGROUND)
    ijk_b = jnp.floor((pts_w - state.bg_origin) / state.bg_pitch + 0.5).astype(jnp.int32)
    inb_b = jnp.all((ijk_b >= 0) & (ijk_b < B), axis=-1) & is_bg
    flat_b = (ijk_b[..., 0] * B + ijk_b[..., 1]) * B + ijk_b[..., 2]
    hit_b = _mark(jnp.where(inb_b, flat_b, B**3), B**3)

    # ---- free space
    if params.free_space == "raymarch":
        s = params.ray_stride
        pr = pts_w[::s, ::s].reshape(-1, 3)
        vr = valid[::s, ::s].reshape(-1)
        d = pr - t
        length = jnp.sqrt(jnp.sum(d * d, -1))
        u = d / jnp.maximum(length, 1e-9)[:, None]

        def march(origin, pitch):
            if params.ray_window > 0:  # only the rays through the grid's image footprint
                uu, ll, vv = _window_rays(pts_w, valid, K, T_world_cam, origin, pitch, D, params.ray_window, s)
            else:
                uu, ll, vv = u, length, vr
            idx = _march_indices(t, uu, ll, vv, origin, pitch, D, params.ray_samples, params.free_margin * pitch)
            return _mark(idx, n_vox)

        def per_grid(args):
            origin, pitch, skip = args  # inactive / CAD-aligned grids are not marched
            return jax.lax.cond(skip, lambda: jnp.zeros((n_vox,), bool), lambda: march(origin, pitch))

        miss = jax.lax.map(per_grid, (state.origins, state.pitches, frozen))  # (K, n_vox)
    else:
        miss = jax.vmap(lambda o, p: _projective_free(depth, K, T_world_cam, o, p, D, params.free_margin))(
            state.origins, state.pitches
        )
    grids = jax.vmap(lambda g, h, m, f: _update_log_odds(g.reshape(-1), h, m, params, f).reshape(D, D, D))(
        state.grids, hit, miss, frozen
    )

    if params.bg_ray_samples > 0:
        s = params.ray_stride
        pr = pts_w[::s, ::s].reshape(-1, 3)
        vr = valid[::s, ::s].reshape(-1)
        dd = pr - t
        length = jnp.sqrt(jnp.sum(dd * dd, -1))
        u = dd / jnp.maximum(length, 1e-9)[:, None]
        idx = _march_indices(t, u, length, vr, state.bg_origin, state.bg_pitch, B, params.bg_ray_samples,
                             params.free_margin * state.bg_pitch)
        miss_b = _mark(idx, B**3)
    else:
        miss_b = jnp.zeros((B**3,), bool)
    bg = _update_log_odds(state.bg_grid.reshape(-1), hit_b, miss_b, params, jnp.asarray(False)).reshape(B, B, B)

    seen = jnp.any(hit, axis=1) & ~frozen
    return dataclasses.replace(state, grids=grids, bg_grid=bg, n_frames=state.n_frames + seen.astype(jnp.int32))


def _window_rays(pts_w, valid, K, T_world_cam, origin, pitch, dim, window, stride):
    """Rays of a window x window pixel lattice spanning the image footprint of a grid's box.

    The footprint is the bounding rectangle of the projected box corners (the whole image when a corner is behind
    the camera). When it is at most window * stride pixels wide/high, the lattice holds every stride-th pixel of
    it (pixels repeat when it is smaller); when larger, the rays are evenly subsampled. Returns unit directions
    (R, 3), lengths (R,), valid (R,) with R = window^2.
    """
    H, W = valid.shape
    corners = origin + pitch * (jnp.array(list(np.ndindex(2, 2, 2)), jnp.float32) * dim - 0.5)
    T_cw = geo.se3_inverse(T_world_cam)
    pc = corners @ T_cw[:3, :3].T + T_cw[:3, 3]
    front = jnp.all(pc[:, 2] > 1e-6)
    z = jnp.where(pc[:, 2] > 1e-6, pc[:, 2], 1.0)
    uc = K[0, 0] * pc[:, 0] / z + K[0, 2]
    vc = K[1, 1] * pc[:, 1] / z + K[1, 2]
    u0 = jnp.where(front, jnp.clip(jnp.floor(jnp.min(uc)), 0, W - 1), 0.0)
    u1 = jnp.where(front, jnp.clip(jnp.ceil(jnp.max(uc)), 0, W - 1), W - 1.0)
    v0 = jnp.where(front, jnp.clip(jnp.floor(jnp.min(vc)), 0, H - 1), 0.0)
    v1 = jnp.where(front, jnp.clip(jnp.ceil(jnp.max(vc)), 0, H - 1), H - 1.0)
    i = jnp.arange(window, dtype=jnp.float32) + 0.5
    # every stride-th pixel of the footprint while it fits in the lattice, evenly spread rays beyond
    step_u = jnp.maximum(float(stride), (u1 - u0 + 1) / window)
    step_v = jnp.maximum(float(stride), (v1 - v0 + 1) / window)
    us = jnp.minimum(u0 + jnp.floor(i * step_u), u1)
    vs = jnp.minimum(v0 + jnp.floor(i * step_v), v1)
    ui = jnp.clip(us, 0, W - 1).astype(jnp.int32)
    vi = jnp.clip(vs, 0, H - 1).astype(jnp.int32)
    vv, uu = jnp.meshgrid(vi, ui, indexing="ij")
    p = pts_w[vv, uu].reshape(-1, 3)
    ok = valid[vv, uu].reshape(-1)
    o = T_world_cam[:3, 3]
    d = p - o
    length = jnp.sqrt(jnp.sum(d * d, -1))
    return d / jnp.maximum(length, 1e-9)[:, None], length, ok


def _projective_free(depth, K, T_world_cam, origin, pitch, dim, margin):
    """Voxels whose centre lies in front of the observed surface along its pixel's ray -> (dim^3,) bool."""
    H, W = depth.shape
    c = voxel.voxel_centers(origin, pitch, dim).reshape(-1, 3)
    T_cw = geo.se3_inverse(T_world_cam)
    pc = c @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    zs = jnp.where(z > 1e-6, z, 1.0)
    u = jnp.floor(K[0, 0] * pc[:, 0] / zs + K[0, 2] + 0.5).astype(jnp.int32)
    v = jnp.floor(K[1, 1] * pc[:, 1] / zs + K[1, 2] + 0.5).astype(jnp.int32)
    inimg = (z > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d = depth[jnp.clip(v, 0, H - 1), jnp.clip(u, 0, W - 1)]
    return inimg & jnp.isfinite(d) & (z < d - margin * pitch)


# --------------------------------------------------------------------------------------------------------------
# queries


def _lookup(grid, origin, pitch, points):
    """Nearest-voxel log-odds of a cubic grid at points (N, 3); 0 (unknown) outside -> (N,)."""
    dim = grid.shape[0]
    ijk = jnp.floor((points - origin) / pitch + 0.5).astype(jnp.int32)
    inb = jnp.all((ijk >= 0) & (ijk < dim), axis=-1)
    ijk = jnp.clip(ijk, 0, dim - 1)
    return jnp.where(inb, grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]], 0.0)


def classify_points(params: FusionParams, state: FusionState, target: int | jax.Array, points: jax.Array):
    """Classes of world points (N, 3) w.r.t. object ``target`` -> (self, other, free, unknown), each (N,) bool.

    self: occupied in the target grid; other: not self and occupied in another active object grid or in the
    background grid; free: neither and observed free in the target grid; unknown: the rest.
    """
    l_t = _lookup(state.grids[target], state.origins[target], state.pitches[target], points)
    l_all = jax.vmap(lambda g, o, p: _lookup(g, o, p, points))(state.grids, state.origins, state.pitches)  # (K, N)
    others = state.active & (jnp.arange(params.max_objects) != target)
    occ_other = jnp.any((l_all > 0) & others[:, None], axis=0)
    occ_bg = _lookup(state.bg_grid, state.bg_origin, state.bg_pitch, points) > 0
    is_self = l_t > 0
    is_other = ~is_self & (occ_other | occ_bg)
    is_free = ~is_self & ~is_other & (l_t < 0)
    is_unknown = ~is_self & ~is_other & ~is_free
    return is_self, is_other, is_free, is_unknown


def _target_grids_at(params, state, target, centers, origin, pitch):
    D = params.dim
    s, o, f, u = classify_points(params, state, target, centers)
    g = lambda x: x.astype(jnp.float32).reshape(D, D, D)
    return TargetGrids(target=g(s), nontarget=g(o), free=g(f), unknown=g(u), origin=origin, pitch=pitch)


def target_grids(params: FusionParams, state: FusionState, target: int | jax.Array) -> TargetGrids:
    """The four grids of object ``target`` in its own voxel frame (world frame; origin/pitch of its grid)."""
    if isinstance(target, (int, np.integer)):
        if not 0 <= target < params.max_objects:
            raise ValueError(f"target slot {target} out of range [0, {params.max_objects})")
        if not isinstance(state.active, jax.core.Tracer) and not bool(state.active[target]):
            raise ValueError(f"target slot {target} is not an active object")
    origin, pitch = state.origins[target], state.pitches[target]
    centers = voxel.voxel_centers(origin, pitch, params.dim).reshape(-1, 3)
    return _target_grids_at(params, state, target, centers, origin, pitch)


def target_grids_in_frame(
    params: FusionParams, state: FusionState, target: int | jax.Array, origin: jax.Array, pitch: jax.Array,
    T_world_frame: jax.Array,
) -> TargetGrids:
    """Target grids resampled into another voxel frame (e.g. the camera-frame grid of the pose network).

    origin (3,), pitch (): the voxel frame in frame F; T_world_frame (4, 4) maps F to world. The returned
    origin/pitch are the given ones (frame F).
    """
    check_shape("origin", origin, (3,))
    check_shape("T_world_frame", T_world_frame, (4, 4))
    check_finite("T_world_frame", T_world_frame)
    centers = voxel.voxel_centers(origin, pitch, params.dim).reshape(-1, 3)
    cw = centers @ T_world_frame[:3, :3].T + T_world_frame[:3, 3]
    return _target_grids_at(params, state, target, cw, jnp.asarray(origin), jnp.asarray(pitch))


def set_object_occupancy(params: FusionParams, state: FusionState, slot: int, occupancy: jax.Array,
                         freeze: bool = True) -> FusionState:
    """Replace the grid of ``slot`` by a CAD-model occupancy (D, D, D) in [0, 1] (> 0.5 occupied, else free).

    Used by ``mf.cad_alignment`` once a pose is accepted: the object switches from grid to CAD model.
    """
    check_shape("occupancy", occupancy, (params.dim,) * 3)
    g = jnp.where(occupancy > 0.5, params.l_max, params.l_min).astype(jnp.float32)
    return dataclasses.replace(
        state, grids=state.grids.at[slot].set(g), cad_aligned=state.cad_aligned.at[slot].set(bool(freeze))
    )


# --------------------------------------------------------------------------------------------------------------
# instance tracking


@jax.jit(static_argnums=(0, 4, 5))
def _render_labels(params: FusionParams, state: FusionState, K, T_world_cam, height: int, width: int):
    s = params.render_stride
    vv, uu = jnp.meshgrid(jnp.arange(0, height, s, dtype=jnp.float32), jnp.arange(0, width, s, dtype=jnp.float32),
                          indexing="ij")
    uv = jnp.stack([uu, vv], -1).reshape(-1, 2)
    dirs_c = geo.backproject(K, uv, jnp.ones(uv.shape[0]))
    dirs = dirs_c @ T_world_cam[:3, :3].T
    dirs = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    o = T_world_cam[:3, 3]
    D, S = params.dim, params.render_samples

    def first_hit(grid, origin, pitch, active):
        lo, hi = origin - 0.5 * pitch, origin + (D - 0.5) * pitch
        s_in, s_out = _ray_box(o, dirs, lo, hi)
        s0 = jnp.maximum(s_in, 0.0)
        ok = s_out > s0
        frac = (jnp.arange(S, dtype=jnp.float32) + 0.5) / S
        ss = s0[:, None] + frac[None] * (s_out - s0)[:, None]  # (R, S)
        pts = o + ss[..., None] * dirs[:, None, :]
        occ = _lookup(grid, origin, pitch, pts.reshape(-1, 3)).reshape(ss.shape) > 0
        occ = occ & ok[:, None] & active
        first = jnp.argmax(occ, axis=1)
        dist = jnp.where(jnp.any(occ, axis=1), jnp.take_along_axis(ss, first[:, None], 1)[:, 0], jnp.inf)
        return dist

    dist = jax.vmap(first_hit)(state.grids, state.origins, state.pitches, state.active)  # (K, R)
    lab = jnp.where(jnp.isfinite(jnp.min(dist, 0)), jnp.argmin(dist, 0), -1)
    return lab.reshape(vv.shape).astype(jnp.int32)


def render_slot_labels(params: FusionParams, state: FusionState, K, T_world_cam, height: int, width: int):
    """Slot label image rendered from the occupied voxels of the map at ``render_stride`` ->
    (ceil(H / s), ceil(W / s)) int32, slot of the nearest occupied voxel along each pixel ray, -1 none."""
    K = jnp.asarray(K, jnp.float32)
    T_world_cam = jnp.asarray(T_world_cam, jnp.float32)
    check_shape("K", K, (3, 3))
    check_shape("T_world_cam", T_world_cam, (4, 4))
    check_finite("T_world_cam", T_world_cam)
    return _render_labels(params, state, K, T_world_cam, int(height), int(width))


def associate(
    params: FusionParams,
    state: FusionState,
    depth: np.ndarray,  # (H, W) m, NaN missing
    instance_label: np.ndarray,  # (H, W) int, 0 background, > 0 detected instance ids (any numbering)
    class_label: np.ndarray,  # (H, W) int, class id per pixel (0 background)
    K: np.ndarray,
    T_world_cam: np.ndarray,
    bbox_diagonals: Mapping[int, float],  # class id -> model bbox diagonal (m)
) -> tuple[FusionState, np.ndarray, dict[int, int]]:
    """Match detected masks to mapped objects, start new objects, and build the slot label image for fuse_frame.

    Host-side (numpy + one jitted render). Returns (state with new objects added, slot_label (H, W) int32,
    {detection id: slot}). A detection whose best IoU with a rendered object mask is below ``iou_threshold``
    (or whose object is already taken by a better match) becomes a new object: class = majority class label of
    its mask, pitch = bbox diagonal / dim, grid centred on the centroid of its back-projected points. Raises
    ValueError when more than ``max_objects`` objects would be needed.
    """
    depth = np.asarray(depth, np.float32)
    instance_label = np.asarray(instance_label)
    class_label = np.asarray(class_label)
    for name, a in (("instance_label", instance_label), ("class_label", class_label)):
        if a.shape != depth.shape:
            raise ValueError(f"{name} shape {a.shape} does not match depth shape {depth.shape}")
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    K = np.asarray(K, np.float32)
    T_world_cam = np.asarray(T_world_cam, np.float32)
    check_shape("K", K, (3, 3))
    check_shape("T_world_cam", T_world_cam, (4, 4))
    check_finite("T_world_cam", T_world_cam)
    H, W = depth.shape
    s = params.render_stride
    valid = np.isfinite(depth) & (depth > 0)
    det_ids = [int(i) for i in np.unique(instance_label[instance_label > 0])]
    det_ids = [i for i in det_ids if int(np.sum((instance_label == i) & valid)) >= params.min_mask_pixels]

    active = np.asarray(state.active)
    slots = np.flatnonzero(active)
    rendered = np.asarray(render_slot_labels(params, state, K, T_world_cam, H, W)) if len(slots) else None
    det_small = instance_label[::s, ::s]
    assign: dict[int, int] = {}
    if len(slots) and det_ids:
        iou = np.zeros((len(det_ids), len(slots)))
        for a, i in enumerate(det_ids):
            m = det_small == i
            for b, k in enumerate(slots):
                r = rendered == k
                union = np.sum(m | r)
                iou[a, b] = np.sum(m & r) / union if union else 0.0
        rows, cols = scipy.optimize.linear_sum_assignment(-iou)
        for a, b in zip(rows, cols):
            if iou[a, b] >= params.iou_threshold:
                assign[det_ids[a]] = int(slots[b])

    pts_cam = None
    for i in det_ids:
        if i in assign:
            continue
        free = np.flatnonzero(~np.asarray(state.active))
        if len(free) == 0:
            raise ValueError(f"associate: more than max_objects={params.max_objects} objects in the map")
        m = (instance_label == i) & valid
        cls = np.bincount(class_label[m].astype(np.int64)).argmax()
        if int(cls) not in bbox_diagonals:
            raise ValueError(f"associate: no bbox diagonal for class id {int(cls)} (detection {i})")
        if pts_cam is None:
            pts_cam = np.asarray(geo.depth_to_points(jnp.asarray(depth), jnp.asarray(K)))
        pw = pts_cam[m] @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        pitch = float(bbox_diagonals[int(cls)]) / params.dim
        state = add_object(params, state, int(free[0]), int(cls), pw.mean(0), pitch)
        assign[i] = int(free[0])

    slot_label = np.full((H, W), IGNORE, np.int32)
    slot_label[instance_label == 0] = BACKGROUND
    for i, k in assign.items():
        slot_label[instance_label == i] = k
    return state, slot_label, assign
