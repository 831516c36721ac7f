"""Running ReorientBot's evaluation tasks (``experiments.eval_reorientbot``): every method on a (tool, task seed), in
this process (``workers=1``) or in spawned worker processes (:func:`run_tasks`).

A unit of work is one (tool, seed) with the methods still to run on it, in method order, so the side-by-side GIF of a
task comes from one process. Each process builds a :class:`TaskEvaluator` from an :class:`EvalSetup` (strings and
numbers): piles, object set, task and planner parameters, and the scorers' weights loaded from the ``scorers_{tool}``
folders (nothing large is pickled). It returns the records and, when asked, the GIF frames; the caller writes them.
``planner.run_task`` is seeded by the task (scene, IK keys, candidate sampling); OMPL's RRT-Connect is not (its
global RNG is seeded once per process, and its runs stop at time limits), so the planned paths, and what follows
from them, may differ between any two runs, in one process or in several.

Paired differences (:func:`paired`, from the JSON files or ``eval/tasks.jsonl`` lines: :func:`paired_from_records`;
markdown: :func:`paired_table`): per tool, the first method minus each other one over the tasks both ran, as paired
percentile bootstraps (``mf.stats.paired_difference``): the mean reorientation and overall success differences over
all those tasks, and over the tasks both solved (overall success) the median per-task difference of planning time,
execution time and trajectory length, with each method's median and the count. Each has the thesis' direction
(learned better: success higher, times and length lower) and a verdict: "held" (the 95 % interval excludes 0 in
that direction), "reversed" (excludes it the other way) or "not resolved" (contains it, or fewer than two tasks:
no interval). Placement given reorientation is conditional on each method's own reorientations (a different n per
method), not paired: it has no paired difference.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Iterator, Mapping, Sequence

import numpy as np

from sim import parallel

GIF_EVERY = 25  # physics steps between recorded snapshots (0.05 s at the 2 ms step)
GIF_EYE, GIF_AT, GIF_FOVY = (1.55, -0.95, 1.25), (0.25, 0.0, 0.35), 52.0  # the GIF camera: pile, table area, shelf


def gif_camera(size) -> tuple[np.ndarray, np.ndarray]:
    """(K, T_world_cam) of the GIF camera for ``size`` = (W, H)."""
    from sim import cameras

    return cameras.intrinsics_from_fovy(GIF_FOVY, *size), cameras.look_at(np.array(GIF_EYE), np.array(GIF_AT))


def outcome(r: dict) -> str:
    """A record's outcome for a GIF label: success, reoriented, or why it failed."""
    return "success" if r["success"] else ("reoriented" if r["success_reorient"] else r.get("message", "failed"))


@dataclasses.dataclass(frozen=True)
class EvalSetup:
    """What a process running tasks builds its state from: the piles folder and the ids drawn from, object set (and
    models folder, None: the default), shelf goal faces, methods (``planner.METHODS``), scorers ((tool, run folder or
    None: untrained scorers) per tool), planner limits, GIF tile size (W, H) px and frames, JAX compile-cache folder
    (None: off)."""

    piles: str
    pile_ids: tuple[int, ...]
    methods: tuple[str, ...]
    scorers: tuple[tuple[str, str | None], ...]
    objects: str = "primitives"
    objects_dir: str | None = None
    faces: tuple[str, ...] = ("front", "right", "left")
    max_plans: int = 96
    rrt_timeout: float = 1.0
    gif_size: tuple[int, int] = (240, 180)
    gif_frames: int = 16
    compile_cache: str | None = None


@dataclasses.dataclass(frozen=True)
class TaskResult:
    """One (tool, seed)'s run: {method: record} of the methods it ran, the GIF frames {label: frames} (method order)
    when asked for, else None."""

    tool: str
    seed: int
    records: dict
    frames: dict | None = None


def load_weights(folder: str | None, tool: str, methods: Sequence[str]) -> dict:
    """{scorer kind: params} of a ``train_reorientbot`` run folder (None: untrained scorers, ``PRNGKey(0)``); {} when
    no method is learned."""
    import jax

    from skills.reorientbot import scorers as sc
    from skills.reorientbot import train as T

    if "learned" not in methods:
        return {}
    return {k: (T.load_scorer_params(pathlib.Path(folder) / f"{k}_params.npz", k, tool) if folder is not None
                else sc.init_params(T.model_of(k), jax.random.PRNGKey(0))) for k in T.KINDS}


