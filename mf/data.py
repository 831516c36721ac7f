"""Dataset readers (plain numpy, host side): frames of ``experiments.gen_dataset``, per-instance training samples
and a prefetching batch loader.

Frame layout (MoreFusion), one ``{scene:08d}/{frame:08d}.npz`` per frame, see :data:`FRAME_SCHEMA`:
rgb (H,W,3) uint8; depth (H,W) float32 metres along the optical axis, NaN = no surface; instance_label (H,W)
int32 (0 = background); class_label (H,W) int32 (0 = background); intrinsic_matrix (3,3) K; T_cam2world (4,4)
(OpenCV camera: x right, y down, z forward); Ts_cad2cam (N,4,4) object (CAD) frame -> camera; instance_ids (N,)
int32; class_ids (N,) int32; visibility (N,) float32 in [0, 1] (visible / rendered-alone pixels).

Instance samples (:func:`instance_sample`, what the pose network consumes), ``S = crop_size``, ``P = n_points``:
rgb (S,S,3) uint8 square crop around the instance mask resized to S x S, pixels outside the mask zeroed
(``mask_rgb``); mask (S,S) bool (instance pixels with depth, nearest resampling); points (P,3) float32 camera-frame 3-D
points of the mask pixels of the crop (the back-projected image pixel each shows; sampled with replacement
when the mask has fewer than P pixels); point_index (P,) int32 flat index (row * S + col) of each point's
pixel in the crop (to gather CNN features) and pix (P,2) int32 the same as (row, col); class_id, instance_id int32; T_cad2cam (4,4) float32; quaternion (4,)
wxyz and translation (3,) m of T_cad2cam; visibility float32; n_pixels int32 visible pixels with depth; bbox (4,)
int32 (y0, x0, y1, x1) crop box in the image (may extend past the border; padded with zeros).
With ``nontarget_points = M > 0`` also: nontarget_points (M,3) float32 camera-frame points of other surfaces
(other objects, floor) within ``nontarget_radius`` of the instance's median point (for "no-entry" occupancy
grids; zeros when there are none) and n_nontarget int32 how many such pixels there were.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import pathlib
import queue
import threading
from typing import Any, Callable, Iterator, Sequence

import cv2
import numpy as np

FRAME_SCHEMA: dict[str, tuple[np.dtype, tuple]] = {
    "rgb": (np.dtype(np.uint8), ("H", "W", 3)),
    "depth": (np.dtype(np.float32), ("H", "W")),
    "instance_label": (np.dtype(np.int32), ("H", "W")),
    "class_label": (np.dtype(np.int32), ("H", "W")),
    "intrinsic_matrix": (np.dtype(np.float64), (3, 3)),
    "T_cam2world": (np.dtype(np.float64), (4, 4)),
    "Ts_cad2cam": (np.dtype(np.float64), ("N", 4, 4)),
    "instance_ids": (np.dtype(np.int32), ("N",)),
    "class_ids": (np.dtype(np.int32), ("N",)),
    "visibility": (np.dtype(np.float32), ("N",)),
}


def _is_rigid(T: np.ndarray, atol: float = 1e-4) -> bool:
    if not np.all(np.isfinite(T)):
        return False
    R = T[..., :3, :3]
    ok = np.allclose(np.swapaxes(R, -1, -2) @ R, np.eye(3), atol=atol)
    ok &= bool(np.all(np.linalg.det(R) > 0)) if R.size else True
    ok &= np.allclose(T[..., 3, :], [0, 0, 0, 1], atol=atol)
    return bool(ok)


def validate_frame(frame: dict[str, np.ndarray], name: str = "frame") -> None:
    """Schema + consistency checks of one frame; raises ValueError naming the first problem.

    Checks keys, dtypes, shapes (H, W, N consistent); depth > 0 or NaN, and NaN only on background pixels;
    every instance id in the label image is one of ``instance_ids`` (unique); class_label agrees with the
    instance's class; visibility in [0, 1] (NaN allowed when not computed), 0 exactly for instances without a
    pixel; K a pinhole matrix; poses rigid.
    """
    missing = [k for k in FRAME_SCHEMA if k not in frame]
    if missing:
        raise ValueError(f"{name}: missing keys {missing}")
    dims: dict[str, int] = {}
    for k, (dtype, shape) in FRAME_SCHEMA.items():
        a = frame[k]
        if a.dtype != dtype:
            raise ValueError(f"{name}: {k} has dtype {a.dtype}, expected {dtype}")
        if a.ndim != len(shape):
            raise ValueError(f"{name}: {k} has shape {a.shape}, expected {shape}")
        for n, s in zip(a.shape, shape):
            if isinstance(s, str):
                if dims.setdefault(s, n) != n:
                    raise ValueError(f"{name}: {k} has shape {a.shape}: {s}={n} but {s}={dims[s]} elsewhere")
            elif n != s:
                raise ValueError(f"{name}: {k} has shape {a.shape}, expected {shape}")
    depth, inst, cls = frame["depth"], frame["instance_label"], frame["class_label"]
    valid = ~np.isnan(depth)
    if np.any(depth[valid] <= 0) or not np.all(np.isfinite(depth[valid])):
        raise ValueError(f"{name}: depth must be > 0 and finite where not NaN")
    if np.any(inst[~valid] != 0):
        raise ValueError(f"{name}: {int(np.sum(inst[~valid] != 0))} object pixels have NaN depth")
    ids, cids = frame["instance_ids"], frame["class_ids"]
    if len(np.unique(ids)) != len(ids) or np.any(ids <= 0):
        raise ValueError(f"{name}: instance_ids must be unique and > 0, got {ids.tolist()}")
    if np.any(cids <= 0):
        raise ValueError(f"{name}: class_ids must be > 0, got {cids.tolist()}")
    present = np.unique(inst)
    stray = sorted(set(present.tolist()) - {0} - set(ids.tolist()))
    if stray:
        raise ValueError(f"{name}: instance_label has ids {stray} that are not in instance_ids {ids.tolist()}")
    lut = np.zeros(max(int(ids.max(initial=0)), int(present.max(initial=0))) + 1, np.int32)
    lut[ids] = cids
    if not np.array_equal(cls, lut[inst]):
        raise ValueError(f"{name}: class_label disagrees with instance_label and class_ids")
    vis = frame["visibility"]
    known = ~np.isnan(vis)
    if np.any((vis[known] < 0) | (vis[known] > 1)):
        raise ValueError(f"{name}: visibility must be in [0, 1], got {vis.tolist()}")
    has_pixels = np.isin(ids, present)
    if np.any(vis[known & ~has_pixels] != 0):
        raise ValueError(f"{name}: instances without pixels must have visibility 0, got {vis.tolist()}")
    if np.any(vis[known & has_pixels] <= 0):
        raise ValueError(f"{name}: instances with pixels must have visibility > 0, got {vis.tolist()}")
    K = frame["intrinsic_matrix"]
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0 and K[0, 1] == 0):
        raise ValueError(f"{name}: intrinsic_matrix is not a pinhole K:\n{K}")
    if not _is_rigid(frame["T_cam2world"]):
        raise ValueError(f"{name}: T_cam2world is not a rigid transform")
    if not _is_rigid(frame["Ts_cad2cam"]):
        raise ValueError(f"{name}: Ts_cad2cam are not rigid transforms (or NaN)")


# numpy parses each .npy header with ast.literal_eval, and CPython's AST construction is not thread-safe (python/cpython
# gh-106905: "SystemError: AST constructor recursion depth mismatch" when loader / cache threads read frames at once);
# frame reads take this lock. Reads are a small part of a sample (occupancy and sampling dominate), so little is lost.
_NPZ_READ_LOCK = threading.Lock()


def read_frame(path: str | pathlib.Path, keys: Sequence[str] | None = None, validate: bool = False) -> dict[str, np.ndarray]:
    """Load one frame ``.npz`` (all keys, or only ``keys``). ``validate`` runs :func:`validate_frame` (all keys)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"frame file {path} does not exist")
    with np.load(path, allow_pickle=False) as z:
        want = list(z.files) if keys is None or validate else list(keys)
        missing = [k for k in want if k not in z.files]
        if missing:
            raise ValueError(f"{path}: missing keys {missing}")
        with _NPZ_READ_LOCK:
            frame = {k: z[k] for k in want}
    if validate:
        validate_frame(frame, str(path))
    return frame


