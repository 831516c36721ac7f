"""The MoreFusion pipeline: frames -> fused object-level map -> pose-network poses -> refined poses.

One public entry per stage, and :func:`run` chaining them for the views of one scene:

* :func:`object_tables`: per-class model tables (ICP model points, ICC object points + signed distances, bbox
  diagonals) of an object set, built once.
* :func:`fuse_views`: the object-level map of a scene (``mf.fusion``: masks tracked by IoU against masks rendered
  from the map) plus the fused depth points and visibilities of every detection.
* :func:`predict_poses`: pose-network poses of a ``PoseBatch`` (padded to fixed batches, one compile).
* :func:`refine`: ``none`` / ``icp`` (``mf.icp``: model surface points to the object's observed points) / ``icc``
  (``mf.icc``: the objects of a group -- a scene, a frame -- refined jointly on their fused grids) / ``icc+icp``
  (ICP from the ICC result).
* :func:`run`: fuse the views, take initial poses from the network (crops of the last view with grids of the fused
  map) or from a caller's function (e.g. perturbed ground truth), refine; returns a :class:`PipelineResult`.

Frames are dicts of ``experiments.gen_dataset`` (``mf.data.read_frame``): depth (H, W) m NaN missing,
instance_label (H, W) (0 background), class_label, intrinsic_matrix, T_cam2world, instance_ids, class_ids,
Ts_cad2cam, visibility. Poses are 4 x 4 ``T_frame_cad`` (model frame -> the frame of the inputs, m).
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mf import fusion, icc, icp
from mf import geometry as geo

METHODS = ("none", "icp", "icc", "icc+icp")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Static settings of every stage (hashable)."""

    fusion: fusion.FusionParams = fusion.FusionParams()
    icc: icc.ICCParams = icc.ICCParams()
    methods: tuple[str, ...] = METHODS
    bg_extent: float = 1.0  # m, side of the background grid of fuse_views
    obs_pixel_stride: int = 2  # pixel stride of the fused depth points kept per detection (ICP targets)
    icc_points: int = 1000  # object points (solid + surface) per class
    icc_max_inside: int | None = None  # with icc_max_surface: fixed-size ICC problems, groups refined in batches
    icc_max_surface: int | None = None
    icc_pad: int = 4  # objects of an ICC group padded to a multiple of this (fewer compiles)
    icc_groups_per_batch: int = 16  # groups per refine_batch call (fixed-size problems only)
    icp_model_points: int = 1000
    icp_scene_points: int = 2000
    icp_voxel: float | None = 0.005  # m, downsampling of the observed points (None: none)
    icp_iters: int = 50
    icp_max_corr_dist: float = 0.02  # m
    icp_batch: int = 16  # objects per ICP call (padded: one compile)
    predict_batch: int = 16  # pose-network batch (padded)

    def __post_init__(self):
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"methods must be a non-empty subset of {METHODS}, got {list(self.methods)}")
        if self.icc.dim != self.fusion.dim:
            raise ValueError(f"icc.dim {self.icc.dim} != fusion.dim {self.fusion.dim}: ICC reads the fused grids")
        for k in ("obs_pixel_stride", "icc_points", "icc_pad", "icc_groups_per_batch", "icp_model_points",
                  "icp_scene_points", "icp_batch", "predict_batch"):
            if getattr(self, k) < 1:
                raise ValueError(f"PipelineConfig.{k} must be >= 1, got {getattr(self, k)}")
        if (self.icc_max_inside is None) != (self.icc_max_surface is None):
            raise ValueError("PipelineConfig: set both icc_max_inside and icc_max_surface, or neither")


