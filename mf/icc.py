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

Implementation (the loss is exactly the one above, as ``mf.voxel.occupancy_voxelize`` grids would give it; the test
``test_loss_and_gradient_match_plain_voxel_grids`` checks value and gradient): one iteration is a short, fixed
sequence of kernels, whatever the number of objects. All grids of all targets (channels inside / other / surface,
a (N, 3, D+6, D+6, D+6) buffer padded so that every 4^3 stencil window that touches a grid lies inside it) come from
ONE scatter-max with one 4^3 window per (target, source point); windows of points that touch no voxel of a grid
are skipped by the scatter (out-of-bounds start), so no entry is written to a dump voxel (atomics on one address
serialise on a GPU). The stencil is computed separably per axis. The gradient is one window gather of
(grid, cotangent) per point (exact subgradient of the max). Both point sets are posed by one float32 matmul; Adam
runs on q and t as one (N, 7) array; ``unroll`` iterations run per while-loop trip (after an early stop the
remaining ones are masked).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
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
    unroll: int = 5  # iterations per while-loop trip (an early stop wastes at most unroll - 1 masked iterations)

    def __post_init__(self):
        if self.dim < 2 or self.n_iters < 0 or self.unroll < 1 or self.threshold <= 0 or self.patience < 0:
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
    max_surface: int | None = None, seed: int = 0, fixed_size: bool = False,
) -> ICCProblem:
    """Build and check an ICCProblem (host side).

    points (N, P, 3) object frame m, sdf (N, P) m (< 0 inside; e.g. from :func:`object_points_sdf`), point_mask
    (N, P) bool, grids (N, D, D, D), origins (N, 3), pitches (N,) m, active (N,) bool (default all True).
    Each object's points are split by signed distance in voxels of its own grid (``mf.voxel.inside_surface_masks``):
    "inside" = deeper than ``inside_depth`` voxels (so that with delta_t = 2 voxels the inside grid stays within
    the object and touching objects are not penalised), "surface" = within ``surface_band`` voxels of the surface.
    ``max_inside`` / ``max_surface`` cap the sets by random subsampling (fewer points = faster ICC).
    ``fixed_size``: pad the sets to exactly ``max_inside`` / ``max_surface`` rows (masked), so that problems of
    different scenes have the same shapes (one compile; stackable for :func:`refine_batch`).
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
    if fixed_size and (max_inside is None or max_surface is None):
        raise ValueError("fixed_size=True needs max_inside and max_surface")
    ni = max_inside if fixed_size else max(1, max(len(x) for x in ins))
    ns = max_surface if fixed_size else max(1, max(len(x) for x in surf))
    ip, imask = _pad_rows(ins, ni)
    sp, smask = _pad_rows(surf, ns)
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


def _offsets(threshold: float) -> np.ndarray:
    """Per-axis offsets o from ``floor(c)`` of the voxels that can lie closer than ``threshold`` voxels to a point
    with continuous index c (|o - f| < threshold for f in [0, 1)): -1..2 for threshold 2, a K^3 = 64 stencil."""
    return np.arange(int(np.floor(-threshold)) + 1, int(np.ceil(threshold)) + 1, dtype=np.int32)


def _ordered_int(x):
    # non-negative IEEE floats order like their bit patterns: an integer scatter-max is a float max
    return jax.lax.bitcast_convert_type(x, jnp.int32 if x.dtype == jnp.float32 else jnp.int64)


_N_CHAN = 3  # per target grid: 0 = own deep points ("inside"), 1 = other objects' deep points, 2 = own surface points


def _splat_entries(c, valid, dim, threshold):
    """Stencil of each source point c (T, S, 3) (continuous voxel index in target t's grid), computed separably per
    axis (K offsets): d = ijk - c per axis (3, T, S, K), distance (T, S, K, K, K) in voxels, value (0 where not
    closer than the threshold or invalid) and the stencil's first voxel (T, S, 3) in the grid padded by K - 1 voxels
    on each side (the padded grid holds every window that can touch the grid)."""
    off = _offsets(threshold)
    base = jnp.floor(c)
    d = [base[..., k, None] + jnp.asarray(off, c.dtype) - c[..., k, None] for k in range(3)]  # 3 x (T, S, K)
    x_, y_, z_ = (slice(None), None, None), (None, slice(None), None), (None, None, slice(None))
    e = lambda a, s: a[(Ellipsis,) + s]  # (T, S, K) -> broadcast along its axis of the (T, S, K, K, K) stencil
    dist = jnp.sqrt(e(d[0] * d[0], x_) + e(d[1] * d[1], y_) + e(d[2] * d[2], z_))
    val = jnp.where(valid[..., None, None, None] & (dist < threshold), 1.0 - dist / threshold, 0.0)
    start = base.astype(jnp.int32) + int(off[-1])  # floor(c) + off[0] + (K - 1)
    return jnp.stack(d), dist, val, start


def _window_index(start, chan, dim, k):
    """(T, S, 5) scatter / gather start indices (target, channel, x, y, z) of the K^3 windows into the padded
    (T, _N_CHAN, P, P, P) buffer, P = dim + 2 (K - 1); windows not inside it (points that touch no voxel of the
    grid) start at P, out of bounds: the scatter skips them, the gather fills them with zeros."""
    p = dim + 2 * (k - 1)
    inside = jnp.all((start >= 0) & (start <= p - k), -1, keepdims=True)
    t = jnp.broadcast_to(jnp.arange(start.shape[0], dtype=jnp.int32)[:, None, None], chan.shape + (1,))
    return jnp.concatenate([t, chan[..., None], jnp.where(inside, start, p)], -1)


_SCATTER_DN = jax.lax.ScatterDimensionNumbers(update_window_dims=(2, 3, 4), inserted_window_dims=(0, 1),
                                              scatter_dims_to_operand_dims=(0, 1, 2, 3, 4))
_GATHER_DN = jax.lax.GatherDimensionNumbers(offset_dims=(2, 3, 4, 5), collapsed_slice_dims=(0, 1),
                                            start_index_map=(0, 1, 2, 3, 4))


def _splat_forward(c, chan, valid, dim, threshold):
    _, _, val, start = _splat_entries(c, valid, dim, threshold)
    k = val.shape[-1]
    p = dim + 2 * (k - 1)
    bits = _ordered_int(val)
    buf = jax.lax.scatter_max(jnp.zeros((c.shape[0], _N_CHAN, p, p, p), bits.dtype),
                              _window_index(start, chan, dim, k), bits, _SCATTER_DN,
                              mode=jax.lax.GatherScatterMode.FILL_OR_DROP)
    buf = jax.lax.bitcast_convert_type(buf, val.dtype)
    return buf, val, start


def _unpad(buf, dim):
    lo = (buf.shape[-1] - dim) // 2
    return buf[..., lo : lo + dim, lo : lo + dim, lo : lo + dim]


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _splat(c, chan, valid, dim, threshold):
    """Occupancy grids (thesis eqs. 3.6-3.9, as ``mf.voxel.occupancy_voxelize``) of all targets and channels in ONE
    scatter-max of one K^3 window per point: c (T, S, 3) continuous voxel indices, chan (T, S) int32, valid (T, S)
    bool -> (T, _N_CHAN, dim, dim, dim); voxel value 1 - min(delta_t, min distance to the channel's points) /
    delta_t."""
    return _unpad(_splat_forward(c, chan, valid, dim, threshold)[0], dim)


def _splat_fwd(c, chan, valid, dim, threshold):
    buf, val, start = _splat_forward(c, chan, valid, dim, threshold)
    # save the scattered values: the winner test must compare the exact bits that were scattered
    return _unpad(buf, dim), (buf, val, start, c, chan, valid)


def _splat_bwd(dim, threshold, saved, g):
    """Exact gradient of the max: each voxel's cotangent goes to the stencil entries that attain its value (exact
    ties, a measure-zero event, each receive it); one window gather of (grid, cotangent) per point."""
    buf, val, start, c, chan, valid = saved
    d, dist, _, _ = _splat_entries(c, valid, dim, threshold)
    k = val.shape[-1]
    lo = (buf.shape[-1] - dim) // 2
    g = jnp.pad(g.astype(buf.dtype), [(0, 0), (0, 0)] + [(lo, lo)] * 3)
    both = jnp.stack([buf, g], -1)
    at = jax.lax.gather(both, _window_index(start, chan, dim, k), _GATHER_DN, slice_sizes=(1, 1, k, k, k, 2),
                        mode=jax.lax.GatherScatterMode.FILL_OR_DROP, fill_value=0)  # (T, S, K, K, K, 2)
    coef = jnp.where((val > 0) & (at[..., 0] == val), at[..., 1], 0.0)
    # d val / d c = (ijk - c) / (dist * threshold) within the threshold; separable sums over the stencil
    w = coef / (jnp.where(dist > 0, dist, 1.0) * threshold)
    grad_c = jnp.stack([jnp.sum(d[0] * jnp.sum(w, (-2, -1)), -1), jnp.sum(d[1] * jnp.sum(w, (-3, -1)), -1),
                        jnp.sum(d[2] * jnp.sum(w, (-3, -2)), -1)], -1)
    return grad_c.astype(c.dtype), None, None


_splat.defvjp(_splat_fwd, _splat_bwd)


def _target_sums(params, prob, p_in, p_sf, m_in, m_sf, lo: int, hi: int):
    """Penalty / reward numerators and denominators (4, T) of the targets lo..hi-1 (static)."""
    D, thr = params.dim, params.threshold
    n, pi = p_in.shape[:2]
    ps = p_sf.shape[1]
    nt = hi - lo
    o = prob.origins[lo:hi, None, :]
    s = prob.pitches[lo:hi, None, None]
    # sources of target t: the deep points of every object (own -> channel 0, others -> channel 1), then its own
    # surface points (channel 2)
    c = jnp.concatenate([(p_in.reshape(1, n * pi, 3) - o) / s, (p_sf[lo:hi] - o) / s], axis=1)  # (T, n*pi + ps, 3)
    own = np.repeat(np.arange(n), pi)[None, :] == np.arange(lo, hi)[:, None]
    chan = jnp.asarray(np.concatenate([np.where(own, 0, 1), np.full((nt, ps), 2)], 1).astype(np.int32))
    act = prob.active[lo:hi]
    valid = jnp.concatenate([jnp.broadcast_to(m_in.reshape(1, n * pi), (nt, n * pi)), m_sf[lo:hi]], 1) & act[:, None]
    g = _splat(c, chan, valid, D, thr).reshape(nt, _N_CHAN, D**3)
    inside, other, surface = g[:, 0], g[:, 1], g[:, 2]
    no_entry = jnp.maximum(prob.grid_no_entry[lo:hi].reshape(nt, -1), other)
    target = prob.grid_target[lo:hi].reshape(nt, -1) * act[:, None]
    return jnp.sum(jnp.stack([inside * no_entry, inside, surface * target, target]), -1)


_TARGET_CHUNK = 16  # more objects than this: targets in chunks (memory grows with N^2 points x stencil)


def _loss(params: ICCParams, prob: ICCProblem, quat, trans):
    # pose both point sets with one matmul (one more for the pose gradient); full float32 precision: a GPU's
    # default (TF32, 10-bit mantissa) would move the points by ~0.1 mm, a visible fraction of a voxel
    R = geo.quat_to_mat(quat)  # normalises q
    pts = jnp.concatenate([prob.inside_points, prob.surface_points], 1)  # loop-invariant
    p_world = jnp.einsum("nij,npj->npi", R, pts, precision=jax.lax.Precision.HIGHEST) + trans[:, None, :]
    pi = prob.inside_points.shape[1]
    p_in, p_sf = p_world[:, :pi], p_world[:, pi:]  # (N, Pi, 3), (N, Ps, 3) world
    m_in = prob.inside_mask & prob.active[:, None]
    m_sf = prob.surface_mask & prob.active[:, None]
    n = p_in.shape[0]
    k = -(-n // _TARGET_CHUNK)
    bounds = np.linspace(0, n, k + 1).round().astype(int)
    sums = sum(jnp.sum(_target_sums(params, prob, p_in, p_sf, m_in, m_sf, int(a), int(b)), -1)
               for a, b in zip(bounds[:-1], bounds[1:]))  # (4,)
    return sums[0] / (sums[1] + 1e-9) - sums[2] / (sums[3] + 1e-9)


def icc_loss(params: ICCParams, prob: ICCProblem, quat: jax.Array, trans: jax.Array) -> jax.Array:
    """ICC loss (scalar) of poses quat (N, 4) (w, x, y, z; need not be unit) and trans (N, 3) m, world frame."""
    check_shape("quat", quat, (prob.inside_points.shape[0], 4))
    check_shape("trans", trans, (prob.inside_points.shape[0], 3))
    _check_problem(params, prob)
    return _loss(params, prob, quat, trans)


_B1, _B2, _EPS = 0.9, 0.999, 1e-8  # Adam (optax.adam defaults)


def _refine_impl(params: ICCParams, prob: ICCProblem, T_init):
    q0, t0 = geo.se3_to_quat_pos(T_init)
    x0 = jnp.concatenate([q0, t0], -1)  # (N, 7): Adam on q and t at once, one learning rate per column
    lr = jnp.asarray([params.lr_quat] * 4 + [params.lr_trans] * 3, x0.dtype)
    loss_grad = jax.value_and_grad(lambda x: _loss(params, prob, x[:, :4], x[:, 4:]))
    act = prob.active[:, None]
    n_iters = params.n_iters
    iters = jnp.arange(max(n_iters, 1))

    def go_on(it, flat):
        go = it < n_iters
        return go & (flat < params.patience) if params.patience > 0 else go

    def step(c):
        it, flat, prev, x, m, v, losses = c
        loss, g = loss_grad(x)
        g = jnp.where(act, g, 0.0)
        m2 = _B1 * m + (1 - _B1) * g
        v2 = _B2 * v + (1 - _B2) * g * g
        k = (it + 1).astype(x.dtype)
        upd = (m2 / (1 - _B1**k)) / (jnp.sqrt(v2 / (1 - _B2**k)) + _EPS)
        flat2 = jnp.where(jnp.abs(loss - prev) < params.tol, flat + 1, 0)
        new = (it + 1, flat2, loss, x - lr * upd, m2, v2, jnp.where(iters == it, loss, losses))
        go = go_on(it, flat)  # an early stop freezes the state: the remaining unrolled steps do nothing
        return tuple(jax.tree_util.tree_map(lambda a, b: jnp.where(go, a, b), new, c))

    def body(c):
        for _ in range(min(params.unroll, max(n_iters, 1))):  # fewer loop trips (a GPU syncs on every trip)
            c = step(c)
        return c

    z = jnp.zeros_like(x0)
    init = (jnp.int32(0), jnp.int32(0), jnp.asarray(jnp.inf, x0.dtype), x0, z, z,
            jnp.full((max(n_iters, 1),), jnp.nan, x0.dtype))
    it, _, _, x, _, _, losses = jax.lax.while_loop(lambda c: go_on(c[0], c[1]), body, init)
    q, t = x[:, :4], x[:, 4:]
    loss_final = _loss(params, prob, q, t)
    loss_init = losses[0] if n_iters > 0 else loss_final  # the first iteration evaluates the initial poses
    T = geo.se3_from_quat_pos(geo.quat_normalize(q), t)
    T = jnp.where(prob.active[:, None, None], T, T_init)
    return ICCResult(T_world_cad=T, loss_init=loss_init, loss_final=loss_final, n_iters=it, losses=losses[:n_iters])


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
