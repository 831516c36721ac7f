"""Iterative collision check (ICC): joint pose refinement of all objects of a scene (MoreFusion thesis eqs. 3.10-3.14).

Each object i has a voxel grid (origin_i, pitch_i, D^3, world frame) with its fused occupancy ``target_i`` and its
"no-entry" grid (other objects' and background occupancy + free space, without the target's own voxels; see
``mf.fusion.TargetGrids.no_entry``). Hypothesised poses ``T_world_cad_i`` (quaternion q_i, translation t_i) place the
object's solid points (object frame, with signed distances ``sdf`` < 0 inside) in the world; with the differentiable
occupancy voxelization of ``mf.voxel`` (delta_t = 2 voxels):

* ``inside_i``  = occupancy of object i's deep solid points (sdf <= -inside_depth, 2 voxels) in grid i,
* ``surface_i`` = occupancy of its near-surface points (sdf > -surface_band, 0.5 voxel) in grid i,
* ``other_i``   = occupancy of the deep points of every other object j != i in grid i (merged by max),
* ``no_entry_i' = max(no_entry_i, other_i)``,

    penalty = sum_i <inside_i, no_entry_i'> / sum_i sum(inside_i)
    reward  = sum_i <surface_i, target_i>   / sum_i sum(target_i)
    loss    = penalty - reward

minimised with Adam (lr 0.01 on the raw quaternions, 0.001 on the translations) for ``n_iters`` iterations (30),
stopping early once the loss changes by less than ``tol`` for ``patience`` consecutive iterations. One jitted
function refines all (padded) objects of a scene; ``refine_batch`` vmaps it over scenes.

Design choices (our reading of the thesis): the point set of an object mixes surface samples (sdf = 0) with solid
samples (sdf approximated by the distance to the surface samples), so the "surface" grid peaks on the true surface
where fusion puts the observed voxels; "inside" uses points deeper than delta_t, so the inside grid ends at the
surface. Both normalisations follow MoreFusion's reference implementation (sums over all objects of the scene).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.spatial

from mf import geometry as geo
from mf import voxel
from mf.voxel import check_finite, check_shape

__all__ = [
    "ICCParams",
    "ICCProblem",
    "ICCResult",
    "object_points_sdf",
    "make_problem",
    "icc_loss",
    "refine",
    "refine_batch",
]


@dataclasses.dataclass(frozen=True)
class ICCParams:
    """Static ICC settings (hashable)."""

    dim: int = 32
    threshold: float = 2.0  # delta_t in voxels
    n_iters: int = 30
    lr_quat: float = 0.01
    lr_trans: float = 0.001
    tol: float = 1e-4  # early stop: |loss_t - loss_{t-1}| < tol ...
    patience: int = 3  # ... for this many consecutive iterations (0 disables early stopping)

    def __post_init__(self):
        if self.dim < 2 or self.n_iters < 0 or self.threshold <= 0 or self.patience < 0:
            raise ValueError(f"ICCParams: invalid settings {self}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ICCProblem:
    """One scene of N (padded) objects, world-frame grids. Build it with :func:`make_problem`, which splits each
    object's points once (host side) into the "inside" set (Pi) and the "surface" set (Ps)."""

    inside_points: jax.Array  # (N, Pi, 3) object-frame points deeper than inside_depth, m
    inside_mask: jax.Array  # (N, Pi) bool
    surface_points: jax.Array  # (N, Ps, 3) object-frame points within surface_band of the surface, m
    surface_mask: jax.Array  # (N, Ps) bool
    grid_target: jax.Array  # (N, D, D, D) fused occupancy of object i in its grid, [0, 1]
    grid_no_entry: jax.Array  # (N, D, D, D) non-target or free, [0, 1], target voxels excluded
    origins: jax.Array  # (N, 3) centre of voxel 0 of each grid
    pitches: jax.Array  # (N,) m
    active: jax.Array  # (N,) bool, real objects (padding: False)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ICCResult:
    T_world_cad: jax.Array  # (N, 4, 4) refined poses
    loss_init: jax.Array  # ()
    loss_final: jax.Array  # () loss of the returned poses
    n_iters: jax.Array  # () int32 iterations run
    losses: jax.Array  # (n_iters,) loss per iteration (NaN after an early stop)


