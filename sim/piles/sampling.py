"""Pile sampling (host numpy, backend independent): parameters, initial configurations, resampling.

Pile ``i`` of a job with ``seed`` uses ``np.random.default_rng([seed, i])``: ``objects_per_pile`` DISTINCT classes
of the set (like YCB-Video scenes) and, for each, an orientation uniform on SO(3) and a drop position. Objects are
stacked in vertical layers (layer height = 2 x the object's bounding radius, gap ``drop_gap``) so no two start
interpenetrating; their centres are uniform in ``drop_xy_fraction`` of the bin's inner footprint (minus their
radius). So a seed gives the same PileSpec whichever backend runs it, and pile ``i`` does not depend on how piles
are batched or sharded. Objects that end outside the region are re-sampled with ``default_rng([seed, i, retry])``
(:func:`resample`: same layer height, new xy and rotation).

Units: metres, seconds, radians; quaternions (w, x, y, z).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from sim import scene as scn


@dataclasses.dataclass(frozen=True)
class PileParams:
    """Static pile-generation settings (SI units): what is simulated, never how (backend knobs are in
    ``sim.backends.options``)."""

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

    @property
    def rest_steps(self) -> int:
        """Physics steps of the at-rest check (``sim.piles.rest``): ``rest_seconds`` rounded up to whole chunks
        (0: no check)."""
        n = int(np.ceil(self.rest_seconds / self.options.timestep - 1e-6))
        return -(-n // self.chunk_steps) * self.chunk_steps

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


# ---------------------------------------------------------------------------------------------------- geometry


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


def resample(spec: PileSpec, rows: np.ndarray, mask: np.ndarray, retry: int, object_set, params: PileParams) -> PileSpec:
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