@dataclasses.dataclass(frozen=True)
class ObjectTables:
    """Per-class tables, row k = ``class_ids[k]``."""

    class_ids: tuple[int, ...]
    symmetric: np.ndarray  # (K,) bool
    diagonals: np.ndarray  # (K,) m, bbox diagonals (grid pitch = diagonal / dim)
    icp_points: np.ndarray  # (K, M, 3) model surface points (object frame, m), padded
    icp_mask: np.ndarray  # (K, M) bool
    icc_points: np.ndarray  # (K, P, 3) solid + surface points
    icc_sdf: np.ndarray  # (K, P) m, < 0 inside
    icc_mask: np.ndarray  # (K, P) bool
    surface_points: tuple[np.ndarray, ...]  # full surface point sets (for metrics and drawings)

    def index(self, class_ids) -> np.ndarray:
        """Class ids -> table rows; ValueError naming ids outside the tables."""
        row = {c: k for k, c in enumerate(self.class_ids)}
        missing = sorted({int(c) for c in class_ids} - set(row))
        if missing:
            raise ValueError(f"class id(s) {missing} not in the object tables (classes {list(self.class_ids)})")
        return np.asarray([row[int(c)] for c in class_ids], np.int32)

    @property
    def diagonal_of(self) -> dict[int, float]:
        return {c: float(d) for c, d in zip(self.class_ids, self.diagonals)}


def object_tables(classes, cfg: PipelineConfig, seed: int = 0) -> ObjectTables:
    """Tables of ``classes`` (an object set or a sequence of its classes: class_id, symmetric, bbox_diagonal,
    surface_points, solid_points). ``seed`` fixes the point subsampling."""
    classes = list(getattr(classes, "classes", classes))
    if not classes:
        raise ValueError("object_tables: no classes")
    mp = [icp.prepare_points(c.surface_points, cfg.icp_model_points, voxel_size=None, seed=seed) for c in classes]
    sd = [icc.object_points_sdf(c.solid_points, c.surface_points, cfg.icc_points, seed=seed) for c in classes]
    return ObjectTables(
        class_ids=tuple(int(c.class_id) for c in classes), symmetric=np.asarray([bool(c.symmetric) for c in classes]),
        diagonals=np.asarray([float(c.bbox_diagonal) for c in classes], np.float32),
        icp_points=np.stack([m[0] for m in mp]), icp_mask=np.stack([m[1] for m in mp]),
        icc_points=np.stack([s[0] for s in sd]), icc_sdf=np.stack([s[1] for s in sd]),
        icc_mask=np.stack([s[2] for s in sd]),
        surface_points=tuple(np.asarray(c.surface_points, np.float32) for c in classes))


def _seed_of(key: jax.Array) -> int:
    """A non-negative int seed for host-side (numpy) sampling drawn from ``key``."""
    return int(jax.random.randint(key, (), 0, 2**31 - 1))


# ------------------------------------------------------------------------------------------------ fusion


@dataclasses.dataclass(frozen=True)
class FusedMap:
    state: fusion.FusionState
    slot_of: dict[int, int]  # detection (instance label) id -> map slot (one detection per slot)
    points: dict[int, np.ndarray]  # detection id -> its observed depth points, world frame (M, 3) m
    visibility: dict[int, list[float]]  # detection id -> visibility in each fused view
    n_frames: int


