"""Multi-view cluttered dataset (MoreFusion synthetic layout): piles from ``sim.piles``, camera trajectories,
RGB / depth / instance + class labels / poses / visibility per frame.

    python -m experiments.gen_dataset out=DIR scenes=INT frames=INT objects=primitives|ycb \
        objects_dir=PATH objects_per_pile=MIN,MAX seed=INT workers=INT   (see configs/gen_dataset.yaml)

Output folder::

    manifest.json        meta (the config, minus out/workers/progress) + one item per FINISHED frame
                         "{scene:08d}/{frame:08d}": {split, class_ids, visible_pixels, visibility}
    splits.json          {"train": [scene ids], "val": [scene ids]} (last ``val_ratio`` of the scene ids are val)
    piles.npz            the settled piles: n_objects (S,), class_ids / quat / pos (S, MAX) zero padded,
                         T_world_obj (S, MAX, 4, 4), stable (S,), inside (S, MAX)
    {scene:08d}/{frame:08d}.npz   one frame, keys and dtypes in ``mf.data.FRAME_SCHEMA``

Every file is written atomically and listed in the manifest only after it is complete; re-running the same
command resumes (frames in the manifest are skipped, others are re-rendered; piles.npz is reused). Scenes
are rendered by ``workers`` processes (spawned; each builds one ``sim.render.ObjectSceneRenderer`` =
one model + GL context reused for all its scenes).

Several processes (``distributed.*``, :mod:`sim.distributed`; one per GPU / host, sharing the folder): process p
of P renders the scenes s with s % P == p and records its frames in ``manifest.p{p}.json`` (merged on read; process
0 writes the merged ``manifest.json`` at the end); with the runtime, process 0 settles ``piles.npz`` and the others
wait for it. The frames equal those of a one-process run; a resumed job skips what any process finished.

Visibility = visible pixels / pixels of the object rendered alone from the same camera (per frame).
"""

from __future__ import annotations

import dataclasses
import io
import multiprocessing as mp
import pathlib
import time
import zipfile
from typing import Any, Callable

import numpy as np

from sim import distributed
from sim import io as sio

# RNG stream tags (np.random.default_rng([seed, scene, TAG])), disjoint from sim.piles' [seed, pile(, retry)]
_TAG_N_OBJECTS = 1 << 20
_TAG_CAMERA = (1 << 20) + 1
# config keys that do not change the content of the output (excluded from the manifest meta)
_NON_CONTENT_KEYS = ("out", "workers", "progress", "manifest_flush_s", "pile_threads", "scene_range", "distributed")


# ------------------------------------------------------------------------------------------------ planning


def check_config(cfg: dict) -> None:
    """Raise ValueError naming the bad setting."""
    if int(cfg["scenes"]) < 1:
        raise ValueError(f"scenes must be >= 1, got {cfg['scenes']}")
    if int(cfg["frames"]) < 1 and not cfg["top_down"]:
        raise ValueError(f"frames must be >= 1 (zero frames requested), got {cfg['frames']}")
    if int(cfg["frames"]) < 0:
        raise ValueError(f"frames must be >= 0, got {cfg['frames']}")
    opp = cfg["objects_per_pile"]
    if len(opp) != 2 or not (1 <= int(opp[0]) <= int(opp[1])):
        raise ValueError(f"objects_per_pile must be MIN,MAX with 1 <= MIN <= MAX, got {opp}")
    if not 0.0 <= float(cfg["val_ratio"]) < 1.0:
        raise ValueError(f"val_ratio must be in [0, 1), got {cfg['val_ratio']}")
    if int(cfg["workers"]) < 1:
        raise ValueError(f"workers must be >= 1, got {cfg['workers']}")
    if not 0 <= int(cfg["compress_level"]) <= 9:
        raise ValueError(f"compress_level must be in 0..9, got {cfg['compress_level']}")
    if cfg["pile_backend"] not in ("auto", "mujoco", "mjx"):
        raise ValueError(f"pile_backend must be auto, mujoco or mjx, got {cfg['pile_backend']!r}")
    sr = cfg.get("scene_range")
    if sr is not None and (len(sr) != 2 or not (0 <= int(sr[0]) < int(sr[1]) <= int(cfg["scenes"]))):
        raise ValueError(f"scene_range must be null or START,STOP with 0 <= START < STOP <= scenes "
                         f"({cfg['scenes']}), got {sr}")
    el = cfg["elevation_deg"]
    if len(el) != 2 or not (0.0 <= el[0] <= el[1] <= 90.0):
        raise ValueError(f"elevation_deg must be LO,HI with 0 <= LO <= HI <= 90, got {el}")


