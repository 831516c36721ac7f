"""Point-to-point ICP in JAX on fixed-size, masked point arrays (batched with vmap).

Typical use (MoreFusion pose refinement): the source is the object model's surface points in the
object frame, the target the depth points of the object's mask (camera or world frame), and ``T`` is
``T_target_model`` (maps model points into the target frame)::

    model, model_mask = prepare_points(obj.surface_points, 1024, voxel_size=0.01)
    scene, scene_mask = prepare_points(points[mask], 2048, voxel_size=0.01)
    T, info = icp(T_init, model, model_mask, scene, scene_mask)           # one object
    T, info = icp_batched(T_inits, models, model_masks, scenes, scene_masks)  # [B, ...]

Correspondences are brute-force nearest neighbours (O(M S) per iteration, fine for ~10^3 points per
object on GPU), rejected beyond ``max_corr_dist`` (m); each iteration solves the weighted Kabsch problem
by SVD; the loop (``lax.while_loop``) stops when the update is below ``tol`` or after ``max_iters``.
By default every *target* point looks for its nearest *source* point (``nn_from="target"``), which is
the right direction when the target is a partial view of the full model (occluded model points then
never pull the estimate); ``nn_from="source"`` gives the classical direction.

Shapes are static: pad point arrays to a fixed size and pass validity masks (``prepare_points``).
Points are stored host-side downsampled with ``voxel_downsample`` (NumPy) or on device with
``voxel_downsample_masked`` (jnp, static shapes).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from mf import geometry as geo

__all__ = [
    "ICPInfo",
    "icp",
    "icp_batched",
    "kabsch",
    "voxel_downsample",
    "voxel_downsample_masked",
    "pad_points",
    "prepare_points",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ICPInfo:
    """Diagnostics of an ICP run (all leaves have the batch shape ``[...]``)."""

    iterations: jax.Array  # int32, iterations run
    converged: jax.Array  # bool, stopped because the update fell below tol (not max_iters / no matches)
    rmse: jax.Array  # m, RMS distance of the inlier correspondences at the final pose (NaN if none)
    fitness: jax.Array  # fraction of valid query points (target points for nn_from="target") with a match
    num_inliers: jax.Array  # int32, number of inlier correspondences at the final pose


# ----------------------------------------------------------------------------------------------------
# point preparation (host side and masked device side)


def voxel_downsample(points, voxel_size: float = 0.01, mask=None) -> np.ndarray:
    """Centroids ``[K, 3]`` of the occupied ``voxel_size`` (m) voxels of ``points[N, 3]`` (NumPy, host side).

    Non-finite points and points with ``mask[N] == False`` are dropped. Voxels are aligned to the
    origin of the points' frame; output order follows sorted voxel index (deterministic).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    keep = np.all(np.isfinite(p), axis=1)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != (p.shape[0],):
            raise ValueError(f"mask must have shape ({p.shape[0]},), got {mask.shape}")
        keep &= mask
    p = p[keep]
    if p.shape[0] == 0:
        return np.zeros((0, 3), np.asarray(points).dtype if np.issubdtype(np.asarray(points).dtype, np.floating) else np.float64)
    keys = np.floor(p / voxel_size).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, inv, p)
    out = sums / counts[:, None]
    dtype = np.asarray(points).dtype
    return out.astype(dtype if np.issubdtype(dtype, np.floating) else np.float64)


