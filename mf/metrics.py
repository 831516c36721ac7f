"""6D pose metrics with the YCB-Video / MoreFusion conventions.

* ``add``: ADD, mean distance between model points under the predicted and the true pose (metres).
* ``add_s``: ADD-S, mean over the true-pose points of the distance to the *nearest* predicted-pose point
  (for symmetric objects).
* ``add_or_adds``: ADD(-S), ADD for non-symmetric and ADD-S for symmetric objects.
* ``auc``: area under the accuracy-vs-threshold curve for thresholds in [0, max_threshold] (YCB-Video:
  0..10 cm), normalised to [0, 1]; by default the ``VOCap`` integral of the YCB-Video toolbox (as in
  PoseCNN / MoreFusion evaluation), optionally the exact integral.
* ``class_averaged_auc``: mean over classes of the per-class AUC (how YCB-Video tables are averaged).

``add`` / ``add_s`` / ``pose_errors`` are pure ``jax.numpy`` (batched, jit/vmap-safe). AUC helpers are
NumPy (host-side tables). A missing prediction may be passed as a NaN ``T_pred``: its error is NaN, and
``auc`` counts NaN or inf errors as failures (never below any threshold).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mf import geometry as geo

__all__ = [
    "add",
    "add_s",
    "add_or_adds",
    "pose_errors",
    "instance_errors",
    "auc",
    "accuracy_at",
    "class_averaged_auc",
    "auc_table",
    "format_table",
]


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _check_inputs(T_pred, T_gt, points, mask):
    T_pred = jnp.asarray(T_pred)
    T_gt = jnp.asarray(T_gt)
    points = jnp.asarray(points)
    for name, T in (("T_pred", T_pred), ("T_gt", T_gt)):
        if T.ndim < 2 or T.shape[-2:] != (4, 4):
            raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(T.shape)}")
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., N, 3), got {tuple(points.shape)}")
    if points.shape[-2] == 0:
        raise ValueError("points is empty (N = 0): ADD needs at least one model point")
    try:
        batch = jnp.broadcast_shapes(T_pred.shape[:-2], T_gt.shape[:-2], points.shape[:-2])
    except ValueError:
        raise ValueError(
            f"batch dimensions do not broadcast: T_pred {T_pred.shape[:-2]}, T_gt {T_gt.shape[:-2]}, "
            f"points {points.shape[:-2]}"
        ) from None
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != points.shape[:-1]:
            raise ValueError(f"mask must have shape {tuple(points.shape[:-1])} (points without xyz), got {mask.shape}")
        mask = mask.astype(bool)
    if _is_concrete(T_gt, points):
        if not np.all(np.isfinite(np.asarray(T_gt))):
            raise ValueError("T_gt contains NaN or inf: the ground-truth pose must be finite")
        if not np.all(np.isfinite(np.asarray(points))):
            raise ValueError("points contains NaN or inf")
    if mask is not None and _is_concrete(mask) and not np.all(np.any(np.asarray(mask), axis=-1)):
        raise ValueError("mask selects no points for at least one object (empty mask)")
    dtype = jnp.result_type(T_pred, T_gt, points)
    if not jnp.issubdtype(dtype, jnp.inexact):
        dtype = jnp.result_type(float)
    return T_pred.astype(dtype), T_gt.astype(dtype), points.astype(dtype), mask, tuple(batch)


def _masked_mean(x, mask):
    if mask is None:
        return jnp.mean(x, axis=-1)
    return jnp.sum(jnp.where(mask, x, 0), axis=-1) / jnp.sum(mask, axis=-1)


def add(T_pred: jax.Array, T_gt: jax.Array, points: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """ADD ``[...]`` (m): ``mean_i |T_pred p_i - T_gt p_i|``.

    ``T_pred[..., 4, 4]`` and ``T_gt[..., 4, 4]`` map the object frame to the same (camera/world) frame;
    ``points[..., N, 3]`` are model points in the object frame (m); optional ``mask[..., N]`` marks valid
    points of padded arrays. Batch dims broadcast (``points[N, 3]`` with ``T[B, 4, 4]`` works).
    """
    T_pred, T_gt, points, mask, _ = _check_inputs(T_pred, T_gt, points, mask)
    p_pred = geo.se3_apply(T_pred[..., None, :, :], points)
    p_gt = geo.se3_apply(T_gt[..., None, :, :], points)
    return _masked_mean(jnp.linalg.norm(p_pred - p_gt, axis=-1), mask)


def _nn_dist(a: jax.Array, b: jax.Array, b_mask: jax.Array | None, chunk: int) -> jax.Array:
    """For every ``a[N, 3]`` the distance to the nearest (valid) ``b[N, 3]``; exact differences, chunked."""

    def row(x):  # x: (3,)
        d = jnp.linalg.norm(b - x, axis=-1)
        if b_mask is not None:
            d = jnp.where(b_mask, d, jnp.inf)
        return jnp.min(d)

    return jax.lax.map(row, a, batch_size=min(chunk, a.shape[0]))


def add_s(
    T_pred: jax.Array, T_gt: jax.Array, points: jax.Array, mask: jax.Array | None = None, chunk: int = 256
) -> jax.Array:
    """ADD-S ``[...]`` (m): ``mean_i min_j |T_gt p_i - T_pred p_j|`` (YCB-Video convention).

    Shapes as in :func:`add`. Exact pairwise distances, O(N^2) work, evaluated ``chunk`` rows at a time
    (memory O(chunk * N)). Distances are computed in the object frame (``T_gt^-1 T_pred``), which is
    equivalent for rigid transforms and keeps float32 precision.
    """
    T_pred, T_gt, points, mask, batch = _check_inputs(T_pred, T_gt, points, mask)
    T_rel = geo.se3_compose(geo.se3_inverse(T_gt), T_pred)  # object(gt) <- object(pred)
    N = points.shape[-2]
    T_rel = jnp.broadcast_to(T_rel, (*batch, 4, 4))
    pts = jnp.broadcast_to(points, (*batch, N, 3))
    m = None if mask is None else jnp.broadcast_to(mask, (*batch, N))

    def one(T, p, mk):
        q = geo.se3_apply(T, p)  # predicted-pose points in the gt object frame
        return _masked_mean(_nn_dist(p, q, mk, chunk), mk)

    flat = int(np.prod(batch)) if batch else 1
    Tf = T_rel.reshape(flat, 4, 4)
    pf = pts.reshape(flat, N, 3)
    if m is None:
        out = jax.vmap(lambda T, p: one(T, p, None))(Tf, pf)
    else:
        out = jax.vmap(one)(Tf, pf, m.reshape(flat, N))
    return out.reshape(batch)


def add_or_adds(
    T_pred: jax.Array,
    T_gt: jax.Array,
    points: jax.Array,
    symmetric: bool | jax.Array,
    mask: jax.Array | None = None,
) -> jax.Array:
    """ADD(-S) ``[...]`` (m): ADD-S where ``symmetric[...]`` is true, ADD otherwise."""
    symmetric = jnp.asarray(symmetric, bool)
    e_add = add(T_pred, T_gt, points, mask)
    try:
        jnp.broadcast_shapes(symmetric.shape, e_add.shape)
    except ValueError:
        raise ValueError(f"symmetric shape {symmetric.shape} does not broadcast with batch {e_add.shape}") from None
    if _is_concrete(symmetric) and not np.any(np.asarray(symmetric)):
        return e_add
    return jnp.where(symmetric, add_s(T_pred, T_gt, points, mask), e_add)


def pose_errors(T_pred: jax.Array, T_gt: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(rotation_error[...] rad in [0, pi], translation_error[...] m)`` between ``T_pred[..., 4, 4]`` and ``T_gt``."""
    T_pred, T_gt = jnp.asarray(T_pred), jnp.asarray(T_gt)
    for name, T in (("T_pred", T_pred), ("T_gt", T_gt)):
        if T.ndim < 2 or T.shape[-2:] != (4, 4):
            raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(T.shape)}")
    rot = geo.rotation_distance(T_pred[..., :3, :3], T_gt[..., :3, :3])
    trans = jnp.linalg.norm(T_pred[..., :3, 3] - T_gt[..., :3, 3], axis=-1)
    return rot, trans