def split_scenes(n_scenes: int, val_ratio: float) -> dict[str, list[int]]:
    """Train/val split by scene id: the last round(n * val_ratio) ids are val (at least 1 of each when n >= 2
    and val_ratio > 0)."""
    n_val = int(round(n_scenes * val_ratio))
    if val_ratio > 0 and n_scenes >= 2:
        n_val = min(max(n_val, 1), n_scenes - 1)
    n_train = n_scenes - n_val
    return {"train": list(range(n_train)), "val": list(range(n_train, n_scenes))}


def objects_per_scene(seed: int, n_scenes: int, lo: int, hi: int) -> np.ndarray:
    """(S,) int: number of objects of each scene, uniform in [lo, hi], from its own RNG stream."""
    return np.array([np.random.default_rng([seed, s, _TAG_N_OBJECTS]).integers(lo, hi + 1) for s in range(n_scenes)])


def _pose_matrices(quat: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """quat (..., 4) wxyz, pos (..., 3) -> T (..., 4, 4)."""
    import mujoco

    shape = quat.shape[:-1]
    q = quat.reshape(-1, 4).astype(np.float64)
    T = np.tile(np.eye(4), (len(q), 1, 1))
    for i, qi in enumerate(q):
        if np.linalg.norm(qi) > 0:
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, qi / np.linalg.norm(qi))
            T[i, :3, :3] = R.reshape(3, 3)
    T[:, :3, 3] = pos.reshape(-1, 3)
    return T.reshape(*shape, 4, 4)


def make_piles(cfg: dict, object_set, progress: bool = True) -> dict[str, np.ndarray]:
    """Settle all piles of the job with ``sim.piles`` (grouped by object count). Returns the piles.npz arrays."""
    from sim import backends, piles

    S = int(cfg["scenes"])
    lo, hi = (int(v) for v in cfg["objects_per_pile"])
    n_obj = objects_per_scene(int(cfg["seed"]), S, lo, hi)
    out = {
        "n_objects": n_obj.astype(np.int32),
        "class_ids": np.zeros((S, hi), np.int32),
        "quat": np.zeros((S, hi, 4), np.float32),
        "pos": np.zeros((S, hi, 3), np.float32),
        "stable": np.zeros(S, bool),
        "inside": np.zeros((S, hi), bool),
    }
    nthread = int(cfg["pile_threads"]) or None
    impl = backends.resolve(cfg["pile_backend"], gpu_faster=piles.GPU_FASTER).impl
    for N in sorted(set(n_obj.tolist())):
        rows = np.nonzero(n_obj == N)[0]
        params = dataclasses.replace(piles.PileParams(), objects_per_pile=int(N), collision=cfg["pile_collision"])
        specs = [piles.sample_pile_specs(object_set, 1, int(cfg["seed"]), params, start=int(r)) for r in rows]
        spec = piles.PileSpec(
            int(cfg["seed"]),
            np.concatenate([s.index for s in specs]),
            np.concatenate([s.class_ids for s in specs]),
            np.concatenate([s.quat for s in specs]),
            np.concatenate([s.pos for s in specs]),
            np.concatenate([s.layer_z for s in specs]),
        )
        t0 = time.perf_counter()
        res = piles.PileGenerator(object_set, params).run(spec, backend=impl, render=False, nthread=nthread)
        if progress:
            print(f"piles: {len(rows)} piles of {N} objects settled in {time.perf_counter() - t0:.1f} s", flush=True)
        out["class_ids"][rows, :N] = res.class_ids
        out["quat"][rows, :N] = res.quat
        out["pos"][rows, :N] = res.pos
        out["stable"][rows] = res.stable
        out["inside"][rows, :N] = res.inside
    out["T_world_obj"] = _pose_matrices(out["quat"], out["pos"]).astype(np.float64)
    return out


