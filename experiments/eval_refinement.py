"""Pose refinement experiment (MoreFusion thesis Fig. 3.8): ``python -m experiments.eval_refinement key=value ...``
(configs/eval_refinement.yaml).

For every scene of a dataset written by ``experiments.gen_dataset``:

1. fuse its views (``frames``) into the object-level map (``mf.fusion``: ground-truth instance masks tracked by
   IoU against masks rendered from the map, camera poses from the dataset);
2. perturb the ground-truth world poses of the mapped objects with noise typical of a pose network
   (rotation about a random axis by |N(0, noise_rot_deg)|, translation N(0, noise_trans) per axis; seeded per
   scene);
3. refine with ``none`` / ``icp`` (``mf.icp``, model surface points to the object's fused depth points) /
   ``icc`` (``mf.icc`` on the fused grids, all objects of the scene jointly) / ``icc+icp`` (ICP from the ICC
   result);
4. ADD(-S) and ADD-S (``mf.metrics``) per object, binned by the object's mean visibility over the fused views.

Outputs in ``out``: ``manifest.json`` (per-scene object records; rerunning resumes, finished scenes are skipped),
``results.json`` (records + AUC per method x visibility bin), ``table.md`` (printed too) and, for the first
``n_png`` scenes, ``png/scene_XXXXXXXX.png``: the last view with the model points projected at the ground truth,
the perturbed (before) and each refined (after) pose.
"""

from __future__ import annotations

import collections
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import harness
from mf import data as mfdata
from mf import fusion, icc, icp, metrics
from mf import geometry as geo
from sim import io as sio

METHODS = ("none", "icp", "icc", "icc+icp")


# ------------------------------------------------------------------------------------------------ pieces


def scene_frames(ds: mfdata.FrameDataset, n_frames: int) -> dict[int, list[int]]:
    """{scene id: dataset indices of its first n_frames frames (frame order)}."""
    by_scene: dict[int, list[int]] = collections.defaultdict(list)
    for i, k in enumerate(ds.keys):
        by_scene[int(k.split("/")[0])].append(i)
    return {s: sorted(v, key=lambda i: ds.keys[i])[: max(n_frames, 1)] for s, v in sorted(by_scene.items())}


def perturb(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans: float) -> np.ndarray:
    """T (N, 4, 4) -> noisy copies: R' = R_noise R (about the object origin), t' = t + N(0, trans)."""
    out = T.copy()
    for i in range(len(T)):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        ang = np.radians(abs(rng.normal(0.0, rot_deg)))
        Rn = np.asarray(geo.axis_angle_to_mat(jnp.asarray(axis * ang, jnp.float32)), np.float64)
        out[i, :3, :3] = Rn @ T[i, :3, :3]
        out[i, :3, 3] = T[i, :3, 3] + rng.normal(0.0, trans, 3)
    return out


def fuse_scene(cfg, fp: fusion.FusionParams, frames: list[dict], diags: dict[int, float]):
    """Fuse the views; returns (state, {gt instance id: slot}, {gt id: world points (M, 3)}, {gt id: [visibility]})."""
    pts_all = [f["T_cam2world"][:3, 3] for f in frames]
    center = np.mean(pts_all, axis=0)
    # background grid centred below the cameras' mean position, on the look-at region
    look = []
    for f in frames:
        T = f["T_cam2world"]
        look.append(T[:3, 3] + T[:3, 2] * float(np.nanmedian(f["depth"])))
    c = np.mean(look, axis=0) if look else center
    bg_pitch = cfg.bg_extent / cfg.bg_dim
    state = fusion.init_state(fp, c - bg_pitch * (cfg.bg_dim - 1) / 2, bg_pitch)
    votes: dict[int, collections.Counter] = collections.defaultdict(collections.Counter)
    obs_pts: dict[int, list] = collections.defaultdict(list)
    vis: dict[int, list] = collections.defaultdict(list)
    for f in frames:
        K, T = f["intrinsic_matrix"], f["T_cam2world"]
        state, slot_label, assign = fusion.associate(fp, state, f["depth"], f["instance_label"], f["class_label"], K, T,
                                                     diags)
        state = fusion.fuse_frame(fp, state, f["depth"], slot_label, K, T)
        for gid, k in assign.items():
            votes[gid][k] += 1
        pc = np.asarray(geo.depth_to_points(jnp.asarray(f["depth"]), jnp.asarray(K)))
        s = cfg.icp_pixel_stride
        lab = f["instance_label"][::s, ::s]
        pw = pc[::s, ::s] @ T[:3, :3].T + T[:3, 3]
        for gid in np.unique(lab[lab > 0]):
            m = (lab == gid) & np.all(np.isfinite(pw), -1)
            obs_pts[int(gid)].append(pw[m])
        for gid, v in zip(f["instance_ids"], f["visibility"]):
            vis[int(gid)].append(float(v))
    slot_of = {gid: c.most_common(1)[0][0] for gid, c in votes.items()}
    # one GT instance per slot: keep the instance with most votes for a slot
    by_slot: dict[int, tuple[int, int]] = {}
    for gid, k in slot_of.items():
        n = votes[gid][k]
        if k not in by_slot or n > by_slot[k][1]:
            by_slot[k] = (gid, n)
    slot_of = {gid: k for k, (gid, _) in by_slot.items()}
    obs = {gid: np.concatenate(v) if v else np.zeros((0, 3)) for gid, v in obs_pts.items()}
    return state, slot_of, obs, vis


