"""Benchmark ReorientBot: ``python -m experiments.bench_reorientbot key=value ...`` (configs/bench_reorientbot.yaml).

Tasks (``tasks``), written to ``out``: ``summary.json`` (rows, the hardware record, the config) and ``table.md``.
The scoring rows use untrained scorers (``scorers.init_params``: the same work as trained ones); the planning rows
use ``planning.scorers`` (trained weights of ``tool``) when given, else untrained ones (``summary.json`` says which).

* ``scoring``: one jit-compiled, batched call of ``scorers.score_reorient_poses`` (pose model: ``scoring.poses``
  reorientation poses x ``scoring.grasps`` goal grasps, averaged over the grasps; the design's full call is
  40,960 x 32) and of ``scorers.score_waypoints`` (waypoint model: ``scoring.waypoint_grasps`` pile grasps x
  ``scoring.waypoint_poses`` selected poses). Inputs are random (the cost does not depend on the values) and put on
  the device first; one untimed call compiles (``compile_s`` = its time less the median), then ``scoring.repeats``
  calls, each waited for (``block_until_ready``): ``ms_median``, ``ms_p90``, ``queries_per_s`` = poses x grasps /
  median; ``target_ms`` is the issue's target for the full pose-model call on one H100.
* ``planning``: ``planner.plan_task`` (scene build and settle, candidates, ``plan_reorient``: the planning time of
  the evaluation protocol, reset until the reorientation plan; nothing is executed) of each method in
  ``planning.methods`` on the first ``planning.tasks`` task seeds from ``planning.first_seed`` with an eligible
  target, after one untimed warm-up task (the next seed: compilation of IK and scorers). Per method: median and 90th
  percentile of the planning time and the median of each stage of ``planner.STAGES`` (scene, heightmap, sampling:
  wrist depth + grasps + candidate poses, scoring: both scorers and the selection, ik: IK and forward kinematics,
  collision: configuration checks, ompl: RRT-Connect + simplification; other: the rest); ``candidates`` planned
  from, ``ik_solved`` of them with every IK solved and ``planned`` = tasks with a plan, summed over the tasks.
  ``planning.max_plans``, ``planning.max_poses`` (learned: reorientation poses scored, a random subset; 0 = all, the
  design) and ``planning.rrt_timeout`` bound the work per task.
* ``labels``: labels/s of ``labels.pose_labels`` for each drop backend of ``labels.backends`` (mujoco: native
  MuJoCo on every core; mjx: MJX-JAX; warp: MJX with MuJoCo Warp; one batched call for all ``labels.seeds`` tasks,
  as a ``gen_reorient_labels`` shard; an untimed call first compiles) and of ``labels.waypoint_labels`` in
  ``labels.workers`` processes (0: every core; 1: in-process), one task at a time, the tasks dealt round-robin;
  each process labels its first task untimed (compilation), then all start together. ``labels_per_s`` = samples /
  wall time of the timed part; ``samples`` counts the labels made (each kind's ``samples_per_seed`` per task).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pathlib
import queue as queue_mod
import time
import traceback

import numpy as np

from experiments import harness

TASKS = ("scoring", "planning", "labels")
LABEL_KINDS = ("pose", "waypoint")
DROP_BACKENDS = ("mujoco", "mjx", "warp")
UNTRAINED = "untrained scorers (scorers.init_params): the same work as trained ones"


def main(argv=None) -> dict:
    """``python -m experiments.bench_reorientbot key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("bench_reorientbot", run, argv)


def _stats_ms(secs: list[float]) -> dict:
    return {"ms_median": 1e3 * float(np.median(secs)), "ms_p90": 1e3 * float(np.percentile(secs, 90))}


