"""Look at a generated dataset: PNG contact sheet (RGB | depth | instances) of chosen frames, a GLB of one scene
(object meshes at their poses, camera frustums, back-projected depth of one frame) and an optional loader
benchmark (table + JSON).

    python -m experiments.show_dataset dataset=DIR frames=0,1,2 scene=0 [bench_batches=20]

Writes ``<out>/contact_sheet.png``, ``<out>/scene_{scene:08d}.glb`` and ``<out>/loader_bench.json``.
"""

from __future__ import annotations

import json
import pathlib
import time

import cv2
import numpy as np
import trimesh

from mf import data
from sim import io as sio


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W) metres (NaN) -> (H, W, 3) uint8 turbo colour map, black where NaN."""
    valid = ~np.isnan(depth)
    if not valid.any():
        return np.zeros(depth.shape + (3,), np.uint8)
    lo = float(np.nanmin(depth)) if lo is None else lo
    hi = float(np.nanmax(depth)) if hi is None else hi
    x = np.clip((np.nan_to_num(depth, nan=lo) - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    img[~valid] = 0
    return img


def label_colors(n: int) -> np.ndarray:
    """(n + 1, 3) uint8 distinct colours, index 0 (background) black."""
    rng = np.random.default_rng(12345)
    c = rng.integers(40, 256, size=(n + 1, 3)).astype(np.uint8)
    c[0] = 0
    return c


def instance_overlay(rgb: np.ndarray, label: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """RGB blended with instance colours and outlined instance boundaries."""
    cols = label_colors(int(label.max(initial=0)))
    over = cols[label]
    out = np.where(label[..., None] > 0, (alpha * over + (1 - alpha) * rgb).astype(np.uint8), rgb)
    edge = (cv2.morphologyEx(label.astype(np.float32), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0)
    out[edge] = 255
    return out


def contact_sheet(frames: list[dict], names: list[str], tile_w: int = 320) -> np.ndarray:
    """One row per frame: RGB | depth (turbo, shared range) | instance overlay, with the frame name."""
    if not frames:
        raise ValueError("no frames to show")
    rows = []
    for fr, name in zip(frames, names):
        H, W = fr["depth"].shape
        th = int(round(tile_w * H / W))
        obj = fr["depth"][fr["instance_label"] > 0]
        lo, hi = (float(obj.min()) - 0.05, float(obj.max()) + 0.05) if obj.size else (None, None)
        tiles = [fr["rgb"], colorize_depth(fr["depth"], lo, hi), instance_overlay(fr["rgb"], fr["instance_label"])]
        tiles = [cv2.resize(t, (tile_w, th), interpolation=cv2.INTER_AREA) for t in tiles]
        row = np.concatenate(tiles, 1)
        vis = ", ".join(f"{c}:{v:.2f}" for c, v in zip(fr["class_ids"], fr["visibility"]))
        cv2.putText(row, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(row, f"class:vis {vis}"[:110], (4, th - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    return np.concatenate(rows, 0)


def frustum_path(K: np.ndarray, T_cam2world: np.ndarray, width: int, height: int, depth: float) -> np.ndarray:
    """Line segments (16, 2, 3), world frame, of a camera frustum of ``depth`` m (apex + image rectangle)."""
    from sim import cameras

    c = cameras.frustum_corners(K, width, height, depth)
    c_w = c @ T_cam2world[:3, :3].T + T_cam2world[:3, 3]
    o = T_cam2world[:3, 3]
    segs = [(o, p) for p in c_w] + [(c_w[i], c_w[(i + 1) % 4]) for i in range(4)]
    # small "up" triangle marks the top edge of the image
    top = 0.5 * (c_w[0] + c_w[1])
    up = -T_cam2world[:3, 1] * depth * 0.15
    segs += [(c_w[0] * 0.7 + c_w[1] * 0.3, top + up), (top + up, c_w[0] * 0.3 + c_w[1] * 0.7)]
    return np.asarray(segs)


def display_mesh(cls) -> trimesh.Trimesh:
    """A fresh trimesh of a class's visual mesh for export: its texture when it has one, else its rgba."""
    vm = cls.visual_mesh
    mesh = trimesh.Trimesh(np.asarray(vm.vertices).copy(), np.asarray(vm.faces).copy(), process=False)
    vis = vm.visual
    if isinstance(vis, trimesh.visual.TextureVisuals) and getattr(vis, "uv", None) is not None and len(vis.uv) == len(vm.vertices):
        mesh.visual = trimesh.visual.TextureVisuals(uv=np.asarray(vis.uv).copy(), material=vis.material)
    else:  # some meshes carry malformed colour visuals: use the class colour
        mesh.visual.face_colors = (np.asarray(cls.rgba) * 255).astype(np.uint8)
    return mesh