class TaskEvaluator:
    """The piles, object set, parameters and scorer weights of one process running tasks; ``self((tool, seed,
    methods, gif))`` runs ``methods`` on the task in order -> :class:`TaskResult` (gif: record and render each run)."""

    def __init__(self, setup: EvalSetup):
        from skills.reorientbot import planner as P
        from skills.reorientbot import tasks as tk
        from skills.safepicking import piles as sp

        if setup.compile_cache:
            from mf.learning import enable_compile_cache

            enable_compile_cache(setup.compile_cache)
        self.setup = setup
        self.piles = sp.load_piles(setup.piles, list(setup.pile_ids))
        self.oset = sp.object_set(setup.objects, setup.objects_dir)
        self.params = P.PlannerParams(max_plans=setup.max_plans, rrt_timeout=setup.rrt_timeout)
        self.tparams = {t: tk.TaskParams(tool=t, faces=tuple(setup.faces), objects=setup.objects)
                        for t, _ in setup.scorers}
        self.weights = {t: load_weights(f, t, setup.methods) for t, f in setup.scorers}

    def __call__(self, task) -> TaskResult:
        from sim import video as svideo
        from skills.reorientbot import planner as P
        from skills.reorientbot import tasks as tk

        tool, seed, methods, gif = task
        tp, w, size = self.tparams[tool], self.weights[tool], tuple(self.setup.gif_size)
        records, frames = {}, {}
        for m in methods:
            rec_ = svideo.FrameRecorder(GIF_EVERY) if gif else None
            t = tk.make_task(seed, self.piles, self.oset, tp)
            r = P.run_task(t, self.oset, tp, m, self.params, w.get("pose"), w.get("waypoint"), recorder=rec_)
            records[m] = r
            if rec_ is not None:
                frames[f"{m}: {outcome(r)}"] = svideo.render_frames(rec_.model, rec_.qpos, *gif_camera(size), size,
                                                                    self.setup.gif_frames)
        return TaskResult(tool, int(seed), records, frames if gif else None)


def run_tasks(setup: EvalSetup, tasks: Sequence[tuple[str, int, tuple[str, ...], bool]],
              workers: int = 1) -> Iterator[TaskResult]:
    """Run ``tasks`` [(tool, seed, methods, gif)] -> one :class:`TaskResult` each, in completion order (task order for
    one process). ``workers``: 1 = in this process, N = N spawned processes, 0 = one per core
    (``sim.parallel.n_workers``), each with its own :class:`TaskEvaluator`. Close the iterator
    (``contextlib.closing``) to stop early; the workers are terminated."""
    n = parallel.n_workers(workers, len(tasks))
    with parallel.worker_pool(n, TaskEvaluator, setup) as run:
        yield from run(list(tasks))


THESIS_BETTER = "learned"  # the thesis: the learned planner succeeds more often, plans, executes and moves less
PAIRED_RATES = (("success_reorient", "reorientation success"), ("success", "overall success"))  # higher is better
PAIRED_SOLVED = (("planning_time", "planning s"), ("execution_time", "execution s"),
                 ("trajectory_length", "trajectory rad"))  # over the tasks both solved; lower is better


def _by_seed(rs: Sequence[dict], what: str) -> dict:
    out = {}
    for r in rs:
        if r["seed"] in out:
            raise ValueError(f"two records of {what} for task seed {r['seed']}: the paired differences need one "
                             "record per method and task (records of two evaluations mixed?)")
        out[r["seed"]] = r
    return out