class FrameDataset:
    """Frames of a generated dataset folder listed in its ``manifest.json`` (only finished frames).

    split: "train" | "val" | "all". ``frame_info[i]`` is the manifest entry (split, class_ids, visible_pixels,
    visibility) of frame ``keys[i]``.
    """

    def __init__(self, root: str | pathlib.Path, split: str = "train"):
        self.root = pathlib.Path(root)
        mpath = self.root / "manifest.json"
        if not mpath.is_file():
            raise ValueError(f"{self.root} is not a dataset folder (no manifest.json)")
        if split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
        m = json.loads(mpath.read_text())
        self.meta = m["meta"]
        items = m["items"]
        self.keys = sorted(k for k, v in items.items() if split == "all" or v.get("split") == split)
        self.frame_info = [items[k] for k in self.keys]
        self.split = split

    def __len__(self) -> int:
        return len(self.keys)

    def path(self, i: int) -> pathlib.Path:
        return self.root / f"{self.keys[i]}.npz"

    def scene_id(self, i: int) -> int:
        return int(self.keys[i].split("/")[0])

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame index {i} out of range for {len(self)} frames")
        return read_frame(self.path(i))


# ------------------------------------------------------------------------------------------- instance samples


@dataclasses.dataclass(frozen=True)
class SampleConfig:
    """Options of the per-instance sample builder."""

    crop_size: int = 256  # px, square crop side after resizing
    n_points: int = 1000  # 3-D points sampled per instance
    min_visible_pixels: int = 50  # instances with fewer mask pixels with valid depth are skipped
    min_visibility: float = 0.0  # and those below this visibility
    crop_margin: float = 0.1  # crop side = (1 + margin) * max(mask bbox height, width)
    mask_rgb: bool = True  # zero RGB outside the instance mask
    nontarget_points: int = 0  # > 0: also sample this many points of OTHER surfaces (objects, floor) near the instance
    nontarget_radius: float = 0.15  # m, ball around the instance's median point they are taken from

    def __post_init__(self):
        if self.crop_size < 8:
            raise ValueError(f"crop_size must be >= 8 px, got {self.crop_size}")
        if self.n_points < 1:
            raise ValueError(f"n_points must be >= 1, got {self.n_points}")
        if self.min_visible_pixels < 1:
            raise ValueError(f"min_visible_pixels must be >= 1, got {self.min_visible_pixels}")
        if not 0.0 <= self.min_visibility <= 1.0:
            raise ValueError(f"min_visibility must be in [0, 1], got {self.min_visibility}")
        if self.crop_margin < 0:
            raise ValueError(f"crop_margin must be >= 0, got {self.crop_margin}")
        if self.nontarget_points < 0 or not self.nontarget_radius > 0:
            raise ValueError(f"need nontarget_points >= 0 and nontarget_radius > 0 m, got {self.nontarget_points}, {self.nontarget_radius}")


