"""Evaluate trained pose networks on the val split (MoreFusion thesis Tables 3.2 / 3.3 and refinement).

    python -m experiments.eval_posenet out=RUN dataset=DATASET      (configs/eval_posenet.yaml)

* Table 3.2: every variant (morefusion, morefusion-occ, densefusion) at ``main_level`` occupancy: ADD(-S) AUC and
  ADD-S AUC (0-10 cm, YCB-Video VOCap, class-averaged) for all visible objects and for visibility < ``vis_threshold``.
* Table 3.3: morefusion with each occupancy input (``levels``: none, single-view / fused multi-view, +target / +bg).
* Refinement: ``refine_variant`` predictions refined with ICP, ICC, ICC+ICP (``mf.pipeline.refine``).
Writes ``<out>/eval/``: ``table.md``, ``results.json``, ``accuracy_vs_threshold.png`` (accuracy vs ADD-S threshold
curves), ``overlays.png`` (predicted model points on the RGB: green = prediction, red = ground truth) and
``predictions.npz``. Parameters come from ``<out>/params/<variant>.json`` (written by experiments.train_posenet).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import cv2
import jax
import numpy as np

from experiments import harness
from mf import fusion, icc, metrics, pipeline
from mf import instances as inst
from mf import posenet as pn
from mf import train as tr
from sim import io as sio


def load_variant(params_dir: pathlib.Path, variant: str):
    path = params_dir / f"{variant}.json"
    if not path.exists():
        raise ValueError(f"no parameters for variant {variant!r} at {path} (train it with experiments.train_posenet)")
    model_cfg = pn.PoseNetConfig.from_dict(json.loads(path.read_text())["model"])
    if model_cfg.variant != variant:
        raise ValueError(f"{path} holds a {model_cfg.variant!r} network, not {variant!r}")
    return model_cfg, tr.load_params(model_cfg, params_dir, prefix=variant)


def auc_summary(errors: dict, class_ids: np.ndarray, visibility: np.ndarray, vis_threshold: float) -> dict:
    from mf import metrics

    out = {}
    for subset, m in (("all", np.ones(len(class_ids), bool)), ("occluded", visibility < vis_threshold)):
        out[f"n_{subset}"] = int(m.sum())
        for k in ("add_or_adds", "add_s"):
            mean, per = metrics.class_averaged_auc(errors[k][m], class_ids[m]) if m.any() else (float("nan"), {})
            out[f"{k}_auc_{subset}"] = mean  # class-averaged (YCB-Video tables)
            out[f"{k}_auc_pooled_{subset}"] = metrics.auc(errors[k][m]) if m.any() else float("nan")
            out[f"{k}_auc_per_class_{subset}"] = {str(c): v for c, v in per.items()}
        out[f"adds_lt_2cm_{subset}"] = metrics.accuracy_at(errors["add_s"][m], 0.02) if m.any() else float("nan")
    return out


def comparisons(errs: dict, pairs, class_ids, visibility, clusters, vis_threshold: float, n_boot: int,
                seed: int) -> list[dict]:
    """Paired bootstrap 95 % intervals (``mf.stats``, frames resampled as clusters) of ADD(-S) AUC differences
    ``A - B`` (class-averaged and pooled) for ``pairs`` of keys of ``errs`` (per-instance ADD(-S) errors on the
    same val instances), on all instances and at visibility < ``vis_threshold``."""
    from mf import stats

    rows = []
    for a, b in pairs:
        for subset, m in (("all", np.ones(len(class_ids), bool)), ("occluded", visibility < vis_threshold)):
            if m.sum() < 2:
                continue
            for name, st in (("class_avg", stats.class_averaged_auc_stat(class_ids[m])), ("pooled", stats.auc_stat())):
                r = stats.paired_bootstrap(errs[a][m], errs[b][m], st, n_boot=n_boot, seed=seed, clusters=clusters[m])
                rows.append({"a": a, "b": b, "subset": subset, "auc": name, **r})
    return rows


def comparison_pairs(errs: dict, variants, levels, main_level: str) -> list[tuple[str, str]]:
    """Every pair of variants at ``main_level``; morefusion at each occupancy level against level none."""
    vs = [f"{v}/{main_level}" for v in variants if f"{v}/{main_level}" in errs]
    pairs = [(vs[i], vs[j]) for i in range(len(vs)) for j in range(i + 1, len(vs))]
    pairs += [(f"morefusion/{lv}", "morefusion/none") for lv in levels
              if lv != "none" and f"morefusion/{lv}" in errs and "morefusion/none" in errs]
    return pairs


# ---------------------------------------------------------------------------------------------- refinement


def pipeline_config(cfg, model_cfg) -> pipeline.PipelineConfig:
    """Refinement settings of this evaluation (camera-frame grids of the instance arrays: dim = grid_size)."""
    D = model_cfg.grid_size
    return pipeline.PipelineConfig(
        fusion=fusion.FusionParams(dim=D, max_objects=cfg.max_objects),
        icc=icc.ICCParams(dim=D, n_iters=cfg.icc.n_iters),
        methods=tuple(cfg.refine), icc_points=cfg.icc.n_points, icc_max_inside=cfg.icc.max_inside,
        icc_max_surface=cfg.icc.max_surface, icc_pad=1, icc_groups_per_batch=cfg.icc.frames_per_batch,
        icp_model_points=cfg.icp.n_model_points, icp_scene_points=cfg.icp.n_scene_points, icp_voxel=0.005,
        icp_iters=cfg.icp.max_iters, icp_max_corr_dist=cfg.icp.max_corr_dist, icp_batch=16)


def refine_inputs(T_init, arrays, level: str, with_grids: bool) -> pipeline.RefineInputs:
    """Every instance in its camera frame: ICP to its own points, ICC (``with_grids``) jointly over the objects of
    each frame on the grids of ``level``."""
    inp = pipeline.RefineInputs(class_index=arrays["class_index"], T_init=np.asarray(T_init),
                                points=list(arrays["points"]))
    if not with_grids:
        return inp
    if f"target_{level}" not in arrays or level == "none":
        raise ValueError(f"ICC needs fused target/no-entry grids; level {level!r} has none")
    return dataclasses.replace(
        inp, target=arrays[f"target_{level}"], no_entry=arrays[f"grid_{level}"], origin=arrays["origin"],
        pitch=arrays["pitch"], group=arrays["scene"].astype(np.int64) * 100000 + arrays["frame"])


# ---------------------------------------------------------------------------------------------- outputs


COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
          (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def plot_curves(curves: dict[str, np.ndarray], path, max_threshold: float = 0.1, title: str = "") -> None:
    """Accuracy vs threshold (0..max_threshold m) line plot with cv2 (RGB PNG)."""
    W, H, L, R, T, Bm = 800, 520, 70, 230, 40, 60
    img = np.full((H, W, 3), 255, np.uint8)
    x0, x1, y0, y1 = L, W - R, H - Bm, T
    cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
    for i in range(11):
        x = int(x0 + (x1 - x0) * i / 10)
        y = int(y0 + (y1 - y0) * i / 10)
        cv2.line(img, (x, y0), (x, y0 + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{i * max_threshold * 10:.0f}", (x - 6, y0 + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.line(img, (x0 - 5, y), (x0, y), (0, 0, 0), 1)
        cv2.putText(img, f"{i / 10:.1f}", (x0 - 40, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
    cv2.putText(img, "threshold (cm)", ((x0 + x1) // 2 - 60, H - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    cv2.putText(img, "accuracy", (5, T - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    cv2.putText(img, title, (x0, T - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    th = np.linspace(0, max_threshold, 201)
    for k, (name, e) in enumerate(curves.items()):
        acc = (np.asarray(e)[None, :] <= th[:, None]).mean(1)
        p = np.stack([x0 + (x1 - x0) * th / max_threshold, y0 + (y1 - y0) * acc], 1).round().astype(np.int32)
        c = COLORS[k % len(COLORS)]
        cv2.polylines(img, [p], False, c, 2, cv2.LINE_AA)
        cv2.line(img, (x1 + 15, T + 20 + 24 * k), (x1 + 45, T + 20 + 24 * k), c, 3)
        cv2.putText(img, name[:24], (x1 + 50, T + 25 + 24 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    import imageio.v3 as iio

    iio.imwrite(path, img)


def overlays(frames, arrays, T_pred, oset, model_cfg, n_frames: int, path) -> int:
    """PNG grid of val frames with each object's model points at the predicted (green) and true (red) pose."""
    import imageio.v3 as iio

    key = arrays["scene"].astype(np.int64) * 100000 + arrays["frame"]
    tiles = []
    for k in np.unique(key)[:n_frames]:
        idx = np.flatnonzero(key == k)
        fr = frames[int(arrays["frame"][idx[0]])]
        img = fr["rgb"].copy()
        K = fr["intrinsic_matrix"]
        for i in idx:
            pts = np.asarray(oset.by_id(model_cfg.class_ids[int(arrays["class_index"][i])]).surface_points)[::8]
            for T, col in ((arrays["T_cam_obj"][i], (255, 0, 0)), (T_pred[i], (0, 255, 0))):
                p = pts @ T[:3, :3].T + T[:3, 3]
                ok = p[:, 2] > 1e-3
                uv = (p[ok, :2] / p[ok, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
                for u, v in uv.round().astype(int):
                    if 0 <= u < img.shape[1] and 0 <= v < img.shape[0]:
                        cv2.circle(img, (int(u), int(v)), 1, col, -1)
        tiles.append(img)
    if not tiles:
        return 0
    while len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + 2], 1) for i in range(0, len(tiles), 2)]
    iio.imwrite(path, np.concatenate(rows, 0))
    return len(tiles)


