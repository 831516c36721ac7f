"""Speed of the MoreFusion pose network: training step, inference for the objects of one frame, frame -> refined poses.

    python -m experiments.bench_posenet                      # tiny CPU smoke run (configs/bench_posenet.yaml)

Full size on one H100 (thesis network: 256 px crops, 32^3 grid, ResNet-18 width, 1000 points, batch 16):

    python -m experiments.bench_posenet out=out/bench_posenet_h100 model.image_size=256 model.grid_size=32 \
        model.width_mult=1.0 model.trunk_blocks=[2,2,2,2] batch_size=16 n_points=1000 n_model_points=500 \
        train_steps=20 infer_reps=20 e2e.reps=5 variants=[morefusion,densefusion]

Rows (printed as a table, written to ``<out>/bench_posenet.json`` and ``.md``):

* ``train_<variant>``: compile + first step (s), steady step time (ms), images (instances) per second.
* ``infer_<variant>``: one forward + most-confident-point selection for ``infer_objects`` instances (ms, median
  after compile) -- the target is < 20 ms for 10 objects on an H100.
* ``e2e_*``: one real frame (dataset frame, rendered by experiments.gen_dataset) -> instance samples (crop, points)
  -> single-view fusion + no-entry grids -> network -> ICP / ICC, stage by stage (ms, median after a warm-up frame).
Parameters are random (speed does not depend on their values) unless ``params_dir`` is given.
"""

from __future__ import annotations

import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import harness
from experiments.config import load_config
from mf import instances as inst
from mf import learning, pipeline
from mf import posenet as pn
from mf import train as tr
from sim import io as sio


def _median_ms(f, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def bench_train(cfg, model_cfg, model_points, params=None) -> dict:
    B, P = cfg.batch_size, cfg.n_points
    batches = [pn.synthetic_batch(model_cfg, cfg.seed + i, B, P, model_points) for i in range(2)]
    opt = learning.OptimConfig()
    aug = tr.AugmentConfig(enabled=cfg.augment)
    state = tr.init_train_state(model_cfg, opt, jax.random.key(cfg.seed), batches[0], params=params)
    mp = jnp.asarray(model_points)
    step = lambda s, i: tr.train_step(s, batches[i % 2], jax.random.key(i), mp, jnp.asarray(True), model_cfg=model_cfg,
                                      opt_cfg=opt, aug_cfg=aug, loss_cfg=tr.LossSettings())
    t = time.perf_counter()
    state, m = step(state, 0)
    jax.block_until_ready(m)
    t_compile = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(cfg.train_steps):
        state, m = step(state, i + 1)
    jax.block_until_ready((state.params, m))
    dt = (time.perf_counter() - t) / max(cfg.train_steps, 1)
    return {"compile_s": round(t_compile, 2), "step_ms": round(1e3 * dt, 2), "images_per_s": round(B / dt, 1),
            "batch": B, "n_points": P, "loss": float(m["loss"]), "n_params": pn.count_params(state.params)}


def bench_infer(cfg, model_cfg, model_points, params) -> dict:
    b = pn.synthetic_batch(model_cfg, cfg.seed, cfg.infer_objects, cfg.n_points, model_points)
    t = time.perf_counter()
    jax.block_until_ready(tr.predict(model_cfg, params, b))
    t_compile = time.perf_counter() - t
    ms = _median_ms(lambda: tr.predict(model_cfg, params, b), cfg.infer_reps)
    return {"compile_s": round(t_compile, 2), "latency_ms": round(ms, 2), "objects": cfg.infer_objects,
            "n_points": cfg.n_points}


def bench_e2e(cfg, model_cfg, params, oset, diagonals, out: pathlib.Path) -> dict:
    """One dataset frame -> refined poses, per stage (ms, median over frames after a warm-up)."""
    from experiments import eval_posenet
    from mf import data as mdata

    root = pathlib.Path(cfg.e2e.dataset) if cfg.e2e.dataset else out / "dataset"
    if not (root / "manifest.json").exists():
        from experiments import gen_dataset

        gen_dataset.main([f"out={root}", "scenes=1", f"frames={cfg.e2e.frames}", f"width={cfg.e2e.width}",
                          f"height={cfg.e2e.height}", f"objects={cfg.objects}", "objects_per_pile=[10,10]",
                          "progress=false", "val_ratio=0.0"])
    frames = mdata.FrameDataset(root, "all")
    if len(frames) == 0:
        raise ValueError(f"dataset {root} has no frames")
    scfg = mdata.SampleConfig(crop_size=model_cfg.image_size, n_points=cfg.n_points)
    D = model_cfg.grid_size
    occ = inst.OccupancyBuilder(D, max_objects=16)
    ecfg = load_config("eval_posenet", [f"icp.max_iters={cfg.e2e.icp_iters}", f"icc.n_iters={cfg.e2e.icc_iters}",
                                        "max_objects=16"])
    pcfg = eval_posenet.pipeline_config(ecfg, model_cfg)
    tables = pipeline.object_tables([oset.by_id(c) for c in model_cfg.class_ids], pcfg, seed=cfg.seed)
    B = cfg.infer_objects
    stages = {k: [] for k in ("samples", "fusion", "network", "icp", "icc", "total")}
    n_obj = []
    reps = max(2, cfg.e2e.reps + 1)
    for r in range(reps):
        fr = frames[r % len(frames)]
        t0 = time.perf_counter()
        rng = np.random.default_rng(r)
        samples = [mdata.instance_sample(fr, i, scfg, rng) for i in mdata.eligible_instances(fr, scfg)][:B]
        if not samples:
            raise ValueError("the benchmark frame has no eligible instance")
        _, info = inst.instance_batch(samples, model_cfg, diagonals, min_points=1)
        origin, pitch = info["origin"], info["pitch"]
        t1 = time.perf_counter()
        T = fr["T_cam2world"]
        ids = np.asarray([int(s["instance_id"]) for s in samples])
        centers = {int(i): T[:3, :3] @ np.median(s["points"], 0) + T[:3, 3] for i, s in zip(ids, samples)}
        st = occ.new_map(centers, {int(i): float(p) for i, p in zip(ids, pitch)})
        st = occ.fuse(st, fr, with_bg=True)
        no_entry, target = occ.grids(st, ids, origin, pitch, T)
        t2 = time.perf_counter()
        n = len(samples)
        batch_np, info = inst.instance_batch(samples, model_cfg, diagonals, min_points=1, grids=no_entry, pad_to=B)
        pad = info["index"]
        batch = jax.tree_util.tree_map(jnp.asarray, batch_np)
        arrays = {"class_index": np.asarray(batch_np.class_index), "points": np.asarray(batch_np.points),
                  "origin": np.asarray(batch_np.origin), "pitch": np.asarray(batch_np.pitch),
                  "grid_single_bg": no_entry[pad], "target_single_bg": target[pad],
                  "scene": np.zeros(B, np.int32), "frame": np.zeros(B, np.int32)}
        T_pred, conf = jax.block_until_ready(tr.predict(model_cfg, params, batch))
        T_pred = np.asarray(T_pred)
        t3 = time.perf_counter()
        inp = eval_posenet.refine_inputs(T_pred[:n], {k: v[:n] for k, v in arrays.items()}, "single_bg", True)
        pipeline.refine_icp(pcfg, tables, inp.class_index, inp.T_init, inp.points, jax.random.key(r))
        t4 = time.perf_counter()
        pipeline.refine_icc(pcfg, tables, inp)
        t5 = time.perf_counter()
        if r == 0:
            continue  # warm-up: compiles
        n_obj.append(n)
        for k, v in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0)):
            stages[k].append(1e3 * v)
    return {"objects_per_frame": float(np.mean(n_obj)), "image": f"{fr['rgb'].shape[1]}x{fr['rgb'].shape[0]}",
            **{f"{k}_ms": round(float(np.median(v)), 2) for k, v in stages.items()}}


