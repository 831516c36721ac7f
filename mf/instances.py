"""Dataset glue of the pose network: frames of ``experiments.gen_dataset`` -> in-memory instance arrays -> PoseBatch.

* :data:`OCCUPANCY_LEVELS`: the occupancy inputs of thesis Table 3.3.
* :func:`class_tables` / :func:`network_config_for`: per-class model points and bbox diagonals; a network config
  whose slots are the classes of an object set.
* :class:`OccupancyBuilder`: no-entry / target grids of instances in the network's camera-frame voxel frames
  (``mf.fusion`` with ground-truth instance ids as slots).
* :func:`build_instance_arrays`: all eligible instances of a ``mf.data.FrameDataset`` as stacked numpy arrays;
  :func:`batch_from_arrays` selects rows as a ``PoseBatch``; :func:`save_arrays` / :func:`load_arrays` cache them.
* :func:`instance_batch`: network input for the instance samples of one frame.
"""

from __future__ import annotations

import json
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from mf import posenet as pn
from sim import io as sio

# occupancy inputs (thesis Table 3.3): grids from the current view only or fused over all views of the scene;
# "+target": no-entry = other objects' occupancy + free space; "+bg": also the background (floor, bin) occupancy.
OCCUPANCY_LEVELS = ("none", "single_target", "single_bg", "fused_target", "fused_bg")


def class_tables(model_cfg: pn.PoseNetConfig, object_set, n_model_points: int, seed: int = 0):
    """Per output slot: model points (K, M, 3) float32 (object frame, m; subsampled surface points), bbox
    diagonals (K,) m. Raises ValueError if a network class is not in ``object_set`` or the symmetry flags differ."""
    rng = np.random.default_rng(seed)
    pts, diag = [], []
    for cid, sym in zip(model_cfg.class_ids, model_cfg.symmetric):
        try:
            oc = object_set.by_id(cid)
        except (KeyError, ValueError) as e:
            raise ValueError(f"network class id {cid} is not in object set {object_set.name!r}") from e
        if bool(oc.symmetric) != sym:
            raise ValueError(f"class {cid} ({oc.name}): symmetric={oc.symmetric} in the object set but {sym} in "
                             "the network config")
        sp = np.asarray(oc.surface_points, np.float32)
        pts.append(sp[rng.choice(len(sp), n_model_points, replace=len(sp) < n_model_points)])
        diag.append(float(oc.bbox_diagonal))
    return np.stack(pts), np.asarray(diag, np.float32)


def network_config_for(object_set, variant: str, **kw) -> pn.PoseNetConfig:
    """PoseNetConfig whose slots are all classes of ``object_set`` (ids and symmetry flags from the set)."""
    return pn.PoseNetConfig(variant=variant, class_ids=tuple(int(c.class_id) for c in object_set.classes),
                            symmetric=tuple(bool(c.symmetric) for c in object_set.classes), **kw)


def check_dataset(frames, object_set, class_ids=None) -> None:
    """Clear errors for a ``mf.data.FrameDataset`` that does not fit: generated with another object set than
    ``object_set`` (its manifest's ``objects``), no frames in its split, or (``class_ids``: the network's classes)
    a network trained on another class set."""
    made = frames.meta.get("objects")
    if made is not None and made != object_set.name:
        raise ValueError(f"dataset {frames.root} was generated with objects={made}, but objects={object_set.name} "
                         f"is used here: pass objects={made} (and its objects_dir) or a dataset of "
                         f"{object_set.name}")
    if len(frames) == 0:
        raise ValueError(f"dataset {frames.root} has no {frames.split!r} frames: generate more scenes (the val split "
                         "takes every n-th scene, val_ratio in its manifest) or choose another split")
    if class_ids is not None:
        have = sorted(int(c.class_id) for c in object_set.classes)
        if sorted(int(c) for c in class_ids) != have:
            raise ValueError(f"the network was trained on class ids {sorted(class_ids)}, but objects="
                             f"{object_set.name} has {have}: pass the objects= (and objects_dir=) it was trained on")