def fuse_views(cfg: PipelineConfig, frames: list[dict], diagonals: dict[int, float]) -> FusedMap:
    """Fuse the views into an object-level map (background grid centred on the cameras' look-at region).
    diagonals: class id -> bbox diagonal (m). Each detection is assigned the slot it matched most often; a slot
    claimed by several detections keeps the one with most votes."""
    if not frames:
        raise ValueError("fuse_views: no frames")
    fp = cfg.fusion
    look = [f["T_cam2world"][:3, 3] + f["T_cam2world"][:3, 2] * float(np.nanmedian(f["depth"])) for f in frames]
    bg_pitch = cfg.bg_extent / fp.bg_dim
    state = fusion.init_state(fp, np.mean(look, axis=0) - bg_pitch * (fp.bg_dim - 1) / 2, bg_pitch)
    votes: dict[int, collections.Counter] = collections.defaultdict(collections.Counter)
    obs_pts: dict[int, list] = collections.defaultdict(list)
    vis: dict[int, list] = collections.defaultdict(list)
    s = cfg.obs_pixel_stride
    for f in frames:
        K, T = f["intrinsic_matrix"], f["T_cam2world"]
        state, slot_label, assign = fusion.associate(fp, state, f["depth"], f["instance_label"], f["class_label"], K,
                                                     T, diagonals)
        state = fusion.fuse_frame(fp, state, f["depth"], slot_label, K, T)
        for gid, k in assign.items():
            votes[gid][k] += 1
        pc = np.asarray(geo.depth_to_points(jnp.asarray(f["depth"]), jnp.asarray(K)))
        lab = f["instance_label"][::s, ::s]
        pw = pc[::s, ::s] @ T[:3, :3].T + T[:3, 3]
        for gid in np.unique(lab[lab > 0]):
            m = (lab == gid) & np.all(np.isfinite(pw), -1)
            obs_pts[int(gid)].append(pw[m])
        for gid, v in zip(f["instance_ids"], f["visibility"]):
            vis[int(gid)].append(float(v))
    by_slot: dict[int, tuple[int, int]] = {}
    for gid, c in votes.items():
        k, n = c.most_common(1)[0]
        if k not in by_slot or n > by_slot[k][1]:
            by_slot[k] = (gid, n)
    slot_of = {gid: k for k, (gid, _) in by_slot.items()}
    points = {gid: np.concatenate(v) if v else np.zeros((0, 3)) for gid, v in obs_pts.items()}
    return FusedMap(state=state, slot_of=slot_of, points=points, visibility=dict(vis), n_frames=len(frames))


# ------------------------------------------------------------------------------------------------ pose network


def _padded_chunks(n: int, B: int):
    for s in range(0, n, B):
        idx = np.arange(s, min(s + B, n))
        yield idx, np.concatenate([idx, np.full(B - len(idx), idx[0])])