def _time_calls(f, args, repeats: int) -> tuple[float, list[float]]:
    """(first call s, [s per timed call]) of ``f(*args)``, every call waited for."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    secs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        secs.append(time.perf_counter() - t0)
    return first, secs


# ------------------------------------------------------------------------------------------------ scoring


def bench_scoring(s) -> list[dict]:
    import functools

    import jax

    from skills.reorientbot import scorers as sc

    rng = np.random.default_rng(0)
    hm = rng.uniform(0.0, 0.2, (sc.HEIGHTMAP_SIZE, sc.HEIGHTMAP_SIZE)).astype(np.float32)
    onehot = sc.class_one_hot(sc.CLASS_IDS[0])
    init = np.concatenate([rng.uniform(-0.5, 0.5, 3), [1.0, 0.0, 0.0, 0.0]]).astype(np.float32)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    rows = []
    for name, model, fn, G, N, chunk in (
        ("pose model", sc.PoseModel(), sc.score_reorient_poses, s.grasps, s.poses, s.chunk),
        ("waypoint model", sc.WaypointModel(), sc.score_waypoints, s.waypoint_grasps, s.waypoint_poses,
         s.waypoint_chunk),
    ):
        params = sc.init_params(model, jax.random.PRNGKey(0))
        args = jax.device_put((params, hm, onehot, init, f32(G, 6), f32(N, 7)))
        first, secs = _time_calls(functools.partial(fn, chunk=chunk), args, s.repeats)
        st = _stats_ms(secs)
        rows.append({"task": "scoring", "impl": name, "poses": N, "grasps": G, "chunk": chunk, "repeats": s.repeats,
                     **st, "compile_s": max(first - st["ms_median"] / 1e3, 0.0),
                     "queries_per_s": N * G / (st["ms_median"] / 1e3),
                     **({"target_ms": s.target_ms} if name == "pose model" else {})})
    return rows


# ------------------------------------------------------------------------------------------------ planning


def find_tasks(piles, oset, tparams, first_seed: int, max_seeds: int, n: int) -> list:
    """The first ``n`` tasks (``tasks.make_task``) from ``first_seed`` with an eligible target (status ok)."""
    from skills.reorientbot import tasks as tk

    out = []
    for seed in range(first_seed, first_seed + max_seeds):
        if len(out) >= n:
            break
        t = tk.make_task(seed, piles, oset, tparams)
        if t.status == 0:
            out.append(t)
    return out


def bench_planning(cfg, tasks, oset, tparams, w: dict) -> list[dict]:
    """Rows per method: planning time (median, p90) and its stages (module doc); ``tasks``: the warm-up task last;
    ``w``: the learned planner's scorer weights ({kind: params}, ``evaluate.load_weights``)."""
    from skills.reorientbot import planner as P

    pc = cfg.planning
    p = P.PlannerParams(max_plans=pc.max_plans, rrt_timeout=pc.rrt_timeout, max_poses=pc.max_poses or None,
                        pose_bucket=min(P.PlannerParams.pose_bucket, pc.max_poses or P.PlannerParams.pose_bucket))
    weights = {"pose_params": w["pose"], "waypoint_params": w["waypoint"]}
    timed, warm = tasks[:-1], tasks[-1]
    rows = []
    for m in pc.methods:
        kw = weights if m == "learned" else {}
        P.plan_task(warm, oset, tparams, m, p, **kw)  # compiles IK (and the scorers for the learned planner)
        planned, recs = 0, []
        for t in timed:
            _, plan, rec, _ = P.plan_task(t, oset, tparams, m, p, **kw)
            planned, recs = planned + (plan is not None), recs + [rec]
        pt = [r["planning_time"] for r in recs]
        row = {"task": "planning", "impl": m, "tasks": len(recs), "planned": planned,
               "candidates": sum(r["counts"]["candidates"] for r in recs),
               "ik_solved": sum(r["counts"]["solved"] for r in recs), "s_median": float(np.median(pt)),
               "s_p90": float(np.percentile(pt, 90))}
        for k in (*P.STAGES, "other"):
            row[f"{k}_s"] = float(np.median([r["timing"][k] for r in recs]))
        row["task_seeds"] = [int(r["seed"]) for r in recs]
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------------------------ labels


def _label_params(cfg):
    from skills.reorientbot import labels as lb

    lc = cfg.labels
    return lb.LabelParams(samples=lc.samples_per_seed, drop_time=lc.drop_time, rrt_timeout=lc.rrt_timeout,
                          ik_batch=lc.ik_batch)


def bench_pose_labels(cfg, tasks, oset, tparams, backend: str) -> dict:
    import jax

    from sim import drops as sdrops
    from skills.reorientbot import labels as lb

    lp = _label_params(cfg)
    if backend == "warp":  # labels.pose_labels takes any sim.drops scene; MJX through MuJoCo Warp
        scene = sdrops.make_drop_scene(oset.classes, sdrops.DropConfig(table_z=tparams.table_z, max_time=lp.drop_time,
                                                                       impl="warp"))
        call = "mjx"
    else:
        scene, call = lb._drop_scene(oset, tparams, lp, backend), backend
    key = jax.random.PRNGKey(0)
    pad = len(tasks) * lp.samples
    t0 = time.perf_counter()
    lb.pose_labels(tasks, oset, tparams, lp, key, backend=call, drop_scene=scene, pad_to=pad)  # compiles
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    d, status = lb.pose_labels(tasks, oset, tparams, lp, jax.random.fold_in(key, 1), backend=call, drop_scene=scene,
                               pad_to=pad)
    secs = time.perf_counter() - t0
    n = len(d.get("seed", ()))
    return {"task": "labels", "impl": f"pose/{backend}", "workers": 1, "seeds": len(tasks), "samples": n,
            "positives": int(d["label"].sum()) if n else 0, "wall_s": secs,
            "labels_per_s": n / secs if secs > 0 else None, "compile_s": max(first - secs, 0.0)}