def _fusion_grids_fn(fparams):
    """Jitted (state, slots (N,), origins (N, 3), pitches (N,), T_world_cam) -> (no-entry, target) grids, each
    (N, D, D, D)."""
    from mf import fusion

    def one(state, slot, origin, pitch, T):
        g = fusion.target_grids_in_frame(fparams, state, slot, origin, pitch, T)
        return g.no_entry, g.target

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None)))


def _single_view_fn(fparams, bg_size: float, with_bg: bool):
    """Jitted single-view occupancy of one frame in one XLA call: empty map (background grid centred on the median
    of the valid instance centres, one object grid per valid row) -> fuse the frame -> (no-entry, target) grids
    in the rows' voxel frames, each (N, D, D, D). Same steps as ``new_map`` + ``fuse`` + ``grids`` (which
    dispatch ~20 small device ops and host checks per frame).

    Arguments: depth (H, W), instance_label (H, W) int, K (3, 3), T_cam2world (4, 4), slots (N,) int32 (rows past
    the real instances: slot = max_objects, dropped by the scatters), centers_world (N, 3), pitches (N,), valid
    (N,) bool, origins_cam (N, 3).
    """
    from mf import fusion

    Kmax = fparams.max_objects
    bg_pitch = bg_size / fparams.bg_dim

    def f(depth, label, K, T, slots, centers, pitches, valid, origins):
        c = jnp.nanmedian(jnp.where(valid[:, None], centers, jnp.nan), axis=0)
        state = fusion.init_state(fparams, c - bg_pitch * (fparams.bg_dim - 1) / 2, bg_pitch)
        state = fusion._start_slots(fparams, state, slots, jnp.zeros_like(slots), centers, pitches)
        lab = label.astype(jnp.int32) - 1
        if not with_bg:
            lab = jnp.where(lab < 0, fusion.IGNORE, lab)
        state = fusion._fuse_frame_impl(fparams, state, depth.astype(jnp.float32), lab, K, T)

        def one(slot, origin, pitch):
            g = fusion.target_grids_in_frame(fparams, state, slot, origin, pitch, T)
            return g.no_entry, g.target

        return jax.vmap(one)(jnp.minimum(slots, Kmax - 1), origins, pitches)

    return jax.jit(f)