def object_points_sdf(
    solid_points: np.ndarray, surface_points: np.ndarray, n_points: int, surface_fraction: float = 0.25,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed-size point set of an object with signed distances (host-side), for the ICC "inside"/"surface" grids.

    solid_points (Ni, 3), surface_points (Ns, 3) object frame, m -> (points (n, 3) float32, sdf (n,) float32,
    mask (n,) bool). ``surface_fraction`` of the n points are surface points (sdf = 0), so that the "surface" grid
    peaks on the true surface where fusion puts the observed voxels; the rest are solid points with sdf = -(distance
    to the nearest surface point), an approximation of the signed distance by the dense surface samples.
    Subsamples without replacement; pads (mask False) when there are fewer points.
    """
    solid_points = np.asarray(solid_points, np.float64)
    surface_points = np.asarray(surface_points, np.float64)
    check_shape("solid_points", solid_points, (None, 3))
    check_shape("surface_points", surface_points, (None, 3))
    if len(solid_points) == 0 or len(surface_points) == 0:
        raise ValueError("object_points_sdf: zero solid or surface points")
    if not 0.0 <= surface_fraction < 1.0 or n_points < 2:
        raise ValueError(f"object_points_sdf: need 0 <= surface_fraction < 1 and n_points >= 2, got "
                         f"{surface_fraction}, {n_points}")
    check_finite("solid_points", solid_points)
    check_finite("surface_points", surface_points)
    rng = np.random.default_rng(seed)
    n_surf = min(int(round(surface_fraction * n_points)), len(surface_points))
    n_solid = min(n_points - n_surf, len(solid_points))
    solid = solid_points[rng.choice(len(solid_points), n_solid, replace=False)]
    surf = surface_points[rng.choice(len(surface_points), n_surf, replace=False)]
    d, _ = scipy.spatial.cKDTree(surface_points).query(solid)
    m = n_solid + n_surf
    pts = np.zeros((n_points, 3), np.float32)
    sdf = np.zeros((n_points,), np.float32)
    mask = np.zeros((n_points,), bool)
    pts[:m] = np.concatenate([solid, surf])
    sdf[:n_solid] = -d
    mask[:m] = True
    return pts, sdf, mask


def _pad_rows(rows: list[np.ndarray], size: int) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((len(rows), size, 3), np.float32)
    mask = np.zeros((len(rows), size), bool)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
        mask[i, : len(r)] = True
    return out, mask


def make_problem(
    points, sdf, point_mask, grid_target, grid_no_entry, origins, pitches, active=None,
    inside_depth: float = 2.0, surface_band: float = 0.5, max_inside: int | None = None,
    max_surface: int | None = None, seed: int = 0,
) -> ICCProblem:
    """Build and check an ICCProblem (host side).

    points (N, P, 3) object frame m, sdf (N, P) m (< 0 inside; e.g. from :func:`object_points_sdf`), point_mask
    (N, P) bool, grids (N, D, D, D), origins (N, 3), pitches (N,) m, active (N,) bool (default all True).
    Each object's points are split by signed distance in voxels of its own grid (``mf.voxel.inside_surface_masks``):
    "inside" = deeper than ``inside_depth`` voxels (so that with delta_t = 2 voxels the inside grid stays within
    the object and touching objects are not penalised), "surface" = within ``surface_band`` voxels of the surface.
    ``max_inside`` / ``max_surface`` cap the sets by random subsampling (fewer points = faster ICC).
    """
    points = np.asarray(points, np.float32)
    check_shape("points", points, (None, None, 3))
    n, p = points.shape[:2]
    if p == 0:
        raise ValueError("points: zero points per object")
    sdf = np.asarray(sdf, np.float32)
    point_mask = np.asarray(point_mask, bool)
    check_shape("sdf", sdf, (n, p))
    check_shape("point_mask", point_mask, (n, p))
    grid_target = np.asarray(grid_target, np.float32)
    if grid_target.ndim != 4 or grid_target.shape[0] != n or len(set(grid_target.shape[1:])) != 1:
        raise ValueError(f"grid_target: expected shape ({n}, D, D, D), got {tuple(grid_target.shape)}")
    grid_no_entry = np.asarray(grid_no_entry, np.float32)
    check_shape("grid_no_entry", grid_no_entry, tuple(grid_target.shape))
    origins = np.asarray(origins, np.float32)
    pitches = np.asarray(pitches, np.float32)
    check_shape("origins", origins, (n, 3))
    check_shape("pitches", pitches, (n,))
    active = np.ones((n,), bool) if active is None else np.asarray(active, bool)
    check_shape("active", active, (n,))
    for name, a in (("points", points), ("sdf", sdf), ("origins", origins), ("pitches", pitches)):
        check_finite(name, a)
    voxel.check_positive("pitches", pitches)
    empty = np.flatnonzero(active & ~point_mask.any(1))
    if len(empty):
        raise ValueError(f"objects {empty.tolist()} have no valid points (point_mask all False)")
    rng = np.random.default_rng(seed)
    ins, surf = [], []
    for i in range(n):
        m = point_mask[i]
        if not m.any():  # inactive padding without points
            ins.append(points[i, :0]), surf.append(points[i, :0])
            continue
        im, sm = voxel.inside_surface_masks(jnp.asarray(sdf[i][m]), inside_depth * pitches[i], surface_band * pitches[i])
        pi, ps = points[i][m][np.asarray(im)], points[i][m][np.asarray(sm)]
        if max_inside is not None and len(pi) > max_inside:
            pi = pi[rng.choice(len(pi), max_inside, replace=False)]
        if max_surface is not None and len(ps) > max_surface:
            ps = ps[rng.choice(len(ps), max_surface, replace=False)]
        ins.append(pi), surf.append(ps)
    ip, imask = _pad_rows(ins, max(1, max(len(x) for x in ins)))
    sp, smask = _pad_rows(surf, max(1, max(len(x) for x in surf)))
    f = jnp.asarray
    return ICCProblem(f(ip), f(imask), f(sp), f(smask), f(grid_target), f(grid_no_entry), f(origins), f(pitches),
                      f(active))


def _check_problem(params: ICCParams, prob: ICCProblem) -> None:
    n = prob.inside_points.shape[0]
    if prob.grid_target.shape[1:] != (params.dim,) * 3:
        raise ValueError(f"grid_target: expected grids of {params.dim}^3 (ICCParams.dim), got {prob.grid_target.shape}")
    check_shape("inside_mask", prob.inside_mask, tuple(prob.inside_points.shape[:2]))
    check_shape("surface_points", prob.surface_points, (n, None, 3))
    check_shape("origins", prob.origins, (n, 3))


def _poses(q, t):
    R = geo.quat_to_mat(q)  # normalises q
    return R, t


def icc_loss(params: ICCParams, prob: ICCProblem, quat: jax.Array, trans: jax.Array) -> jax.Array:
    """ICC loss (scalar) of poses quat (N, 4) (w, x, y, z; need not be unit) and trans (N, 3) m, world frame."""
    check_shape("quat", quat, (prob.inside_points.shape[0], 4))
    check_shape("trans", trans, (prob.inside_points.shape[0], 3))
    _check_problem(params, prob)
    return _loss(params, prob, quat, trans)


def _loss(params: ICCParams, prob: ICCProblem, quat, trans):
    D, thr = params.dim, params.threshold
    n, pi = prob.inside_points.shape[:2]
    R, t = _poses(quat, trans)
    pose = lambda p: jnp.einsum("nij,npj->npi", R, p) + t[:, None, :]
    p_in = pose(prob.inside_points)  # (N, Pi, 3) world
    p_sf = pose(prob.surface_points)  # (N, Ps, 3)
    m_in = prob.inside_mask & prob.active[:, None]
    m_sf = prob.surface_mask & prob.active[:, None]
    all_in = p_in.reshape(-1, 3)
    obj_of = jnp.repeat(jnp.arange(n), pi)

    def per_target(i):
        o, s = prob.origins[i], prob.pitches[i]
        inside = voxel._occupancy_impl(p_in[i], o, s, D, thr, m_in[i])
        surface = voxel._occupancy_impl(p_sf[i], o, s, D, thr, m_sf[i])
        other = voxel._occupancy_impl(all_in, o, s, D, thr, m_in.reshape(-1) & (obj_of != i))
        no_entry = jnp.maximum(prob.grid_no_entry[i], other)
        a = prob.active[i]
        return (
            jnp.where(a, jnp.sum(inside * no_entry), 0.0),
            jnp.where(a, jnp.sum(inside), 0.0),
            jnp.where(a, jnp.sum(surface * prob.grid_target[i]), 0.0),
            jnp.where(a, jnp.sum(prob.grid_target[i]), 0.0),
        )

    idx = jnp.arange(n)
    pen_num, pen_den, rew_num, rew_den = jax.lax.map(per_target, idx) if n > 16 else jax.vmap(per_target)(idx)
    penalty = jnp.sum(pen_num) / (jnp.sum(pen_den) + 1e-9)
    reward = jnp.sum(rew_num) / (jnp.sum(rew_den) + 1e-9)
    return penalty - reward


def _refine_impl(params: ICCParams, prob: ICCProblem, T_init):
    q0, t0 = geo.se3_to_quat_pos(T_init)
    opt_q = optax.adam(params.lr_quat)
    opt_t = optax.adam(params.lr_trans)
    loss_grad = jax.value_and_grad(lambda q, t: _loss(params, prob, q, t), argnums=(0, 1))
    losses0 = jnp.full((max(params.n_iters, 1),), jnp.nan, jnp.float32)

    def cond(c):
        it, flat = c[0], c[1]
        go = it < params.n_iters
        if params.patience > 0:
            go = go & (flat < params.patience)
        return go

    def body(c):
        it, flat, prev, q, t, sq, st, losses = c
        loss, (gq, gt) = loss_grad(q, t)
        act = prob.active[:, None]
        gq, gt = jnp.where(act, gq, 0.0), jnp.where(act, gt, 0.0)
        uq, sq = opt_q.update(gq, sq, q)
        ut, st = opt_t.update(gt, st, t)
        q, t = optax.apply_updates(q, uq), optax.apply_updates(t, ut)
        flat = jnp.where(jnp.abs(loss - prev) < params.tol, flat + 1, 0)
        return it + 1, flat, loss, q, t, sq, st, losses.at[it].set(loss)

    init = (jnp.int32(0), jnp.int32(0), jnp.float32(jnp.inf), q0, t0, opt_q.init(q0), opt_t.init(t0), losses0)
    it, _, _, q, t, _, _, losses = jax.lax.while_loop(cond, body, init)
    loss_final = _loss(params, prob, q, t)
    q = geo.quat_normalize(q)
    T = geo.se3_from_quat_pos(q, t)
    T = jnp.where(prob.active[:, None, None], T, T_init)
    return ICCResult(T_world_cad=T, loss_init=_loss(params, prob, q0, t0), loss_final=loss_final, n_iters=it,
                     losses=losses[: params.n_iters])


_refine_jit = jax.jit(_refine_impl, static_argnums=0)
_refine_batch_jit = jax.jit(jax.vmap(_refine_impl, in_axes=(None, 0, 0)), static_argnums=0)


def _check_T(name, T, n):
    check_shape(name, T, (n, 4, 4))
    check_finite(name, T)
    if not isinstance(T, jax.core.Tracer):
        R = np.asarray(T)[..., :3, :3]
        if not np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-3):
            raise ValueError(f"{name}: rotation part is not orthonormal")


def refine(params: ICCParams, prob: ICCProblem, T_world_cad_init: jax.Array) -> ICCResult:
    """Jointly refine the poses T_world_cad_init (N, 4, 4) of one scene's objects. Jitted (params static)."""
    T = jnp.asarray(T_world_cad_init, jnp.float32)
    _check_problem(params, prob)
    _check_T("T_world_cad_init", T, prob.inside_points.shape[0])
    return _refine_jit(params, prob, T)


def refine_batch(params: ICCParams, probs: ICCProblem, T_world_cad_init: jax.Array) -> ICCResult:
    """vmap of :func:`refine` over scenes: every field of ``probs`` and T (S, N, 4, 4) has a leading scene axis."""
    T = jnp.asarray(T_world_cad_init, jnp.float32)
    if T.ndim != 4:
        raise ValueError(f"T_world_cad_init: expected shape (S, N, 4, 4), got {tuple(T.shape)}")
    for s in range(T.shape[0]):
        _check_T(f"T_world_cad_init[{s}]", T[s], probs.inside_points.shape[1])
    if probs.grid_target.shape[2:] != (params.dim,) * 3:
        raise ValueError(f"grid_target: expected (S, N, {params.dim}, {params.dim}, {params.dim}), got "
                         f"{probs.grid_target.shape}")
    return _refine_batch_jit(params, probs, T)
