"""Voxel operations for MoreFusion: average voxelization, trilinear interpolation, occupancy voxelization.

Grid convention (used by every module of ``mf``): a grid of ``dim`` voxels per side has ``origin`` (3,) in metres
(world or camera frame, whatever frame the points are in) and isotropic ``pitch`` (metres per voxel). Voxel
``(i, j, k)`` has its CENTRE at ``origin + pitch * (i, j, k)``; a point ``p`` falls into voxel
``floor((p - origin) / pitch + 0.5)`` (i.e. ``round``, halves rounded up). Grids are indexed ``grid[i, j, k]``
with i along x, j along y, k along z. Points outside the grid are dropped.

All functions are pure ``jax.numpy``, jit- and vmap-safe; ``dim`` (and ``threshold``) are static Python numbers.
Shape problems raise ``ValueError`` at trace time; value problems (NaN points/origin, non-positive pitch) raise
``ValueError`` when the inputs are concrete arrays (outside jit). Gradients:

* ``average_voxelize``: exact w.r.t. the features (the point -> voxel assignment is piecewise constant).
* ``trilinear_interpolate``: w.r.t. both the grid values and the query points.
* ``occupancy_voxelize`` (MoreFusion thesis eqs. 3.6-3.9): voxel value
  ``1 - min(delta_t, min_q ||u_k - l_q||) / delta_t`` with ``delta_t = threshold * pitch`` (2 voxels by default),
  computed with a local (2r+1)^3 stencil around each point and a scatter-max, so the gradient w.r.t. the points
  is the exact (sub)gradient of the min.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "voxel_centers",
    "point_to_index",
    "average_voxelize",
    "trilinear_interpolate",
    "occupancy_voxelize",
    "inside_surface_masks",
    "inside_surface_grids",
]


# --------------------------------------------------------------------------------------------------------------
# checks (shared by mf.fusion / mf.icc / mf.cad_alignment)


def _is_concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_shape(name: str, x: Any, shape: tuple) -> None:
    """Raise ValueError unless ``x.shape`` matches ``shape`` (``None`` entries match any size; ``...`` leading)."""
    xs = tuple(np.shape(x))
    if shape and shape[0] is Ellipsis:
        tail = shape[1:]
        ok = len(xs) >= len(tail) and all(s is None or s == d for s, d in zip(tail, xs[len(xs) - len(tail):]))
    else:
        ok = len(xs) == len(shape) and all(s is None or s == d for s, d in zip(shape, xs))
    if not ok:
        want = tuple("*" if s is None else ("..." if s is Ellipsis else s) for s in shape)
        raise ValueError(f"{name}: expected shape {want}, got {xs}")


def check_finite(name: str, x: Any) -> None:
    """Raise ValueError if a concrete array ``x`` holds NaN/inf (no-op under jit)."""
    if _is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"{name} contains NaN or inf values")


def check_positive(name: str, x: Any) -> None:
    """Raise ValueError if a concrete ``x`` is not strictly positive and finite (no-op under jit)."""
    if _is_concrete(x):
        a = np.asarray(x)
        if not (np.all(np.isfinite(a)) and np.all(a > 0)):
            raise ValueError(f"{name} must be positive and finite, got {a}")


def _as_float(x: Any) -> jax.Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _check_grid_args(origin, pitch, dim) -> None:
    check_shape("origin", origin, (3,))
    check_shape("pitch", pitch, ())
    if not isinstance(dim, (int, np.integer)) or dim <= 0:
        raise ValueError(f"dim must be a positive Python int (static), got {dim!r}")
    check_finite("origin", origin)
    check_positive("pitch", pitch)


# --------------------------------------------------------------------------------------------------------------


def voxel_centers(origin: jax.Array, pitch: jax.Array | float, dim: int) -> jax.Array:
    """Centres of all voxels. origin (3,) m, pitch () m -> (dim, dim, dim, 3) m."""
    pitch = _as_float(pitch)
    _check_grid_args(origin, pitch, dim)
    r = jnp.arange(dim, dtype=pitch.dtype)
    ijk = jnp.stack(jnp.meshgrid(r, r, r, indexing="ij"), axis=-1)
    return jnp.asarray(origin) + pitch * ijk


def point_to_index(points: jax.Array, origin: jax.Array, pitch: jax.Array | float) -> jax.Array:
    """Voxel index of points: points (..., 3) m -> int32 (..., 3) = floor((p - origin) / pitch + 0.5)."""
    check_shape("points", points, (..., 3))
    return jnp.floor((points - origin) / pitch + 0.5).astype(jnp.int32)


def _flat_index(ijk: jax.Array, dim: int) -> tuple[jax.Array, jax.Array]:
    """(..., 3) int -> flat index (...,) in [0, dim^3) and in-bounds mask (...,)."""
    inside = jnp.all((ijk >= 0) & (ijk < dim), axis=-1)
    flat = (ijk[..., 0] * dim + ijk[..., 1]) * dim + ijk[..., 2]
    return flat, inside


def average_voxelize(
    points: jax.Array,  # (N, 3) m
    features: jax.Array,  # (N, C)
    origin: jax.Array,  # (3,) m, centre of voxel (0, 0, 0)
    pitch: jax.Array | float,  # () m
    dim: int,
    mask: jax.Array | None = None,  # (N,) bool, False = ignore the point
) -> tuple[jax.Array, jax.Array]:
    """Scatter-mean of per-point features into a dim^3 grid.

    Returns ``(grid (dim, dim, dim, C), count (dim, dim, dim) float32)``: the mean feature of the points falling in
    each voxel (0 for empty voxels) and the number of points per voxel. Points outside the grid or with
    ``mask == False`` are dropped. Gradients w.r.t. ``features`` are exact (1 / count for each point's voxel).
    """
    check_shape("points", points, (None, 3))
    check_shape("features", features, (None, None))
    if features.shape[0] != points.shape[0]:
        raise ValueError(f"features: expected {points.shape[0]} rows (one per point), got {features.shape[0]}")
    if mask is not None:
        check_shape("mask", mask, (points.shape[0],))
    pitch = _as_float(pitch)
    _check_grid_args(origin, pitch, dim)
    check_finite("points", points)
    return _average_impl(points, features, jnp.asarray(origin), pitch, dim, mask)


@jax.jit(static_argnames=("dim",))
def _average_impl(points, features, origin, pitch, dim, mask):
    n, c = features.shape
    flat, valid = _flat_index(point_to_index(points, origin, pitch), dim)
    if mask is not None:
        valid = valid & mask.astype(bool)
    seg = jnp.where(valid, flat, dim**3)  # dump bucket for dropped points
    w = valid.astype(features.dtype)
    sums = jax.ops.segment_sum(features * w[:, None], seg, num_segments=dim**3 + 1)[: dim**3]
    count = jax.ops.segment_sum(w, seg, num_segments=dim**3 + 1)[: dim**3]
    grid = sums / jnp.maximum(count, 1.0)[:, None]
    return grid.reshape(dim, dim, dim, c), count.reshape(dim, dim, dim).astype(jnp.float32)


def trilinear_interpolate(
    grid: jax.Array,  # (D, D, D) or (D, D, D, C)
    points: jax.Array,  # (N, 3) m
    origin: jax.Array,  # (3,) m
    pitch: jax.Array | float,  # () m
    fill_value: float = 0.0,
) -> jax.Array:
    """Trilinear interpolation of voxel values (defined at voxel centres) at points -> (N,) or (N, C).

    Outside the grid the value blends towards ``fill_value`` (the grid is padded with it), so it is continuous.
    Differentiable w.r.t. ``grid`` and ``points``.
    """
    if grid.ndim not in (3, 4) or not (grid.shape[0] == grid.shape[1] == grid.shape[2]):
        raise ValueError(f"grid: expected shape (D, D, D) or (D, D, D, C), got {tuple(grid.shape)}")
    check_shape("points", points, (None, 3))
    pitch = _as_float(pitch)
    _check_grid_args(origin, pitch, int(grid.shape[0]))
    check_finite("points", points)
    return _trilinear_impl(grid, points, jnp.asarray(origin), pitch, fill_value)


@jax.jit
def _trilinear_impl(grid, points, origin, pitch, fill_value):
    dim = grid.shape[0]
    g = grid if grid.ndim == 4 else grid[..., None]
    c = (points - origin) / pitch  # (N, 3) continuous index
    c0 = jnp.floor(c)
    f = c - c0
    i0 = c0.astype(jnp.int32)
    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                off = jnp.array([dx, dy, dz], jnp.int32)
                ijk = i0 + off
                flat, inside = _flat_index(ijk, dim)
                wx = f[:, 0] if dx else 1.0 - f[:, 0]
                wy = f[:, 1] if dy else 1.0 - f[:, 1]
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                w = (wx * wy * wz)[:, None]
                v = g.reshape(dim**3, -1)[jnp.clip(flat, 0, dim**3 - 1)]
                v = jnp.where(inside[:, None], v, fill_value)
                out = out + w * v
    return out if grid.ndim == 4 else out[:, 0]


def _stencil(threshold: float) -> np.ndarray:
    """Integer offsets that can lie within ``threshold`` voxels of a point, relative to its rounded index."""
    r = int(math.floor(threshold + 0.5))
    o = np.arange(-r, r + 1)
    off = np.stack(np.meshgrid(o, o, o, indexing="ij"), -1).reshape(-1, 3)
    # |c - base| <= 0.5 per axis, so |(base + off) - c| >= || max(|off| - 0.5, 0) ||: drop offsets never in range
    keep = np.linalg.norm(np.maximum(np.abs(off) - 0.5, 0.0), axis=1) < threshold
    return off[keep].astype(np.int32)


def occupancy_voxelize(
    points: jax.Array,  # (N, 3) m
    origin: jax.Array,  # (3,) m
    pitch: jax.Array | float,  # () m
    dim: int,
    threshold: float = 2.0,  # delta_t in voxels (static)
    mask: jax.Array | None = None,  # (N,) bool
) -> jax.Array:
    """Differentiable occupancy grid (thesis eqs. 3.6-3.9) -> (dim, dim, dim) float32 in [0, 1].

    ``g_k = 1 - min(delta_t, min_q ||u_k - l_q||) / delta_t`` where ``u_k`` is the centre of voxel k, ``l_q`` the
    points (with ``mask``) and ``delta_t = threshold * pitch``. Voxels farther than ``delta_t`` from every point
    are 0; the grid is 0 everywhere when no point is valid. Gradients flow to ``points`` (and through them to a
    pose); also to ``origin``/``pitch``.
    """
    check_shape("points", points, (None, 3))
    if mask is not None:
        check_shape("mask", mask, (points.shape[0],))
    if not (isinstance(threshold, (int, float)) and threshold > 0):
        raise ValueError(f"threshold must be a positive static number of voxels, got {threshold!r}")
    pitch = _as_float(pitch)
    _check_grid_args(origin, pitch, dim)
    check_finite("points", points)
    return _occupancy_impl(points, jnp.asarray(origin), pitch, dim, float(threshold), mask)


@jax.jit(static_argnames=("dim", "threshold"))
def _occupancy_impl(points, origin, pitch, dim, threshold, mask):
    if mask is None:
        mask = jnp.ones(points.shape[:1], bool)
    return _occupancy_vjp(points, origin, jnp.asarray(pitch, points.dtype), mask.astype(bool), dim, threshold)


def _occ_entries(points, origin, pitch, mask, dim, threshold):
    """Stencil entries: continuous index c (N, 3), ijk - c (N, M, 3), dist (N, M) voxels, value (N, M), flat (N, M)
    (dim**3 for dropped entries)."""
    off = jnp.asarray(_stencil(threshold))  # (M, 3)
    c = (points - origin) / pitch  # (N, 3)
    base = jnp.floor(c + 0.5).astype(jnp.int32)
    ijk = base[:, None, :] + off[None]  # (N, M, 3)
    diff = ijk.astype(c.dtype) - c[:, None, :]
    dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1))  # (N, M) in voxels
    flat, valid = _flat_index(ijk, dim)
    valid = valid & mask[:, None] & (dist < threshold)
    val = jnp.where(valid, 1.0 - dist / threshold, 0.0)
    return c, diff, dist, val, jnp.where(valid, flat, dim**3)


def _as_ordered_int(x):
    # non-negative IEEE floats order like their bit patterns: an integer scatter-max is a float max
    return jax.lax.bitcast_convert_type(x, jnp.int32 if x.dtype == jnp.float32 else jnp.int64)


def _occ_forward(points, origin, pitch, mask, dim, threshold):
    c, diff, dist, val, flat = _occ_entries(points, origin, pitch, mask, dim, threshold)
    bits = _as_ordered_int(val.reshape(-1))
    grid_bits = jnp.zeros((dim**3 + 1,), bits.dtype).at[flat.reshape(-1)].max(bits)
    grid = jax.lax.bitcast_convert_type(grid_bits, val.dtype)
    return grid, (c, diff, dist, val, flat)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _occupancy_vjp(points, origin, pitch, mask, dim, threshold):
    grid, _ = _occ_forward(points, origin, pitch, mask, dim, threshold)
    return grid[: dim**3].reshape(dim, dim, dim)


def _occupancy_fwd(points, origin, pitch, mask, dim, threshold):
    grid, (_, _, _, val, flat) = _occ_forward(points, origin, pitch, mask, dim, threshold)
    # save the scattered values and indices (the winner test must compare the exact bits that were scattered);
    # the geometric derivatives are recomputed in the backward pass
    return grid[: dim**3].reshape(dim, dim, dim), (grid, val, flat, points, origin, pitch, mask)


def _occupancy_bwd(dim, threshold, saved, g):
    """Exact gradient of the max: each voxel's cotangent goes to the stencil entry that attains its value
    (exact ties, a measure-zero event, each receive it)."""
    grid, val, flat, points, origin, pitch, mask = saved
    c, diff, dist, _, _ = _occ_entries(points, origin, pitch, mask, dim, threshold)
    g_flat = jnp.concatenate([g.reshape(-1), jnp.zeros((1,), g.dtype)])
    win = (val > 0) & (grid[flat] == val)
    coef = jnp.where(win, g_flat[flat], 0.0)  # (N, M)
    # d val / d c = (ijk - c) / (dist * threshold) inside the threshold
    dvdc = diff / (jnp.where(win & (dist > 0), dist, 1.0) * threshold)[..., None]
    grad_c = jnp.sum(coef[..., None] * dvdc, axis=1)  # (N, 3)
    grad_p = grad_c / pitch
    grad_o = -jnp.sum(grad_p, axis=0)
    grad_s = -jnp.sum(grad_c * c) / pitch
    return grad_p, grad_o.astype(origin.dtype), grad_s.astype(pitch.dtype).reshape(jnp.shape(pitch)), None


_occupancy_vjp.defvjp(_occupancy_fwd, _occupancy_bwd)


def inside_surface_masks(
    sdf: jax.Array,  # (N,) m, negative inside the object
    inside_depth: jax.Array | float,  # () m
    surface_band: jax.Array | float,  # () m
) -> tuple[jax.Array, jax.Array]:
    """Split an object's solid points by signed distance -> (inside (N,) bool, surface (N,) bool).

    ``inside``: points deeper than ``inside_depth`` below the surface, so that with ``delta_t <= inside_depth`` the
    "inside" grid stays within the object (touching objects are not penalised). For thin objects without such
    points, the deeper half (sdf <= min(sdf) / 2) is used. ``surface``: points within ``surface_band`` of the
    surface (sdf > -surface_band).
    """
    check_shape("sdf", sdf, (None,))
    if sdf.shape[0] == 0:
        raise ValueError("sdf: zero points")
    cut = jnp.maximum(-jnp.asarray(inside_depth), 0.5 * jnp.min(sdf))
    return sdf <= cut, sdf > -jnp.asarray(surface_band)


def inside_surface_grids(
    points: jax.Array,  # (N, 3) m, solid points already posed into the grid's frame
    inside_mask: jax.Array,  # (N,) bool
    surface_mask: jax.Array,  # (N,) bool
    origin: jax.Array,  # (3,)
    pitch: jax.Array | float,  # ()
    dim: int,
    threshold: float = 2.0,
) -> tuple[jax.Array, jax.Array]:
    """"Inside" and "surface" occupancy grids of an object -> two (dim, dim, dim) grids (see occupancy_voxelize)."""
    inside = occupancy_voxelize(points, origin, pitch, dim, threshold, inside_mask)
    surface = occupancy_voxelize(points, origin, pitch, dim, threshold, surface_mask)
    return inside, surface