class OccupancyBuilder:
    """No-entry grids of instances in the network's camera-frame voxel frames, built with ``mf.fusion``.

    Slots of the fusion map are ``instance_id - 1`` (instance ids of generated frames are 1..N). The map's
    object grids are centred on each object's first observation (median of its points); the background grid
    (``bg_dim``^3, ``bg_size`` m) is centred on the objects.
    """

    def __init__(self, grid_size: int, max_objects: int = 16, bg_dim: int = 64, bg_size: float = 1.2,
                 ray_samples: int = 64):
        from mf import fusion

        self.fusion = fusion
        self.params = fusion.FusionParams(dim=grid_size, max_objects=max_objects, bg_dim=bg_dim,
                                          ray_samples=ray_samples)
        self.bg_size = bg_size
        self._grids = _fusion_grids_fn(self.params)
        self._single = {b: _single_view_fn(self.params, bg_size, b) for b in (False, True)}

    def single_view_grids(self, frame: dict[str, np.ndarray], instance_ids: np.ndarray, centers_world: np.ndarray,
                          pitches: np.ndarray, origins_cam: np.ndarray, with_bg: bool):
        """Single-view (no-entry, target) (N, D, D, D) uint8 of instances of one frame in one jitted call (the
        result of ``new_map`` with these centres + ``fuse`` + ``grids``). ids (N,) 1..max_objects, centres (N, 3)
        world m (grid centres), pitches (N,) m, origins_cam (N, 3) camera-frame voxel-0 centres."""
        n = len(instance_ids)
        ids = np.asarray(instance_ids)
        if n == 0 or ids.max() > self.params.max_objects or ids.min() < 1 or len(np.unique(ids)) != n:
            raise ValueError(f"instance ids must be distinct in 1..{self.params.max_objects}, got {ids}")
        c = np.asarray(centers_world, np.float32)
        if not np.all(np.isfinite(c)):
            raise ValueError("single_view_grids: centres contain NaN or inf values")
        pad = min(self.params.max_objects, -(-n // 8) * 8) - n  # few compiles, as in grids()
        slots = np.concatenate([ids - 1, np.full(pad, self.params.max_objects)]).astype(np.int32)
        args = (np.concatenate([c, np.zeros((pad, 3), np.float32)]),
                np.concatenate([np.asarray(pitches, np.float32), np.ones(pad, np.float32)]),
                np.arange(n + pad) < n,
                np.concatenate([np.asarray(origins_cam, np.float32), np.zeros((pad, 3), np.float32)]))
        g = self._single[bool(with_bg)](frame["depth"], frame["instance_label"].astype(np.int32),
                                        np.asarray(frame["intrinsic_matrix"], np.float32),
                                        np.asarray(frame["T_cam2world"], np.float32), slots, *args)
        return tuple((np.asarray(x[:n]) > 0.5).astype(np.uint8) for x in g)

    def new_map(self, centers_world: dict[int, np.ndarray], pitches: dict[int, float]):
        """Empty map with one object grid per instance id (centres (3,) world m, pitches m)."""
        if not centers_world:
            raise ValueError("OccupancyBuilder.new_map: no instances")
        if max(centers_world) > self.params.max_objects:
            raise ValueError(f"instance id {max(centers_world)} exceeds max_objects={self.params.max_objects}")
        c = np.median(np.stack(list(centers_world.values())), axis=0)
        bg_pitch = self.bg_size / self.params.bg_dim
        state = self.fusion.init_state(self.params, c - bg_pitch * (self.params.bg_dim - 1) / 2, bg_pitch)
        ids = list(centers_world)
        return self.fusion.add_objects(self.params, state, np.asarray(ids) - 1, np.zeros(len(ids), np.int32),
                                       np.stack([centers_world[i] for i in ids]), [pitches[i] for i in ids])

    def fuse(self, state, frame: dict[str, np.ndarray], with_bg: bool):
        lab = frame["instance_label"].astype(np.int32) - 1  # instance k -> slot k - 1, background -> -1
        if not with_bg:
            lab = np.where(lab < 0, self.fusion.IGNORE, lab)
        return self.fusion.fuse_frame(self.params, state, frame["depth"], lab, frame["intrinsic_matrix"],
                                      frame["T_cam2world"])

    def grids(self, state, instance_ids: np.ndarray, origins_cam: np.ndarray, pitches: np.ndarray,
              T_cam2world: np.ndarray) -> np.ndarray:
        """(N,) ids, (N, 3) camera-frame voxel-0 centres, (N,) pitches -> (no-entry, target) (N, D, D, D) uint8."""
        n = len(instance_ids)
        # pad to a multiple of 8 (few compiles; the work grows with the padded size, padded rows are dropped)
        pad = min(self.params.max_objects, -(-n // 8) * 8) - n
        slots = np.concatenate([np.asarray(instance_ids) - 1, np.zeros(pad, int)]).astype(np.int32)
        o = np.concatenate([origins_cam, np.zeros((pad, 3))]).astype(np.float32)
        p = np.concatenate([pitches, np.ones(pad)]).astype(np.float32)
        g = self._grids(state, jnp.asarray(slots), jnp.asarray(o), jnp.asarray(p),
                        jnp.asarray(T_cam2world, jnp.float32))
        return tuple((np.asarray(x[:n]) > 0.5).astype(np.uint8) for x in g)


def build_instance_arrays(frames, model_cfg: pn.PoseNetConfig, sample_cfg, diagonals: np.ndarray,
                          levels: tuple[str, ...] = ("single_bg",), max_frames: int = 0, seed: int = 0,
                          progress: bool = True, max_objects: int = 16, with_target: bool = False,
                          workers: int = 1, stats: dict | None = None, single_view: str = "jit") -> dict[str, np.ndarray]:
    """All eligible instances of a ``mf.data.FrameDataset`` as stacked numpy arrays (host memory).

    Keys: rgb (N, S, S, 3) uint8, pix (N, P, 2) int32, points (N, P, 3) float32, class_index (N,) int32, origin
    (N, 3), pitch (N,) float32, T_cam_obj (N, 4, 4) float32, visibility (N,), n_pixels (N,), scene (N,), frame
    (N,), instance_id (N,), class_id (N,), bbox (N, 4), T_cam2world (N, 4, 4), and ``grid_<level>`` (N, D, D, D)
    uint8 for every occupancy level (and ``target_<level>``, the target's own fused occupancy, with ``with_target``,
    for ICC). Instances below ``sample_cfg.min_visible_pixels`` are skipped; classes outside
    the network's set raise ValueError. ``max_frames`` > 0 limits the frames (first scenes first). ``workers``
    threads build scenes concurrently (host sampling overlaps the fusion on the device); the rows and their order
    do not depend on it (each frame's sampling seed is ``[seed, scene, frame]``). ``stats``: a dict that receives
    the time per stage summed over threads (read_s, sample_s, occupancy_s), wall_s, frames and workers.
    ``single_view``: "jit" builds each frame's single-view grids in one jitted call
    (:meth:`OccupancyBuilder.single_view_grids`), "steps" with the separate map / fuse / grid calls (same grids
    up to float rounding at the 0.5 threshold).
    """
    import concurrent.futures as cf

    from mf import data as mdata

    for lv in levels:
        if lv not in OCCUPANCY_LEVELS:
            raise ValueError(f"unknown occupancy level {lv!r}; expected one of {OCCUPANCY_LEVELS}")
    if sample_cfg.crop_size != model_cfg.image_size:
        raise ValueError(f"sample crop_size {sample_cfg.crop_size} != network image_size {model_cfg.image_size}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if single_view not in ("jit", "steps"):
        raise ValueError(f"single_view must be 'jit' or 'steps', got {single_view!r}")
    D = model_cfg.grid_size
    n = len(frames) if max_frames <= 0 else min(max_frames, len(frames))
    if n == 0:
        raise ValueError(f"no frames in {frames.root} (split {frames.split!r})")
    by_scene: dict[int, list[int]] = {}
    for i in range(n):
        by_scene.setdefault(frames.scene_id(i), []).append(i)
    occ = OccupancyBuilder(D, max_objects=max_objects) if any(lv != "none" for lv in levels) else None

    def scene_rows(scene: int, fids: list[int]) -> tuple[list[dict], dict[str, float]]:
        rows: list[dict] = []
        t = {"read": time.perf_counter()}
        frame_data = [frames[i] for i in fids]
        t["sample"] = time.perf_counter()
        samples_per_frame = []
        for fi, fr in zip(fids, frame_data):
            rng = np.random.default_rng([seed, scene, fi])
            out = []
            for iid in mdata.eligible_instances(fr, sample_cfg):
                try:
                    s = mdata.instance_sample(fr, iid, sample_cfg, rng)
                except ValueError:
                    continue  # fewer points than required after the crop: skipped, counted by the caller
                out.append(s)
            samples_per_frame.append(out)
        # grid frames: centred on the median of the instance's points, pitch = class diagonal / D
        for out in samples_per_frame:
            for s in out:
                ci = int(model_cfg.class_index([int(s["class_id"])])[0])
                pitch = float(diagonals[ci]) / D
                s["class_index"] = np.int32(ci)
                s["pitch"] = np.float32(pitch)
                s["origin"] = (np.median(s["points"], 0) - pitch * (D - 1) / 2).astype(np.float32)
        t["occupancy"] = time.perf_counter()
        fused_states = {}
        if any(lv.startswith("fused") for lv in levels):
            centers, pitches = {}, {}
            for fr, out in zip(frame_data, samples_per_frame):  # first observation of each object
                T = fr["T_cam2world"]
                for s in out:
                    iid = int(s["instance_id"])
                    if iid not in centers:
                        centers[iid] = T[:3, :3] @ np.median(s["points"], 0) + T[:3, 3]
                        pitches[iid] = float(s["pitch"])
            if centers:
                for lv in levels:
                    if lv.startswith("fused"):
                        st = occ.new_map(centers, pitches)
                        for fr in frame_data:
                            st = occ.fuse(st, fr, with_bg=lv.endswith("bg"))
                        fused_states[lv] = st
        for fi, fr, out in zip(fids, frame_data, samples_per_frame):
            if not out:
                continue
            ids = np.asarray([int(s["instance_id"]) for s in out])
            origins = np.stack([s["origin"] for s in out])
            pitches_a = np.asarray([s["pitch"] for s in out], np.float32)
            T = fr["T_cam2world"]
            grids, targets = {}, {}
            for lv in levels:
                if lv == "none":
                    grids[lv] = np.zeros((len(out), D, D, D), np.uint8)
                    targets[lv] = grids[lv]
                elif lv.startswith("single") and single_view == "jit":
                    cw = np.stack([T[:3, :3] @ np.median(s["points"], 0) + T[:3, 3] for s in out])
                    grids[lv], targets[lv] = occ.single_view_grids(fr, ids, cw, pitches_a, origins,
                                                                   lv.endswith("bg"))
                elif lv.startswith("single"):
                    c = {int(s["instance_id"]): T[:3, :3] @ np.median(s["points"], 0) + T[:3, 3] for s in out}
                    st = occ.new_map(c, {int(s["instance_id"]): float(s["pitch"]) for s in out})
                    st = occ.fuse(st, fr, with_bg=lv.endswith("bg"))
                    grids[lv], targets[lv] = occ.grids(st, ids, origins, pitches_a, T)
                else:
                    grids[lv], targets[lv] = occ.grids(fused_states[lv], ids, origins, pitches_a, T)
            for j, s in enumerate(out):
                row = {
                    "rgb": s["rgb"], "pix": s["pix"], "points": s["points"], "class_index": s["class_index"],
                    "origin": s["origin"], "pitch": s["pitch"], "T_cam_obj": s["T_cad2cam"].astype(np.float32),
                    "visibility": s["visibility"], "n_pixels": s["n_pixels"], "scene": np.int32(scene),
                    "frame": np.int32(fi), "instance_id": s["instance_id"], "class_id": s["class_id"],
                    "bbox": s["bbox"], "T_cam2world": T.astype(np.float32),
                }
                for lv in levels:
                    row[f"grid_{lv}"] = grids[lv][j]
                    if with_target:
                        row[f"target_{lv}"] = targets[lv][j]
                rows.append(row)
        t["end"] = time.perf_counter()
        k = list(t)
        return rows, {a: t[b] - t[a] for a, b in zip(k[:-1], k[1:])}

    try:
        from tqdm import tqdm
        bar = tqdm(total=n, desc=f"samples {frames.split}", disable=not progress)
    except ImportError:  # pragma: no cover
        bar = None
    rows: list[dict] = []
    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(workers, thread_name_prefix="mf-cache") as pool:
        futures = [pool.submit(scene_rows, scene, fids) for scene, fids in by_scene.items()]
        for fut, fids in zip(futures, by_scene.values()):  # in scene order
            r, st = fut.result()
            rows.extend(r)
            if stats is not None:
                for key, v in st.items():
                    stats[f"{key}_s"] = stats.get(f"{key}_s", 0.0) + v
            if bar is not None:
                bar.update(len(fids))
    if bar is not None:
        bar.close()
    if stats is not None:
        stats["wall_s"] = time.perf_counter() - t0
        stats["frames"], stats["workers"] = n, workers
    if not rows:
        raise ValueError(f"no instance of {frames.root} (split {frames.split!r}) passes the sample filters "
                         f"(min_visible_pixels={sample_cfg.min_visible_pixels})")
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def batch_from_arrays(arrays: dict[str, np.ndarray], idx, level: str = "single_bg") -> pn.PoseBatch:
    """PoseBatch (numpy leaves) of rows ``idx`` of :func:`build_instance_arrays` output, with grids of ``level``."""
    key = f"grid_{level}"
    if key not in arrays:
        raise ValueError(f"occupancy level {level!r} was not built; available: "
                         f"{[k[5:] for k in arrays if k.startswith('grid_')]}")
    idx = idx if isinstance(idx, slice) else np.asarray(idx)
    return pn.PoseBatch(rgb=arrays["rgb"][idx], pix=arrays["pix"][idx], points=arrays["points"][idx],
                        class_index=arrays["class_index"][idx], origin=arrays["origin"][idx],
                        pitch=arrays["pitch"][idx], grid=arrays[key][idx], T_cam_obj=arrays["T_cam_obj"][idx])


def save_arrays(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Cache instance arrays (uncompressed npz, atomic) with ``meta`` to detect stale caches."""
    sio.atomic_save_npz(path, compress=False, _meta=np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8),
                        **arrays)


def load_arrays(path: str | os.PathLike, meta: dict) -> dict[str, np.ndarray] | None:
    """Cached arrays if ``path`` exists and was built with the same ``meta``, else None."""
    path = pathlib.Path(path)
    if not path.exists():
        return None
    with np.load(path) as z:
        if bytes(z["_meta"]).decode() != json.dumps(meta, sort_keys=True):
            return None
        return {k: z[k] for k in z.files if k != "_meta"}


def instance_batch(samples, model_cfg: pn.PoseNetConfig, diagonals: np.ndarray, min_points: int = 50,
                   grids: np.ndarray | None = None, pad_to: int | None = None) -> tuple[pn.PoseBatch, dict]:
    """Network input for instance samples of ``mf.data.instance_sample`` (e.g. all objects of one frame).

    Returns (PoseBatch with numpy leaves, extra) where extra holds ``origin``/``pitch`` (the voxel frames, for the
    occupancy grids), ``n`` (real instances) and ``index`` (row -> sample, padded rows repeat sample 0).
    ``grids``: (N, D, D, D) no-entry grids in those frames (None: zeros). ``pad_to``: pad the batch to this size
    (fixed shapes, one compile). Raises ValueError for a class outside the network's set, an instance with fewer
    than ``min_points`` visible points, or NaN points.
    """
    if len(samples) == 0:
        raise ValueError("instance_batch: no samples")
    D = model_cfg.grid_size
    for s in samples:
        if int(s["n_pixels"]) < min_points:
            raise ValueError(f"instance {int(s['instance_id'])} has {int(s['n_pixels'])} visible points with depth, "
                             f"fewer than the required {min_points}")
        if not np.all(np.isfinite(s["points"])):
            raise ValueError(f"instance {int(s['instance_id'])} has NaN/inf points")
    ci = model_cfg.class_index([int(s["class_id"]) for s in samples])
    pitch = (np.asarray(diagonals)[ci] / D).astype(np.float32)
    origin = (np.stack([np.median(s["points"], 0) for s in samples]) - pitch[:, None] * (D - 1) / 2).astype(np.float32)
    n = len(samples)
    B = n if pad_to is None else pad_to
    if B < n:
        raise ValueError(f"pad_to={pad_to} < {n} instances")
    idx = np.concatenate([np.arange(n), np.zeros(B - n, int)])
    if grids is None:
        grids = np.zeros((n, D, D, D), np.uint8)
    if grids.shape != (n, D, D, D):
        raise ValueError(f"grids must be ({n}, {D}, {D}, {D}), got {grids.shape}")
    batch = pn.PoseBatch(
        rgb=np.stack([s["rgb"] for s in samples])[idx], pix=np.stack([s["pix"] for s in samples])[idx],
        points=np.stack([s["points"] for s in samples])[idx].astype(np.float32), class_index=ci[idx],
        origin=origin[idx], pitch=pitch[idx], grid=grids[idx],
        T_cam_obj=np.stack([s["T_cad2cam"] for s in samples])[idx].astype(np.float32))
    return batch, {"origin": origin, "pitch": pitch, "n": n, "index": idx}