def _fmt(v):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else (
        f"{100 * v:.1f}" if isinstance(v, float) else str(v))


def markdown(results: dict, vis_threshold: float) -> str:
    cols = [("add_or_adds_auc_all", "ADD(-S) AUC"), ("add_s_auc_all", "ADD-S AUC"),
            ("add_or_adds_auc_occluded", f"ADD(-S) AUC vis<{vis_threshold}"),
            ("add_s_auc_occluded", f"ADD-S AUC vis<{vis_threshold}"), ("adds_lt_2cm_all", "ADD-S<2cm"),
            ("n_all", "n"), ("n_occluded", f"n vis<{vis_threshold}")]

    def table(title, rows):
        head = "| " + " | ".join(["", *[c[1] for c in cols]]) + " |"
        lines = [f"### {title}", "", head, "|" + "---|" * (len(cols) + 1)]
        lines += ["| " + " | ".join([name, *[_fmt(r.get(c[0])) for c in cols]]) + " |" for name, r in rows]
        return "\n".join(lines) + "\n"

    parts = [f"device: {results['device']}; {results['n_instances']} val instances of {results['n_frames']} frames; "
             "AUC x100 (class-averaged, 0-10 cm)\n"]
    parts.append(table(f"Variants (Table 3.2), occupancy {results['main_level']}", list(results["variants"].items())))
    if results["levels"]:
        parts.append(table("MoreFusion occupancy inputs (Table 3.3)", list(results["levels"].items())))
    if results["refinement"]:
        parts.append(table(f"Refinement of {results['refine_variant']}", list(results["refinement"].items())))
    if results.get("comparisons"):
        lines = ["### Paired differences (ADD(-S) AUC x100, bootstrap over val frames, 95 % interval)", "",
                 "| A - B | subset | AUC | difference | 95 % interval | P(diff <= 0) |", "|---|---|---|---|---|---|"]
        for r in results["comparisons"]:
            sub = "all" if r["subset"] == "all" else f"vis<{vis_threshold}"
            lines.append(f"| {r['a']} - {r['b']} | {sub} | {r['auc']} | {100 * r['estimate']:+.1f} | "
                         f"[{100 * r['lo']:+.1f}, {100 * r['hi']:+.1f}] | {r['p_le_0']:.3f} |")
        parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


