"""Collision hulls: CoACD convex decomposition cached by mesh hash, hull caps, point-in-hull tests.

Usage::

    from sim import hulls
    parts = hulls.convex_decomposition(vertices, faces, hulls.HullParams(max_hulls=8))  # tuple of (V<=32, 3)
    hulls.points_in_hulls(points, parts)     # (N,) bool
    hulls.solid_grid_points(parts, 0.005)    # (Ni, 3) float32 grid inside the parts

Conventions: SI units (m); hulls are (V, 3) float64 vertex arrays of convex parts, in the mesh's frame.

Decomposition: a mesh (not necessarily watertight) is decomposed by CoACD. The CoACD parts are then capped
(``finalize_hulls``): greedy merging of the pair whose merged hull adds the least volume relative to the pair,
down to ``HullParams.max_hulls`` and further while that added volume is <= ``merge_volume_tol``; each part is
replaced by its convex hull, cut down to ``HullParams.max_hull_vertices`` (<= 32, the MJX limit) vertices: a
subset of the hull vertices added greedily farthest-outside-first (an inscribed hull). Designed convex parts
(``sim.objects`` primitives) skip CoACD and are only capped.

Caches: on disk in ``cache_dir`` (default ``$CLUTTERBOT_CACHE/hulls`` or ``~/.cache/clutterbot/hulls``),
written atomically: ``coacd-<sha256>.npz`` raw CoACD parts keyed by (vertices, faces, CoACD params),
``hulls-<sha256>.npz`` the capped hulls keyed by (that key, caps, ``HULL_ALGO_VERSION``). ``coacd_call_count()``
counts the CoACD runs of this process (cache hits do not count).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import threading
import warnings
from typing import Sequence

import numpy as np
import scipy.spatial

from sim.io import save_cache_npz

MAX_HULL_VERTICES = 32  # MJX cost grows steeply with hull vertices; hard cap for every set
HULL_ALGO_VERSION = 3  # bump to invalidate cached capped hulls when the post-processing changes


@dataclasses.dataclass(frozen=True)
class HullParams:
    """Convex decomposition settings (CoACD) and the caps applied afterwards."""

    threshold: float = 0.08  # CoACD concavity threshold (0.01 fine .. 1 coarse)
    max_hulls: int = 8
    max_hull_vertices: int = 32
    preprocess_resolution: int = 30
    resolution: int = 1000
    mcts_iterations: int = 60
    mcts_nodes: int = 10
    mcts_max_depth: int = 3
    seed: int = 0
    merge_volume_tol: float = 0.05  # below the cap, also merge 2 parts if that adds <= this x their volume

    def __post_init__(self):
        if not 0 < self.threshold <= 1:
            raise ValueError(f"HullParams.threshold must be in (0, 1], got {self.threshold}")
        if self.max_hulls < 1:
            raise ValueError(f"HullParams.max_hulls must be >= 1, got {self.max_hulls}")
        if not 4 <= self.max_hull_vertices <= MAX_HULL_VERTICES:
            raise ValueError(
                f"HullParams.max_hull_vertices must be in [4, {MAX_HULL_VERTICES}], got {self.max_hull_vertices}"
            )
        if not 0 <= self.merge_volume_tol < 1:
            raise ValueError(f"HullParams.merge_volume_tol must be in [0, 1), got {self.merge_volume_tol}")

    def coacd_key(self) -> dict:
        """The fields that change CoACD's output (the on-disk cache key); the caps are applied after."""
        d = dataclasses.asdict(self)
        for k in ("max_hull_vertices", "merge_volume_tol"):
            d.pop(k)
        return d


_COACD_CALLS = [0]  # number of coacd.run_coacd calls in this process (cache-reuse checks)
_COACD_LOCK = threading.Lock()


def coacd_call_count() -> int:
    """How many times this process ran CoACD (cache hits do not count)."""
    return _COACD_CALLS[0]


def default_cache_dir() -> pathlib.Path:
    """``$CLUTTERBOT_CACHE/hulls`` or ``~/.cache/clutterbot/hulls``."""
    root = os.environ.get("CLUTTERBOT_CACHE")
    return pathlib.Path(root) / "hulls" if root else pathlib.Path.home() / ".cache" / "clutterbot" / "hulls"


def _hull(points: np.ndarray) -> scipy.spatial.ConvexHull:
    try:
        return scipy.spatial.ConvexHull(points)
    except scipy.spatial.QhullError as e:
        raise ValueError(f"degenerate hull ({len(points)} points, flat or too few): {str(e).splitlines()[0]}") from None