def main(argv=None):
    """``python -m experiments.bench_posenet key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("bench_posenet", run, argv)


def run(cfg):
    from sim.objects import load_object_set

    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    oset = load_object_set(cfg.objects, cfg.objects_dir)
    kw = dict(image_size=cfg.model.image_size, grid_size=cfg.model.grid_size, width_mult=cfg.model.width_mult,
              trunk_blocks=tuple(cfg.model.trunk_blocks), compute_dtype=cfg.model.compute_dtype)
    rows = []
    device = f"{jax.devices()[0].device_kind} x{jax.device_count()}"
    e2e_done = False
    for v in cfg.variants:
        model_cfg = inst.network_config_for(oset, v, **kw)
        model_points, diagonals = inst.class_tables(model_cfg, oset, cfg.n_model_points, seed=cfg.seed)
        params = tr.load_params(model_cfg, cfg.params_dir, prefix=v) if cfg.params_dir else None
        print(f"[bench] {v}: train step ...", flush=True)
        r = bench_train(cfg, model_cfg, model_points, params)
        rows.append({"name": f"train_{v}", **r})
        if params is None:
            params = pn.init_params(model_cfg, jax.random.key(cfg.seed),
                                    pn.synthetic_batch(model_cfg, 0, 1, 8, model_points))
        print(f"[bench] {v}: inference ...", flush=True)
        rows.append({"name": f"infer_{v}", **bench_infer(cfg, model_cfg, model_points, params)})
        if cfg.e2e.enabled and not e2e_done and v != "densefusion":
            print(f"[bench] {v}: frame -> refined poses ...", flush=True)
            rows.append({"name": f"e2e_{v}", **bench_e2e(cfg, model_cfg, params, oset, diagonals, out)})
            e2e_done = True
    md = f"device: {device}; model {kw}\n\n" + harness.table(rows) + "\n"
    print(md)
    sio.atomic_write_json(out / "bench_posenet.json", {"device": device, "hardware": harness.hardware(),
                                                       "config": cfg.to_dict(), "rows": rows})
    sio.atomic_write_bytes(out / "bench_posenet.md", md.encode())
    print(f"[bench] wrote {out / 'bench_posenet.json'}", flush=True)
    return rows


if __name__ == "__main__":
    main()
