"""Worker processes for evaluation jobs: how many (:func:`n_workers`) and a pool of them (:func:`worker_pool`).

A job's unit of work (a pile, a task) is run by a per-process object built from a small picklable setup (strings and
numbers): in this process for ``workers=1``, else once per spawned worker (the pool initializer), so nothing large
such as JAX arrays or environments is pickled. Workers only compute and return results; the caller writes files.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
from typing import Any, Callable, Iterable, Iterator

from sim import io as sio

MAX_AUTO_WORKERS = 16  # workers=0: every core of this process' affinity, at most this many


def n_workers(workers: int, n_tasks: int, what: str = "tasks") -> int:
    """Processes for ``n_tasks`` units of work: ``workers`` (0: every core, at most :data:`MAX_AUTO_WORKERS`), never
    more than the tasks, at least 1; ValueError for ``workers`` < 0 (``what`` names the units in its message)."""
    if int(workers) < 0:
        raise ValueError(f"workers must be >= 0, got {workers}: 1 runs the {what} in this process, N > 1 in N worker "
                         f"processes, 0 in one per CPU core (at most {MAX_AUTO_WORKERS})")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(int(workers) or min(cores, MAX_AUTO_WORKERS), n_tasks))


_WORKER: list = []  # the runner of a spawned worker process, or the exception that building it raised


def _worker_init(factory: Callable, setup: Any) -> None:
    try:
        _WORKER.append(factory(setup))
    except Exception as e:  # noqa: BLE001 - raised by the first task: a pool whose initializer raises respawns forever
        _WORKER.append(e)


def _worker_run(task):
    if isinstance(_WORKER[0], Exception):
        raise _WORKER[0]
    return _WORKER[0](task)


@contextlib.contextmanager
def _environ(**values: str) -> Iterator[None]:
    """These environment variables inside the block (inherited by the processes it starts), the old ones after."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def worker_pool(n: int, factory: Callable, setup: Any, ordered: bool = False) -> Iterator[Callable[[Iterable], Iterator]]:
    """``with worker_pool(n, factory, setup) as run: for result in run(tasks): ...``: ``runner = factory(setup)``
    (a module-level callable, e.g. a class, and a picklable setup), ``result = runner(task)``.

    ``n == 1``: one runner in this process, built on first use, results in task order. ``n > 1``: ``n`` spawned
    processes (JAX is not fork-safe) with this environment (MUJOCO_GL, JAX_PLATFORMS, ...) and JAX's GPU memory
    allocated on demand (many processes may share one GPU), each building its runner once; results in completion
    order (``ordered=True``: in task order); an error building a runner is raised by its first task. Ctrl-C: the workers ignore it, the parent stops
    and leaving the block terminates them. On leaving, a local runner's ``close()`` (if any) is called."""
    pool, local = None, []
    if n > 1:
        with sio.sigint_ignored_in_children(), _environ(XLA_PYTHON_CLIENT_PREALLOCATE="false"):
            pool = mp.get_context("spawn").Pool(n, initializer=_worker_init, initargs=(factory, setup))

    def run(tasks: Iterable) -> Iterator:
        if pool is not None:
            return (pool.imap if ordered else pool.imap_unordered)(_worker_run, tasks, chunksize=1)
        local[:] = local or [factory(setup)]
        return map(local[0], tasks)

    try:
        yield run
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        for r in local:
            if hasattr(r, "close"):
                r.close()