# ----------------------------------------------------------------------------------------------------
# AUC (NumPy)


def _errors_1d(errors) -> np.ndarray:
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise ValueError("errors is empty: AUC needs at least one error value")
    if np.any(e < 0):
        raise ValueError("errors must be >= 0 (distances); got a negative value")
    return np.where(np.isfinite(e), e, np.inf)


def auc(errors, max_threshold: float = 0.1, method: str = "vocap") -> float:
    """Area under the accuracy-vs-threshold curve on [0, max_threshold], normalised to [0, 1].

    ``accuracy(t)`` is the fraction of ``errors`` (any shape, metres) with ``e <= t``; NaN/inf errors
    count as failures (they are in the denominator, never below a threshold).

    * ``method="vocap"`` (default): the YCB-Video toolbox ``VOCap`` used by PoseCNN, DenseFusion and
      MoreFusion (thresholds 0..10 cm). It integrates the sorted-error accuracy curve taking, on each
      interval between consecutive distinct errors, the accuracy at its right end. In closed form
      ``exact + max(e_i <= max_threshold) / (n * max_threshold)`` (a bias of at most 1/n).
    * ``method="exact"``: the exact integral of the step function,
      ``mean_i max(0, 1 - e_i / max_threshold)``.
    """
    if not max_threshold > 0:
        raise ValueError(f"max_threshold must be > 0, got {max_threshold}")
    if method not in ("vocap", "exact"):
        raise ValueError(f"method must be 'vocap' or 'exact', got {method!r}")
    e = _errors_1d(errors)
    exact = float(np.mean(np.clip(1.0 - e / max_threshold, 0.0, 1.0)))
    if method == "exact":
        return exact
    inside = e[e <= max_threshold]
    if inside.size == 0:
        return 0.0
    return exact + float(inside.max()) / (e.size * max_threshold)