def scene_glb(root: pathlib.Path, scene_id: int, object_set, frustum_depth: float = 0.08, cloud_points: int = 20000,
              rng: np.random.Generator | None = None) -> trimesh.Scene:
    """trimesh Scene of one dataset scene: meshes at ``piles.npz`` world poses, frustums of its frames,
    and the back-projected depth of its first frame (coloured by RGB)."""
    piles = np.load(root / "piles.npz")
    if not 0 <= scene_id < len(piles["n_objects"]):
        raise ValueError(f"scene {scene_id} not in the dataset ({len(piles['n_objects'])} scenes)")
    N = int(piles["n_objects"][scene_id])
    sc = trimesh.Scene()
    for j in range(N):
        cls = object_set.by_id(int(piles["class_ids"][scene_id, j]))
        mesh = display_mesh(cls)
        sc.add_geometry(mesh, node_name=f"obj_{j}_{cls.name}", geom_name=f"obj_{j}_{cls.name}",
                        transform=piles["T_world_obj"][scene_id, j])
    floor = trimesh.creation.box((0.6, 0.6, 0.002), transform=trimesh.transformations.translation_matrix([0, 0, -0.001]))
    floor.visual.face_colors = [140, 140, 130, 255]
    sc.add_geometry(floor, node_name="floor")
    frames = sorted((root / f"{scene_id:08d}").glob("*.npz"))
    if not frames:
        raise ValueError(f"scene {scene_id} has no frames in {root}")
    segs = []
    for p in frames:
        fr = data.read_frame(p, keys=("intrinsic_matrix", "T_cam2world", "depth"))
        H, W = fr["depth"].shape
        segs.append(frustum_path(fr["intrinsic_matrix"], fr["T_cam2world"], W, H, frustum_depth))
    path = trimesh.load_path(np.concatenate(segs, 0))
    path.colors = np.tile([[255, 40, 40, 255]], (len(path.entities), 1))
    sc.add_geometry(path, node_name="cameras")
    if cloud_points > 0:
        rng = rng or np.random.default_rng(0)
        fr = data.read_frame(frames[0])
        from sim.render import depth_to_points

        P = depth_to_points(fr["depth"], fr["intrinsic_matrix"])
        ok = ~np.isnan(fr["depth"])
        pts, cols = P[ok], fr["rgb"][ok]
        pick = rng.choice(len(pts), size=min(cloud_points, len(pts)), replace=False)
        T = fr["T_cam2world"]
        pw = pts[pick] @ T[:3, :3].T + T[:3, 3]
        sc.add_geometry(trimesh.PointCloud(pw, colors=np.c_[cols[pick], np.full(len(pick), 255)]), node_name="cloud_frame0")
    return sc


def bench_loader(root: pathlib.Path, cfg: dict) -> list[dict]:
    """Consumer wait time per batch of :class:`mf.data.Loader` over the instance dataset, per thread count."""
    frames = data.FrameDataset(root, "all")
    scfg = data.SampleConfig(crop_size=int(cfg["crop_size"]), n_points=int(cfg["n_points"]),
                             min_visible_pixels=int(cfg["min_visible_pixels"]))
    bs, nb = int(cfg["bench_batch_size"]), int(cfg["bench_batches"])
    rows = []
    for nt, mode in [(nt, mode) for mode in ("uniform", "grouped") for nt in cfg["bench_threads"]]:
        if mode == "uniform":
            inst = data.InstanceDataset(frames, scfg)
            loader = data.Loader(len(inst), inst.get, bs, epochs=None, num_threads=int(nt), prefetch=4)
        else:  # frames decoded once for all their instances (LRU cache + frame-grouped shuffling)
            inst = data.InstanceDataset(frames, scfg, cache_frames=32)
            loader = data.Loader(len(inst), inst.get, bs, epochs=None, num_threads=int(nt), prefetch=4,
                                 order=lambda e, inst=inst: inst.grouped_order(np.random.default_rng([0, e]), 8))
        waits = []
        t0 = time.perf_counter()
        it = iter(loader)
        t = time.perf_counter()
        for b in range(nb):
            next(it)
            waits.append(time.perf_counter() - t)
            time.sleep(float(cfg["bench_step_s"]))  # the training step
            t = time.perf_counter()
        total = time.perf_counter() - t0
        it.close()
        loader.close()
        w = np.array(waits[1:]) if nb > 1 else np.array(waits)
        rows.append({"order": mode, "threads": int(nt), "batch_size": bs, "batches": nb, "first_batch_s": round(waits[0], 4),
                     "mean_wait_s": round(float(w.mean()), 4), "max_wait_s": round(float(w.max()), 4),
                     "samples_per_s": round(nb * bs / total, 1), "step_s": float(cfg["bench_step_s"])})
    return rows


def main(argv=None) -> dict:
    """``python -m experiments.show_dataset key=value ...`` (``argv``: a list raises instead of exiting)."""
    from experiments import harness

    return harness.main("show_dataset", run, argv)


def run(config) -> dict:
    from experiments import harness
    from sim import objects

    cfg = config.to_dict()
    root = pathlib.Path(cfg["dataset"])
    fds = data.FrameDataset(root, "all")
    out = pathlib.Path(cfg["out"]) if cfg["out"] else root / "show"
    out.mkdir(parents=True, exist_ok=True)
    bad = [i for i in cfg["frames"] if not 0 <= i < len(fds)]
    if bad:
        raise ValueError(f"frames {bad} out of range: the dataset has {len(fds)} frames")
    frames = [fds[i] for i in cfg["frames"]]
    sheet = contact_sheet(frames, [fds.keys[i] for i in cfg["frames"]], int(cfg["sheet_width"]))
    ok, png = cv2.imencode(".png", sheet[..., ::-1])
    sio.atomic_write_bytes(out / "contact_sheet.png", png.tobytes())
    meta = fds.meta
    oset = objects.load_object_set(meta["objects"], meta.get("objects_dir"))
    sc = scene_glb(root, int(cfg["scene"]), oset, float(cfg["frustum_depth"]), int(cfg["cloud_points"]))
    glb = out / f"scene_{int(cfg['scene']):08d}.glb"
    sio.atomic_write_bytes(glb, sc.export(file_type="glb"))
    result = {"contact_sheet": str(out / "contact_sheet.png"), "glb": str(glb), "frames": len(fds)}
    if int(cfg["bench_batches"]) > 0:
        rows = bench_loader(root, cfg)
        print(harness.table(rows))
        sio.atomic_write_json(out / "loader_bench.json", rows)
        result["loader_bench"] = rows
    print(json.dumps({k: v for k, v in result.items() if k != "loader_bench"}, indent=2))
    return result


if __name__ == "__main__":
    main()