def build_icc_problem(cfg, fp, state, slots, objs, pad_to: int):
    pts, sdf, msk, tgt, ne, org, pit = [], [], [], [], [], [], []
    for k, oc in zip(slots, objs):
        p, s, m = icc.object_points_sdf(oc.solid_points, oc.surface_points, cfg.icc_points, seed=cfg.seed)
        g = fusion.target_grids(fp, state, int(k))
        pts.append(p), sdf.append(s), msk.append(m)
        tgt.append(np.asarray(g.target)), ne.append(np.asarray(g.no_entry))
        org.append(np.asarray(g.origin)), pit.append(float(g.pitch))
    n = len(slots)
    active = [True] * n + [False] * (pad_to - n)
    for lst in (pts, sdf, msk, tgt, ne, org):
        lst.extend([lst[0]] * (pad_to - n))
    pit.extend([pit[0]] * (pad_to - n))
    return icc.make_problem(np.stack(pts), np.stack(sdf), np.stack(msk), np.stack(tgt), np.stack(ne), np.stack(org),
                            np.array(pit), active)


def run_icp(cfg, T_init: np.ndarray, objs, obs: list[np.ndarray]) -> np.ndarray:
    models, mmasks, scenes, smasks, ok = [], [], [], [], []
    for oc, pts in zip(objs, obs):
        mp, mm = icp.prepare_points(oc.surface_points, cfg.icp_model_points, voxel_size=None, seed=cfg.seed)
        sp, sm = icp.prepare_points(pts if len(pts) else np.zeros((0, 3)), cfg.icp_scene_points,
                                    voxel_size=cfg.icp_voxel, seed=cfg.seed)
        models.append(mp), mmasks.append(mm), scenes.append(sp), smasks.append(sm)
        ok.append(int(sm.sum()) >= 3)
    ok = np.array(ok)
    out = T_init.copy()
    if not ok.any():
        return out
    idx = np.flatnonzero(ok)
    T, _ = icp.icp_batched(jnp.asarray(T_init[idx], jnp.float32), jnp.asarray(np.stack(models)[idx]),
                           jnp.asarray(np.stack(mmasks)[idx]), jnp.asarray(np.stack(scenes)[idx]),
                           jnp.asarray(np.stack(smasks)[idx]), max_iters=cfg.icp_iters,
                           max_corr_dist=cfg.icp_max_corr_dist)
    out[idx] = np.asarray(T, np.float64)
    return out