def accuracy_at(errors, threshold: float) -> float:
    """Fraction of ``errors`` (metres) ``<= threshold`` (e.g. ADD-S < 2 cm); NaN/inf count as failures."""
    e = _errors_1d(errors)
    return float(np.mean(e <= threshold))


def class_averaged_auc(
    errors, class_ids, max_threshold: float = 0.1, method: str = "vocap"
) -> tuple[float, dict[int, float]]:
    """``(mean over classes of the per-class AUC, {class_id: AUC})`` for ``errors[N]`` with ``class_ids[N]``."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    c = np.asarray(class_ids).reshape(-1)
    if e.shape != c.shape:
        raise ValueError(f"errors ({e.size}) and class_ids ({c.size}) must have the same number of elements")
    if e.size == 0:
        raise ValueError("errors is empty")
    per_class = {int(k): auc(e[c == k], max_threshold, method) for k in np.unique(c)}
    return float(np.mean(list(per_class.values()))), per_class


def auc_table(
    errors: Mapping[str, Sequence[float]],
    class_ids,
    class_names: Mapping[int, str] | None = None,
    max_threshold: float = 0.1,
    method: str = "vocap",
) -> list[dict]:
    """Rows ``{"class_id", "name", "n", <metric>: AUC...}`` per class plus a final ``"mean"`` row (class-averaged).

    ``errors`` maps a metric name (e.g. ``"add"``, ``"add_s"``, ``"add_or_adds"``) to ``errors[N]`` (m)
    aligned with ``class_ids[N]``. AUC values are in [0, 1].
    """
    c = np.asarray(class_ids).reshape(-1)
    if not errors:
        raise ValueError("errors has no metrics")
    classes = [int(k) for k in np.unique(c)]
    rows = []
    means = {}
    per = {}
    for metric, vals in errors.items():
        means[metric], per[metric] = class_averaged_auc(vals, c, max_threshold, method)
    for k in classes:
        row = {"class_id": k, "name": (class_names or {}).get(k, str(k)), "n": int(np.sum(c == k))}
        row.update({m: per[m][k] for m in errors})
        rows.append(row)
    rows.append({"class_id": -1, "name": "mean", "n": int(c.size), **means})
    return rows


def format_table(rows: Sequence[Mapping], scale: float = 100.0) -> str:
    """Markdown table of :func:`auc_table` rows (AUC shown x ``scale``, i.e. percent by default)."""
    if not rows:
        raise ValueError("no rows")
    keys = [k for k in rows[0] if k not in ("class_id",)]
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        cells = []
        for k in keys:
            v = r[k]
            cells.append(f"{v * scale:.1f}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _padded_batches(n: int, B: int):
    for s in range(0, n, B):
        idx = np.arange(s, min(s + B, n))
        yield idx, np.concatenate([idx, np.full(B - len(idx), idx[0])])


@jax.jit
def _errors(T_pred, T_gt, points):
    return add(T_pred, T_gt, points), add_s(T_pred, T_gt, points)


def instance_errors(T_pred, arrays, model_points, symmetric, B: int = 64):
    """ADD, ADD-S and ADD(-S) (ADD-S for symmetric classes) of every instance, metres: ``T_pred`` (N, 4, 4),
    ``arrays`` with ``class_index`` (N,) and ``T_cam_obj`` (N, 4, 4), ``model_points`` (C, P, 3) per class index,
    ``symmetric`` (C,) bool. Batches of ``B`` (the last padded: one compiled shape)."""
    n = len(T_pred)
    e_add = np.zeros(n)
    e_s = np.zeros(n)
    for idx, pidx in _padded_batches(n, B):
        ci = arrays["class_index"][pidx]
        a, s = _errors(jnp.asarray(T_pred[pidx]), jnp.asarray(arrays["T_cam_obj"][pidx]), jnp.asarray(model_points[ci]))
        e_add[idx], e_s[idx] = np.asarray(a)[: len(idx)], np.asarray(s)[: len(idx)]
    sym = np.asarray(symmetric)[arrays["class_index"]]
    return {"add": e_add, "add_s": e_s, "add_or_adds": np.where(sym, e_s, e_add)}