def pile_bbox(object_set, class_ids: np.ndarray, T_world_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World AABB (min (3,), max (3,)) of the pile objects' surface points; class_ids (N,), T_world_obj (N, 4, 4)."""
    T_world_obj = np.asarray(T_world_obj)
    if len(class_ids) == 0 or T_world_obj.shape != (len(class_ids), 4, 4):
        raise ValueError(f"need class_ids (N>=1,) and T_world_obj (N, 4, 4), got {len(class_ids)} and {T_world_obj.shape}")
    pts = []
    for c, T in zip(class_ids, T_world_obj):
        p = np.asarray(object_set.by_id(int(c)).surface_points, np.float64)
        pts.append(p @ T[:3, :3].T + T[:3, 3])
    pts = np.concatenate(pts, 0)
    return pts.min(0), pts.max(0)


def scene_cameras(cfg: dict, object_set, scene_id: int, class_ids, T_world_obj) -> np.ndarray:
    """(F, 4, 4) T_world_cam of a scene: the random trajectory (+ the top-down camera if ``top_down``)."""
    from sim import cameras

    bmin, bmax = pile_bbox(object_set, class_ids, T_world_obj)
    rng = np.random.default_rng([int(cfg["seed"]), int(scene_id), _TAG_CAMERA])
    Ts = []
    if int(cfg["frames"]) > 0:
        Ts.append(
            cameras.random_trajectory(
                rng, bmin, bmax, n_frames=int(cfg["frames"]), distance=float(cfg["distance"]),
                elevation_range_deg=tuple(cfg["elevation_deg"]), n_keyframes=int(cfg["n_keyframes"]),
                max_azimuth_step_deg=float(cfg["max_azimuth_step_deg"]),
            )
        )
    if cfg["top_down"]:
        c = np.array([0.5 * (bmin[0] + bmax[0]), 0.5 * (bmin[1] + bmax[1]), 0.0])
        Ts.append(cameras.top_down_camera(c, float(cfg["distance"]))[None])
    return np.concatenate(Ts, 0)


# ------------------------------------------------------------------------------------------------ writing


def npz_bytes(arrays: dict[str, np.ndarray], compress_level: int = 1) -> bytes:
    """The bytes of an ``.npz`` (readable by ``np.load``) with a chosen zlib level (0 = stored).

    ``np.savez_compressed`` has no level; level 1 is ~3x faster than its default at ~1.4x the size."""
    buf = io.BytesIO()
    comp = zipfile.ZIP_DEFLATED if compress_level > 0 else zipfile.ZIP_STORED
    kw = {"compresslevel": compress_level} if compress_level > 0 else {}
    with zipfile.ZipFile(buf, "w", compression=comp, **kw) as zf:
        for k, v in arrays.items():
            arr = io.BytesIO()
            np.lib.format.write_array(arr, np.asanyarray(v), allow_pickle=False)
            info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))  # fixed: byte-identical reruns
            zf.writestr(info, arr.getvalue(), compress_type=comp, compresslevel=kw.get("compresslevel"))
    return buf.getvalue()


def frame_key(scene_id: int, frame_id: int) -> str:
    return f"{scene_id:08d}/{frame_id:08d}"


# ------------------------------------------------------------------------------------------------ workers


@dataclasses.dataclass
class _WorkerState:
    cfg: dict
    object_set: Any
    renderer: Any  # sim.render.ObjectSceneRenderer


_STATE: _WorkerState | None = None  # per-process renderer cache (built once by _init_worker)


def _init_worker(cfg: dict) -> None:
    global _STATE
    from sim import objects, render

    oset = objects.load_object_set(cfg["objects"], cfg["objects_dir"])
    r = render.ObjectSceneRenderer(oset, int(cfg["width"]), int(cfg["height"]), znear=float(cfg["znear"]),
                                   zfar=float(cfg["zfar"]), shadows=bool(cfg["shadows"]))
    _STATE = _WorkerState(cfg, oset, r)


def _close_worker() -> None:
    global _STATE
    if _STATE is not None:
        _STATE.renderer.close()
        _STATE = None


