"""Host-side work of a pile job in spawned processes (:class:`PileWorkers`): measuring and sampling."""

from __future__ import annotations

import multiprocessing as mp
import os
from typing import TYPE_CHECKING

import numpy as np

from sim.piles.measure import PileResult
from sim.piles.phases import DIAG_KEYS
from sim.piles.sampling import PileParams, PileSpec, sample_pile_specs

if TYPE_CHECKING:
    from sim.piles.generator import PileGenerator

_WORKER: dict = {}  # state of one spawned PileWorkers process: its object set, params, generators per subset


def _worker_init(object_set, params) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER.update(object_set=object_set, params=params, gens={})


def _worker_gen(ids: tuple) -> "PileGenerator":
    """This worker's generator on the classes ``ids`` of its object set (built once per subset)."""
    gens = _WORKER["gens"]
    if ids not in gens:
        full = _WORKER["object_set"]
        sub = full if tuple(full.ids) == ids else type(full)(f"{full.name}{list(ids)}", tuple(full.by_id(i) for i in ids))
        from sim.piles.generator import PileGenerator

        gens[ids] = PileGenerator(sub, _WORKER["params"])
    return gens[ids]


def _visibility_job(job: tuple) -> np.ndarray:
    """job = (class ids of the generator's set, qpos (n, nq), class_ids (n, N)) -> (n, N) visibility."""
    ids, qpos, class_ids = job
    return _worker_gen(ids).visibility(qpos, class_ids)


def _measure_job(job: tuple) -> "PileResult":
    """job = (class ids of the generator's set, spec (n piles), qpos (n, nq), diag (n,) arrays, render) -> PileResult."""
    ids, spec, qpos, diag, render = job
    return _worker_gen(ids).measure(spec, qpos, diag, render=render)


def _sample_job(job: tuple) -> PileSpec:
    """job = (class ids of the generator's set, n, seed, start) -> PileSpec of piles start .. start+n-1."""
    ids, n, seed, start = job
    g = _worker_gen(ids)
    return sample_pile_specs(g.object_set, n, seed, g.params, start=start)


class WorkerJob:
    """Work on one batch of piles running in :class:`PileWorkers`; :meth:`get` waits for it and joins the parts."""

    def __init__(self, parts: list, combine):
        self._parts, self._combine = parts, combine

    def ready(self) -> bool:
        return all(p.ready() for p in self._parts)

    def get(self):
        """The result for all submitted piles, in their order; re-raises a worker's exception."""
        return self._combine([p.get() for p in self._parts])


