"""Train the MoreFusion pose network variants (morefusion, morefusion-occ, densefusion) in one command:
dataset (experiments.gen_dataset, resumable) -> instance samples + single-view occupancy (mf.fusion) -> time-budgeted
training of each variant (jit train step, orbax checkpoints, jsonl metrics, resumable) -> bf16 parameter export ->
evaluation (experiments.eval_posenet).

    python -m experiments.train_posenet                       # tiny CPU run (configs/train_posenet.yaml)

GPU (one H100, one <= 10 min command, the dataset generated in the same run; numbers: experiments/README.md):

    python -m experiments.train_posenet out=out/posenet_gpu dataset=out/posenet_gpu/dataset gen.scenes=120 \
        gen.frames=5 gen.workers=16 gen.width=640 gen.height=480 model.image_size=128 model.grid_size=32 \
        model.width_mult=0.5 model.trunk_blocks=[2,2,2,2] model.compute_dtype=bfloat16 data.n_points=500 \
        data.n_model_points=300 train.batch_size=32 train.lr=0.0003 train.max_steps=100000 train.max_minutes=4.5

Outputs (under ``out``): ``<variant>/metrics.jsonl`` (one line per logged step), ``<variant>/ckpt/`` (orbax),
``params/<variant>.json`` + ``params/<variant>_NN.bin`` (bf16 parameters, parts <= export.max_part_mib),
``train_summary.json`` + ``train_summary.md`` (steps, time per step, images/s, losses), ``eval/`` (eval_posenet).
A rerun with the same ``out`` resumes every variant from its latest checkpoint (``train.max_steps`` is the total).

Several GPUs / hosts (``distributed.*``, :mod:`sim.distributed`): every device of the job is one slot of a data
mesh (``mf.learning.make_mesh``); the global batch ``train.batch_size`` is split over them, each process loading only
its own rows (``mf.data.Loader(part=...)``, ``jax.make_array_from_process_local_data``), and XLA all-reduces the
gradients, so a step equals the one-device step of the same global batch. The processes share ``out`` and
``dataset``: the dataset's scenes are split over them (experiments.gen_dataset), process 0 builds the instance cache
and alone writes metrics, checkpoints, exports, summaries and the evaluation; stop decisions (time budget,
validation plateau) are process 0's, broadcast to the others. One process per host with all its GPUs:

    python -m sim.distributed launch 2 -- python -m experiments.train_posenet out=... train.batch_size=64
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import harness
from mf import instances as inst
from mf import learning
from mf import posenet as pn
from mf import train as tr
from sim import distributed
from sim import io as sio


def dist_args(cfg) -> list[str]:
    """The ``distributed.*`` overrides that hand this job's settings to experiments.gen_dataset (the same topology:
    jax.distributed starts once per process)."""
    d = cfg.distributed
    args = [f"distributed.enabled={str(d.enabled).lower()}", f"distributed.num_processes={d.num_processes}",
            f"distributed.process_id={d.process_id}", f"distributed.timeout_s={d.timeout_s}"]
    return args + ([f"distributed.coordinator={d.coordinator}"] if d.coordinator else [])


def ensure_dataset(cfg) -> pathlib.Path:
    """Generate (or resume) the dataset with experiments.gen_dataset when ``gen.enabled`` (its scenes split over the
    job's processes)."""
    root = pathlib.Path(cfg.dataset)
    if cfg.gen.enabled:
        from experiments import gen_dataset

        args = [f"out={root}", f"scenes={cfg.gen.scenes}", f"frames={cfg.gen.frames}", f"workers={cfg.gen.workers}",
                f"width={cfg.gen.width}", f"height={cfg.gen.height}", f"objects={cfg.objects}",
                f"objects_per_pile=[{cfg.gen.objects_per_pile[0]},{cfg.gen.objects_per_pile[1]}]",
                f"seed={cfg.seed}", f"progress={str(cfg.progress).lower()}", *dist_args(cfg), *cfg.gen.args]
        if cfg.objects_dir is not None:
            args.append(f"objects_dir={cfg.objects_dir}")
        gen_dataset.main(args)
    if not (root / "manifest.json").exists():
        raise ValueError(f"dataset {root} has no manifest.json; set gen.enabled=true or point dataset= at one")
    return root


def model_kwargs(cfg) -> dict:
    m = cfg.model
    return dict(image_size=m.image_size, grid_size=m.grid_size, width_mult=m.width_mult,
                trunk_blocks=tuple(m.trunk_blocks), compute_dtype=m.compute_dtype)


def sample_config(cfg, model_cfg: pn.PoseNetConfig):
    from mf import data as mdata

    return mdata.SampleConfig(crop_size=model_cfg.image_size, n_points=cfg.data.n_points,
                              min_visible_pixels=cfg.data.min_visible_pixels)


def instance_arrays(cfg, root, split, model_cfg, diagonals, levels, out_dir, max_frames=0, progress=True,
                    with_target=False):
    """Instance arrays of a split, cached in ``out_dir/cache`` (keyed by everything that changes them)."""
    from mf import data as mdata

    frames = mdata.FrameDataset(root, split)
    scfg = sample_config(cfg, model_cfg)
    meta = {"dataset": str(pathlib.Path(root).resolve()), "n_frames": len(frames), "split": split,
            "sample": dataclasses.asdict(scfg), "grid": model_cfg.grid_size, "classes": list(model_cfg.class_ids),
            "levels": list(levels), "max_frames": max_frames, "seed": cfg.seed, "max_objects": cfg.data.max_objects,
            "with_target": with_target}
    key = hashlib.sha1(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:12]
    path = pathlib.Path(out_dir) / "cache" / f"{split}_{key}.npz"
    arrays = inst.load_arrays(path, meta)
    if arrays is None:
        t, st = time.time(), {}
        arrays = inst.build_instance_arrays(frames, model_cfg, scfg, diagonals, tuple(levels), max_frames=max_frames,
                                          seed=cfg.seed, progress=progress, max_objects=cfg.data.max_objects,
                                          with_target=with_target, workers=cfg.data.cache_threads, stats=st)
        t_build = time.time() - t
        inst.save_arrays(path, arrays, meta)
        print(f"[data] {split}: {len(arrays['rgb'])} instances from {st['frames']} of {len(frames)} frames in "
              f"{time.time() - t:.1f} s (build {t_build:.1f} s with {st['workers']} threads; summed over threads: "
              f"read {st['read_s']:.1f} s, sample {st['sample_s']:.1f} s, occupancy {st['occupancy_s']:.1f} s; "
              f"save {time.time() - t - t_build:.1f} s) -> {path}", flush=True)
    return arrays


def train_variant(cfg, variant: str, arrays, model_points, object_set, budget_s: float | None, out: pathlib.Path,
                  val_arrays=None, topo: distributed.Topology = distributed.Topology(0, 1, False)):
    """Train (or resume) one variant; returns its summary dict. ``val_arrays``: val instance rows, validated every
    ``train.val_every`` steps (val loss, val ADD(-S) AUC in metrics.jsonl; plateau stop; curves.png). ``topo``: this
    process's place in the job (several: data parallel over every device of the job, process 0 writes)."""
    from mf import monitor as mon
    from mf import data as mdata

    model_cfg = inst.network_config_for(object_set, variant, **model_kwargs(cfg))
    decay = 0
    if cfg.train.schedule == "warmup_cosine":
        decay = cfg.train.decay_steps if cfg.train.decay_steps > 0 else cfg.train.max_steps
    opt_cfg = learning.OptimConfig(lr=cfg.train.lr, grad_clip=cfg.train.grad_clip, warmup_steps=cfg.train.warmup_steps,
                                   decay_steps=decay)
    aug_cfg = tr.AugmentConfig(**cfg.augment.to_dict())
    loss_cfg = tr.LossSettings()
    run = out / variant
    B = cfg.train.batch_size
    N = len(arrays["rgb"])
    if N < B:
        raise ValueError(f"{N} training instances < batch_size {B}; generate more scenes (gen.scenes)")
    mesh = learning.make_mesh()  # every device of the job
    n_dev = mesh.devices.size
    multi = topo.num_processes > 1
    main = topo.process_id == 0
    if B % n_dev:
        raise ValueError(f"train.batch_size {B} is not divisible by the {n_dev} devices of the job "
                         f"({topo.num_processes} process(es)); use a multiple of {n_dev}")
    level = cfg.data.occupancy

    example = jax.tree_util.tree_map(jnp.asarray, inst.batch_from_arrays(arrays, np.arange(B), level))
    pn.check_batch_values(model_cfg, inst.batch_from_arrays(arrays, np.arange(N), level))  # NaN / range check once
    init = None
    if cfg.train.init_params is not None:
        init = tr.load_params(model_cfg, cfg.train.init_params, prefix=variant)
    state = tr.init_train_state(model_cfg, opt_cfg, jax.random.key(cfg.seed), example, params=init)
    ck = learning.Checkpointer(run / "ckpt", model_cfg.to_dict())
    restored = ck.restore(state)
    if restored is not None:
        state = restored[0]
        print(f"[{variant}] resumed from step {int(state.step)}", flush=True)
    if not main:  # only process 0 saves (the checkpointer of a multi-process job is its process's alone)
        ck.close()
    if n_dev > 1:
        state = learning.replicate(state, mesh)
    mp = learning.replicate(jnp.asarray(model_points), mesh) if n_dev > 1 else jnp.asarray(model_points)
    step0 = int(state.step)
    steps_per_epoch = max(1, N // B)
    warmup = int(round(cfg.train.adds_warmup_epochs * steps_per_epoch))
    max_steps = cfg.train.max_steps
    summary = {"variant": variant, "n_train": N, "batch_size": B, "devices": n_dev, "start_step": step0,
               "n_params": pn.count_params(state.params), "steps_per_epoch": steps_per_epoch}
    if step0 >= max_steps:
        print(f"[{variant}] already at step {step0} >= max_steps {max_steps}", flush=True)
        if main:
            ck.close()
        return {**summary, "end_step": step0, "skipped": True}

    def to_device(b):
        pb = inst.batch_from_arrays(b, slice(None), level)
        return learning.shard_batch(pb, mesh) if n_dev > 1 else jax.device_put(pb)

    def get(i, rng):
        return {k: arrays[k][i] for k in ("rgb", "pix", "points", "class_index", "origin", "pitch", "T_cam_obj",
                                            f"grid_{level}")}

    # batch k of the run is the same on a resumed run (start_batch) as on an uninterrupted one
    # every process runs the same batch sequence and loads its own rows of each batch
    loader = mdata.Loader(N, get, B, seed=cfg.seed, epochs=None, num_threads=cfg.data.threads,
                          prefetch=8, transform=to_device, start_batch=step0,
                          part=(topo.process_id, topo.num_processes))
    history = learning.read_jsonl(run / "metrics.jsonl", step0) if main else []
    plateau = mon.Plateau(cfg.train.patience, cfg.train.min_delta)
    for r in history:
        if "val_auc" in r:
            plateau.update(r["val_auc"], r["step"])
    val_every = cfg.train.val_every if val_arrays is not None else 0
    stop_reason = None
    lr_at = learning.make_lr(opt_cfg)
    logger = learning.JsonlLogger(run / "metrics.jsonl", flush_every=10) if main else None
    base_key = jax.random.key(cfg.seed + 1)
    t_start = time.time()
    deadline = None if budget_s is None else t_start + budget_s
    # decisions that depend on time or validation are process 0's, broadcast (the others must step along)
    agree = multi and (deadline is not None or val_every > 0)
    last_ck = t_start
    step = step0
    t_compile = None
    t_steady, n_steady = 0.0, 0
    losses = []
    try:
        bar = sio.progress(total=max_steps - step0, desc=variant, disable=not cfg.progress)
        t_prev = time.time()
        stall, n_int, t_val = 0.0, 0, 0.0
        it = iter(loader)
        while True:
            t_wait = time.perf_counter()
            batch = next(it, None)
            if batch is None:
                break
            stall += time.perf_counter() - t_wait  # host waiting for the input pipeline
            n_int += 1
            adds = jnp.asarray(step >= warmup)
            state, m = tr.train_step(state, batch, jax.random.fold_in(base_key, step), mp, adds,
                                     model_cfg=model_cfg, opt_cfg=opt_cfg, aug_cfg=aug_cfg, loss_cfg=loss_cfg)
            step += 1
            if step == step0 + 1 or step % cfg.train.log_every == 0:
                m = {k: float(v) for k, v in learning.host_copy(m).items()}
                if not m["grads_finite"] or not np.isfinite(m["loss"]):
                    raise FloatingPointError(f"[{variant}] non-finite loss/gradients at step {step}: {m}")
                now = time.time()
                rate = {}
                if t_compile is None:
                    t_compile = now - t_start
                else:
                    t_steady += now - t_prev
                    n_steady += n_int
                    dt = max(now - t_prev - t_val, 1e-9)  # validation time excluded
                    rate = {"steps_per_s": n_int / dt, "images_per_s": B * n_int / dt}
                rate["stall_ms"] = 1e3 * stall / max(n_int, 1)  # mean input wait per step since the last record
                stall, n_int, t_val = 0.0, 0, 0.0
                t_prev = now
                if main:
                    logger.log(step=step, epoch=step / steps_per_epoch, adds=bool(step - 1 >= warmup),
                               lr=float(lr_at(step - 1) if callable(lr_at) else lr_at), **m, **rate)
                losses.append(m["loss"])
                bar.set_postfix(loss=f"{m['loss']:.4f}", dist=f"{m['dist_selected']:.3f}")
            bar.update(1)
            if step >= max_steps:
                stop_reason = f"max_steps {max_steps} reached"
            elif main and deadline is not None and time.time() >= deadline:
                stop_reason = f"time budget {budget_s:.0f} s spent"
            if main and val_every and (step % val_every == 0 or stop_reason is not None):  # and a last one at the end
                tv = time.time()
                params = learning.host_copy(state.params) if multi else state.params
                v = mon.validate(params, model_cfg, val_arrays, model_points if multi else mp, B, level)
                t_val += time.time() - tv
                logger.log(step=step, epoch=step / steps_per_epoch, **v)
                if plateau.update(v["val_auc"], step) and stop_reason is None:
                    stop_reason = plateau.reason
            if agree:
                from jax.experimental import multihost_utils

                code = multihost_utils.broadcast_one_to_all(np.int32(0 if stop_reason is None else 1))
                if int(code) and stop_reason is None:
                    stop_reason = "stopped by process 0"
            if stop_reason is not None:
                break
            now = time.time()
            if main and now - last_ck >= 60.0 * cfg.train.ckpt_minutes:
                ck.save(state, extra={"epoch": step / steps_per_epoch})
                last_ck = now
        bar.close()
    finally:
        loader.close()
        if logger is not None:
            logger.close()
    if stop_reason is None:
        stop_reason = "input exhausted"
    jax.block_until_ready(state.params)
    wall = time.time() - t_start
    if not main:
        return {**summary, "end_step": step, "steps": step - step0, "wall_s": round(wall, 2), "stop_reason": stop_reason}
    recs = learning.read_jsonl(run / "metrics.jsonl")
    tr_recs = [r for r in recs if "loss" in r]
    va_recs = [r for r in recs if "val_auc" in r]
    mon.plot_training([r["step"] for r in tr_recs], [r["loss"] for r in tr_recs], [r["step"] for r in va_recs],
                      [r["val_loss"] for r in va_recs], [r["val_auc"] for r in va_recs], run / "curves.png",
                      title=variant)
    ck.save(state, extra={"epoch": step / steps_per_epoch})
    ck.close()
    step_s = t_steady / n_steady if n_steady else None
    summary.update({
        "end_step": step, "steps": step - step0, "wall_s": round(wall, 2),
        "compile_and_first_step_s": round(t_compile, 2) if t_compile else None,
        "step_s": round(step_s, 5) if step_s else None,
        "images_per_s": round(B / step_s, 1) if step_s else None,
        "loss_first": losses[0] if losses else None, "loss_last": losses[-1] if losses else None,
        "loss_last10": float(np.mean(losses[-10:])) if losses else None, "epochs": round(step / steps_per_epoch, 3),
        "stop_reason": stop_reason,
        "val_auc_last": va_recs[-1]["val_auc"] if va_recs else None,
        "val_auc_best": max(r["val_auc"] for r in va_recs) if va_recs else None,
        "val_loss_last": va_recs[-1]["val_loss"] if va_recs else None,
        # how close to converged: relative change over the last 20 % of the steps (near 0: flat)
        "val_auc_rel_change_last20": mon.convergence([r["step"] for r in va_recs], [r["val_auc"] for r in va_recs]),
        "loss_rel_change_last20": mon.convergence([r["step"] for r in tr_recs], [r["loss"] for r in tr_recs]),
        "stall_ms_mean": float(np.mean([r["stall_ms"] for r in tr_recs if "stall_ms" in r])) if tr_recs else None,
    })
    if cfg.export.enabled:
        paths = tr.export_params(learning.host_copy(state.params), model_cfg, out / "params", prefix=variant,
                                 max_part_mib=cfg.export.max_part_mib, extra={"step": step})
        summary["params_files"] = [str(p) for p in paths]
        summary["params_mib"] = round(sum(p.stat().st_size for p in paths) / 2**20, 2)
    return summary


def pack_dir(src: pathlib.Path, dst: pathlib.Path, name: str, max_part_mib: float) -> list[pathlib.Path]:
    """Tar ``src`` (as folder ``src.name``) and split the tar into parts ``name.partNN`` of <= max_part_mib MiB, so
    that a few files of bounded size carry everything off a remote machine; ``cat name.part* > name && tar xf name`` restores it."""
    import io
    import tarfile

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        tf.add(src, arcname=src.name)
    data = buf.getvalue()
    limit = int(max_part_mib * 2**20)
    for old in dst.glob(f"{name}.part*"):
        old.unlink()
    paths = []
    for i in range(max(1, -(-len(data) // limit))):
        p = dst / f"{name}.part{i:02d}"
        sio.atomic_write_bytes(p, data[i * limit : (i + 1) * limit])
        paths.append(p)
    return paths


def format_summary(rows) -> str:
    keys = ["variant", "n_params", "n_train", "batch_size", "start_step", "end_step", "epochs", "wall_s",
            "compile_and_first_step_s", "step_s", "images_per_s", "stall_ms_mean", "loss_first", "loss_last10",
            "val_loss_last", "val_auc_best", "val_auc_last", "val_auc_rel_change_last20", "stop_reason", "params_mib"]
    return harness.table(rows, keys)


def main(argv=None):
    """``python -m experiments.train_posenet key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("train_posenet", run, argv, resumable=True)


def run(cfg):
    from sim.objects import load_object_set

    dist = distributed.DistSettings.from_config(cfg.distributed)
    topo = distributed.initialize(dist)  # before JAX's first device use
    if topo.num_processes > 1 and not topo.runtime:
        raise ValueError(f"train_posenet with {topo.num_processes} processes trains one network together and needs "
                         "JAX's distributed runtime: set distributed.enabled=true (or start the processes with python "
                         "-m sim.distributed launch N -- python -m experiments.train_posenet ...)")
    if topo.num_processes > 1:
        print(f"process {topo.process_id} of {topo.num_processes}: {jax.local_device_count()} of the job's "
              f"{jax.device_count()} devices", flush=True)
    main = topo.process_id == 0
    for v in cfg.variants:
        if v not in pn.VARIANTS:
            raise ValueError(f"unknown variant {v!r}; expected some of {pn.VARIANTS}")
    if cfg.data.occupancy not in inst.OCCUPANCY_LEVELS:
        raise ValueError(f"data.occupancy must be one of {inst.OCCUPANCY_LEVELS}, got {cfg.data.occupancy!r}")
    if not cfg.train.max_minutes >= 0:
        raise ValueError(f"train.max_minutes must be >= 0 (0 = no time limit), got {cfg.train.max_minutes}")
    if cfg.train.schedule not in ("constant", "warmup_cosine"):
        raise ValueError(f"train.schedule must be constant or warmup_cosine, got {cfg.train.schedule!r}")
    if cfg.train.val_every < 0 or cfg.train.patience < 0:
        raise ValueError("train.val_every and train.patience must be >= 0 (0 = off)")
    if cfg.data.cache_threads < 1:
        raise ValueError(f"data.cache_threads must be >= 1, got {cfg.data.cache_threads}")
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    root = ensure_dataset(cfg)
    t_gen = time.time() - t0
    oset = load_object_set(cfg.objects, cfg.objects_dir)
    from mf import data as mdata

    for split in ("train", "val") if cfg.train.val_every > 0 else ("train",):
        inst.check_dataset(mdata.FrameDataset(root, split), oset)
    ref_cfg = inst.network_config_for(oset, cfg.variants[0], **model_kwargs(cfg))
    model_points, diagonals = inst.class_tables(ref_cfg, oset, cfg.data.n_model_points, seed=cfg.seed)
    t1 = time.time()

    def load_instances():
        arrays = instance_arrays(cfg, root, "train", ref_cfg, diagonals, (cfg.data.occupancy,), out,
                                 max_frames=cfg.data.max_frames, progress=cfg.progress)
        val_arrays = None
        if cfg.train.val_every > 0:
            val_arrays = instance_arrays(cfg, root, "val", ref_cfg, diagonals, (cfg.data.occupancy,), out,
                                         max_frames=cfg.train.val_frames, progress=cfg.progress)
        return arrays, val_arrays

    if main:  # process 0 builds the instance cache, the others read it
        arrays, val_arrays = load_instances()
    distributed.barrier("train_posenet:instance_cache", topo, dist.timeout_s)
    if not main:
        arrays, val_arrays = load_instances()
    t_data = time.time() - t1
    budget = None
    if cfg.train.max_minutes > 0:
        remaining = 60.0 * cfg.train.max_minutes
    rows = []
    for i, v in enumerate(cfg.variants):
        if cfg.train.max_minutes > 0:
            spent = sum(r.get("wall_s", 0.0) for r in rows)
            budget = max(10.0, (60.0 * cfg.train.max_minutes - spent) / (len(cfg.variants) - i))
        rows.append(train_variant(cfg, v, arrays, model_points, oset, budget, out, val_arrays, topo))
    if not main:  # process 0 writes the summaries and evaluates
        return {"process_id": topo.process_id, "num_processes": topo.num_processes, "variants": rows}
    if cfg.export.enabled and cfg.export.pack:
        parts = pack_dir(out / "params", out / "carry", "params.tar", cfg.export.max_part_mib)
        print(f"[export] params of all variants packed into {len(parts)} part(s) under {out / 'carry'} "
              f"(restore: cat {out}/carry/params.tar.part* > params.tar && tar xf params.tar)", flush=True)
    summary = {"dataset": str(root), "gen_s": round(t_gen, 2), "data_s": round(t_data, 2),
               "device": str(jax.devices()[0].device_kind), "n_devices": jax.device_count(),
               "num_processes": topo.num_processes, "hardware": harness.hardware(), "variants": rows,
               "config": cfg.to_dict()}
    sio.atomic_write_json(out / "train_summary.json", summary)
    table = format_summary(rows)
    sio.atomic_write_bytes(out / "train_summary.md", (f"device: {summary['device']} x{summary['n_devices']}\n\n"
                                                      f"{table}\n").encode())
    print(table)
    print(f"gen {t_gen:.1f} s, samples {t_data:.1f} s; summary -> {out / 'train_summary.json'}", flush=True)
    if cfg.eval.enabled:
        from experiments import eval_posenet

        eval_args = [f"out={out}", f"dataset={root}", f"objects={cfg.objects}", f"seed={cfg.seed}",
                     f"variants=[{','.join(cfg.variants)}]", f"progress={str(cfg.progress).lower()}",
                     f"n_points={cfg.data.n_points}", f"min_visible_pixels={cfg.data.min_visible_pixels}",
                     f"max_objects={cfg.data.max_objects}", *cfg.eval.args]
        if cfg.objects_dir is not None:
            eval_args.append(f"objects_dir={cfg.objects_dir}")
        if cfg.compile_cache:
            eval_args.append(f"compile_cache={cfg.compile_cache}")
        eval_posenet.main(eval_args)
    return summary


if __name__ == "__main__":
    main()