def predict_poses(model_cfg, params, batch, batch_size: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Most-confident-point poses of every row of ``batch`` (a ``PoseBatch`` with numpy leaves, any size), run in
    padded batches of ``batch_size`` -> (T_cam_obj (N, 4, 4), confidence (N,))."""
    from mf import train

    n = int(batch.rgb.shape[0])
    T = np.zeros((n, 4, 4), np.float32)
    conf = np.zeros((n,), np.float32)
    for idx, pidx in _padded_chunks(n, batch_size):
        b = jax.tree_util.tree_map(lambda x: jnp.asarray(x[pidx]), batch)
        t, c = train.predict(model_cfg, params, b)
        T[idx], conf[idx] = np.asarray(t)[: len(idx)], np.asarray(c)[: len(idx)]
    return T, conf


# ------------------------------------------------------------------------------------------------ refinement


@dataclasses.dataclass(frozen=True)
class RefineInputs:
    """N objects in one frame of reference F (world, or a camera)."""

    class_index: np.ndarray  # (N,) rows of the ObjectTables
    T_init: np.ndarray  # (N, 4, 4) T_F_cad
    points: list[np.ndarray]  # N observed point sets (M_i, 3) in F (ICP targets)
    target: np.ndarray | None = None  # (N, D, D, D) fused occupancy of the object itself (ICC)
    no_entry: np.ndarray | None = None  # (N, D, D, D) other objects + free space (+ background)
    origin: np.ndarray | None = None  # (N, 3) voxel-0 centres of the grids in F
    pitch: np.ndarray | None = None  # (N,) m
    group: np.ndarray | None = None  # (N,) int: ICC refines each group's objects jointly (None: one group)


@dataclasses.dataclass(frozen=True)
class RefineResult:
    poses: dict[str, np.ndarray]  # method -> (N, 4, 4) T_F_cad
    icc: list[dict]  # per ICC group: group, loss_init, loss_final, iters
    timings_s: dict[str, float]  # icp_s, icc_s


def refine_icp(cfg: PipelineConfig, tables: ObjectTables, class_index, T_init: np.ndarray, points, key) -> np.ndarray:
    """ICP of every object (model surface points -> its observed points); objects with fewer than 3 observed
    points keep their pose. -> (N, 4, 4)."""
    seed = _seed_of(key)
    out = np.array(T_init, np.float64)
    prepared = [icp.prepare_points(p if len(p) else np.zeros((0, 3)), cfg.icp_scene_points,
                                   voxel_size=cfg.icp_voxel, seed=seed) for p in points]
    ok = np.flatnonzero([int(m.sum()) >= 3 for _, m in prepared])
    ci = np.asarray(class_index)
    for idx, pidx in _padded_chunks(len(ok), cfg.icp_batch):
        rows = ok[pidx]
        T, _ = icp.icp_batched(jnp.asarray(T_init[rows], jnp.float32), jnp.asarray(tables.icp_points[ci[rows]]),
                               jnp.asarray(tables.icp_mask[ci[rows]]),
                               jnp.asarray(np.stack([prepared[r][0] for r in rows])),
                               jnp.asarray(np.stack([prepared[r][1] for r in rows])), max_iters=cfg.icp_iters,
                               max_corr_dist=cfg.icp_max_corr_dist)
        out[ok[idx]] = np.asarray(T, np.float64)[: len(idx)]
    return out


def refine_icc(cfg: PipelineConfig, tables: ObjectTables, inp: RefineInputs) -> tuple[np.ndarray, list[dict]]:
    """Joint ICC refinement of each group's objects on their grids -> ((N, 4, 4), per-group info)."""
    if inp.target is None or inp.no_entry is None or inp.origin is None or inp.pitch is None:
        raise ValueError("ICC needs target / no-entry grids with their origins and pitches (RefineInputs)")
    n = len(inp.T_init)
    group = np.zeros(n, np.int64) if inp.group is None else np.asarray(inp.group)
    keys = np.unique(group)
    members = [np.flatnonzero(group == g) for g in keys]
    fixed = cfg.icc_max_inside is not None
    # one padded size: a multiple of icc_pad above the largest group (ICC cost grows with N^2)
    n_max = max(len(m) for m in members)
    n_pad = int(np.ceil(n_max / cfg.icc_pad) * cfg.icc_pad)
    ci = np.asarray(inp.class_index)
    probs, T0 = [], []
    for m in members:
        pad = np.concatenate([m, np.full(n_pad - len(m), m[0])])
        c = ci[pad]
        probs.append(icc.make_problem(
            tables.icc_points[c], tables.icc_sdf[c], tables.icc_mask[c], np.asarray(inp.target[pad], np.float32),
            np.asarray(inp.no_entry[pad], np.float32), inp.origin[pad], inp.pitch[pad],
            active=np.arange(n_pad) < len(m), max_inside=cfg.icc_max_inside, max_surface=cfg.icc_max_surface,
            fixed_size=fixed))
        T0.append(np.asarray(inp.T_init[pad], np.float32))
    out = np.array(inp.T_init, np.float64)
    info = []

    def record(k, res_T, l0, l1, it):
        out[members[k]] = np.asarray(res_T, np.float64)[: len(members[k])]
        info.append({"group": int(keys[k]), "loss_init": float(l0), "loss_final": float(l1), "iters": int(it)})

    if not fixed:  # problems of different sizes: one group at a time
        for k, (p, t) in enumerate(zip(probs, T0)):
            r = jax.block_until_ready(icc.refine(cfg.icc, p, t))
            record(k, r.T_world_cad, r.loss_init, r.loss_final, r.n_iters)
        return out, info
    S = min(cfg.icc_groups_per_batch, len(probs))  # fewer groups than a batch: no padded copies
    for s in range(0, len(probs), S):
        chunk = list(range(s, min(s + S, len(probs))))
        chunk_p = chunk + [chunk[0]] * (S - len(chunk))  # pad the last chunk: one compiled shape
        batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[probs[k] for k in chunk_p])
        r = jax.block_until_ready(icc.refine_batch(cfg.icc, batch, jnp.asarray(np.stack([T0[k] for k in chunk_p]))))
        for j, k in enumerate(chunk):
            record(k, r.T_world_cad[j], r.loss_init[j], r.loss_final[j], r.n_iters[j])
    return out, info