def cap_hull_vertices(points: np.ndarray, max_vertices: int = MAX_HULL_VERTICES) -> np.ndarray:
    """Vertices (V <= max_vertices, 3) float64 of the convex hull of ``points`` (N, 3) (m).

    If the hull has more vertices, keeps a subset of them chosen greedily: start from a large tetrahedron
    (extreme points), then repeatedly add the hull vertex farthest outside the current subset's hull
    (quickhull order, a greedy Hausdorff-distance fit); returns the vertices of that inscribed hull.
    """
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"cap_hull_vertices: points must be (N, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("cap_hull_vertices: points contain NaN/inf")
    if max_vertices < 4:
        raise ValueError(f"cap_hull_vertices: max_vertices must be >= 4, got {max_vertices}")
    v = points[_hull(points).vertices]
    if len(v) <= max_vertices:
        return v
    i0 = int(np.argmax(np.linalg.norm(v - v.mean(0), axis=1)))
    i1 = int(np.argmax(np.linalg.norm(v - v[i0], axis=1)))
    d = (v[i1] - v[i0]) / np.linalg.norm(v[i1] - v[i0])
    r = v - v[i0]
    i2 = int(np.argmax(np.linalg.norm(r - np.outer(r @ d, d), axis=1)))
    n = np.cross(v[i1] - v[i0], v[i2] - v[i0])
    i3 = int(np.argmax(np.abs(r @ (n / np.linalg.norm(n)))))
    chosen = [i0, i1, i2, i3]
    while len(chosen) < max_vertices:
        eq = _hull(v[chosen]).equations
        dist = (v @ eq[:, :3].T + eq[:, 3]).max(1)  # > 0: outside the current hull, by this much (m)
        dist[chosen] = -np.inf
        i = int(np.argmax(dist))
        if dist[i] <= 0:
            break
        chosen.append(i)
    sub = v[chosen]
    return sub[_hull(sub).vertices]


def _hull_volume(points: np.ndarray) -> float:
    return float(_hull(points).volume)


def cap_hull_count(parts: Sequence[np.ndarray], max_hulls: int, merge_volume_tol: float = 0.0) -> list[np.ndarray]:
    """Merge convex parts (each (V, 3) vertices) until at most ``max_hulls`` remain.

    Greedy: repeatedly merge the pair whose merged convex hull adds the least volume over the two parts;
    below the cap, merging goes on while that added volume is <= ``merge_volume_tol`` x the two parts'
    volume (nearly convex objects and slivers then get few hulls). Returns hull-vertex arrays (uncapped vertex count).
    """
    parts = [np.asarray(p, np.float64)[_hull(np.asarray(p, np.float64)).vertices] for p in parts]
    if max_hulls < 1:
        raise ValueError(f"max_hulls must be >= 1, got {max_hulls}")
    vols = [_hull_volume(p) for p in parts]
    while len(parts) > 1:
        best = None
        for i in range(len(parts)):
            for j in range(i + 1, len(parts)):
                m = np.concatenate([parts[i], parts[j]])
                cost = (_hull_volume(m) - vols[i] - vols[j]) / (vols[i] + vols[j])
                if best is None or cost < best[0]:
                    best = (cost, i, j, m)
        cost, i, j, m = best
        if len(parts) <= max_hulls and cost > merge_volume_tol:
            break
        m = m[_hull(m).vertices]
        parts = [p for k, p in enumerate(parts) if k not in (i, j)] + [m]
        vols = [v for k, v in enumerate(vols) if k not in (i, j)] + [_hull_volume(m)]
    return parts


def finalize_hulls(parts: Sequence[np.ndarray], params: HullParams) -> tuple[np.ndarray, ...]:
    """Caps a list of convex parts ((V, 3) point sets, m): <= max_hulls parts, each <= max_hull_vertices."""
    good = []
    for p in parts:
        p = np.asarray(p, np.float64)
        if len(p) < 4:
            continue
        try:
            if _hull_volume(p) > 1e-12:
                good.append(p)
        except ValueError:  # flat sliver from the decomposition: nothing to collide with
            continue
    if not good:
        raise ValueError("convex decomposition produced no non-degenerate part")
    merged = cap_hull_count(good, params.max_hulls, params.merge_volume_tol)
    return tuple(cap_hull_vertices(p, params.max_hull_vertices) for p in merged)


def _hash_key(vertices: np.ndarray, faces: np.ndarray, params: HullParams) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, np.int64).tobytes())
    h.update(json.dumps(params.coacd_key(), sort_keys=True).encode())
    return h.hexdigest()