def paired(recs: Mapping[str, Sequence[dict]], methods: Sequence[str], n_resamples: int = 2000, seed: int = 0,
           level: float = 0.95) -> dict:
    """One tool's paired differences (module doc): ``recs`` {method: per-task records (``planner.run_task``, each
    with its "seed")}; the first of ``methods`` (A) against each later one (B), both with records -> {"A - B": {"a",
    "b", "tasks" (seeds both ran), "both_solved", "n_resamples", "seed", "level", "metrics": {key: {"label",
    "statistic" ("mean" | "median": of the per-task differences), "over" ("tasks" | "both solved"), "n",
    "difference", "lo", "hi", "verdict", "thesis" (e.g. "learned higher"), and for the timings "median_a",
    "median_b" (None: no task)}}}}; {} with fewer than two methods. Bootstrap: ``n_resamples`` replicates from
    ``seed`` at ``level`` (``mf.stats.paired_difference``)."""
    from mf import stats

    have = [m for m in dict.fromkeys(methods) if m in recs]
    if len(have) < 2 or have[0] != methods[0]:
        return {}

    def test(x, y, statistic, direction):  # direction 0: no thesis on the pair, no verdict
        d = stats.paired_difference(x, y, statistic, direction or 1, n_boot=n_resamples, seed=seed, level=level)
        return {**d, "verdict": d["verdict"] if direction else None}

    def med(v):
        return float(np.median(v)) if v.size else None

    a_name, out = have[0], {}
    a_recs = _by_seed(recs[a_name], a_name)
    for b_name in have[1:]:
        b_recs = _by_seed(recs[b_name], b_name)
        seeds = sorted(set(a_recs) & set(b_recs))
        sign = 1 if a_name == THESIS_BETTER else -1 if b_name == THESIS_BETTER else 0
        better = {1: a_name, -1: b_name}.get(sign)
        metrics = {}
        for k, label in PAIRED_RATES:
            x, y = ([float(rs[s][k]) for s in seeds] for rs in (a_recs, b_recs))
            metrics[k] = {"label": label, "statistic": "mean", "over": "tasks", **test(x, y, "mean", sign),
                          "thesis": better and f"{better} higher"}
        solved = [s for s in seeds if a_recs[s]["success"] and b_recs[s]["success"]]
        for k, label in PAIRED_SOLVED:
            x, y = (np.array([rs[s][k] for s in solved], np.float64) for rs in (a_recs, b_recs))
            metrics[k] = {"label": label, "statistic": "median", "over": "both solved", **test(x, y, "median", -sign),
                          "median_a": med(x), "median_b": med(y), "thesis": better and f"{better} lower"}
        out[f"{a_name} - {b_name}"] = {"a": a_name, "b": b_name, "tasks": len(seeds), "both_solved": len(solved),
                                       "n_resamples": n_resamples, "seed": seed, "level": level, "metrics": metrics}
    return out


def paired_from_records(records: Sequence[dict], methods: Sequence[str], n_resamples: int = 2000, seed: int = 0,
                        level: float = 0.95) -> dict:
    """{tool: :func:`paired`} from flat per-task records (each with "tool", "method", "seed": the evaluation's JSON
    files, or the lines of ``eval/tasks.jsonl``), tools in order of first appearance; records of methods not in
    ``methods`` are ignored."""
    by: dict = {}
    for r in records:
        if r["method"] in methods:
            by.setdefault(r["tool"], {}).setdefault(r["method"], []).append(r)
    return {t: paired(ms, methods, n_resamples, seed, level) for t, ms in by.items()}


def paired_table(by_tool: Mapping[str, dict]) -> str:
    """Markdown of {tool: :func:`paired`}: a heading (the bootstrap's level, resamples and seed), then a row per tool,
    pair and metric (the difference [interval], each method's median over the tasks both solved, the thesis'
    direction, the verdict); "" where there is no pair."""
    first = next((p for pairs in by_tool.values() for p in pairs.values()), None)
    if first is None:
        return ""
    f = lambda x, sign="": "-" if x is None else f"{x:{sign}.3f}"  # noqa: E731
    level = f"{100 * first['level']:g} %"
    lines = [f"## Paired differences (first method - each other on the same tasks; {level} paired percentile "
             f"bootstrap, {first['n_resamples']} resamples, seed {first['seed']}; verdict: held where the interval "
             "excludes 0 in the thesis' direction, reversed where it excludes 0 the other way, else not resolved)", "",
             f"| tool | difference | metric | statistic | n | medians (first / second) | difference [{level}] | thesis "
             "| verdict |", "|" + "---|" * 9]
    for tool, pairs in by_tool.items():
        for name, p in pairs.items():
            for v in p["metrics"].values():
                stat = ("mean over the paired tasks" if v["statistic"] == "mean"
                        else "median per-task difference, both solved")
                meds = f"{f(v['median_a'])} / {f(v['median_b'])}" if "median_a" in v else "-"
                ci = "" if v["lo"] is None else f" [{f(v['lo'])}, {f(v['hi'])}]"
                lines.append(f"| {tool} | {name} | {v['label']} | {stat} | {v['n']} | {meds} | "
                             f"{f(v['difference'], '+')}{ci} | {v['thesis'] or '-'} | {v['verdict'] or '-'} |")
    return "\n".join(lines)
