"""Object sets: one record per object class (visual mesh, texture, convex collision hulls, point samples, mass).

Usage::

    from sim import objects
    oset = objects.load_object_set("primitives")          # embedded, generated from dimensions
    ycb = objects.load_object_set("ycb", "/work/shared/ycb/models")
    cls = ycb.by_name("003_cracker_box")                     # or ycb.by_name("cracker_box"), ycb.by_id(2)
    cls.hulls          # tuple of (V<=32, 3) float64 convex-hull vertices, object frame (m)
    cls.surface_points # (Ns, 3) float32, on the visual mesh (m)
    cls.solid_points   # (Ni, 3) float32, regular grid inside the hulls (m)

Conventions: SI units; every geometric quantity is in the object (CAD) frame of the class's visual mesh.
``primitives`` meshes are centred on their bbox centre; ``ycb`` meshes keep their own frame (not re-centred).
Class ids and names follow the YCB-Video list (ids 1..21, so a set's ids need not be contiguous).

Collision hulls: ``ycb`` meshes (not watertight) are decomposed by CoACD. The CoACD parts are then capped:
greedy merging of the pair whose merged hull adds the least volume relative to the pair, down to
``HullParams.max_hulls`` and further while that added volume is <= ``merge_volume_tol``; each part is replaced
by its convex hull, cut down to ``HullParams.max_hull_vertices`` (<= 32, the MJX limit) vertices: a subset of
the hull vertices added greedily farthest-outside-first (an inscribed hull). ``primitives`` hulls are designed
convex parts (boxes, 16-gon prisms, tube segments), only capped.

Caches: on disk in ``cache_dir`` (default ``$CLUTTERBOT_CACHE/hulls`` or ``~/.cache/clutterbot/hulls``),
written atomically: ``coacd-<sha256>.npz`` raw CoACD parts keyed by (vertices, faces, CoACD params),
``hulls-<sha256>.npz`` the capped hulls, ``mesh-<sha256>.npz`` parsed YCB meshes + downsampled textures
(keyed by the files' bytes). In-process: whole sets (``functools.cache`` on (name, dir, cache, params));
``clear_cache()`` empties it. The returned records are shared: treat them (and their trimesh meshes) as
read-only, ``mesh.copy()`` before changing one. Arrays are flagged read-only.

New sets: ``register_object_set(name, loader)`` with ``loader(objects_dir, cache_dir, hull_params) ->
Sequence[ObjectClass]``; ``make_object_class`` computes the derived fields from a mesh and its hulls.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import re
import threading
import warnings
from typing import Callable, Iterator, Sequence

import numpy as np
import scipy.spatial
import trimesh
from PIL import Image

from sim import _primitives
from sim.io import atomic_save_npz

MAX_HULL_VERTICES = 32  # MJX cost grows steeply with hull vertices; hard cap for every set
YCB_TEXTURE_SIZE = 1024  # YCB textures (4096^2) are downsampled to at most this many pixels a side
HULL_ALGO_VERSION = 3  # bump to invalidate cached capped hulls when the post-processing changes

# YCB-Video classes: id -> name (Xiang et al. 2018) and published YCB masses (kg).
YCB_VIDEO_CLASSES: dict[int, str] = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
    13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
    18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}
YCB_MASSES: dict[str, float] = {
    "002_master_chef_can": 0.414, "003_cracker_box": 0.411, "004_sugar_box": 0.514,
    "005_tomato_soup_can": 0.349, "006_mustard_bottle": 0.603, "007_tuna_fish_can": 0.171,
    "008_pudding_box": 0.187, "009_gelatin_box": 0.097, "010_potted_meat_can": 0.370, "011_banana": 0.066,
    "019_pitcher_base": 0.178, "021_bleach_cleanser": 1.131, "024_bowl": 0.147, "025_mug": 0.118,
    "035_power_drill": 0.895, "036_wood_block": 0.729, "037_scissors": 0.082, "040_large_marker": 0.016,
    "051_large_clamp": 0.125, "052_extra_large_clamp": 0.202, "061_foam_brick": 0.028,
}
# YCB-Video ADD-S convention.
YCB_SYMMETRIC = frozenset({"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"})


# --------------------------------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------------------------------


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)  # own copy
    a.flags.writeable = False
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectClass:
    """One object class. All geometry in the object frame of ``visual_mesh`` (metres).

    class_id: 1-based (YCB-Video ids); name: e.g. "003_cracker_box";
    visual_mesh: trimesh.Trimesh, may carry a texture (TextureVisuals with UVs; vertices split at UV seams,
        so use ``geometry_mesh`` for watertight geometry queries);
    rgba: (4,) base colour in [0, 1]; texture: (H, W, 3) uint8 or None;
    hulls: tuple of (V, 3) float64 convex-hull vertices, 4 <= V <= 32;
    surface_points: (Ns, 3) float32 on the visual surface; solid_points: (Ni, 3) float32 inside the hulls;
    mass: kg; symmetric: YCB-Video ADD-S flag; extents: (3,) bbox size of the visual mesh;
    bbox_diagonal: |extents| (m).
    """

    class_id: int
    name: str
    visual_mesh: trimesh.Trimesh
    rgba: tuple
    texture: np.ndarray | None
    hulls: tuple
    surface_points: np.ndarray
    solid_points: np.ndarray
    mass: float
    symmetric: bool
    bbox_diagonal: float
    extents: np.ndarray

    @functools.cached_property
    def geometry_mesh(self) -> trimesh.Trimesh:
        """The visual mesh's geometry with vertices merged across UV seams, no texture (watertight for
        ``primitives``; YCB scans have holes). Use it for ``contains`` / ``volume`` / proximity queries."""
        return trimesh.Trimesh(np.asarray(self.visual_mesh.vertices), np.asarray(self.visual_mesh.faces), process=True)

    def __post_init__(self):
        n = f"object class {self.name!r} (id {self.class_id})"
        if not isinstance(self.class_id, (int, np.integer)) or self.class_id < 1:
            raise ValueError(f"{n}: class_id must be an int >= 1")
        if not isinstance(self.visual_mesh, trimesh.Trimesh) or len(self.visual_mesh.faces) == 0:
            raise ValueError(f"{n}: visual_mesh must be a non-empty trimesh.Trimesh")
        if len(self.rgba) != 4 or not all(0.0 <= float(c) <= 1.0 for c in self.rgba):
            raise ValueError(f"{n}: rgba must be 4 floats in [0, 1], got {self.rgba}")
        if self.texture is not None and (
            self.texture.ndim != 3 or self.texture.shape[2] != 3 or self.texture.dtype != np.uint8
        ):
            raise ValueError(f"{n}: texture must be (H, W, 3) uint8, got {self.texture.shape} {self.texture.dtype}")
        if len(self.hulls) == 0:
            raise ValueError(f"{n}: needs at least one collision hull")
        for i, h in enumerate(self.hulls):
            if h.ndim != 2 or h.shape[1] != 3 or not 4 <= h.shape[0] <= MAX_HULL_VERTICES:
                raise ValueError(f"{n}: hull {i} must be (4..{MAX_HULL_VERTICES}, 3), got {h.shape}")
            if not np.all(np.isfinite(h)):
                raise ValueError(f"{n}: hull {i} has non-finite vertices")
        for key in ("surface_points", "solid_points"):
            p = getattr(self, key)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.all(np.isfinite(p)):
                raise ValueError(f"{n}: {key} must be a non-empty finite (N, 3) array, got {p.shape}")
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"{n}: mass must be > 0 kg, got {self.mass}")
        if np.shape(self.extents) != (3,) or not np.all(np.asarray(self.extents) > 0):
            raise ValueError(f"{n}: extents must be (3,) > 0, got {self.extents}")


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectSet:
    """An ordered tuple of ``ObjectClass`` records with unique ids and names."""

    name: str
    classes: tuple

    def __post_init__(self):
        ids = [c.class_id for c in self.classes]
        names = [c.name for c in self.classes]
        if len(self.classes) == 0:
            raise ValueError(f"object set {self.name!r} is empty")
        if len(set(ids)) != len(ids) or len(set(names)) != len(names):
            raise ValueError(f"object set {self.name!r}: duplicate class ids or names: {ids} {names}")

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(c.class_id for c in self.classes)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.classes)

    def __len__(self) -> int:
        return len(self.classes)

    def __iter__(self) -> Iterator[ObjectClass]:
        return iter(self.classes)

    def by_id(self, class_id: int) -> ObjectClass:
        for c in self.classes:
            if c.class_id == class_id:
                return c
        raise KeyError(f"object set {self.name!r} has no class id {class_id}; ids: {self.ids}")

    def subset(self, keys: Sequence[int | str], name: str | None = None) -> "ObjectSet":
        """New set of the classes given by id or name (in that order)."""
        classes = tuple(self.by_id(int(k)) if isinstance(k, (int, np.integer)) else self.by_name(k) for k in keys)
        return ObjectSet(name if name is not None else f"{self.name}{list(keys)}", classes)

    def by_name(self, name: str) -> ObjectClass:
        """Exact name ("003_cracker_box"), or the name without its YCB number prefix ("cracker_box")."""
        for c in self.classes:
            if c.name == name:
                return c
        for c in self.classes:
            if re.sub(r"^\d+_", "", c.name) == name:
                return c
        raise KeyError(f"object set {self.name!r} has no class {name!r}; names: {self.names}")


# --------------------------------------------------------------------------------------------------
# hulls
# --------------------------------------------------------------------------------------------------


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

        coacd.set_log_level("error")
        with _COACD_LOCK:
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


def _save_cache(path: pathlib.Path, compress: bool = True, **arrays) -> None:
    """Atomic cache write; an unwritable cache folder only warns (the result is still returned)."""
    try:
        atomic_save_npz(path, compress=compress, **arrays)
    except OSError as e:
        warnings.warn(f"could not write cache file {path}: {e}")


def _write_parts(path: pathlib.Path, parts: Sequence[np.ndarray]) -> None:
    _save_cache(path, vertices=np.concatenate(parts), counts=np.array([len(p) for p in parts]))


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


# --------------------------------------------------------------------------------------------------
# building records
# --------------------------------------------------------------------------------------------------


def make_object_class(
    class_id: int,
    name: str,
    visual_mesh: trimesh.Trimesh,
    hulls: Sequence[np.ndarray],
    mass: float,
    symmetric: bool,
    rgba=None,
    texture: np.ndarray | None = None,
    n_surface: int = 2000,
    solid_spacing: float = 0.005,
    seed: int = 0,
) -> ObjectClass:
    """Builds an ``ObjectClass``: samples ``n_surface`` surface points on ``visual_mesh`` (fixed ``seed``),
    a regular grid of solid points inside ``hulls`` (see ``solid_grid_points``), bbox extents/diagonal and,
    if ``rgba`` is None, the mean surface colour (from the texture where there is one)."""
    if n_surface < 1:
        raise ValueError(f"{name}: n_surface must be >= 1")
    if not isinstance(visual_mesh, trimesh.Trimesh) or len(visual_mesh.faces) == 0:
        raise ValueError(f"{name}: visual_mesh must be a non-empty trimesh.Trimesh")
    if len(hulls) == 0:
        raise ValueError(f"{name}: needs at least one collision hull")
    for i, h in enumerate(hulls):
        if np.ndim(h) != 2 or np.shape(h)[1] != 3 or not 4 <= len(h) <= MAX_HULL_VERTICES:
            raise ValueError(f"{name}: hull {i} must be (4..{MAX_HULL_VERTICES}, 3), got {np.shape(h)}")
    hulls = tuple(_readonly(np.asarray(h, np.float64)) for h in hulls)
    if rgba is None:
        try:
            pts, _, col = trimesh.sample.sample_surface(visual_mesh, 512, sample_color=True, seed=seed)
            rgba = tuple(float(c) for c in np.asarray(col, float).mean(0)[:3] / 255.0) + (1.0,)
        except Exception:  # no usable colour information
            rgba = (0.6, 0.6, 0.6, 1.0)
    surface, _ = trimesh.sample.sample_surface(visual_mesh, n_surface, seed=seed)
    extents = np.asarray(visual_mesh.extents, np.float64)
    return ObjectClass(
        class_id=int(class_id),
        name=name,
        visual_mesh=visual_mesh,
        rgba=tuple(float(c) for c in rgba),
        texture=None if texture is None else _readonly(texture),
        hulls=hulls,
        surface_points=_readonly(np.asarray(surface, np.float32)),
        solid_points=_readonly(solid_grid_points(hulls, solid_spacing)),
        mass=float(mass),
        symmetric=bool(symmetric),
        bbox_diagonal=float(np.linalg.norm(extents)),
        extents=_readonly(extents),
    )


def box_uv_mesh(mesh: trimesh.Trimesh, texture: np.ndarray) -> trimesh.Trimesh:
    """Copy of ``mesh`` with box-projected UVs and ``texture`` (H, W, 3) uint8 attached.

    Each face is projected along its dominant normal axis onto the bbox-normalised other two axes
    (x-faces: (y, z), y-faces: (x, z), z-faces: (x, y)); vertices are split per face so UVs have no seams.
    """
    v = np.asarray(mesh.vertices)[np.asarray(mesh.faces)].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    lo, ext = mesh.bounds[0], np.maximum(mesh.extents, 1e-9)
    axis = np.repeat(np.argmax(np.abs(mesh.face_normals), axis=1), 3)
    uv_axes = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    q = (v - lo) / ext
    uv = np.take_along_axis(q, uv_axes, axis=1)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
    return trimesh.Trimesh(v, f, visual=visual, process=False)


def _primitive_class(spec: _primitives.PrimitiveSpec, params: HullParams) -> ObjectClass:
    parts = [np.asarray(p, np.float64) for p in spec.parts]
    meshes = list(spec.visual) if spec.visual is not None else [trimesh.convex.convex_hull(p) for p in parts]
    solid = meshes[0].copy() if len(meshes) == 1 else trimesh.boolean.union(meshes, engine="manifold")
    centre = solid.bounds.mean(0)
    solid.apply_translation(-centre)
    parts = [p - centre for p in parts]
    hulls = finalize_hulls(parts, dataclasses.replace(params, merge_volume_tol=0.0))  # designed parts: caps only
    tex = _primitives.make_texture(spec.base, spec.accent, spec.pattern, spec.stripes, marker=not spec.symmetric)
    mesh = box_uv_mesh(solid, tex)
    return make_object_class(
        spec.class_id, spec.name, mesh, hulls, spec.mass, spec.symmetric, rgba=(*spec.base, 1.0), texture=tex
    )


def _load_primitives(objects_dir, cache_dir, params: HullParams) -> list[ObjectClass]:
    if objects_dir is not None:
        raise ValueError("object set 'primitives' is generated from dimensions; objects_dir must be None")
    return [_primitive_class(s, params) for s in _primitives.primitive_specs()]


def default_ycb_dir() -> pathlib.Path:
    """``$CLUTTERBOT_YCB_DIR`` or ``<repo>/../shared/ycb/models``."""
    env = os.environ.get("CLUTTERBOT_YCB_DIR")
    if env:
        return pathlib.Path(env)
    return pathlib.Path(__file__).resolve().parent.parent.parent / "shared" / "ycb" / "models"


def load_mesh(path: pathlib.Path) -> trimesh.Trimesh:
    """Loads one mesh file as a single ``trimesh.Trimesh`` (texture kept); ValueError naming the file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {path} does not exist")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mesh = trimesh.load(str(path), force="mesh")
    except Exception as e:
        raise ValueError(f"could not load mesh file {path}: {type(e).__name__}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) < 4:
        raise ValueError(f"mesh file {path} holds no triangles (corrupt or not a mesh)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"mesh file {path} has NaN/inf vertices")
    if np.any(mesh.extents <= 0):
        raise ValueError(f"mesh file {path} is flat (extents {mesh.extents})")
    return mesh


def _flat_color_visual(rgba, n_faces: int) -> "trimesh.visual.ColorVisuals":
    """One colour on every face (an (n_faces, 4) uint8 array: trimesh cannot broadcast a single colour)."""
    c = np.round(np.asarray(rgba, dtype=np.float64) * 255).astype(np.uint8)
    return trimesh.visual.ColorVisuals(face_colors=np.tile(c, (n_faces, 1)))

def _texture_of(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(H, W, 3) uint8 texture of a textured mesh (downsampled to <= YCB_TEXTURE_SIZE), replacing it in place."""
    vis = mesh.visual
    if not isinstance(vis, trimesh.visual.TextureVisuals) or vis.uv is None:
        return None
    img = getattr(vis.material, "image", None)
    if img is None:
        return None
    img = img.convert("RGB")
    if max(img.size) > YCB_TEXTURE_SIZE:
        scale = YCB_TEXTURE_SIZE / max(img.size)
        img = img.resize((max(1, round(img.size[0] * scale)), max(1, round(img.size[1] * scale))), Image.BOX)
    mesh.visual = trimesh.visual.TextureVisuals(uv=vis.uv, image=img)
    return np.asarray(img, np.uint8)


def _main_color(mesh: trimesh.Trimesh) -> tuple:
    """(4,) rgba in [0, 1] of an untextured mesh (material diffuse or face colours)."""
    vis = mesh.visual
    mat = getattr(vis, "material", None)
    if mat is not None and hasattr(mat, "main_color"):
        c = np.asarray(mat.main_color, float)
    else:
        c = np.asarray(vis.main_color, float)
    c = c / 255.0
    return (float(c[0]), float(c[1]), float(c[2]), 1.0)


def _load_ycb(objects_dir, cache_dir, params: HullParams) -> list[ObjectClass]:
    root = pathlib.Path(objects_dir) if objects_dir is not None else default_ycb_dir()
    if not root.exists():
        raise FileNotFoundError(f"YCB objects folder {root} does not exist")
    if not root.is_dir():
        raise ValueError(f"YCB objects folder {root} is not a folder")
    entries = sorted(p.name for p in root.iterdir())
    if not entries:
        raise ValueError(f"YCB objects folder {root} is empty")
    known = {name: cid for cid, name in YCB_VIDEO_CLASSES.items()}
    found = [n for n in entries if n in known and (root / n).is_dir()]
    if not found:
        raise ValueError(
            f"YCB objects folder {root} has no recognised class folders (found {entries[:10]}); "
            f"expected some of {sorted(known)}"
        )
    from sim.io import progress

    loaded = [_load_ycb_mesh(root / name, pathlib.Path(cache_dir)) for name in found]
    # CoACD releases the GIL: decompose the classes in threads (cache hits return at once)
    with concurrent.futures.ThreadPoolExecutor(max_workers=min(len(found), os.cpu_count() or 1)) as pool:
        futures = [
            pool.submit(convex_decomposition, gv, gf, params, cache_dir, str(root / name))
            for name, (_, _, _, gv, gf) in zip(found, loaded)
        ]
        out = []
        for name, (mesh, texture, rgba, _, _), fut in progress(  # reported on a non-terminal too (CoACD: minutes)
            list(zip(found, loaded, futures)), desc="ycb objects (convex hulls)", leave=False, mininterval=5.0
        ):
            cid = known[name]
            sym = name in YCB_SYMMETRIC
            out.append(
                make_object_class(cid, name, mesh, fut.result(), YCB_MASSES[name], sym, rgba=rgba, texture=texture)
            )
    return out


MESH_CACHE_VERSION = 1


def _load_ycb_mesh(folder: pathlib.Path, cache_dir: pathlib.Path):
    """Loads ``folder/textured_simple.obj`` (+ .mtl, texture) through an on-disk cache of the parsed result.

    Returns (visual mesh, texture (H, W, 3) uint8 | None, rgba | None (None: mean texture colour),
    merged geometry vertices (V, 3), faces (F, 3)); the merged geometry joins vertices split at UV seams.
    Cache file ``<cache_dir>/mesh-<sha256 of the files>.npz``.
    """
    obj = folder / "textured_simple.obj"
    if not obj.is_file():
        raise FileNotFoundError(f"mesh file {obj} does not exist")
    h = hashlib.sha256(f"v{MESH_CACHE_VERSION} tex{YCB_TEXTURE_SIZE}".encode())
    for f in (obj, folder / "textured_simple.obj.mtl", folder / "texture_map.png"):
        h.update(f.name.encode())
        h.update(f.read_bytes() if f.is_file() else b"<missing>")
    path = cache_dir / f"mesh-{h.hexdigest()}.npz"
    if path.exists():
        try:
            with np.load(path) as z:
                d = {k: z[k] for k in z.files}
            if "texture" in d:
                texture = d["texture"]
                visual = trimesh.visual.TextureVisuals(uv=d["uv"], image=Image.fromarray(texture))
                rgba = None
            else:
                texture, rgba = None, tuple(float(c) for c in d["rgba"])
                visual = _flat_color_visual(rgba, len(d["faces"]))
            mesh = trimesh.Trimesh(d["vertices"], d["faces"], visual=visual, process=False)
            return mesh, texture, rgba, d["geom_vertices"], d["geom_faces"]
        except Exception as e:
            warnings.warn(f"ignoring unreadable mesh cache {path}: {e}")
    mesh = load_mesh(obj)
    texture = _texture_of(mesh)
    rgba = None
    if texture is None:  # untextured (e.g. 061_foam_brick): the material's diffuse colour
        rgba = _main_color(mesh)
        mesh.visual = _flat_color_visual(rgba, len(mesh.faces))
    geom = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # merged across UV seams
    arrays = dict(
        vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces),
        geom_vertices=np.asarray(geom.vertices), geom_faces=np.asarray(geom.faces),
    )
    if texture is not None:
        arrays.update(uv=np.asarray(mesh.visual.uv), texture=texture)
    else:
        arrays.update(rgba=np.array(rgba))
    _save_cache(path, compress=False, **arrays)  # faster to read than compressed
    return mesh, texture, rgba, arrays["geom_vertices"], arrays["geom_faces"]


# --------------------------------------------------------------------------------------------------
# registry
# --------------------------------------------------------------------------------------------------

Loader = Callable[[object, pathlib.Path, HullParams], Sequence[ObjectClass]]
_REGISTRY: dict[str, Loader] = {"primitives": _load_primitives, "ycb": _load_ycb}


def register_object_set(name: str, loader: Loader, overwrite: bool = False) -> None:
    """Adds an object set: ``loader(objects_dir, cache_dir, hull_params) -> Sequence[ObjectClass]``."""
    if not isinstance(name, str) or not name:
        raise ValueError("object set name must be a non-empty string")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"object set {name!r} already registered (pass overwrite=True to replace it)")
    if not callable(loader):
        raise ValueError(f"loader for object set {name!r} is not callable")
    _REGISTRY[name] = loader
    clear_cache()


def object_set_names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


@functools.cache
def _load_cached(name: str, objects_dir: str | None, cache_dir: str, params: HullParams) -> ObjectSet:
    odir = None if objects_dir is None else pathlib.Path(objects_dir)
    classes = _REGISTRY[name](odir, pathlib.Path(cache_dir), params)
    return ObjectSet(name=name, classes=tuple(classes))


def clear_cache() -> None:
    """Empties the in-process cache of loaded sets (the on-disk hull cache stays)."""
    _load_cached.cache_clear()


def load_object_set(
    name: str, objects_dir: str | os.PathLike | None = None, cache_dir: str | os.PathLike | None = None,
    hull_params: HullParams | None = None,
) -> ObjectSet:
    """Loads (once per process) the object set ``name`` ("primitives" | "ycb" | registered).

    objects_dir: folder of the set's files (ycb: ``<objects_dir>/<class>/textured_simple.obj``; default
    ``default_ycb_dir()``); must be None for "primitives". cache_dir: hull cache (default ``default_cache_dir()``).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown object set {name!r}; valid names: {', '.join(object_set_names())}")
    params = hull_params if hull_params is not None else HullParams()
    if not isinstance(params, HullParams):
        raise ValueError(f"hull_params must be a HullParams, got {type(params).__name__}")
    d = None if objects_dir is None else str(pathlib.Path(objects_dir).expanduser().resolve())
    c = str(pathlib.Path(cache_dir).expanduser().resolve()) if cache_dir is not None else str(default_cache_dir())
    return _load_cached(name, d, c, params)