def render_scene(job: dict, write_bytes: Callable[[str, bytes], None] = sio.atomic_write_bytes
                 ) -> tuple[list[tuple[str, dict]], dict[str, float]]:
    """Render and write the frames ``job["frames"]`` of one scene.

    Returns ([(key, manifest info)] of the written frames, seconds spent {"render", "encode", "write"}).

    job: scene (int), split (str), class_ids (N,), T_world_obj (N,4,4), frames (list of int), root (str).
    Raises ValueError (with the scene id) when a frame fails its checks.
    """
    from sim import cameras

    st = _STATE
    if st is None:
        raise RuntimeError("render_scene called before _init_worker")
    cfg = st.cfg
    K = cameras.intrinsics_from_fovy(float(cfg["fovy_deg"]), int(cfg["width"]), int(cfg["height"]))
    st.renderer.set_objects(job["class_ids"], job["T_world_obj"])
    Ts = scene_cameras(cfg, st.object_set, job["scene"], job["class_ids"], job["T_world_obj"])
    root = pathlib.Path(job["root"])
    done = []
    secs = {"render": 0.0, "encode": 0.0, "write": 0.0}
    for f in job["frames"]:
        t0 = time.perf_counter()
        try:
            fr = st.renderer.render_frame(K, Ts[f], visibility=bool(cfg["visibility"]))
        except ValueError as e:
            raise ValueError(f"scene {job['scene']} frame {f}: {e}") from e
        key = frame_key(job["scene"], f)
        t1 = time.perf_counter()
        payload = npz_bytes(fr, int(cfg["compress_level"]))
        t2 = time.perf_counter()
        write_bytes(str(root / f"{key}.npz"), payload)
        secs["render"] += t1 - t0
        secs["encode"] += t2 - t1
        secs["write"] += time.perf_counter() - t2
        counts = np.bincount(fr["instance_label"].ravel(), minlength=len(fr["instance_ids"]) + 1)[1:]
        done.append((key, {
            "split": job["split"],
            "class_ids": fr["class_ids"].tolist(),
            "visible_pixels": counts.tolist(),
            "visibility": [None if np.isnan(v) else round(float(v), 4) for v in fr["visibility"]],
        }))
    return done, secs


def _render_scene_worker(job: dict):
    return render_scene(job)


# ------------------------------------------------------------------------------------------------ main


