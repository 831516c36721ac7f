"""Statistics of the evaluation tables: bootstrap confidence intervals (seeded).

* :func:`mean_interval`: the mean of per-episode / per-task values and its 95 % percentile-bootstrap interval
  (``scipy.stats.bootstrap``), for the SafePicking and ReorientBot tables.

* :func:`paired_bootstrap`: percentile bootstrap interval of ``stat(a) - stat(b)`` where ``a`` and ``b`` are
  per-instance values of two methods on the same instances (e.g. ADD(-S) errors of two variants on one val set):
  each replicate resamples the instances (or whole clusters, e.g. frames) with replacement and applies the same
  resample to both, so the interval reflects the paired difference, not the two spreads.
* :func:`auc_stat` / :func:`class_averaged_auc_stat` / :func:`median_stat`: statistics for it (pooled /
  class-averaged AUC of ``mf.metrics``; the median).
* :func:`paired_difference`: a thesis ordering tested on paired values (the SafePicking and ReorientBot evaluations):
  the mean difference or the median per-instance difference, its :func:`paired_bootstrap` interval and a
  :func:`verdict` ("held" / "reversed" / "not resolved").

:func:`paired_bootstrap` is hand-written (a few lines of NumPy) rather than ``scipy.stats.bootstrap``: resampling
whole clusters (frames) for a class-averaged AUC is not one of scipy's resampling schemes.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from mf import metrics

__all__ = ["mean_interval", "paired_bootstrap", "auc_stat", "class_averaged_auc_stat", "median_stat", "verdict",
           "paired_difference"]


def mean_interval(values, confidence: float = 0.95, n_resamples: int = 2000,
                  seed: int = 0) -> tuple[float, float, float]:
    """(mean, lo, hi): the mean of ``values`` and its percentile-bootstrap interval (``scipy.stats.bootstrap``);
    NaN mean and interval for no values, NaN interval for one value, a zero-width interval for constant values."""
    import scipy.stats

    v = np.asarray(values, np.float64).ravel()
    if len(v) == 0:
        return float("nan"), float("nan"), float("nan")
    if len(v) < 2:
        return float(v[0]), float("nan"), float("nan")
    if np.all(v == v[0]):  # every resample has the same mean (scipy warns on a degenerate distribution)
        return float(v[0]), float(v[0]), float(v[0])
    r = scipy.stats.bootstrap((v,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                              method="percentile", random_state=np.random.default_rng(seed))
    return float(v.mean()), float(r.confidence_interval.low), float(r.confidence_interval.high)


def auc_stat(max_threshold: float = 0.1) -> Callable[[np.ndarray, np.ndarray], float]:
    """``stat(errors, idx)``: pooled AUC (``mf.metrics.auc``) of ``errors[idx]``."""
    return lambda e, idx: metrics.auc(e[idx], max_threshold)


def class_averaged_auc_stat(class_ids, max_threshold: float = 0.1) -> Callable[[np.ndarray, np.ndarray], float]:
    """``stat(errors, idx)``: class-averaged AUC of ``errors[idx]`` with ``class_ids[idx]`` (classes absent from a
    resample do not count)."""
    c = np.asarray(class_ids).reshape(-1)
    return lambda e, idx: metrics.class_averaged_auc(e[idx], c[idx], max_threshold)[0]


def median_stat(values: np.ndarray, idx: np.ndarray) -> float:
    """``stat(values, idx)``: the median of ``values[idx]``."""
    return float(np.median(values[idx]))


def paired_bootstrap(a, b, stat: Callable[[np.ndarray, np.ndarray], float] | None = None, n_boot: int = 1000,
                     seed: int = 0, level: float = 0.95, clusters=None) -> dict:
    """Percentile bootstrap interval of ``stat(a, idx) - stat(b, idx)``.

    a, b: (N,) per-instance values of two methods on the same N instances. ``stat(values, idx)`` -> float, a
    statistic of ``values[idx]`` (default: the mean). ``clusters``: (N,) labels (e.g. scene * 100000 + frame);
    None resamples instances, else whole clusters (instances of one frame are not independent). Returns
    ``{"estimate", "lo", "hi", "level", "n_boot", "n", "p_le_0"}`` where ``estimate`` is the difference on all
    instances, ``lo``/``hi`` the (1 - level)/2 and (1 + level)/2 quantiles of the bootstrap differences and
    ``p_le_0`` the fraction of replicates with a difference <= 0 (a one-sided bootstrap p-value for a > b).
    """
    a = np.asarray(a, np.float64).reshape(-1)
    b = np.asarray(b, np.float64).reshape(-1)
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"paired_bootstrap: a and b must be non-empty and of one length, got {a.size} and {b.size}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"paired_bootstrap: level must be in (0, 1), got {level}")
    if n_boot < 1:
        raise ValueError(f"paired_bootstrap: n_boot must be >= 1, got {n_boot}")
    if stat is None:
        stat = lambda v, idx: float(np.mean(v[idx]))  # noqa: E731
    n = a.size
    rng = np.random.default_rng(seed)
    if clusters is None:
        groups = None
    else:
        cl = np.asarray(clusters).reshape(-1)
        if cl.shape != a.shape:
            raise ValueError(f"paired_bootstrap: clusters must have {n} labels, got {cl.size}")
        _, inv = np.unique(cl, return_inverse=True)
        groups = [np.flatnonzero(inv == g) for g in range(inv.max() + 1)]
    diffs = np.empty(n_boot)
    for k in range(n_boot):
        if groups is None:
            idx = rng.integers(0, n, n)
        else:
            idx = np.concatenate([groups[g] for g in rng.integers(0, len(groups), len(groups))])
        diffs[k] = stat(a, idx) - stat(b, idx)
    full = np.arange(n)
    lo, hi = np.quantile(diffs, [(1 - level) / 2, (1 + level) / 2])
    return {"estimate": float(stat(a, full) - stat(b, full)), "lo": float(lo), "hi": float(hi), "level": level,
            "n_boot": n_boot, "n": n, "p_le_0": float(np.mean(diffs <= 0))}


def verdict(lo: float | None, hi: float | None, direction: int = 1) -> str:
    """The verdict of a thesis ordering from the interval [lo, hi] of a difference whose sign the thesis states
    (``direction`` +1: the difference is > 0, -1: < 0): "held" where the interval excludes 0 on the thesis' side,
    "reversed" where it excludes 0 on the other side, "not resolved" where it contains 0 or there is none (None /
    NaN bounds)."""
    if direction not in (1, -1):
        raise ValueError(f"verdict: direction must be 1 or -1, got {direction}")
    if lo is None or hi is None or not (np.isfinite(lo) and np.isfinite(hi)):
        return "not resolved"
    lo, hi = (lo, hi) if direction == 1 else (-hi, -lo)
    return "held" if lo > 0 else "reversed" if hi < 0 else "not resolved"


def paired_difference(a, b, statistic: str = "mean", direction: int = 1, n_boot: int = 1000, seed: int = 0,
                      level: float = 0.95) -> dict:
    """A thesis ordering tested on paired values ``a``, ``b`` (N,) of two methods on the same N instances.

    ``statistic`` "mean": mean(a) - mean(b) (the mean per-instance difference); "median": the median per-instance
    difference, median(a_i - b_i) (not median(a) - median(b)), bootstrapped as :func:`paired_bootstrap` of the
    differences a - b against zeros with :func:`median_stat` (stat(d, idx) - stat(0, idx) = median(d[idx])). The
    interval: :func:`paired_bootstrap` (``n_boot`` replicates, ``seed``, ``level``); the verdict: :func:`verdict`
    with ``direction`` (the thesis' sign of the difference). Returns ``{"n", "difference", "lo", "hi",
    "verdict"}``: ``difference`` None for no instances, ``lo`` / ``hi`` None for fewer than two (no interval: the
    verdict is then "not resolved")."""
    if statistic not in ("mean", "median"):
        raise ValueError(f"paired_difference: statistic must be 'mean' or 'median', got {statistic!r}")
    a = np.asarray(a, np.float64).reshape(-1)
    b = np.asarray(b, np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired_difference: a and b must be of one length, got {a.size} and {b.size}")
    n = a.size
    if statistic == "median":
        a, b, stat = a - b, np.zeros_like(a), median_stat
    else:
        stat = None
    if n < 2:
        d = None if n == 0 else float(a[0] - b[0])
        return {"n": n, "difference": d, "lo": None, "hi": None, "verdict": verdict(None, None, direction)}
    r = paired_bootstrap(a, b, stat, n_boot=n_boot, seed=seed, level=level)
    return {"n": n, "difference": r["estimate"], "lo": r["lo"], "hi": r["hi"],
            "verdict": verdict(r["lo"], r["hi"], direction)}