def pad_points(points, size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-size ``(padded[size, 3], mask[size])`` from ``points[K, 3]`` (NumPy).

    If ``K > size`` a random subset (``seed``) of ``size`` points is kept; otherwise the rest is zero
    padding with ``mask == False``.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (K, 3), got {p.shape}")
    if size <= 0:
        raise ValueError(f"size must be > 0, got {size}")
    dtype = p.dtype if np.issubdtype(p.dtype, np.floating) else np.float32
    if p.shape[0] > size:
        idx = np.sort(np.random.default_rng(seed).choice(p.shape[0], size, replace=False))
        return p[idx].astype(dtype), np.ones(size, bool)
    out = np.zeros((size, 3), dtype)
    out[: p.shape[0]] = p
    mask = np.zeros(size, bool)
    mask[: p.shape[0]] = True
    return out, mask


def prepare_points(points, size: int, voxel_size: float | None = 0.01, mask=None, seed: int = 0):
    """``pad_points(voxel_downsample(points, voxel_size, mask), size, seed)``; ``voxel_size=None`` skips it."""
    p = np.asarray(points)
    if voxel_size is None:
        if mask is not None:
            p = p[np.asarray(mask, bool)]
        p = p[np.all(np.isfinite(p), axis=1)]
    else:
        p = voxel_downsample(p, voxel_size, mask)
    return pad_points(p, size, seed)


def voxel_downsample_masked(
    points: jax.Array, mask: jax.Array, voxel_size: float = 0.01
) -> tuple[jax.Array, jax.Array]:
    """Static-shape voxel downsampling in jnp: ``(points_out[N, 3], mask_out[N])``.

    For every occupied voxel, the first valid point (in sorted voxel order) is replaced by the voxel
    centroid and kept; all other points are masked out. jit/vmap-safe. Invalid or non-finite inputs
    are ignored.
    """
    points = jnp.asarray(points)
    mask = jnp.asarray(mask, bool)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    if mask.shape != points.shape[:1]:
        raise ValueError(f"mask must have shape ({points.shape[0]},), got {tuple(mask.shape)}")
    n = points.shape[0]
    valid = mask & jnp.all(jnp.isfinite(points), axis=1)
    p = jnp.where(valid[:, None], points, 0)
    keys = jnp.floor(p / voxel_size).astype(jnp.int32)
    # invalid points sort last (key 0 = invalid flag)
    order = jnp.lexsort((keys[:, 2], keys[:, 1], keys[:, 0], ~valid))
    ks, vs = keys[order], valid[order]
    new = jnp.concatenate([jnp.ones((1,), bool), jnp.any(ks[1:] != ks[:-1], axis=1) | (vs[1:] != vs[:-1])])
    seg = jnp.cumsum(new) - 1
    w = vs.astype(p.dtype)
    sums = jax.ops.segment_sum(p[order] * w[:, None], seg, num_segments=n)
    cnt = jax.ops.segment_sum(w, seg, num_segments=n)
    cent = sums / jnp.maximum(cnt, 1)[:, None]
    out_sorted = jnp.where(new[:, None], cent[seg], p[order])
    keep_sorted = new & vs
    inv = jnp.zeros(n, jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    return out_sorted[inv], keep_sorted[inv]


# ----------------------------------------------------------------------------------------------------
# core


def kabsch(a: jax.Array, b: jax.Array, w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rigid ``(R[3, 3], t[3])`` minimising ``sum_i w_i |R a_i + t - b_i|^2`` for ``a, b [N, 3]``, ``w [N] >= 0``.

    SVD of the weighted cross-covariance with the determinant fixed to +1 (no reflections). With a total
    weight of 0 it returns the identity.
    """
    if a.ndim != 2 or a.shape[-1] != 3 or b.shape != a.shape:
        raise ValueError(f"a and b must both have shape (N, 3), got {tuple(a.shape)} and {tuple(b.shape)}")
    if w.shape != a.shape[:1]:
        raise ValueError(f"w must have shape ({a.shape[0]},), got {tuple(w.shape)}")
    w = w.astype(a.dtype)
    n = jnp.sum(w)
    ok = n > 0
    n_safe = jnp.where(ok, n, 1)
    ca = jnp.sum(w[:, None] * a, 0) / n_safe
    cb = jnp.sum(w[:, None] * b, 0) / n_safe
    H = jnp.einsum("n,ni,nj->ij", w, a - ca, b - cb)
    U, _, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(Vt.T @ U.T))
    d = jnp.where(d == 0, 1, d)
    D = jnp.diag(jnp.asarray([1, 1, 0], a.dtype) + jnp.asarray([0, 0, 1], a.dtype) * d)
    R = Vt.T @ D @ U.T
    t = cb - R @ ca
    R = jnp.where(ok, R, jnp.eye(3, dtype=a.dtype))
    t = jnp.where(ok, t, jnp.zeros(3, a.dtype))
    return R, t


def _nearest(q: jax.Array, ref: jax.Array, ref_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Index ``[Q]`` of the nearest valid ``ref[R, 3]`` point for each ``q[Q, 3]`` and the distance ``[Q]``."""
    d2 = jnp.sum(q * q, 1)[:, None] + jnp.sum(ref * ref, 1)[None, :] - 2.0 * q @ ref.T
    d2 = jnp.where(ref_mask[None, :], d2, jnp.inf)
    j = jnp.argmin(d2, axis=1)
    dist = jnp.linalg.norm(q - ref[j], axis=1)  # exact distance of the chosen pair
    return j, dist


def _icp_single(T_init, src, src_mask, tgt, tgt_mask, max_iters, max_corr_dist, tol, nn_from_target: bool):
    dtype = jnp.result_type(T_init, src, tgt)
    T_init, src, tgt = T_init.astype(dtype), src.astype(dtype), tgt.astype(dtype)
    src = jnp.where(src_mask[:, None], src, 0)
    tgt = jnp.where(tgt_mask[:, None], tgt, 0)
    # work in coordinates centred on the target centroid (keeps float32 precision for world frames)
    n_tgt = jnp.maximum(jnp.sum(tgt_mask), 1)
    c = jnp.sum(jnp.where(tgt_mask[:, None], tgt, 0), 0) / n_tgt
    tgt_c = tgt - c

    def correspond(R, t):
        p = src @ R.T + (t - c)  # source in centred target coordinates
        if nn_from_target:
            j, dist = _nearest(tgt_c, p, src_mask)
            w = tgt_mask & (dist <= max_corr_dist)
            return p[j], tgt_c, w, dist, tgt_mask
        j, dist = _nearest(p, tgt_c, tgt_mask)
        w = src_mask & (dist <= max_corr_dist)
        return p, tgt_c[j], w, dist, src_mask

    def cond(state):
        it, done = state[2], state[3]
        return (it < max_iters) & ~done

    def body(state):
        R, t, it, _, _ = state
        a, b, w, _, _ = correspond(R, t)
        n = jnp.sum(w)
        dR, dt = kabsch(a, b, w)
        enough = n >= 3
        dR = jnp.where(enough, dR, jnp.eye(3, dtype=dtype))
        dt = jnp.where(enough, dt, jnp.zeros(3, dtype))
        # p' = dR p + dt with p = R src + t - c  =>  R' = dR R, t' = dR (t - c) + dt + c
        R_new = dR @ R
        t_new = dR @ (t - c) + dt + c
        step = jnp.linalg.norm(dR - jnp.eye(3, dtype=dtype)) + jnp.linalg.norm(dt)
        converged = enough & (step <= tol)
        return R_new, t_new, it + 1, converged | ~enough, converged

    R0, t0 = T_init[:3, :3], T_init[:3, 3]
    init = (R0, t0, jnp.asarray(0, jnp.int32), jnp.asarray(False), jnp.asarray(False))
    R, t, it, _, converged = jax.lax.while_loop(cond, body, init)
    _, _, w, dist, query_mask = correspond(R, t)
    n = jnp.sum(w)
    rmse = jnp.sqrt(jnp.sum(jnp.where(w, dist**2, 0)) / jnp.where(n > 0, n, 1))
    rmse = jnp.where(n > 0, rmse, jnp.nan)
    fitness = n / jnp.maximum(jnp.sum(query_mask), 1)
    T = geo.se3_from_rot_trans(R, t)
    info = ICPInfo(
        iterations=it,
        converged=converged,
        rmse=rmse.astype(dtype),
        fitness=fitness.astype(dtype),
        num_inliers=n.astype(jnp.int32),
    )
    return T, info


@functools.partial(jax.jit, static_argnames=("nn_from_target",))
def _icp_jit(T_init, src, src_mask, tgt, tgt_mask, max_iters, max_corr_dist, tol, nn_from_target):
    return _icp_single(T_init, src, src_mask, tgt, tgt_mask, max_iters, max_corr_dist, tol, nn_from_target)


@functools.partial(jax.jit, static_argnames=("nn_from_target",))
def _icp_batched_jit(T_init, src, src_mask, tgt, tgt_mask, max_iters, max_corr_dist, tol, nn_from_target):
    f = functools.partial(_icp_single, nn_from_target=nn_from_target)
    return jax.vmap(f, in_axes=(0, 0, 0, 0, 0, None, None, None))(
        T_init, src, src_mask, tgt, tgt_mask, max_iters, max_corr_dist, tol
    )


# ----------------------------------------------------------------------------------------------------
# public API with input checks


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _validate(T_init, model_points, model_mask, scene_points, scene_mask, max_iters, max_corr_dist, tol, nn_from, batch):
    lead = "(B, " if batch else "("
    pre = 1 if batch else 0
    T_init, model_points, scene_points = jnp.asarray(T_init), jnp.asarray(model_points), jnp.asarray(scene_points)
    model_mask, scene_mask = jnp.asarray(model_mask), jnp.asarray(scene_mask)
    if T_init.ndim != pre + 2 or T_init.shape[-2:] != (4, 4):
        raise ValueError(f"T_init must have shape {lead}4, 4), got {tuple(T_init.shape)}")
    for name, p in (("model_points", model_points), ("scene_points", scene_points)):
        if p.ndim != pre + 2 or p.shape[-1] != 3:
            raise ValueError(f"{name} must have shape {lead}N, 3), got {tuple(p.shape)}")
        if p.shape[-2] == 0:
            raise ValueError(f"{name} has zero points")
    for name, m, p in (("model_mask", model_mask, model_points), ("scene_mask", scene_mask, scene_points)):
        if m.shape != p.shape[:-1]:
            raise ValueError(f"{name} must have shape {tuple(p.shape[:-1])} to match the points, got {tuple(m.shape)}")
    if batch:
        B = {T_init.shape[0], model_points.shape[0], scene_points.shape[0]}
        if len(B) != 1:
            raise ValueError(
                f"batch sizes differ: T_init {T_init.shape[0]}, model_points {model_points.shape[0]}, "
                f"scene_points {scene_points.shape[0]}"
            )
    if nn_from not in ("target", "source"):
        raise ValueError(f"nn_from must be 'target' or 'source', got {nn_from!r}")
    for name, v in (("max_iters", max_iters), ("max_corr_dist", max_corr_dist), ("tol", tol)):
        if jnp.ndim(v) != 0:
            raise ValueError(f"{name} must be a scalar, got shape {jnp.shape(v)}")
    if _concrete(max_iters, max_corr_dist, tol):
        if int(max_iters) < 1:
            raise ValueError(f"max_iters must be >= 1, got {max_iters}")
        if not float(max_corr_dist) > 0:
            raise ValueError(f"max_corr_dist must be > 0 (m), got {max_corr_dist}")
        if not float(tol) >= 0:
            raise ValueError(f"tol must be >= 0, got {tol}")
    if _concrete(T_init):
        T = np.asarray(T_init, np.float64)
        if not np.all(np.isfinite(T)):
            raise ValueError("T_init contains NaN or inf")
        R = T[..., :3, :3]
        err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
        if err > 1e-3 or np.any(np.linalg.det(R) < 0):
            raise ValueError(f"T_init rotation block is not a rotation (|R^T R - I| = {err:.2e} or det < 0)")
        if np.abs(T[..., 3, :] - np.array([0, 0, 0, 1.0])).max() > 1e-6:
            raise ValueError("T_init bottom row must be [0, 0, 0, 1]")
    for name, m, p in (("model", model_mask, model_points), ("scene", scene_mask, scene_points)):
        if _concrete(m, p):
            mm = np.asarray(m, bool)
            cnt = mm.sum(-1)
            if np.any(cnt < 3):
                raise ValueError(f"{name}_mask selects {int(np.min(cnt))} points; ICP needs at least 3 (empty mask?)")
            pp = np.asarray(p)
            if not np.all(np.isfinite(pp[mm])):
                raise ValueError(f"{name}_points has NaN/inf at valid (masked-in) entries")
    dtype = jnp.result_type(T_init, model_points, scene_points)
    if not jnp.issubdtype(dtype, jnp.inexact):
        dtype = jnp.result_type(float)
    return (
        T_init.astype(dtype),
        model_points.astype(dtype),
        model_mask.astype(bool),
        scene_points.astype(dtype),
        scene_mask.astype(bool),
    )


def icp(
    T_init: jax.Array,
    model_points: jax.Array,
    model_mask: jax.Array,
    scene_points: jax.Array,
    scene_mask: jax.Array,
    max_iters: int = 100,
    max_corr_dist: float = 0.02,
    tol: float = 1e-6,
    nn_from: str = "target",
) -> tuple[jax.Array, ICPInfo]:
    """Refine ``T_init[4, 4]`` (``T_scene_model``) by point-to-point ICP.

    Args:
      T_init: [4, 4] initial pose mapping model (object-frame) points into the scene frame.
      model_points: [M, 3] model surface points, object frame (m). model_mask: [M] bool validity.
      scene_points: [S, 3] observed points, scene frame (m). scene_mask: [S] bool validity.
      max_iters: iteration cap. max_corr_dist: correspondence rejection distance (m).
      tol: stop when ``|dR - I|_F + |dt|`` of an update is ``<= tol``.
      nn_from: ``"target"`` (each scene point matches its nearest model point; for partial views) or
        ``"source"`` (each model point matches its nearest scene point).

    Returns ``(T[4, 4], ICPInfo)``. Raises ValueError for wrong shapes, a NaN / non-rigid ``T_init``,
    fewer than 3 valid points, NaN at valid points or bad parameters (value checks run when the inputs
    are concrete, i.e. not when ``icp`` itself is traced inside ``jit``; the work is always jitted).
    """
    args = _validate(T_init, model_points, model_mask, scene_points, scene_mask, max_iters, max_corr_dist, tol, nn_from, False)
    return _icp_jit(*args, jnp.asarray(max_iters, jnp.int32), max_corr_dist, tol, nn_from_target=nn_from == "target")


def icp_batched(
    T_init: jax.Array,
    model_points: jax.Array,
    model_mask: jax.Array,
    scene_points: jax.Array,
    scene_mask: jax.Array,
    max_iters: int = 100,
    max_corr_dist: float = 0.02,
    tol: float = 1e-6,
    nn_from: str = "target",
) -> tuple[jax.Array, ICPInfo]:
    """:func:`icp` over a batch of objects: ``T_init[B, 4, 4]``, ``model_points[B, M, 3]``,
    ``model_mask[B, M]``, ``scene_points[B, S, 3]``, ``scene_mask[B, S]`` -> ``(T[B, 4, 4], ICPInfo[B])``.

    One vmapped ``while_loop``: it runs until every object has stopped (finished objects keep their pose).
    """
    args = _validate(T_init, model_points, model_mask, scene_points, scene_mask, max_iters, max_corr_dist, tol, nn_from, True)
    return _icp_batched_jit(
        *args, jnp.asarray(max_iters, jnp.int32), max_corr_dist, tol, nn_from_target=nn_from == "target"
    )