SAMPLE_KEYS = ("rgb", "mask", "points", "point_index", "pix", "class_id", "instance_id", "T_cad2cam", "quaternion",
               "translation", "visibility", "n_pixels", "bbox")


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    """(3,3) rotation -> (4,) wxyz with w >= 0 (largest-eigenvector method)."""
    m = R
    Kq = np.array([
        [m[0, 0] - m[1, 1] - m[2, 2], m[1, 0] + m[0, 1], m[2, 0] + m[0, 2], m[2, 1] - m[1, 2]],
        [m[1, 0] + m[0, 1], m[1, 1] - m[0, 0] - m[2, 2], m[2, 1] + m[1, 2], m[0, 2] - m[2, 0]],
        [m[2, 0] + m[0, 2], m[2, 1] + m[1, 2], m[2, 2] - m[0, 0] - m[1, 1], m[1, 0] - m[0, 1]],
        [m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], m[0, 0] + m[1, 1] + m[2, 2]],
    ]) / 3.0
    w, v = np.linalg.eigh(Kq)
    x, y, z, qw = v[:, np.argmax(w)]
    q = np.array([qw, x, y, z])
    return q if q[0] >= 0 else -q


def _square_box(vmin: int, vmax: int, umin: int, umax: int, margin: float) -> tuple[int, int, int, int]:
    cy, cx = 0.5 * (vmin + vmax + 1), 0.5 * (umin + umax + 1)
    side = max(int(np.ceil(max(vmax - vmin + 1, umax - umin + 1) * (1.0 + margin))), 2)
    y0, x0 = int(np.floor(cy - side / 2)), int(np.floor(cx - side / 2))
    return y0, x0, y0 + side, x0 + side


