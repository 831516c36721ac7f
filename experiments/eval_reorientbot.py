"""Evaluate ReorientBot's planners: ``python -m experiments.eval_reorientbot piles=DIR tools=[i,l]
methods=[learned,heuristic] scorers_i=RUN scorers_l=RUN n_tasks=100 ...`` (configs/eval_reorientbot.yaml).

Tasks (per tool, ``tasks_{tool}.json``, made once and reused): seeds from ``first_seed`` on draw a pile among the
unseen piles, a target of visibility > 0.95 and a goal face (``skills.reorientbot.tasks``); a task is kept only if
direct pick-and-place planning fails (``planner.plan_place`` from the settled pile), so that every task needs a
reorientation. Rejected seeds are counted by reason (no eligible target, direct pick-and-place planned).
Per tool, method and task: ``skills.reorientbot.planner.run_task`` -> ``{tool}/{method}/{seed:06d}.json``
(success_reorient, success_place, success, auc, planning_time, execution_time, trajectory_length, counts); finished
tasks are skipped on a rerun. Summary (``summary.json``, ``tables.md``): reorientation success, placement success
given reorientation, overall success with 95 % bootstrap intervals (``mf.stats``), and planning time, execution time
and trajectory length (mean, median) over the tasks that both methods solved; and per tool (``paired`` in the
summary, a second table) the paired differences of the first method minus each other one on the same tasks
(``evaluate.paired``): mean reorientation and overall success differences, and over the tasks both solved the
median per-task difference of planning time, execution time and trajectory length, each with its 95 % paired
bootstrap interval (``n_resamples`` from ``bootstrap_seed``), the thesis' direction and a verdict (held, reversed,
not resolved).
GIFs (``gifs/{tool}_{seed:06d}.gif``): for the first ``gif_tasks`` tasks of each tool, every method's executed run
of the same task, labelled with its outcome, side by side (``sim.video``: qpos every ``evaluate.GIF_EVERY`` physics
steps, ``gif_frames`` frames of ``gif_size`` from a fixed camera over the pile, the reorientation area and the shelf; a
method without a plan shows the start state); a task whose GIF is missing is run again for it (its JSON rewritten
with that run).
Running (``skills.reorientbot.evaluate``): task collection is serial, in this process; then each (tool, task) whose
records or GIF are missing runs its methods in order, in this process (``workers: 1``) or in N spawned processes
(``workers: N``; 0 = one per CPU core, at most 16), each building its own piles, parameters and scorers from the
config; only this process writes the JSON files and GIFs, as each task finishes, so the layout and resume are the
same whatever ``workers``. Records depend on the task seed only, except what follows from OMPL's RRT-Connect
paths, which are not seeded (its global RNG, its time limits) and may differ between any two runs.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from experiments import harness


def main(argv=None) -> dict:
    """``python -m experiments.eval_reorientbot key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("eval_reorientbot", run, argv, resumable=True)


def _ci(values, n_resamples: int, seed: int = 0) -> dict:
    from mf import stats

    v = np.asarray(values, np.float64).ravel()
    m, lo, hi = stats.mean_interval(v, n_resamples=n_resamples, seed=seed)
    f = lambda x: float(x) if np.isfinite(x) else None  # noqa: E731  (no values / one value: no interval)
    return {"mean": f(m), "lo": f(lo), "hi": f(hi), "n": int(v.size)}