def refine(cfg: PipelineConfig, tables: ObjectTables, inp: RefineInputs, key: jax.Array,
           methods: tuple[str, ...] | None = None) -> RefineResult:
    """Refined poses for each of ``methods`` (default ``cfg.methods``; ``none`` is the initial pose)."""
    methods = tuple(cfg.methods if methods is None else methods)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown refinement method(s) {bad}; expected a subset of {METHODS}")
    n = len(inp.T_init)
    if inp.T_init.shape != (n, 4, 4) or len(inp.class_index) != n or len(inp.points) != n:
        raise ValueError(f"RefineInputs: T_init {inp.T_init.shape}, class_index {len(inp.class_index)} and points "
                         f"{len(inp.points)} must describe the same N objects")
    poses = {"none": np.asarray(inp.T_init, np.float64)}
    timings = {"icp_s": 0.0, "icc_s": 0.0}
    info: list[dict] = []
    k_icp, k_icc_icp = jax.random.split(key)
    if n == 0:
        return RefineResult({m: poses["none"] for m in methods}, info, timings)
    if "icp" in methods:
        t = time.perf_counter()
        poses["icp"] = refine_icp(cfg, tables, inp.class_index, inp.T_init, inp.points, k_icp)
        timings["icp_s"] += time.perf_counter() - t
    if "icc" in methods or "icc+icp" in methods:
        t = time.perf_counter()
        poses["icc"], info = refine_icc(cfg, tables, inp)
        timings["icc_s"] = time.perf_counter() - t
        if "icc+icp" in methods:
            t = time.perf_counter()
            poses["icc+icp"] = refine_icp(cfg, tables, inp.class_index, poses["icc"], inp.points, k_icc_icp)
            timings["icp_s"] += time.perf_counter() - t
    return RefineResult({m: poses[m] for m in methods}, info, timings)


# ------------------------------------------------------------------------------------------------ whole pipeline


@dataclasses.dataclass(frozen=True)
class PoseNet:
    """A trained pose network for :func:`run`: its config, parameters and sampling settings."""

    model_cfg: object  # mf.posenet.PoseNetConfig
    params: object
    n_points: int = 128
    min_visible_pixels: int = 50


@dataclasses.dataclass(frozen=True)
class PipelineResult:
    """Objects of the reference (last) view that are in the map, in instance-id order; poses in the world frame."""

    instance_ids: np.ndarray  # (N,)
    class_ids: np.ndarray  # (N,)
    slots: np.ndarray  # (N,) map slots
    visibility: np.ndarray  # (N,) mean visibility over the fused views
    poses: dict[str, np.ndarray]  # method -> (N, 4, 4) T_world_cad
    confidence: np.ndarray | None  # (N,) network confidence (None without a network)
    icc: list[dict]
    timings_s: dict[str, float]  # fuse_s, init_s, icp_s, icc_s
    n_frames: int  # views fused
    fused: FusedMap


def _network_poses(cfg: PipelineConfig, tables: ObjectTables, net: PoseNet, fmap: FusedMap, frame: dict,
                   gids: list[int], key) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """World poses of the detections ``gids`` of ``frame`` from the network (crops of the frame, no-entry grids of
    the fused map in the network's camera-frame voxel frames); detections too small for a crop are dropped."""
    from mf import data as mdata
    from mf import instances

    scfg = mdata.SampleConfig(crop_size=net.model_cfg.image_size, n_points=net.n_points,
                              min_visible_pixels=net.min_visible_pixels)
    rng = np.random.default_rng(_seed_of(key))
    eligible = set(mdata.eligible_instances(frame, scfg))
    samples, kept = [], []
    for g in gids:
        if g not in eligible:
            continue
        try:
            samples.append(mdata.instance_sample(frame, g, scfg, rng))
            kept.append(g)
        except ValueError:
            continue  # fewer points than required after the crop
    if not samples:
        return np.zeros((0, 4, 4)), np.zeros((0,)), []
    net_diag = np.asarray([tables.diagonal_of[c] for c in net.model_cfg.class_ids], np.float32)
    _, extra = instances.instance_batch(samples, net.model_cfg, net_diag, min_points=1)
    D = net.model_cfg.grid_size
    if D != cfg.fusion.dim:
        raise ValueError(f"network grid_size {D} != fusion dim {cfg.fusion.dim}")
    T_wc = np.asarray(frame["T_cam2world"], np.float32)
    grids = np.stack([np.asarray(fusion.target_grids_in_frame(cfg.fusion, fmap.state, fmap.slot_of[g], o, p, T_wc)
                                 .no_entry) for g, o, p in zip(kept, extra["origin"], extra["pitch"])])
    batch, _ = instances.instance_batch(samples, net.model_cfg, net_diag, min_points=1,
                                        grids=(grids > 0.5).astype(np.uint8))
    T_cam, conf = predict_poses(net.model_cfg, net.params, batch, cfg.predict_batch)
    return np.einsum("ij,njk->nik", T_wc.astype(np.float64), T_cam.astype(np.float64)), conf, kept