def errors(T_pred: np.ndarray, T_gt: np.ndarray, objs, n_points: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(ADD(-S) (N,), ADD-S (N,)) in metres with each class' surface points."""
    e1, e2 = [], []
    for Tp, Tg, oc in zip(T_pred, T_gt, objs):
        p, m = icp.pad_points(oc.surface_points, n_points, seed)
        Tp, Tg, p, m = (jnp.asarray(x, jnp.float32) if x.dtype != bool else jnp.asarray(x) for x in (Tp, Tg, p, m))
        e1.append(float(metrics.add_or_adds(Tp, Tg, p, bool(oc.symmetric), m)))
        e2.append(float(metrics.add_s(Tp, Tg, p, m)))
    return np.array(e1), np.array(e2)


def draw_png(path, frame: dict, poses: dict[str, np.ndarray], objs, max_points: int = 400) -> None:
    import cv2

    rgb = frame["rgb"]
    K = frame["intrinsic_matrix"]
    T_cw = np.linalg.inv(frame["T_cam2world"])
    panels = []
    colors = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
              (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]
    for name, Ts in poses.items():
        img = (0.5 * rgb).astype(np.uint8).copy()
        for i, (T, oc) in enumerate(zip(Ts, objs)):
            p = oc.surface_points[:: max(1, len(oc.surface_points) // max_points)]
            pc = p @ (T_cw @ T)[:3, :3].T + (T_cw @ T)[:3, 3]
            z = pc[:, 2]
            ok = z > 1e-3
            uv = (pc[ok, :2] / z[ok, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            for u, v in uv.astype(int):
                if 0 <= u < img.shape[1] and 0 <= v < img.shape[0]:
                    cv2.circle(img, (int(u), int(v)), 1, colors[i % len(colors)], -1)
        cv2.putText(img, name, (5, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(img)
    sheet = np.concatenate(panels, axis=1)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    sio.atomic_write_bytes(path, buf.tobytes())


# ------------------------------------------------------------------------------------------------ main


def evaluate_scene(cfg, fp, ip, ds, idxs, oset, diags, scene: int, png_path=None) -> dict:
    frames = [ds[i] for i in idxs]
    t0 = time.perf_counter()
    state, slot_of, obs, vis = fuse_scene(cfg, fp, frames, diags)
    t_fuse = time.perf_counter() - t0
    f0 = frames[-1]
    T_world_cam = f0["T_cam2world"]
    gt_of = {int(g): T_world_cam @ T for g, T in zip(f0["instance_ids"], f0["Ts_cad2cam"])}
    cls_of = {int(g): int(c) for g, c in zip(f0["instance_ids"], f0["class_ids"])}
    gids = sorted(g for g in slot_of if g in gt_of)
    if not gids:
        return {"objects": [], "fuse_s": t_fuse, "icc_s": 0.0}
    objs = [oset.by_id(cls_of[g]) for g in gids]
    slots = [slot_of[g] for g in gids]
    T_gt = np.stack([gt_of[g] for g in gids])
    rng = np.random.default_rng([cfg.seed, scene])
    T_init = perturb(T_gt, rng, cfg.noise_rot_deg, cfg.noise_trans)

    poses = {"none": T_init}
    obs_list = [obs.get(g, np.zeros((0, 3))) for g in gids]
    if "icp" in cfg.methods:
        poses["icp"] = run_icp(cfg, T_init, objs, obs_list)
    t_icc = 0.0
    if "icc" in cfg.methods or "icc+icp" in cfg.methods:
        n = len(gids)
        pad = int(np.ceil(n / cfg.icc_pad) * cfg.icc_pad)
        prob = build_icc_problem(cfg, fp, state, slots, objs, pad)
        T0 = np.concatenate([T_init, np.repeat(T_init[:1], pad - n, 0)]).astype(np.float32)
        t0 = time.perf_counter()
        res = icc.refine(ip, prob, T0)
        jax.block_until_ready(res)
        t_icc = time.perf_counter() - t0
        poses["icc"] = np.asarray(res.T_world_cad, np.float64)[:n]
        icc_info = {"loss_init": float(res.loss_init), "loss_final": float(res.loss_final),
                    "iters": int(res.n_iters)}
        if "icc+icp" in cfg.methods:
            poses["icc+icp"] = run_icp(cfg, poses["icc"], objs, obs_list)
    else:
        icc_info = {}
    records = []
    errs = {m: errors(poses[m], T_gt, objs, cfg.eval_points, cfg.seed) for m in poses}
    for i, g in enumerate(gids):
        v = vis.get(g, [0.0])
        rec = {"scene": scene, "instance_id": g, "class_id": cls_of[g], "slot": int(slots[i]),
               "visibility": float(np.nanmean(v)) if np.any(np.isfinite(v)) else 0.0}
        for m in poses:
            rec[f"add_or_adds/{m}"] = float(errs[m][0][i])
            rec[f"add_s/{m}"] = float(errs[m][1][i])
        records.append(rec)
    if png_path is not None:
        draw_png(png_path, f0, {"ground truth": T_gt, "before (noisy)": T_init,
                                **{f"after {m}": poses[m] for m in poses if m != "none"}}, objs)
    return {"objects": records, "fuse_s": t_fuse, "icc_s": t_icc, "icc": icc_info}


def summarize(records: list[dict], methods, bins) -> dict:
    """AUC (0..10 cm) of ADD(-S) and ADD-S per method, overall and per visibility bin."""
    vis = np.array([r["visibility"] for r in records])
    out = {"bins": bins, "n": len(records), "rows": []}
    edges = list(bins)
    groups = [("all", np.ones(len(records), bool))]
    for lo, hi in zip(edges[:-1], edges[1:]):
        groups.append((f"vis [{lo:.2f},{hi:.2f}{']' if hi == edges[-1] else ')'}",
                       (vis >= lo) & ((vis <= hi) if hi == edges[-1] else (vis < hi))))
    for name, sel in groups:
        row = {"group": name, "n": int(sel.sum())}
        for m in methods:
            for metric in ("add_or_adds", "add_s"):
                e = np.array([r[f"{metric}/{m}"] for r in records])[sel]
                row[f"{metric}/{m}"] = metrics.auc(e) if len(e) else float("nan")
                if metric == "add_or_adds":
                    row[f"mean_add_or_adds_cm/{m}"] = float(100 * np.mean(e)) if len(e) else float("nan")
        out["rows"].append(row)
    return out


def format_summary(summary: dict, methods) -> str:
    head = ["group", "n"] + [f"ADD(-S) AUC {m}" for m in methods] + [f"ADD-S AUC {m}" for m in methods]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in summary["rows"]:
        vals = [r["group"], str(r["n"])]
        vals += [f"{100 * r[f'add_or_adds/{m}']:.1f}" for m in methods]
        vals += [f"{100 * r[f'add_s/{m}']:.1f}" for m in methods]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    """``python -m experiments.eval_refinement key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("eval_refinement", run, argv, resumable=True)


def run(cfg) -> dict:
    from sim import objects

    bad = [m for m in cfg.methods if m not in METHODS]
    if bad or not cfg.methods:
        raise ValueError(f"methods must be a non-empty subset of {METHODS}, got {cfg.methods}")
    methods = [m for m in METHODS if m in cfg.methods]
    if "none" not in methods:
        methods = ["none"] + methods
    root = pathlib.Path(cfg.dataset)
    ds = mfdata.FrameDataset(root, cfg.split)
    if len(ds) == 0:
        raise ValueError(f"dataset {root} has no frames in split {cfg.split!r}")
    # the object set of the dataset (from its manifest) unless given
    set_name = cfg.objects if cfg.objects is not None else ds.meta.get("objects", "primitives")
    set_dir = cfg.objects_dir if cfg.objects is not None else ds.meta.get("objects_dir")
    oset = objects.load_object_set(set_name, set_dir)
    diags = {oc.class_id: float(oc.bbox_diagonal) for oc in oset}
    fp = fusion.FusionParams(dim=cfg.dim, max_objects=cfg.max_objects, bg_dim=cfg.bg_dim, free_space=cfg.free_space,
                             ray_samples=cfg.ray_samples, ray_stride=cfg.ray_stride, ray_window=cfg.ray_window,
                             render_stride=cfg.render_stride)
    ip = icc.ICCParams(dim=cfg.dim, n_iters=cfg.icc_iters, lr_quat=cfg.icc_lr_quat, lr_trans=cfg.icc_lr_trans)
    scenes = scene_frames(ds, cfg.frames)
    if cfg.scenes > 0:
        scenes = dict(list(scenes.items())[: cfg.scenes])
    out = pathlib.Path(cfg.out)
    meta = {k: v for k, v in cfg.to_dict().items() if k not in ("out", "scenes", "n_png", "progress")}
    shard = sio.ShardedOutput(out, meta, path_keys=("dataset", "objects_dir"))
    done = shard.done
    t_start = time.perf_counter()
    for n, (s, idxs) in enumerate(sio.progress(scenes.items(), desc="scenes", disable=not cfg.progress)):
        key = f"{s:08d}"
        if key in done:
            continue
        png = out / "png" / f"scene_{key}.png" if n < cfg.n_png else None
        res = evaluate_scene(cfg, fp, ip, ds, idxs, oset, diags, s, png)
        res["frames"] = len(idxs)
        shard.add(key, res)
    records = [r for k in sorted(shard.items) if k in {f"{s:08d}" for s in scenes} for r in shard.items[k]["objects"]]
    if not records:
        raise ValueError("no object was mapped in the evaluated scenes (nothing to evaluate)")
    summary = summarize(records, methods, list(cfg.visibility_bins))
    timing = {k: float(np.mean([shard.items[f"{s:08d}"][k] for s in scenes])) for k in ("fuse_s", "icc_s")}
    dev = jax.devices()[0]
    result = {"config": cfg.to_dict(), "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
              "summary": summary, "records": records, "mean_scene_timing_s": timing,
              "wall_s": time.perf_counter() - t_start, "hardware": harness.hardware()}
    table = format_summary(summary, methods)
    sio.atomic_write_json(out / "results.json", result)
    sio.atomic_write_bytes(out / "table.md", (f"device: {result['device']}, scenes: {len(scenes)}, objects: "
                                              f"{len(records)}\n\n" + table + "\n").encode())
    print(table)
    print(f"mean per scene: fusion {timing['fuse_s']:.2f} s, icc {timing['icc_s']:.3f} s; wrote {out}/results.json, "
          f"{out}/table.md" + (f", {out}/png/" if cfg.n_png else ""))
    return result


if __name__ == "__main__":
    main()