def main(argv=None):
    """``python -m experiments.eval_posenet key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("eval_posenet", run, argv)


def run(cfg):
    from mf import data as mdata
    from sim.objects import load_object_set

    out = pathlib.Path(cfg.out)
    params_dir = pathlib.Path(cfg.params_dir) if cfg.params_dir else out / "params"
    ev = out / "eval"
    ev.mkdir(parents=True, exist_ok=True)
    for lv in [*cfg.levels, cfg.main_level]:
        if lv not in inst.OCCUPANCY_LEVELS:
            raise ValueError(f"unknown occupancy level {lv!r}; expected one of {inst.OCCUPANCY_LEVELS}")
    for r in cfg.refine:
        if r not in ("none", "icp", "icc", "icc+icp"):
            raise ValueError(f"unknown refinement {r!r}; expected none, icp, icc, icc+icp")
    if cfg.compute_dtype not in (None, "float32", "bfloat16"):
        raise ValueError(f"compute_dtype must be null, float32 or bfloat16, got {cfg.compute_dtype!r}")
    if cfg.threads < 1:
        raise ValueError(f"threads must be >= 1, got {cfg.threads}")
    if cfg.icc.frames_per_batch < 1:
        raise ValueError(f"icc.frames_per_batch must be >= 1, got {cfg.icc.frames_per_batch}")
    for v in cfg.variants:
        if v not in pn.VARIANTS:
            raise ValueError(f"unknown variant {v!r}; expected some of {list(pn.VARIANTS)}")
    if cfg.n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {cfg.n_boot}")
    t0 = time.time()
    oset = load_object_set(cfg.objects, cfg.objects_dir)
    frames = mdata.FrameDataset(cfg.dataset, cfg.split)
    inst.check_dataset(frames, oset)
    nets = {v: load_variant(params_dir, v) for v in cfg.variants}
    for v, (mc, _) in nets.items():
        inst.check_dataset(frames, oset, mc.class_ids)
    if cfg.compute_dtype is not None:  # e.g. float32 on a CPU, where bfloat16 convolutions are emulated and slow
        nets = {v: (dataclasses.replace(mc, compute_dtype=cfg.compute_dtype), p) for v, (mc, p) in nets.items()}
    ref_cfg = next(iter(nets.values()))[0]
    for v, (mc, _) in nets.items():
        if (mc.image_size, mc.grid_size, mc.class_ids) != (ref_cfg.image_size, ref_cfg.grid_size, ref_cfg.class_ids):
            raise ValueError(f"variant {v} was trained with another crop / grid size / class set than "
                             f"{ref_cfg.variant}; evaluate them separately")
    model_points, diagonals = inst.class_tables(ref_cfg, oset, cfg.n_model_points, seed=cfg.seed)
    levels = tuple(dict.fromkeys(["none", cfg.main_level, *(cfg.levels if "morefusion" in nets else [])]))
    scfg = mdata.SampleConfig(crop_size=ref_cfg.image_size, n_points=cfg.n_points,
                              min_visible_pixels=cfg.min_visible_pixels)
    arrays = inst.build_instance_arrays(frames, ref_cfg, scfg, diagonals, levels, max_frames=cfg.max_frames,
                                      seed=cfg.seed, progress=cfg.progress, max_objects=cfg.max_objects,
                                      with_target=True, workers=cfg.threads)
    n = len(arrays["rgb"])
    n_fr = len(np.unique(arrays["scene"] * 100000 + arrays["frame"]))
    print(f"[eval] {n} instances from {n_fr} of {len(frames)} {cfg.split} frames in {time.time() - t0:.1f} s",
          flush=True)
    cid = np.asarray(ref_cfg.class_ids)[arrays["class_index"]]
    vis = arrays["visibility"]
    results = {"device": str(jax.devices()[0].device_kind), "hardware": harness.hardware(), "n_instances": n,
               "n_frames": int(n_fr),
               "main_level": cfg.main_level, "variants": {}, "levels": {}, "refinement": {},
               "refine_variant": cfg.refine_variant, "timing_s": {}}
    curves, preds, errs = {}, {}, {}

    def save_partial(what: str) -> None:  # a run cut off later still leaves the finished sections
        results["timing_s"]["total"] = round(time.time() - t0, 2)
        sio.atomic_write_json(ev / "results.json", {**results, "partial": True})
        sio.atomic_write_bytes(ev / "table.md", markdown(results, cfg.vis_threshold).encode())
        print(f"[eval] {what} done at {time.time() - t0:.0f} s", flush=True)

    for v, (mc, params) in nets.items():
        t = time.time()
        lvls = levels if v == "morefusion" else (cfg.main_level,)
        for lv in lvls:
            T, conf = pipeline.predict_poses(mc, params, inst.batch_from_arrays(arrays, slice(None), lv),
                                             cfg.batch_size)
            e = metrics.instance_errors(T, arrays, model_points, mc.symmetric)
            s = auc_summary(e, cid, vis, cfg.vis_threshold)
            preds[f"{v}/{lv}"] = T
            errs[f"{v}/{lv}"] = e["add_or_adds"]
            if lv == cfg.main_level:
                results["variants"][v] = s
                curves[v] = e["add_s"]
            if v == "morefusion" and lv in cfg.levels:
                results["levels"][lv] = s
        results["timing_s"][f"predict_{v}"] = round(time.time() - t, 2)
        save_partial(f"variant {v}")
    t = time.time()
    clusters = arrays["scene"].astype(np.int64) * 100000 + arrays["frame"]
    results["comparisons"] = comparisons(errs, comparison_pairs(errs, list(nets), cfg.levels, cfg.main_level), cid,
                                         vis, clusters, cfg.vis_threshold, cfg.n_boot, cfg.seed)
    results["timing_s"]["bootstrap"] = round(time.time() - t, 2)
    save_partial("comparisons")
    rv = cfg.refine_variant
    if cfg.refine and rv in nets:
        mc, _ = nets[rv]
        pcfg = pipeline_config(cfg, mc)
        tables = pipeline.object_tables([oset.by_id(c) for c in mc.class_ids], pcfg, seed=cfg.seed)
        T0 = preds[f"{rv}/{cfg.main_level}"]
        inp = refine_inputs(T0, arrays, cfg.main_level, any(r in ("icc", "icc+icp") for r in cfg.refine))
        done = {"none": T0}
        for k, r in enumerate(cfg.refine):
            t = time.time()
            key = jax.random.fold_in(jax.random.key(cfg.seed), k)
            if r == "icc+icp" and "icc" in done:  # ICP from the ICC poses of this run
                done[r] = pipeline.refine_icp(pcfg, tables, inp.class_index, done["icc"], inp.points, key)
                done[r] = done[r].astype(np.float32)
            else:
                done[r] = pipeline.refine(pcfg, tables, inp, key, methods=(r,)).poses[r].astype(np.float32)
            e = metrics.instance_errors(done[r], arrays, model_points, mc.symmetric)
            results["refinement"][r] = auc_summary(e, cid, vis, cfg.vis_threshold)
            results["timing_s"][f"refine_{r}"] = round(time.time() - t, 2)
            save_partial(f"refinement {r}")
            if r != "none":
                curves[f"{rv}+{r}"] = e["add_s"]
                preds[f"{rv}/{cfg.main_level}/{r}"] = done[r]
    plot_curves(curves, ev / "accuracy_vs_threshold.png", title="ADD-S accuracy vs threshold")
    key0 = f"{rv}/{cfg.main_level}" if f"{rv}/{cfg.main_level}" in preds else next(iter(preds))
    n_tiles = overlays(frames, arrays, preds[key0], oset, ref_cfg, cfg.overlays, ev / "overlays.png")
    sio.atomic_save_npz(ev / "predictions.npz", **{k.replace("/", "__"): v for k, v in preds.items()},
                        T_gt=arrays["T_cam_obj"], class_id=cid, visibility=vis, scene=arrays["scene"],
                        frame=arrays["frame"])
    results["overlay_frames"] = n_tiles
    results["timing_s"]["total"] = round(time.time() - t0, 2)
    sio.atomic_write_json(ev / "results.json", results)
    md = markdown(results, cfg.vis_threshold)
    sio.atomic_write_bytes(ev / "table.md", md.encode())
    print(md)
    print(f"[eval] wrote {ev}/table.md, results.json, accuracy_vs_threshold.png, overlays.png", flush=True)
    return results


if __name__ == "__main__":
    main()