class PileWorkers:
    """The host-side work of a pile job in ``workers`` spawned processes: measuring (penetration, visibility renders)
    and pile sampling, while the simulating process goes on.

    * :meth:`measure` / :meth:`visibility`: :meth:`PileGenerator.visibility` renders each pile 1 + N times on one
      thread, nearly all of its cost; the rest of :meth:`PileGenerator.measure` is small per pile but adds up over
      a large shard, which would stall a stream.
    * :meth:`sample_specs`: :func:`sample_pile_specs` in chunks; pile i depends only on (seed, i), so chunks sampled
      apart concatenate exactly.

    ``object_set``: the job's whole set (sent to each worker once); every method takes the generator of any subset
    of it (per-batch compositions), with the pool's params. Same functions on the same inputs, so the results equal
    the in-process calls. Workers are spawned (not forked: the parent may hold a CUDA context); MUJOCO_GL defaults
    to egl in them. Use as a context manager or call :meth:`close`."""

    def __init__(self, object_set, params: PileParams, workers: int, chunk: int = 32):
        if workers < 1 or chunk < 1:
            raise ValueError(f"workers and chunk must be >= 1, got workers={workers}, chunk={chunk}")
        self.object_set, self.params, self.workers, self.chunk = object_set, params, int(workers), int(chunk)
        from sim.io import sigint_ignored_in_children

        with sigint_ignored_in_children():  # Ctrl-C: the parent reports it and terminates the workers (__exit__)
            self._pool = mp.get_context("spawn").Pool(self.workers, initializer=_worker_init, initargs=(object_set, params))

    def _ids(self, gen: "PileGenerator") -> tuple:
        unknown = sorted(set(gen.object_set.ids) - set(self.object_set.ids))
        if unknown:
            raise ValueError(f"generator classes {unknown} are not in this pool's object set {self.object_set.name!r}")
        if gen.params != self.params:
            raise ValueError("the generator's PileParams differ from this pool's (render size, bin, ...): its "
                             "piles would be made or rendered with the wrong scene")
        if self._pool is None:
            raise RuntimeError("PileWorkers is closed")
        return tuple(int(i) for i in gen.object_set.ids)

    def _submit(self, fn, gen: "PileGenerator", n: int, args, combine, chunk: int | None = None) -> WorkerJob:
        """``fn((ids, *args(a, e)))`` for row chunks [a, e) of n piles, in the workers."""
        ids, step = self._ids(gen), chunk or self.chunk
        return WorkerJob([self._pool.apply_async(fn, ((ids, *args(a, min(a + step, n))),)) for a in range(0, n, step)],
                         combine)

    def _check_qpos(self, gen: "PileGenerator", qpos: np.ndarray, class_ids: np.ndarray) -> None:
        if qpos.ndim != 2 or qpos.shape[1] != gen.physics.nq or class_ids.ndim != 2 or len(class_ids) != len(qpos):
            raise ValueError(f"qpos must be (B, {gen.physics.nq}) and class_ids (B, N), got {qpos.shape} and {class_ids.shape}")

    def visibility(self, gen: "PileGenerator", qpos: np.ndarray, class_ids: np.ndarray) -> WorkerJob:
        """Start :meth:`PileGenerator.visibility` of piles qpos (B, gen.physics.nq) with class_ids (B, N) of ``gen``;
        returns at once. ``.get()``: (B, N) float32."""
        qpos, class_ids = np.asarray(qpos, np.float64), np.asarray(class_ids)
        self._check_qpos(gen, qpos, class_ids)
        B, N = class_ids.shape
        return self._submit(_visibility_job, gen, B, lambda a, e: (qpos[a:e], class_ids[a:e]),
                            lambda parts: np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, N), np.float32))

    def measure(self, gen: "PileGenerator", spec: PileSpec, qpos: np.ndarray, diag: dict, render: bool = True) -> WorkerJob:
        """Start :meth:`PileGenerator.measure` (spec, qpos, diag, render) of ``gen``'s piles, the output of
        :meth:`PileGenerator.simulate`; returns at once. ``.get()``: the PileResult."""
        qpos = np.asarray(qpos, np.float64)
        self._check_qpos(gen, qpos, spec.class_ids)
        B = len(spec)
        if set(diag) != set(DIAG_KEYS) or any(len(v) != B for v in diag.values()):
            raise ValueError(f"diag must map {' / '.join(DIAG_KEYS)} to ({B},) arrays, got "
                             f"{ {k: np.shape(v) for k, v in diag.items()} }")
        return self._submit(_measure_job, gen, B, lambda a, e: (spec.take(np.arange(a, e)), qpos[a:e],
                                                                {k: np.asarray(v)[a:e] for k, v in diag.items()}, render),
                            PileResult.concat)

    def sample_specs(self, gen: "PileGenerator", n: int, seed: int, start: int = 0) -> PileSpec:
        """:func:`sample_pile_specs` (gen.object_set, n, seed, gen.params, start) in parallel; waits for it."""
        if n < 1 or start < 0:
            raise ValueError(f"n must be >= 1 and start >= 0, got n={n}, start={start}")
        job = self._submit(_sample_job, gen, n, lambda a, e: (e - a, int(seed), int(start) + a), PileSpec.concat,
                           chunk=max(1, -(-n // (4 * self.workers))))  # ~4 chunks per worker
        return job.get()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> "PileWorkers":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is not None and self._pool is not None:
            self._pool.terminate()  # an error in the job: do not wait for work nobody will read
            self._pool = None
        self.close()
