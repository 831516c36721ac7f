"""Robot benchmarks: ``python -m experiments.bench_robot key=value ...`` (configs/bench_robot.yaml).

1. Batched JAX kinematics on the default JAX device: FK configs/s, IK solves/s (full 6-D and free tool
   axis) for each batch size in ``ik_batch`` with the success rate at 1 mm / 1 deg on random reachable
   targets (FK of random configurations within the planning bounds), for ``ik`` (``n_restarts`` parallel
   restarts) and ``ik_two_stage`` (``first_restarts``, then ``n_restarts`` more for the failures only), and the
   JAX capsule collision check
   (configs/s against ``n_spheres`` spheres + ``n_boxes`` boxes). Compile time is reported separately; a
   rate is ``batch / median wall time`` of ``repeats`` runs after the compile.
2. RRT-Connect planning (OMPL + native MuJoCo checks, CPU, single thread) in pile scenes: for each of
   ``plan_scenes`` settled piles of ``n_objects`` primitives in front of the robot, ``plan_queries`` queries
   between collision-free configurations with the tool above random pile objects / over the containers
   (like the pick-and-place queries). Reports median and 90th percentile planning time and success rate.

Writes ``out/summary.json`` and ``out/table.md`` and prints the table. Tiny defaults run on the CPU; the
GPU command is in the README of experiments (IK on the accelerator, planning always on the host CPU).
"""

from __future__ import annotations

import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from experiments import harness
from sim import io as sio
from sim import objects as sobj
from sim import piles
from skills import kinematics as kin
from skills import pick_place as pp
from skills import planning as pl


def _time(fn, repeats: int) -> tuple[float, float]:
    """(first call s incl. compile, median s of ``repeats`` further calls)."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return first, float(np.median(ts))


def bench_kinematics(cfg) -> list[dict]:
    p = kin.make_params(cfg.tool)
    p_ik = kin.make_params(cfg.tool, range_fraction=0.955)
    rows = []
    key = jax.random.PRNGKey(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    sph = np.concatenate([rng.uniform([0.3, -0.4, 0.0], [0.8, 0.4, 0.4], (cfg.n_spheres, 3)),
                          np.full((cfg.n_spheres, 1), 0.02)], 1)
    boxes = []
    for _ in range(cfg.n_boxes):
        T = np.eye(4)
        T[:3, 3] = rng.uniform([0.3, -0.4, 0.0], [0.8, 0.4, 0.3])
        boxes.append((T, rng.uniform(0.02, 0.06, 3)))
    scene = kin.make_scene(sph, boxes)
    fk = jax.jit(kin.tip_pose)
    col = jax.jit(kin.collision_distance)
    for B in cfg.ik_batch:
        kq, kik, key = jax.random.split(key, 3)
        q = jax.random.uniform(kq, (B, 7), minval=p_ik.lower, maxval=p_ik.upper)
        T = fk(p, q)
        c_fk, t_fk = _time(lambda: fk(p, q), cfg.repeats)
        c_col, t_col = _time(lambda: col(p, q, scene), cfg.repeats)
        for method, free in (("ik", False), ("ik", True), ("ik_two_stage", False), ("ik_two_stage", True)):
            if method == "ik":
                f = lambda: kin.ik(p_ik, T, kik, free_axis=free, n_restarts=cfg.n_restarts, n_iters=cfg.n_iters)
            else:
                f = lambda: kin.ik_two_stage(p_ik, T, kik, free_axis=free, first_restarts=cfg.first_restarts,
                                             second_restarts=cfg.n_restarts, n_iters=cfg.n_iters)
            c_ik, t_ik = _time(f, cfg.repeats)
            r = f()
            rows.append({
                "method": method, "batch": B, "free_axis": free, "ik_solves_per_s": B / t_ik, "ik_time_s": t_ik,
                "ik_compile_s": c_ik - t_ik,
                "ik_success": float(jnp.mean(r.success)), "ik_pos_err_p99_m": float(jnp.percentile(r.pos_err, 99)),
                "fk_configs_per_s": B / t_fk, "collision_configs_per_s": B / t_col,
                "n_restarts": cfg.n_restarts, "n_iters": cfg.n_iters,
            })
            tqdm.write(f"{method} B={B} free_axis={free}: {B / t_ik:.0f} IK solves/s, success {rows[-1]['ik_success']:.4f}")
    return rows


def bench_planning(cfg) -> dict:
    object_set = sobj.load_object_set("primitives")
    params = piles.PileParams(objects_per_pile=cfg.n_objects)
    times, ok, msgs = [], [], []
    side = pp.Container("side", (0.25, 0.48))
    box = pp.Container("box", (0.25, -0.48))
    for s in sio.progress(range(cfg.plan_scenes), desc="plan scenes"):
        res = piles.generate_piles(object_set, n=1, seed=cfg.seed + s, params=params, backend="mujoco", render=False, nthread=1)
        classes = [object_set.by_id(int(c)) for c in res.class_ids[0]]
        wc = pp.Workcell(classes, res.quat[0], res.pos[0] + np.array([0.5, 0.0, 0.0]), [side, box], object_set,
                         tool=cfg.tool, cfg=pp.SkillConfig(n_candidates=32), seed=cfg.seed + s)
        wc.step(0.2)
        wc.checker.sync(wc.data)
        rng = np.random.default_rng([cfg.seed, s])
        # tool-down poses above random objects / containers
        T = []
        for _ in range(32):
            if rng.random() < 0.7:
                b = wc.info.body_ids[rng.integers(len(classes))]
                p = wc.data.xipos[b] + np.array([0, 0, rng.uniform(0.12, 0.25)])
            else:
                c = side if rng.random() < 0.5 else box
                p = np.array([c.center[0], c.center[1], rng.uniform(0.15, 0.3)])
            Tt = np.eye(4)
            Tt[:3, :3] = np.diag([1.0, -1.0, -1.0])
            Tt[:3, 3] = p + np.append(rng.uniform(-0.03, 0.03, 2), 0)
            T.append(Tt)
        r = wc.ik_batch(np.stack(T), wc.q(), free_axis=True)
        qs = [q for q, good in zip(r.q, r.success) if good and wc.checker.is_valid(q)]
        qs.append(wc.q())
        for k in range(cfg.plan_queries):
            i, j = rng.choice(len(qs), 2, replace=False)
            pr = pl.plan(wc.checker, qs[i], qs[j], timeout=cfg.plan_timeout, seed=cfg.seed + 1)
            times.append(pr.planning_time)
            ok.append(pr.success)
            msgs.append(pr.message)
    t = np.array(times)
    return {
        "n_queries": len(t), "success_rate": float(np.mean(ok)) if ok else None,
        "planning_time_median_s": float(np.median(t)) if len(t) else None,
        "planning_time_p90_s": float(np.percentile(t, 90)) if len(t) else None,
        "planning_time_max_s": float(t.max()) if len(t) else None,
        "failures": [m for m, g in zip(msgs, ok) if not g],
        "n_objects": cfg.n_objects, "plan_scenes": cfg.plan_scenes,
    }


def main(argv=None):
    """``python -m experiments.bench_robot key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("bench_robot", run, argv)


