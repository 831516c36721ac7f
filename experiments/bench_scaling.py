"""Scaling benchmark: piles/s and training steps/s on 1, 2, 4, 8 devices (whatever ``jax.devices()`` offers).

    python -m experiments.bench_scaling                                  # CPU, tiny (defaults; 8 fake CPU devices)
    python -m experiments.bench_scaling piles.per_device=6144 piles.backend=mjx piles.sharded_extra=[] \\
        train.batch_per_device=32 train.steps=50 posenet.image_size=256 posenet.width_mult=1.0 \\
        posenet.trunk_blocks=[2,2,2,2] out=out/bench_scaling_h100x8

Weak scaling (the work per device fixed), for every ``k`` of ``devices`` not above the devices JAX sees:

* ``piles``: ``k`` gen_piles processes on this host as one ``jax.distributed`` job (``sim.distributed.launch``; on
  GPUs one GPU each) settle ``k x piles.per_device`` piles into a fresh folder; piles/s = piles / wall seconds of
  the job (process start, compile and writes included: use jobs of minutes for steady rates).
* ``piles_sharded``: ONE gen_piles process on MJX-JAX (``backend=mjx mjx_collision=grouped mjx_devices=k``, plus
  ``piles.sharded_extra``) whose batch of ``k x piles.batch`` worlds is split over its first ``k`` devices
  (``sim.backends.mjx_jax``: a NamedSharding on the world axis); ``k x piles.per_device`` piles, piles/s as above.
* ``train_posenet`` / ``train_dqn``: data-parallel steps (``mf.train.train_step``, ``skills.safepicking.dqn.
  learner_step`` with the fusion_net Q network) on a mesh of the first ``k`` devices, global batch
  ``k x train.batch_per_device``; steps/s over ``train.steps`` steps after ``train.warmup`` (compile) steps.

Efficiency per device = rate(k) / (k rate(1)) (1.0: perfect scaling). Rows go to ``<out>/summary.json`` and a
table to ``<out>/table.md``. On the CPU with fake devices (``xla_flags``) all "devices" share the same cores, so the
numbers there only show that the code path runs.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import sys
import time

import numpy as np

from experiments import harness


TASKS = ("piles", "piles_sharded", "train_posenet", "train_dqn")


def main(argv=None) -> dict:
    """``python -m experiments.bench_scaling key=value ...``"""
    return harness.main("bench_scaling", run, argv)


def device_counts(wanted, available: int) -> list[int]:
    """The entries of ``wanted`` that fit ``available`` devices, sorted, without duplicates; ValueError if none."""
    ks = sorted({int(k) for k in wanted if 1 <= int(k) <= available})
    if not ks:
        raise ValueError(f"devices={list(wanted)}: none fits the {available} device(s) JAX sees; use values in "
                         f"1..{available} (fake CPU devices: xla_flags=--xla_force_host_platform_device_count=N)")
    return ks


def efficiency(rows: list[dict]) -> list[dict]:
    """Add ``efficiency`` = rate / (devices x rate on the fewest devices / their count) per task."""
    for task in dict.fromkeys(r["task"] for r in rows):
        rs = [r for r in rows if r["task"] == task]
        base = min(rs, key=lambda r: r["devices"])
        per = base["rate"] / base["devices"]
        for r in rs:
            r["efficiency"] = r["rate"] / (r["devices"] * per) if per > 0 else None
    return rows


# ------------------------------------------------------------------------------------------------ generation


def bench_piles(cfg, k: int, gpu: bool, work: pathlib.Path, sharded: bool = False) -> dict:
    """``k`` gen_piles processes (one device each), or with ``sharded`` one process whose MJX-JAX batch is split
    over ``k`` local devices; the row of the task."""
    import subprocess

    from sim import distributed

    task = "piles_sharded" if sharded else "piles"
    out = work / f"{task}_{k}"
    shutil.rmtree(out, ignore_errors=True)
    p = cfg.piles
    n = k * p.per_device
    cmd = [sys.executable, "-m", "experiments.gen_piles", f"out={out}", f"n={n}",
           f"objects_per_pile={p.objects_per_pile}", "contact_sheet=0", "render=false", *p.extra]
    if sharded:
        cmd += [f"batch={k * p.batch}", "backend=mjx", "mjx_collision=grouped", f"mjx_devices={k}", *p.sharded_extra]
    else:
        cmd += [f"batch={p.batch}", f"backend={p.backend}"]
    env = {} if gpu else {"JAX_PLATFORMS": "cpu"}
    t = time.perf_counter()
    if sharded:
        procs = [subprocess.Popen(cmd, env={**os.environ, **env})]
    else:
        procs = distributed.launch(k, cmd, one_gpu_each=gpu, env=env)
    rcs = [q.wait() for q in procs]
    wall = time.perf_counter() - t
    if any(rcs):
        raise RuntimeError(f"bench_scaling: gen_piles ({task}, {k} devices) failed (exit codes {rcs}); run "
                           f"{' '.join(cmd)} alone to see why")
    import json

    items = json.loads((out / "manifest.json").read_text())["items"]
    got = sum(v["count"] for v in items.values())
    if got != n:
        raise RuntimeError(f"bench_scaling: {task} on {k} devices wrote {got} piles, expected {n}")
    sim_s = sum(v["sim_seconds"] for v in items.values())
    return {"task": task, "devices": k, "work": n, "seconds": wall, "rate": n / wall, "unit": "piles/s",
            "sim_seconds_summed": sim_s, "backend": sorted({v["backend"] for v in items.values()})[0]}


# ------------------------------------------------------------------------------------------------ training


def _time_steps(step, carry, warmup: int, steps: int):
    import jax

    for _ in range(warmup):
        carry = step(carry)
    jax.block_until_ready(carry)
    t = time.perf_counter()
    for _ in range(steps):
        carry = step(carry)
    jax.block_until_ready(carry)
    return time.perf_counter() - t


def bench_posenet(cfg, k: int) -> dict:
    import jax
    import jax.numpy as jnp

    from mf import learning
    from mf import posenet as pn
    from mf import train as tr

    c = cfg.posenet
    mcfg = pn.PoseNetConfig(variant=c.variant, class_ids=tuple(range(1, c.classes + 1)), symmetric=(False,) * c.classes,
                            image_size=c.image_size, grid_size=c.grid_size, width_mult=c.width_mult,
                            trunk_blocks=tuple(c.trunk_blocks))
    opt = learning.OptimConfig()
    B, P, S, D = k * cfg.train.batch_per_device, c.n_points, c.image_size, c.grid_size
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
    T[:, :3, :3] = np.linalg.qr(rng.normal(size=(B, 3, 3)))[0]
    T[:, :3, 3] = [0.0, 0.0, 0.6]
    batch = pn.PoseBatch(
        rgb=rng.integers(0, 255, (B, S, S, 3)).astype(np.uint8), pix=rng.integers(0, S, (B, P, 2)).astype(np.int32),
        points=(rng.normal(0, 0.03, (B, P, 3)) + [0, 0, 0.6]).astype(np.float32),
        class_index=(np.arange(B) % c.classes).astype(np.int32), origin=np.full((B, 3), -0.04, np.float32) + [0, 0, 0.6],
        pitch=np.full((B,), 0.08 / D, np.float32), grid=rng.integers(0, 2, (B, D, D, D)).astype(np.uint8), T_cam_obj=T)
    mesh = learning.make_mesh(jax.devices()[:k])
    state = learning.replicate(tr.init_train_state(mcfg, opt, jax.random.key(0), jax.tree.map(jnp.asarray, batch)), mesh)
    sb = learning.shard_batch(batch, mesh)
    mp = learning.replicate(jnp.asarray(pn.box_model_points([[0.1, 0.06, 0.04]] * c.classes, 64)), mesh)
    kw = dict(model_cfg=mcfg, opt_cfg=opt, aug_cfg=tr.AugmentConfig(), loss_cfg=tr.LossSettings())
    key, adds = jax.random.key(1), jnp.asarray(True)
    secs = _time_steps(lambda s: tr.train_step(s, sb, key, mp, adds, **kw)[0], state, cfg.train.warmup, cfg.train.steps)
    return {"task": "train_posenet", "devices": k, "work": B, "seconds": secs, "rate": cfg.train.steps / secs,
            "unit": "steps/s", "samples_per_s": cfg.train.steps * B / secs}


def bench_dqn(cfg, k: int) -> dict:
    import functools

    import jax

    from mf import learning
    from skills.safepicking import dqn as D
    from skills.safepicking import qnet as Q
    from skills.safepicking import replay as R

    B = k * cfg.train.batch_per_device
    dcfg = D.DQNConfig(batch_size=B, replay_capacity=4 * B)
    model = Q.make_qnet(Q.QNetConfig(model=cfg.dqn.model))
    q_fn = Q.make_q_fn(model)
    ks = jax.random.split(jax.random.key(0), 6)
    n = dcfg.replay_capacity
    data = R.random_transitions(ks[0], n)
    buf = R.add_batch(R.init(jax.tree.map(lambda x: x[0], data), n), data)
    mesh = learning.make_mesh(jax.devices()[:k])
    state = learning.replicate(D.init_state(Q.init_params(model, ks[4]), dcfg), mesh)
    buf = learning.replicate(buf, mesh)
    step = jax.jit(functools.partial(D.learner_step, q_fn=q_fn, cfg=dcfg, mesh=mesh))
    key = ks[5]
    secs = _time_steps(lambda c: step(c[0], c[1], key)[:2], (state, buf), cfg.train.warmup, cfg.train.steps)
    return {"task": "train_dqn", "devices": k, "work": B, "seconds": secs, "rate": cfg.train.steps / secs,
            "unit": "steps/s", "samples_per_s": cfg.train.steps * B / secs}


def run(cfg) -> dict:
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # the gen_piles processes need the GPUs too
    import jax

    unknown = sorted(set(cfg.tasks) - set(TASKS))
    if unknown:
        raise ValueError(f"tasks: unknown {unknown}; valid: {', '.join(TASKS)}")
    ks = device_counts(cfg.devices, jax.device_count())
    gpu = jax.default_backend() == "gpu"
    out = pathlib.Path(cfg.out)
    rows = []
    for task in cfg.tasks:
        for k in ks:
            if task in ("piles", "piles_sharded"):
                row = bench_piles(cfg, k, gpu, out / "work", sharded=task == "piles_sharded")
            else:
                row = (bench_posenet if task == "train_posenet" else bench_dqn)(cfg, k)
            print(f"{task} on {k} device(s): {row['rate']:.4g} {row['unit']}", flush=True)
            rows.append(row)
    efficiency(rows)
    shutil.rmtree(out / "work", ignore_errors=True)
    cols = ["task", "devices", "work", "seconds", "rate", "unit", "efficiency", "samples_per_s"]
    text = harness.table(rows, cols)
    print(text)
    summary = {"rows": rows, "device": str(jax.devices()[0].device_kind), "n_devices": jax.device_count(),
               "hardware": harness.hardware(), "config": cfg.to_dict()}
    harness.write_json(out / "summary.json", summary)
    from sim import io as sio

    sio.atomic_write_bytes(out / "table.md", (f"device: {summary['device']} x{summary['n_devices']}\n\n{text}\n").encode())
    return summary


if __name__ == "__main__":
    main()