def convex_decomposition(
    vertices: np.ndarray, faces: np.ndarray, params: HullParams = HullParams(), cache_dir=None, label: str = "mesh"
) -> tuple[np.ndarray, ...]:
    """CoACD decomposition of a triangle mesh, capped (see ``finalize_hulls``), cached on disk.

    vertices: (V, 3) float (m); faces: (F, 3) int. Returns a tuple of (Vi <= 32, 3) float64 hull vertices.
    Cache files (written atomically): ``<cache_dir>/coacd-<sha256(vertices, faces, CoACD params)>.npz`` holds
    the raw CoACD parts' hull vertices, ``hulls-<sha256(that key, caps)>.npz`` the capped hulls, so changing
    only the caps (count, vertices, merging) does not rerun CoACD.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4:
        raise ValueError(f"{label}: vertices must be (V>=4, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"{label}: faces must be (F>0, 3), got {faces.shape}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{label}: vertices contain NaN/inf")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{label}: face indices out of range [0, {len(vertices)})")
    cache_dir = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = _hash_key(vertices, faces, params)
    capped_path = cache_dir / f"hulls-{_caps_key(key, params)}.npz"
    hulls = _read_parts(capped_path)
    if hulls is not None:
        return tuple(hulls)
    path = cache_dir / f"coacd-{key}.npz"
    parts = _read_parts(path)
    if parts is None:
        import coacd

        # under the lock: coacd creates its spdlog logger on first use, and two threads doing that at once abort the
        # process ("logger with name 'CoACD' already exists"), as the YCB loader's thread pool did on an empty cache
        with _COACD_LOCK:
            coacd.set_log_level("error")
            _COACD_CALLS[0] += 1
        out = coacd.run_coacd(
            coacd.Mesh(vertices, faces),
            threshold=params.threshold,
            max_convex_hull=params.max_hulls,
            preprocess_resolution=params.preprocess_resolution,
            resolution=params.resolution,
            mcts_iterations=params.mcts_iterations,
            mcts_nodes=params.mcts_nodes,
            mcts_max_depth=params.mcts_max_depth,
            seed=params.seed,
        )
        parts = []
        for pv, _ in out:  # keep each part's hull vertices only (all that matters for convex parts)
            pv = np.asarray(pv, np.float64)
            try:
                parts.append(pv[_hull(pv).vertices])
            except ValueError:
                continue  # flat sliver
        if not parts:
            raise ValueError(f"{label}: convex decomposition produced no non-degenerate part")
        _write_parts(path, parts)
    hulls = finalize_hulls(parts, params)
    _write_parts(capped_path, hulls)
    return hulls


def _caps_key(coacd_key: str, params: HullParams) -> str:
    caps = {"coacd": coacd_key, "max_hulls": params.max_hulls, "max_hull_vertices": params.max_hull_vertices,
            "merge_volume_tol": params.merge_volume_tol, "algo": HULL_ALGO_VERSION}
    return hashlib.sha256(json.dumps(caps, sort_keys=True).encode()).hexdigest()


def _write_parts(path: pathlib.Path, parts: Sequence[np.ndarray]) -> None:
    save_cache_npz(path, vertices=np.concatenate(parts), counts=np.array([len(p) for p in parts]))


def _read_parts(path: pathlib.Path) -> list[np.ndarray] | None:
    """Parts stored by ``_write_parts``, or None if absent / unreadable (then recomputed)."""
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            counts = z["counts"]
            part_v = z["vertices"]
        if counts.sum() != len(part_v) or part_v.ndim != 2 or part_v.shape[1] != 3:
            raise ValueError("inconsistent arrays")
        return np.split(part_v.astype(np.float64), np.cumsum(counts)[:-1])
    except Exception as e:  # corrupt cache file: recompute and overwrite
        warnings.warn(f"ignoring unreadable hull cache {path}: {e}")
        return None


def points_in_hulls(points: np.ndarray, hulls: Sequence[np.ndarray], tol: float = 1e-9) -> np.ndarray:
    """(N,) bool: which of ``points`` (N, 3) lie inside (or within ``tol`` m of) any convex hull (V, 3)."""
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_in_hulls: points must be (N, 3), got {points.shape}")
    inside = np.zeros(len(points), bool)
    for h in hulls:
        eq = _hull(np.asarray(h, np.float64)).equations  # (F, 4): n . x + d <= 0 inside, |n| = 1
        inside |= np.all(points @ eq[:, :3].T + eq[:, 3] <= tol, axis=1)
    return inside


def solid_grid_points(
    hulls: Sequence[np.ndarray], spacing: float = 0.005, max_points: int = 4096, min_points: int = 256
) -> np.ndarray:
    """(Ni, 3) float32 regular-grid points inside the union of ``hulls``, centred on their bbox centre.

    The grid spacing is ``spacing`` (m), widened so that at most ``max_points`` result and narrowed for small
    objects so that about ``min_points`` (at least 8) result.
    """
    allv = np.concatenate([np.asarray(h, np.float64) for h in hulls])
    lo, hi = allv.min(0), allv.max(0)
    vol = sum(_hull_volume(h) for h in hulls)
    s = max(spacing, (vol / max_points) ** (1 / 3))
    if vol / s**3 < min_points:
        s = (vol / min_points) ** (1 / 3)
    for _ in range(8):
        c = (lo + hi) / 2
        m = np.maximum(np.floor((hi - lo) / s).astype(int), 1)  # cells centred in the bbox, >= s/2 from its faces
        axes = [c[i] + s * (np.arange(m[i]) - (m[i] - 1) / 2) for i in range(3)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        pts = g[points_in_hulls(g, hulls, tol=-1e-6)]  # strictly inside (not on a face)
        if len(pts) > max_points:  # thin shapes: the grid's end points add more than vol / s^3
            s *= (len(pts) / max_points) ** (1 / 3) * 1.01
        elif len(pts) >= min(min_points, 8):
            return pts.astype(np.float32)
        else:
            s /= 2
    raise ValueError(f"could not place grid points inside the hulls (bbox {hi - lo} m)")