def _waypoint_worker(w: int, n_workers: int, cfg_dict: dict, seeds: list, barrier, out) -> None:
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # many processes may share one GPU
    try:
        import jax

        from experiments import config as cfgmod
        from skills.reorientbot import labels as lb

        cfg = cfgmod.from_mapping(cfgmod.schema("bench_reorientbot"), cfg_dict)
        harness.setup_jax(cfg)
        piles, oset, tparams = _load(cfg)
        lp = _label_params(cfg)
        from skills.reorientbot import tasks as tk

        mine = [tk.make_task(s, piles, oset, tparams) for s in seeds[w::n_workers]]
        key = jax.random.PRNGKey(2)
        if mine:
            lb.waypoint_labels(mine[0], oset, tparams, lp, key)  # warm-up (compiles IK), untimed
        if barrier is not None:
            barrier.wait()
        t0, n, pos = time.monotonic(), 0, 0
        for t in mine:
            d, _ = lb.waypoint_labels(t, oset, tparams, lp, jax.random.fold_in(key, int(t.seed)))
            n += len(d.get("seed", ()))
            pos += int(d["reorientable"].sum()) if d else 0
        out.put({"worker": w, "t0": t0, "t1": time.monotonic(), "samples": n, "positives": pos})
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises
        if barrier is not None:
            barrier.abort()
        out.put({"worker": w, "error": traceback.format_exc()})


def bench_waypoint_labels(cfg, seeds: list) -> dict:
    W = max(1, min(cfg.labels.workers or os.cpu_count() or 1, len(seeds)))
    if W == 1:  # in-process
        q: queue_mod.Queue = queue_mod.Queue()
        _waypoint_worker(0, 1, cfg.to_dict(), seeds, None, q)
        results = [q.get()]
    else:
        results = _spawn(W, cfg, seeds)
    err = [r for r in results if "error" in r]
    if err:
        raise RuntimeError(f"waypoint label worker {err[0]['worker']} failed:\n{err[0]['error']}")
    wall = max(r["t1"] for r in results) - min(r["t0"] for r in results)
    n = sum(r["samples"] for r in results)
    return {"task": "labels", "impl": "waypoint/native", "workers": W, "seeds": len(seeds), "samples": n,
            "positives": sum(r["positives"] for r in results), "wall_s": wall,
            "labels_per_s": n / wall if wall > 0 else None}


def _spawn(W: int, cfg, seeds: list) -> list[dict]:
    ctx = mp.get_context("spawn")  # JAX does not survive fork
    barrier, out = ctx.Barrier(W), ctx.Queue()
    procs = [ctx.Process(target=_waypoint_worker, args=(w, W, cfg.to_dict(), seeds, barrier, out), daemon=True)
             for w in range(W)]
    for p in procs:
        p.start()
    results = []
    try:
        deadline = time.monotonic() + cfg.labels.timeout_s
        while len(results) < W:
            try:
                results.append(out.get(timeout=5.0))
            except queue_mod.Empty:
                if time.monotonic() > deadline or not any(p.is_alive() for p in procs):
                    raise RuntimeError(f"waypoint label workers: {len(results)} of {W} reported before the timeout "
                                       f"({cfg.labels.timeout_s:.0f} s) or their exit") from None
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    return results


# ------------------------------------------------------------------------------------------------ run


def _load(cfg):
    """(piles, object set, task params) of the config (piles generated into ``out/piles`` when no folder)."""
    from experiments.train_safepicking import load_or_generate_piles
    from skills.reorientbot import tasks as tk
    from skills.safepicking import piles as sp

    piles, ids = load_or_generate_piles(cfg.piles, cfg.out, train_range=False)
    piles = {i: piles[i] for i in ids}
    return piles, sp.object_set(cfg.piles.objects), tk.TaskParams(tool=cfg.tool, objects=cfg.piles.objects)


COLS = {  # table columns per task
    "scoring": ["task", "impl", "poses", "grasps", "ms_median", "ms_p90", "queries_per_s", "compile_s", "target_ms"],
    "planning": ["task", "impl", "tasks", "candidates", "ik_solved", "planned", "s_median", "s_p90", "scene_s",
                 "heightmap_s", "sampling_s", "scoring_s", "ik_s", "collision_s", "ompl_s", "other_s"],
    "labels": ["task", "impl", "workers", "seeds", "samples", "positives", "wall_s", "labels_per_s", "compile_s",
               "status"],
}


def tables(rows: list[dict]) -> str:
    """One markdown table per task that has rows, in ``TASKS`` order."""
    parts = []
    for t in TASKS:
        rs = [r for r in rows if r["task"] == t]
        if rs:
            parts.append(f"## {t}\n\n" + harness.table(rs, [c for c in COLS[t] if any(c in r for r in rs)]))
    return "\n\n".join(parts)