def make_tasks(cfg, tool, piles, oset, tparams, p) -> dict:
    """``tasks_{tool}.json``: accepted seeds and rejection counts (resumable: reused when present)."""
    from sim import io as sio
    from skills.reorientbot import planner as P
    from skills.reorientbot import tasks as tk

    path = pathlib.Path(cfg.out) / f"tasks_{tool}.json"
    key = {"first_seed": cfg.first_seed, "max_seeds": cfg.max_seeds, "n_tasks": cfg.n_tasks, "faces": list(cfg.faces),
           "piles": sorted(piles)}
    if path.exists():
        d = json.loads(path.read_text())
        if d.get("key") == key:
            return d
    seeds, rejected = [], {"no_target": 0, "direct_pick_place_planned": 0}
    for seed in range(cfg.first_seed, cfg.first_seed + cfg.max_seeds):
        if len(seeds) >= cfg.n_tasks:
            break
        t = tk.make_task(seed, piles, oset, tparams)
        if t.status:
            rejected[tk.STATUS[t.status]] = rejected.get(tk.STATUS[t.status], 0) + 1
            continue
        scene = P.ReorientScene(t, oset, tparams, seed=seed)
        if P.plan_place(scene, p, np.random.default_rng([seed, 7])) is not None:
            rejected["direct_pick_place_planned"] += 1
            continue
        seeds.append(seed)
    d = {"key": key, "seeds": seeds, "rejected": rejected, "scanned": len(seeds) + sum(rejected.values())}
    sio.atomic_write_json(path, d)
    return d


def summarize(recs: dict, n_resamples: int, seed: int = 0) -> dict:
    """{method: rates with intervals} and the timings over the tasks every method solved."""
    out = {}
    for m, rs in recs.items():
        reo = [float(r["success_reorient"]) for r in rs]
        place = [float(r["success_place"]) for r in rs if r["success_reorient"]]
        out[m] = {"tasks": len(rs), "success_reorient": _ci(reo, n_resamples, seed),
                  "success_place_given_reorient": _ci(place, n_resamples, seed),
                  "success": _ci([float(r["success"]) for r in rs], n_resamples, seed)}
    solved = set.intersection(*[{r["seed"] for r in rs if r["success"]} for rs in recs.values()]) if recs else set()
    for m, rs in recs.items():
        both = [r for r in rs if r["seed"] in solved]
        for k in ("planning_time", "execution_time", "trajectory_length"):
            v = np.array([r[k] for r in both], np.float64)
            out[m][k] = {"mean": float(v.mean()) if v.size else None, "median": float(np.median(v)) if v.size else None,
                         "n": int(v.size)}
    return out


def _fmt(c):
    if c["mean"] is None:
        return "-"
    ci = "" if c["lo"] is None else f" [{c['lo']:.3f}, {c['hi']:.3f}]"
    return f"{c['mean']:.3f}{ci} (n={c['n']})"