def crop_box(mask: np.ndarray, margin: float) -> tuple[int, int, int, int]:
    """Square box (y0, x0, y1, x1), exclusive ends, centred on the mask's bounding box, side (1 + margin) x
    its larger extent."""
    vs, us = np.nonzero(mask)
    if len(vs) == 0:
        raise ValueError("empty mask: cannot build a crop")
    return _square_box(vs.min(), vs.max(), us.min(), us.max(), margin)


def _crop_pad(img: np.ndarray, box: tuple[int, int, int, int], fill=0) -> np.ndarray:
    y0, x0, y1, x1 = box
    H, W = img.shape[:2]
    out = np.full((y1 - y0, x1 - x0) + img.shape[2:], fill, img.dtype)
    sy0, sx0, sy1, sx1 = max(y0, 0), max(x0, 0), min(y1, H), min(x1, W)
    if sy1 > sy0 and sx1 > sx0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


def instance_sample(frame: dict[str, np.ndarray], instance_id: int, cfg: SampleConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Training sample of one instance of ``frame`` (see the module doc for keys, shapes, units).

    Raises ValueError if the instance is not in the frame or has fewer than ``cfg.min_visible_pixels``
    pixels with depth (so callers never get an empty sample).
    """
    ids = frame["instance_ids"]
    hit = np.nonzero(ids == instance_id)[0]
    if len(hit) != 1:
        raise ValueError(f"instance {instance_id} is not in the frame (instance_ids {ids.tolist()})")
    j = int(hit[0])
    depth, K = frame["depth"], frame["intrinsic_matrix"]
    H, W = depth.shape
    mask = frame["instance_label"] == instance_id
    rows_any, cols_any = mask.any(axis=1), mask.any(axis=0)
    if not rows_any.any():
        raise ValueError(f"instance {instance_id} has 0 visible pixels with depth < min_visible_pixels={cfg.min_visible_pixels}")
    vr, ur = np.flatnonzero(rows_any), np.flatnonzero(cols_any)
    box = _square_box(vr[0], vr[-1], ur[0], ur[-1], cfg.crop_margin)
    # everything below works on the crop window only (pixels outside the image: mask False, depth NaN)
    mask_b = _crop_pad(mask, box)
    depth_b = _crop_pad(depth, box, fill=np.nan)
    valid_b = mask_b & ~np.isnan(depth_b)
    n_pix = int(valid_b.sum())
    if n_pix < cfg.min_visible_pixels:
        raise ValueError(f"instance {instance_id} has {n_pix} visible pixels with depth < min_visible_pixels={cfg.min_visible_pixels}")
    S = cfg.crop_size
    side = box[2] - box[0]
    rgb_b = _crop_pad(frame["rgb"], box)
    if cfg.mask_rgb:
        rgb_b = rgb_b * mask_b[..., None].astype(np.uint8)
    rgb_c = cv2.resize(rgb_b, (S, S), interpolation=cv2.INTER_LINEAR if side < S else cv2.INTER_AREA)
    # nearest resampling (pixel-centre convention) of mask and depth: crop pixel (r, c) shows image pixel
    # (y0 + floor((r + 0.5) * side / S), x0 + floor((c + 0.5) * side / S)); its 3-D point is that pixel's.
    src = np.floor((np.arange(S) + 0.5) * side / S).astype(np.int64)
    mask_c = valid_b[src[:, None], src[None, :]]
    idx = np.flatnonzero(mask_c)
    if len(idx) == 0:  # cannot happen for a non-empty mask (its bbox is inside the crop); keep the error explicit
        raise ValueError(f"instance {instance_id}: empty mask after resizing to {S} px")
    pick = idx[rng.choice(len(idx), size=cfg.n_points, replace=len(idx) < cfg.n_points)]
    vb, ub = src[pick // S], src[pick % S]
    z = depth_b[vb, ub].astype(np.float64)
    v, u = vb + box[0], ub + box[1]
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).astype(np.float32)
    T = frame["Ts_cad2cam"][j]
    extra = {}
    if cfg.nontarget_points > 0:
        center = np.median(pts, axis=0)
        # candidate pixels: inside the projection of the ball (a box), then exact distance test
        zc = max(float(center[2]) - cfg.nontarget_radius, 1e-3)
        r_px = cfg.nontarget_radius / zc * max(K[0, 0], K[1, 1])
        uc, vc = K[0, 0] * center[0] / center[2] + K[0, 2], K[1, 1] * center[1] / center[2] + K[1, 2]
        v0, v1 = int(max(vc - r_px, 0)), int(min(vc + r_px + 1, H))
        u0, u1 = int(max(uc - r_px, 0)), int(min(uc + r_px + 1, W))
        ov, ou = np.nonzero(~mask[v0:v1, u0:u1] & ~np.isnan(depth[v0:v1, u0:u1]))
        ov, ou = ov + v0, ou + u0
        oz = depth[ov, ou].astype(np.float64)
        op = np.stack([(ou - K[0, 2]) / K[0, 0] * oz, (ov - K[1, 2]) / K[1, 1] * oz, oz], -1)
        op = op[np.linalg.norm(op - center, axis=1) <= cfg.nontarget_radius]
        M = cfg.nontarget_points
        if len(op):
            sel = rng.choice(len(op), size=M, replace=len(op) < M)
            extra["nontarget_points"] = op[sel].astype(np.float32)
        else:
            extra["nontarget_points"] = np.zeros((M, 3), np.float32)
        extra["n_nontarget"] = np.int32(len(op))
    return {
        **extra,
        "rgb": rgb_c,
        "mask": mask_c,
        "points": pts,
        "point_index": pick.astype(np.int32),
        "pix": np.stack([pick // S, pick % S], -1).astype(np.int32),
        "class_id": np.int32(frame["class_ids"][j]),
        "instance_id": np.int32(instance_id),
        "T_cad2cam": T.astype(np.float32),
        "quaternion": _mat_to_quat(T[:3, :3]).astype(np.float32),
        "translation": T[:3, 3].astype(np.float32),
        "visibility": np.float32(frame["visibility"][j]),
        "n_pixels": np.int32(n_pix),
        "bbox": np.array(box, np.int32),
    }


def eligible_instances(frame: dict[str, np.ndarray], cfg: SampleConfig) -> list[int]:
    """Instance ids of ``frame`` that pass ``min_visible_pixels`` and ``min_visibility``."""
    depth_ok = ~np.isnan(frame["depth"])
    counts = np.bincount(frame["instance_label"][depth_ok].ravel(), minlength=int(frame["instance_ids"].max(initial=0)) + 1)
    out = []
    for iid, vis in zip(frame["instance_ids"], frame["visibility"]):
        if counts[iid] >= cfg.min_visible_pixels and not (vis < cfg.min_visibility):
            out.append(int(iid))
    return out


class InstanceDataset:
    """Flat index of (frame, instance) pairs of a :class:`FrameDataset` that pass the sample filters.

    Built from the manifest (``visible_pixels``, ``visibility``) without opening frame files; the pixel count
    in the manifest includes pixels without depth, so :meth:`get` re-checks on the real frame and raises if the
    instance fell below ``min_visible_pixels`` (cannot happen for generated data: object pixels have depth).
    ``class_ids``: keep only these classes (None = all). ``cache_frames``: keep this many decoded frames
    (thread-safe LRU), so the instances of one frame decode it once when read close together (see
    :meth:`grouped_order`).
    """

    _KEYS = ("rgb", "depth", "instance_label", "intrinsic_matrix", "Ts_cad2cam", "instance_ids", "class_ids", "visibility")

    def __init__(self, frames: FrameDataset, cfg: SampleConfig = SampleConfig(), class_ids: Sequence[int] | None = None,
                 cache_frames: int = 0):
        self.frames, self.cfg = frames, cfg
        keep = None if class_ids is None else set(int(c) for c in class_ids)
        index = []
        for fi, info in enumerate(frames.frame_info):
            for j, (c, npx, vis) in enumerate(zip(info["class_ids"], info["visible_pixels"], info["visibility"])):
                if npx >= cfg.min_visible_pixels and (vis is None or vis >= cfg.min_visibility) and (keep is None or c in keep):
                    index.append((fi, j + 1))
        self.index = index  # (frame index, instance id); instance ids of generated frames are 1..N
        self.cache_frames = int(cache_frames)
        self._cache: "dict[int, dict]" = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.index)

    def frame(self, fi: int) -> dict[str, np.ndarray]:
        """Decoded frame ``fi`` (the keys samples need), through the LRU cache."""
        if self.cache_frames > 0:
            with self._lock:
                fr = self._cache.pop(fi, None)
                if fr is not None:
                    self._cache[fi] = fr  # most recent last
                    return fr
        fr = read_frame(self.frames.path(fi), keys=self._KEYS)
        if self.cache_frames > 0:
            with self._lock:
                self._cache[fi] = fr
                while len(self._cache) > self.cache_frames:
                    self._cache.pop(next(iter(self._cache)))
        return fr

    def get(self, i: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        fi, iid = self.index[i]
        return instance_sample(self.frame(fi), iid, self.cfg, rng)

    def grouped_order(self, rng: np.random.Generator, group_frames: int = 8) -> np.ndarray:
        """A permutation of the items: frames in random order, items shuffled within blocks of ``group_frames``
        consecutive frames (so each frame is decoded about once with ``cache_frames >= 2 * group_frames``)."""
        if group_frames < 1:
            raise ValueError(f"group_frames must be >= 1, got {group_frames}")
        by_frame: dict[int, list[int]] = {}
        for i, (fi, _) in enumerate(self.index):
            by_frame.setdefault(fi, []).append(i)
        fids = np.array(sorted(by_frame))
        fids = fids[rng.permutation(len(fids))]
        out = []
        for b in range(0, len(fids), group_frames):
            block = np.array([i for f in fids[b : b + group_frames] for i in by_frame[int(f)]], np.int64)
            out.append(block[rng.permutation(len(block))])
        return np.concatenate(out) if out else np.zeros(0, np.int64)


def collate(samples: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack a list of same-keyed sample dicts into a batch dict (leading axis B)."""
    if len(samples) == 0:
        raise ValueError("cannot collate an empty list of samples")
    keys = samples[0].keys()
    return {k: np.stack([np.asarray(s[k]) for s in samples]) for k in keys}


class Loader:
    """Prefetching batch iterator over an indexable dataset: background threads build the next batches.

    ``get(i, rng) -> dict`` of numpy arrays is called for each item (e.g. ``InstanceDataset.get``); batches are
    ``collate``-d dicts with leading axis ``batch_size``. Each epoch visits a permutation (``shuffle``) of all
    items drawn from ``np.random.default_rng([seed, epoch])``; item ``i`` of epoch ``e`` uses the RNG
    ``default_rng([seed, e, i])``, so batches do not depend on thread timing. ``epochs=None`` repeats forever.
    ``transform`` (e.g. ``jax.device_put``) runs in the producer thread on each finished batch.
    ``order(epoch) -> permutation`` replaces the uniform shuffle (e.g. ``lambda e:
    ds.grouped_order(np.random.default_rng([seed, e]))`` for frame-cache-friendly orders).
    ``start_batch`` skips that many batches of the sequence (a resumed training run continues with the batches it
    would have seen). ``part=(p, P)``: load only rows ``p*b .. (p+1)*b - 1`` (``b = batch_size / P``) of each batch,
    process ``p``'s slice of the global batch in a job of ``P`` processes (every process runs the same sequence).

    Iterate with ``for batch in loader``; call :meth:`close` (or use ``with``) to stop the threads early.
    """

    def __init__(self, n_items: int, get: Callable[[int, np.random.Generator], dict], batch_size: int, *,
                 shuffle: bool = True, seed: int = 0, drop_last: bool = True, epochs: int | None = 1,
                 num_threads: int = 4, prefetch: int = 4, transform: Callable[[dict], Any] | None = None,
                 order: Callable[[int], np.ndarray] | None = None, start_batch: int = 0,
                 part: tuple[int, int] = (0, 1)):
        if n_items < 1:
            raise ValueError(f"dataset is empty (n_items={n_items}); check the split and the sample filters")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if drop_last and batch_size > n_items:
            raise ValueError(f"batch_size {batch_size} > {n_items} items with drop_last=True gives no batch")
        if num_threads < 1 or prefetch < 1:
            raise ValueError("num_threads and prefetch must be >= 1")
        self.n_items, self.get, self.batch_size = int(n_items), get, int(batch_size)
        self.shuffle, self.seed, self.drop_last, self.epochs = shuffle, int(seed), drop_last, epochs
        self.num_threads, self.prefetch, self.transform = int(num_threads), int(prefetch), transform
        self.order = order
        if start_batch < 0:
            raise ValueError(f"start_batch must be >= 0, got {start_batch}")
        self.start_batch = int(start_batch)
        p, n_parts = (int(v) for v in part)
        if n_parts < 1 or not 0 <= p < n_parts or batch_size % n_parts:
            raise ValueError(f"part={tuple(part)}: need 0 <= p < P and batch_size {batch_size} divisible by P")
        self.part = (p, n_parts)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue | None = None
        self._pool: cf.ThreadPoolExecutor | None = None

    def batches_per_epoch(self) -> int:
        return self.n_items // self.batch_size if self.drop_last else -(-self.n_items // self.batch_size)

    def epoch_batches(self, epoch: int) -> list[np.ndarray]:
        """Item indices of each batch of ``epoch``."""
        if self.order is not None:
            order = np.asarray(self.order(epoch))
            if order.shape != (self.n_items,) or not np.array_equal(np.sort(order), np.arange(self.n_items)):
                raise ValueError(f"order({epoch}) must be a permutation of {self.n_items} item indices")
        elif self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.n_items)
        else:
            order = np.arange(self.n_items)
        nb = self.batches_per_epoch()
        return [order[b * self.batch_size : (b + 1) * self.batch_size] for b in range(nb)]

    def _make_batch(self, epoch: int, idx: np.ndarray):
        p, n_parts = self.part
        if n_parts > 1:
            b = len(idx) // n_parts
            idx = idx[p * b : (p + 1) * b]
        batch = collate([self.get(int(i), np.random.default_rng([self.seed, epoch, int(i)])) for i in idx])
        return self.transform(batch) if self.transform is not None else batch

    def _produce(self) -> None:
        q = self._queue
        try:
            epoch, skip = divmod(self.start_batch, self.batches_per_epoch())
            while not self._stop.is_set() and (self.epochs is None or epoch < self.epochs):
                for idx in self.epoch_batches(epoch)[skip:]:
                    fut = self._pool.submit(self._make_batch, epoch, idx)
                    if not self._put(fut):
                        return
                epoch, skip = epoch + 1, 0
        except BaseException as e:  # hand the error to the consumer (re-raised by fut.result())
            fut = cf.Future()
            fut.set_exception(e)
            self._put(fut)
        finally:
            self._put(None)

    def _put(self, item) -> bool:
        """Put into the queue unless stopped; False when stopped."""
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self) -> Iterator[Any]:
        self.close()
        self._stop.clear()
        self._queue = queue.Queue(maxsize=self.prefetch)
        self._pool = cf.ThreadPoolExecutor(self.num_threads, thread_name_prefix="mf-data")
        self._thread = threading.Thread(target=self._produce, daemon=True, name="mf-data-producer")
        self._thread.start()
        try:
            while True:
                fut = self._queue.get()
                if fut is None:
                    return
                yield fut.result()
        finally:
            self.close()

    def close(self) -> None:
        self._stop.set()
        if self._queue is not None:
            while True:  # unblock the producer
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    break
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
