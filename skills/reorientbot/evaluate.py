"""Running ReorientBot's evaluation tasks (``experiments.eval_reorientbot``): every method on a (tool, task seed), in
this process (``workers=1``) or in spawned worker processes (:func:`run_tasks`).

A unit of work is one (tool, seed) with the methods still to run on it, in method order, so the side-by-side GIF of a
task comes from one process. Each process builds a :class:`TaskEvaluator` from an :class:`EvalSetup` (strings and
numbers): piles, object set, task and planner parameters, and the scorers' weights loaded from the ``scorers_{tool}``
folders (nothing large is pickled). It returns the records and, when asked, the GIF frames; the caller writes them.
``planner.run_task`` is seeded by the task (scene, IK keys, candidate sampling); OMPL's RRT-Connect is not (its
global RNG is seeded once per process, and its runs stop at time limits), so the planned paths, and what follows
from them, may differ between any two runs, in one process or in several.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Iterator, Sequence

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