def run(cfg) -> dict:
    import contextlib

    from sim import io as sio
    from sim import parallel
    from sim import video as svideo
    from skills.reorientbot import evaluate as E
    from skills.reorientbot import planner as P
    from skills.reorientbot import tasks as tk
    from skills.reorientbot import train as T
    from skills.safepicking import piles as sp

    for tool in cfg.tools:
        T.check_tool(tool)
    bad = [m for m in cfg.methods if m not in P.METHODS]
    if bad or not cfg.methods:
        raise ValueError(f"methods must name planners from {', '.join(P.METHODS)}, got {list(cfg.methods)}")
    if cfg.n_tasks < 1 or cfg.max_seeds < 1:
        raise ValueError(f"n_tasks and max_seeds must be >= 1, got {cfg.n_tasks} and {cfg.max_seeds}")
    if cfg.gif_tasks < 0 or cfg.gif_frames < 1 or len(cfg.gif_size) != 2 or min(cfg.gif_size) < 16:
        raise ValueError(f"gif_tasks must be >= 0, gif_frames >= 1 and gif_size [width, height] with both >= 16 px, "
                         f"got {cfg.gif_tasks}, {cfg.gif_frames} and {list(cfg.gif_size)}")
    parallel.n_workers(cfg.workers, 1)  # bad values fail before any work
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    piles = sp.load_piles(cfg.piles, cfg.pile_ids or None)
    if not cfg.pile_ids:
        test = {i: v for i, v in piles.items() if i not in sp.TRAIN_IDS}
        piles = test or piles
    oset = sp.object_set(cfg.objects, cfg.objects_dir)
    p = P.PlannerParams(max_plans=cfg.max_plans, rrt_timeout=cfg.rrt_timeout)
    scorers = tuple((t, cfg.scorers_i if t == "i" else cfg.scorers_l) for t in cfg.tools)
    for t, folder in scorers:  # a missing or mismatched scorer fails before any work (the runners load their own)
        E.load_weights(folder, t, cfg.methods)
    setup = E.EvalSetup(str(cfg.piles), tuple(sorted(piles)), tuple(cfg.methods), scorers, cfg.objects,
                        cfg.objects_dir, tuple(cfg.faces), cfg.max_plans, cfg.rrt_timeout, tuple(cfg.gif_size),
                        cfg.gif_frames, cfg.compile_cache)
    t0 = time.perf_counter()
    summary: dict = {"config": cfg.to_dict(), "hardware": harness.hardware(), "tools": {}}
    lines = ["| tool | method | tasks | reorientation | placement given reorientation | overall | planning s (median) "
             "| execution s (median) | trajectory rad (median) |", "|" + "---|" * 9]
    tasks, todo = {}, []
    for tool in cfg.tools:
        tparams = tk.TaskParams(tool=tool, faces=tuple(cfg.faces), objects=cfg.objects)
        tasks[tool] = make_tasks(cfg, tool, piles, oset, tparams, p)
        for m in cfg.methods:
            (out / tool / m).mkdir(parents=True, exist_ok=True)
        for i, seed in enumerate(tasks[tool]["seeds"]):
            gif = i < cfg.gif_tasks and not (out / "gifs" / f"{tool}_{seed:06d}.gif").exists()
            ms = tuple(m for m in cfg.methods if gif or not (out / tool / m / f"{seed:06d}.json").exists())
            if ms:
                todo.append((tool, seed, ms, gif))
    with contextlib.closing(E.run_tasks(setup, todo, cfg.workers)) as results:
        for res in results:
            for m, r in res.records.items():
                sio.atomic_write_json(out / res.tool / m / f"{res.seed:06d}.json", r)
            if res.frames is not None:
                (out / "gifs").mkdir(parents=True, exist_ok=True)
                svideo.side_by_side_gif(res.frames, out / "gifs" / f"{res.tool}_{res.seed:06d}.gif")
    paired = {}
    for tool in cfg.tools:
        recs = {m: [json.loads((out / tool / m / f"{seed:06d}.json").read_text()) for seed in tasks[tool]["seeds"]]
                for m in cfg.methods}
        s = summarize(recs, cfg.n_resamples, cfg.bootstrap_seed)
        paired[tool] = E.paired(recs, cfg.methods, cfg.n_resamples, cfg.bootstrap_seed)
        summary["tools"][tool] = {"tasks": tasks[tool], "methods": s, "paired": paired[tool]}
        for m, v in s.items():
            med = lambda k: "-" if v[k]["median"] is None else f"{v[k]['median']:.3f}"  # noqa: E731
            lines.append(f"| {tool} | {m} | {v['tasks']} | {_fmt(v['success_reorient'])} | "
                         f"{_fmt(v['success_place_given_reorient'])} | {_fmt(v['success'])} | {med('planning_time')} | "
                         f"{med('execution_time')} | {med('trajectory_length')} |")
        t = tasks[tool]
        print(f"tool {tool}: {len(t['seeds'])} tasks from {t['scanned']} seeds, rejected {t['rejected']}", flush=True)
    summary["seconds"] = time.perf_counter() - t0
    summary["gifs"] = sorted(str(g) for g in (out / "gifs").glob("*.gif"))
    pt = E.paired_table(paired)
    if pt:
        lines += ["", pt]
    sio.atomic_write_json(out / "summary.json", summary)
    (out / "tables.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return summary


if __name__ == "__main__":
    main()