def run(frames: list[dict], tables: ObjectTables, cfg: PipelineConfig, key: jax.Array, *,
        net: PoseNet | None = None,
        init_poses: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> PipelineResult:
    """The pipeline on the views of one scene (all of ``frames`` are fused; the last is the reference view).

    Initial poses: ``net`` (pose network on the reference view) or ``init_poses(instance_ids (N,), class_ids (N,))
    -> T_world_cad (N, 4, 4)`` (e.g. perturbed ground truth); exactly one of them.
    """
    if (net is None) == (init_poses is None):
        raise ValueError("pipeline.run: give exactly one of net (pose network) or init_poses (a function)")
    k_net, k_ref = jax.random.split(key)
    t = time.perf_counter()
    fmap = fuse_views(cfg, frames, tables.diagonal_of)
    jax.block_until_ready(fmap.state)
    timings = {"fuse_s": time.perf_counter() - t}
    f0 = frames[-1]
    cls_of = {int(g): int(c) for g, c in zip(f0["instance_ids"], f0["class_ids"])}
    gids = sorted(g for g in fmap.slot_of if g in cls_of)
    t = time.perf_counter()
    conf = None
    if net is not None:
        T_init, conf, gids = _network_poses(cfg, tables, net, fmap, f0, gids, k_net)
    else:
        T_init = np.asarray(init_poses(np.asarray(gids, np.int64), np.asarray([cls_of[g] for g in gids], np.int64)),
                            np.float64) if gids else np.zeros((0, 4, 4))
        if T_init.shape != (len(gids), 4, 4):
            raise ValueError(f"init_poses returned shape {T_init.shape}, expected ({len(gids)}, 4, 4)")
    timings["init_s"] = time.perf_counter() - t
    slots = np.asarray([fmap.slot_of[g] for g in gids], np.int64)
    cids = np.asarray([cls_of[g] for g in gids], np.int64)
    inp = RefineInputs(class_index=tables.index(cids), T_init=T_init,
                       points=[fmap.points.get(g, np.zeros((0, 3))) for g in gids])
    if gids and any(m in cfg.methods for m in ("icc", "icc+icp")):
        grids = [fusion.target_grids(cfg.fusion, fmap.state, int(k)) for k in slots]
        inp = dataclasses.replace(
            inp, target=np.stack([np.asarray(g.target) for g in grids]),
            no_entry=np.stack([np.asarray(g.no_entry) for g in grids]),
            origin=np.stack([np.asarray(g.origin) for g in grids]),
            pitch=np.asarray([float(g.pitch) for g in grids], np.float32))
    res = refine(cfg, tables, inp, k_ref)
    vis = np.asarray([float(np.nanmean(v)) if np.any(np.isfinite(v := fmap.visibility.get(g, [0.0]))) else 0.0
                      for g in gids])
    return PipelineResult(instance_ids=np.asarray(gids, np.int64), class_ids=cids, slots=slots, visibility=vis,
                          poses=res.poses, confidence=conf, icc=res.icc, timings_s={**timings, **res.timings_s},
                          n_frames=len(frames), fused=fmap)