def generate(cfg: dict, write_bytes: Callable[[str, bytes], None] | None = None) -> dict:
    """Run (or resume) the job of config ``cfg`` (a plain dict of configs/gen_dataset.yaml). Returns a summary.

    ``write_bytes(path, data)`` writes one frame file atomically (default ``sim.io.atomic_write_bytes``;
    injectable to test failures; only used with workers=1).
    """
    from sim import objects

    check_config(cfg)
    dist = distributed.DistSettings.from_config(cfg.get("distributed"))
    topo = distributed.initialize(dist)
    progress = bool(cfg["progress"])
    t_start = time.perf_counter()
    oset = objects.load_object_set(cfg["objects"], cfg["objects_dir"])
    root = pathlib.Path(cfg["out"])
    meta = {k: v for k, v in cfg.items() if k not in _NON_CONTENT_KEYS}
    meta["object_set_ids"] = list(oset.ids)
    meta["format"] = "morefusion-frames-v1"
    shard = sio.ShardedOutput(root, meta, path_keys=("objects_dir",), part=topo.part)
    splits = split_scenes(int(cfg["scenes"]), float(cfg["val_ratio"]))
    split_of = {s: name for name, ids in splits.items() for s in ids}
    sio.atomic_write_json(root / "splits.json", splits)

    t0 = time.perf_counter()
    piles_path = root / "piles.npz"
    if not piles_path.exists() and (topo.process_id == 0 or not topo.runtime):  # (without the runtime: each the same)
        sio.atomic_save_npz(piles_path, compress=True, **make_piles(cfg, oset, progress=progress))
    distributed.barrier("gen_dataset:piles", topo, dist.timeout_s)
    with np.load(piles_path) as z:
        pile = {k: z[k] for k in z.files}
    t_piles = time.perf_counter() - t0

    n_frames = int(cfg["frames"]) + int(bool(cfg["top_down"]))
    done = shard.done
    jobs = []
    sr = cfg.get("scene_range")
    scene_ids = range(int(cfg["scenes"])) if sr is None else range(int(sr[0]), int(sr[1]))
    scene_ids = [s for s in scene_ids if s % topo.num_processes == topo.process_id]
    for s in scene_ids:
        todo = [f for f in range(n_frames) if frame_key(s, f) not in done]
        if todo:
            N = int(pile["n_objects"][s])
            jobs.append({"scene": s, "split": split_of[s], "class_ids": pile["class_ids"][s, :N],
                         "T_world_obj": pile["T_world_obj"][s, :N], "frames": todo, "root": str(root)})
    total = sum(len(j["frames"]) for j in jobs)
    skipped = len(scene_ids) * n_frames - total

    pending: dict[str, dict] = {}
    last_flush = time.perf_counter()
    worker_s = {"render": 0.0, "encode": 0.0, "write": 0.0}

    def record(result):
        nonlocal last_flush
        items, secs = result
        for k in worker_s:
            worker_s[k] += secs[k]
        pending.update(items)
        if time.perf_counter() - last_flush >= float(cfg["manifest_flush_s"]):
            shard.add_many(pending)
            pending.clear()
            last_flush = time.perf_counter()

    bar = sio.progress(total=total, desc="frames", unit="frame", disable=not progress or total == 0)
    t1 = time.perf_counter()
    workers = int(cfg["workers"])
    try:
        if workers == 1:
            _init_worker(cfg)
            try:
                for job in jobs:
                    wb = write_bytes or sio.atomic_write_bytes
                    # write frame by frame so a failure mid-scene still records the finished frames
                    for f in job["frames"]:
                        res = render_scene({**job, "frames": [f]}, write_bytes=wb)
                        record(res)
                        bar.update(len(res[0]))
            finally:
                _close_worker()
        else:
            if write_bytes is not None:
                raise ValueError("write_bytes can only be injected with workers=1")
            ctx = mp.get_context("spawn")
            with sio.sigint_ignored_in_children():  # Ctrl-C: the parent reports it, leaving the block terminates them
                pool = ctx.Pool(workers, initializer=_init_worker, initargs=(cfg,))
            with pool:
                for res in pool.imap_unordered(_render_scene_worker, jobs, chunksize=1):
                    record(res)
                    bar.update(len(res[0]))
    finally:
        bar.close()
        if pending:
            shard.add_many(pending)
    t_render = time.perf_counter() - t1
    if topo.runtime and topo.num_processes > 1:
        distributed.barrier("gen_dataset:frames_written", topo, dist.timeout_s)
        if topo.process_id == 0:
            shard.merge()
        distributed.barrier("gen_dataset:merged", topo, dist.timeout_s)
        shard.refresh()
    summary = {
        "frames_written": total,
        "frames_skipped": skipped,
        "frames_total": len(shard.done),
        "piles_s": round(t_piles, 3),
        "render_s": round(t_render, 3),
        "total_s": round(time.perf_counter() - t_start, 3),
        "frames_per_s": round(total / t_render, 3) if t_render > 0 and total else None,
        "workers": workers,
        # per-frame seconds inside the workers (summed over workers / frames)
        "worker_render_s_per_frame": round(worker_s["render"] / total, 4) if total else None,
        "worker_encode_s_per_frame": round(worker_s["encode"] / total, 4) if total else None,
        "worker_write_s_per_frame": round(worker_s["write"] / total, 4) if total else None,
        "image": f"{cfg['width']}x{cfg['height']}",
        "scenes": int(cfg["scenes"]),
        "frames_per_scene": n_frames,
        "size_bytes": int(sum(p.stat().st_size for p in root.glob("*/*.npz"))),
    }
    if topo.num_processes > 1:
        summary.update(process_id=topo.process_id, num_processes=topo.num_processes)
    name = "generate_summary.json" if topo.process_id == 0 and (topo.runtime or topo.num_processes == 1) else \
        f"generate_summary.p{topo.process_id}.json"
    sio.atomic_write_json(root / name, summary)
    return summary


def main(argv=None) -> dict:
    """``python -m experiments.gen_dataset key=value ...`` (``argv``: a list raises instead of exiting)."""
    from experiments import harness

    return harness.main("gen_dataset", run, argv, resumable=True)


def run(config) -> dict:
    from experiments import harness

    cfg = config.to_dict()
    summary = generate(cfg)
    width = max(len(k) for k in summary)
    print(f"{'metric':<{width}} | value")
    for k, v in summary.items():
        print(f"{k:<{width}} | {harness.fmt(v)}")
    print(f"summary written to {pathlib.Path(cfg['out'])}/generate_summary*.json")
    return summary


if __name__ == "__main__":
    main()