def run(cfg):
    out = pathlib.Path(cfg.out)
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    summary = {"config": cfg.to_dict(), "jax_device": device, "cpu_count": os.cpu_count(), "hardware": harness.hardware()}
    if cfg.kinematics:
        summary["kinematics"] = bench_kinematics(cfg)
    if cfg.planning:
        summary["planning"] = bench_planning(cfg)
    lines = [f"# bench_robot ({device}, {os.cpu_count()} CPU cores)", ""]
    if "kinematics" in summary:
        lines += ["| IK method | batch | free axis | IK solves/s | IK success | IK compile s | FK configs/s | collision configs/s |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in summary["kinematics"]:
            lines.append(f"| {r['method']} | {r['batch']} | {r['free_axis']} | {r['ik_solves_per_s']:.0f} | {r['ik_success']:.4f} | "
                         f"{r['ik_compile_s']:.1f} | {r['fk_configs_per_s']:.0f} | {r['collision_configs_per_s']:.0f} |")
        lines.append("")
    if "planning" in summary:
        p = summary["planning"]
        lines += ["| planning (RRT-Connect, native MuJoCo checks, 1 CPU thread) | value |", "|---|---|",
                  f"| queries | {p['n_queries']} |", f"| success rate | {harness.fmt(p['success_rate'])} |",
                  f"| median s | {harness.fmt(p['planning_time_median_s'])} |", f"| p90 s | {harness.fmt(p['planning_time_p90_s'])} |"]
    table = "\n".join(lines) + "\n"
    print(table)
    sio.atomic_write_bytes(out / "table.md", table.encode())
    sio.atomic_write_json(out / "summary.json", summary)
    return summary


if __name__ == "__main__":
    main()