def _check(cfg) -> None:
    from skills.reorientbot import planner as P
    from skills.reorientbot import train as T

    def bad(name, got, valid):
        wrong = sorted(set(got) - set(valid))
        if wrong:
            raise ValueError(f"{name}: unknown {wrong}; valid: {', '.join(valid)}")

    bad("tasks", cfg.tasks, TASKS)
    bad("planning.methods", cfg.planning.methods, P.METHODS)
    bad("labels.kinds", cfg.labels.kinds, LABEL_KINDS)
    bad("labels.backends", cfg.labels.backends, DROP_BACKENDS)
    T.check_tool(cfg.tool)
    s, pc, lc = cfg.scoring, cfg.planning, cfg.labels
    if min(s.poses, s.grasps, s.chunk, s.waypoint_grasps, s.waypoint_poses, s.waypoint_chunk, s.repeats) < 1:
        raise ValueError("scoring.poses, grasps, chunk, waypoint_grasps, waypoint_poses, waypoint_chunk and repeats "
                         "must be >= 1")
    if min(pc.tasks, pc.max_seeds, pc.max_plans) < 1 or pc.max_poses < 0 or pc.rrt_timeout <= 0:
        raise ValueError("planning.tasks, max_seeds and max_plans must be >= 1, planning.max_poses >= 0 (0: all) and "
                         "planning.rrt_timeout > 0")
    if min(lc.seeds, lc.samples_per_seed, lc.ik_batch) < 1 or lc.workers < 0:
        raise ValueError("labels.seeds, samples_per_seed and ik_batch must be >= 1 and labels.workers >= 0 "
                         "(0: every core)")


def run(cfg) -> dict:
    _check(cfg)
    from skills.reorientbot import evaluate as ev

    # untrained for scorers=None; a missing file or another tool's weights: the error before any work
    weights = ev.load_weights(cfg.planning.scorers, cfg.tool, ["learned"]) if "planning" in cfg.tasks else {}
    out = pathlib.Path(cfg.out)
    t_start = time.perf_counter()
    say = lambda msg: print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)  # noqa: E731
    rows: list[dict] = []
    if "scoring" in cfg.tasks:
        rows += bench_scoring(cfg.scoring)
        say(f"scoring: pose model {harness.fmt(rows[0]['ms_median'])} ms per call")
    if "planning" in cfg.tasks or "labels" in cfg.tasks:
        piles, oset, tparams = _load(cfg)
        say(f"{len(piles)} piles")
        n_plan = cfg.planning.tasks + 1 if "planning" in cfg.tasks else 0
        n_lab = cfg.labels.seeds if "labels" in cfg.tasks else 0
        tasks = find_tasks(piles, oset, tparams, cfg.planning.first_seed, cfg.planning.max_seeds, max(n_plan, n_lab))
        if len(tasks) < max(n_plan, n_lab, 2 if n_plan else 1):
            raise ValueError(f"only {len(tasks)} task seeds with an eligible target in seeds "
                             f"{cfg.planning.first_seed}..{cfg.planning.first_seed + cfg.planning.max_seeds - 1}; "
                             f"need {max(n_plan, n_lab)}: raise planning.max_seeds or use more piles (piles.*)")
        say(f"{len(tasks)} tasks (seeds {[int(t.seed) for t in tasks]})")
        if n_plan:
            rows += bench_planning(cfg, tasks[:n_plan], oset, tparams, weights)
            say("planning: " + ", ".join(f"{r['impl']} {harness.fmt(r['s_median'])} s" for r in rows
                                         if r["task"] == "planning"))
        if n_lab:
            lt = tasks[:n_lab]
            if "pose" in cfg.labels.kinds:
                for b in cfg.labels.backends:
                    try:
                        rows.append(bench_pose_labels(cfg, lt, oset, tparams, b))
                    except (ImportError, RuntimeError) as e:  # e.g. no warp-lang: the row says so
                        rows.append({"task": "labels", "impl": f"pose/{b}", "status": f"failed: {e}"[:300]})
                    say(f"labels {rows[-1]['impl']}: {harness.fmt(rows[-1].get('labels_per_s'))} labels/s")
            if "waypoint" in cfg.labels.kinds:
                rows.append(bench_waypoint_labels(cfg, [int(t.seed) for t in lt]))
                say(f"labels waypoint: {harness.fmt(rows[-1]['labels_per_s'])} labels/s")
    text = tables(rows)
    scorers = {"scoring": UNTRAINED, "planning": f"trained: {cfg.planning.scorers}" if cfg.planning.scorers else UNTRAINED}
    summary = {"rows": rows, "scorers": scorers, "hardware": harness.hardware(), "config": cfg.to_dict(),
               "seconds": time.perf_counter() - t_start}
    harness.write_bench(out, summary, text)
    return summary


if __name__ == "__main__":
    main()
