"""Generate ReorientBot's scorer training labels: ``python -m experiments.gen_reorient_labels out=DIR piles=DIR tool=i|l
kinds=[pose,waypoint] seeds=[0,5000] samples_per_seed=100 backend=auto|mujoco|mjx ...`` (configs/gen_reorient_labels.yaml).

Each seed is one task (``skills.reorientbot.tasks``: a pile of the ``piles`` folder, a visible target of a ReorientBot
class, a shelf goal face) and gives up to ``samples_per_seed`` samples of each kind (``skills.reorientbot.labels``):
``pose`` labels from batched reorientation drops (``sim.drops``, one batch per shard) and batched JAX IK of the goal
grasp's approach; ``waypoint`` labels from batched IK and OMPL RRT-Connect transport planning, one task per worker
process (``workers``). The design trains on seeds 0-3999 and validates on 4000-4999 (both on train piles).

Output folder ``out``:
* ``{kind}_{k:05d}.npz``: shard ``k`` = seeds ``seeds[0] + k*seeds_per_shard ...`` (the last may be shorter). Sample
  arrays (one row per sample; fields in ``skills.reorientbot.labels``: the shared ``seed, pile_id, target, class_id,
  thesis_id, face, init_pose, reorient_pose, grasp, grasp_point, grasp_normal``; pose: ``label, settled, ik_ok,
  collision_free, settled_pose, q``; waypoint: ``graspable, placable, reorientable, length, planning_time, q_grasp,
  q_place, q_post, post_ok, retreat, transport, path_offset``) and task arrays (one row per seed: ``task_seed,
  task_status`` (index into ``tasks.STATUS``: ok, no_target, no_goal_grasp, no_pile_grasp, no_reorient_pose),
  ``task_pile_id, task_target, task_face, task_class_id, task_pile_class_ids (T, N), task_pile_poses (T, N, 7)``
  world, for the heightmaps).
* ``manifest.json`` (``sim.io.ShardedOutput``): the job's config + finished shards with a summary each (samples,
  positives, tasks by status, compute seconds (summed over worker processes), wall seconds, labels/s per process).
  Shards are written atomically and recorded when complete, so a rerun with the same arguments continues with the
  missing ones; a larger ``seeds`` range extends the job.
* Several processes (``distributed.*``): process p of P makes the shards k with k % P == p (as gen_piles).

Read the labels with :func:`read_labels` (folder, kind) -> one dict of arrays.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

from experiments import harness
from sim import distributed
from sim import parallel
from sim import io as sio

KINDS = ("pose", "waypoint")
_NOT_IN_META = ("out", "workers", "compile_cache", "distributed", "mjx_devices")  # do not change the labels


def main(argv=None) -> dict:
    """``python -m experiments.gen_reorient_labels key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("gen_reorient_labels", run, argv, resumable=True)


def read_labels(folder, kind: str) -> dict[str, np.ndarray]:
    """All finished shards of ``kind`` in ``folder`` as one dict (sample and task arrays concatenated; ``path_offset``
    re-based). FileNotFoundError for a folder without such shards (one paragraph naming the fix)."""
    if kind not in KINDS:
        raise ValueError(f"unknown label kind {kind!r}; valid: {', '.join(KINDS)}")
    d = pathlib.Path(folder)
    items = sorted(k for k in (_items(d) if d.is_dir() else {}) if k.startswith(f"{kind}_") and (d / k).exists())
    if not items:
        raise FileNotFoundError(f"no {kind} label shards in {str(d)!r}: the folder is missing, empty or holds no finished "
                                f"{kind} shard. Generate labels first: python -m experiments.gen_reorient_labels "
                                f"out={d} kinds=[{kind}] ...")
    from skills.reorientbot import labels as lb

    parts = [dict(np.load(d / k)) for k in items]
    tasks = {f: np.concatenate([p[f] for p in parts]) for f in parts[0] if f.startswith("task_")}
    samples = lb.concat([{f: v for f, v in p.items() if not f.startswith("task_")} for p in parts])
    return {**samples, **tasks}


def _items(d: pathlib.Path) -> dict:
    import json

    out: dict = {}
    for f in sio.manifest_files(d):
        out.update(json.loads(f.read_text()).get("items", {}))
    return out


def _params(cfg):
    from skills.reorientbot import labels as lb
    from skills.reorientbot import tasks as tk

    tp = tk.TaskParams(tool=str(cfg.tool), faces=tuple(cfg.faces), objects=cfg.objects)
    lp = lb.LabelParams(samples=cfg.samples_per_seed, drop_time=cfg.drop_time, rrt_timeout=cfg.rrt_timeout,
                        simplify_time=cfg.simplify_time, ik_batch=cfg.ik_batch,
                        devices=cfg.mjx_devices)
    return tp, lp


def _load(cfg):
    from skills.safepicking import piles as sp

    if cfg.objects_dir is not None and not pathlib.Path(str(cfg.objects_dir)).expanduser().is_dir():
        raise FileNotFoundError(f"objects_dir={cfg.objects_dir!r} does not exist or is not a folder")
    piles = {i: p for i, p in sp.load_piles(cfg.piles).items() if i in sp.TRAIN_IDS}
    if not piles:
        raise ValueError(f"piles={cfg.piles!r} holds no train pile (ids < {sp.TRAIN_IDS.stop}); tasks are drawn from "
                         "the train piles: generate them with python -m experiments.gen_safepicking_piles")
    return piles, sp.object_set(cfg.objects, cfg.objects_dir)


# ---------------------------------------------------------------------------------------------- worker processes

class _WaypointSeed:
    """``(task, samples, status, seconds) = runner(seed)``: one seed's waypoint labels (the runner of a worker
    process, built once from the job's config, or of this process for ``workers=1``)."""

    def __init__(self, cfg_dict: dict):
        from experiments import config as cfgmod

        self.cfg = cfgmod.from_mapping(cfgmod.schema("gen_reorient_labels"), cfg_dict)
        harness.setup_jax(self.cfg)
        self.params, self.data = _params(self.cfg), _load(self.cfg)

    def __call__(self, seed: int):
        import jax

        from skills.reorientbot import labels as lb
        from skills.reorientbot import tasks as tk

        (tp, lp), (piles, oset) = self.params, self.data
        ts = time.perf_counter()
        task = tk.make_task(seed, piles, oset, tp)
        d, status = lb.waypoint_labels(task, oset, tp, lp, jax.random.fold_in(jax.random.PRNGKey(seed), 2))
        return task, d, status, time.perf_counter() - ts


# ---------------------------------------------------------------------------------------------- shards


def _task_arrays(tasks, status) -> dict:
    N = max([len(t.pile_class_ids) for t in tasks] + [1])
    cls = np.full((len(tasks), N), -1, np.int32)
    poses = np.zeros((len(tasks), N, 7), np.float32)
    for i, t in enumerate(tasks):
        cls[i, : len(t.pile_class_ids)] = t.pile_class_ids
        poses[i, : len(t.pile_poses)] = t.pile_poses
    return {"task_seed": np.array([t.seed for t in tasks], np.int64), "task_status": np.asarray(status, np.int32),
            "task_pile_id": np.array([t.pile_id for t in tasks], np.int32),
            "task_target": np.array([t.target for t in tasks], np.int32),
            "task_face": np.array([t.face for t in tasks], np.int32),
            "task_class_id": np.array([t.class_id for t in tasks], np.int32),
            "task_pile_class_ids": cls, "task_pile_poses": poses}


def _record(kind: str, k: int, seeds, samples: dict, status, seconds: float, wall: float) -> dict:
    """Manifest entry of a shard: seeds, samples, positives, tasks by status; seconds = compute time of its seeds
    (summed over worker processes for waypoint shards), labels_per_s = samples / seconds (per process)."""
    from skills.reorientbot import tasks as tk

    n = len(samples.get("seed", ()))
    pos = int(samples["label"].sum()) if kind == "pose" and n else (
        int(samples["reorientable"].sum()) if n else 0)
    return {"start": int(seeds[0]), "count": len(seeds), "samples": n, "positives": pos,
            "status": {s: int(np.sum(np.asarray(status) == i)) for i, s in enumerate(tk.STATUS)},
            "seconds": round(seconds, 3), "wall_seconds": round(wall, 3), "labels_per_s": round(n / max(seconds, 1e-9), 3)}


def run(cfg) -> dict:
    lo, hi = (list(cfg.seeds) + [None, None])[:2]
    if len(cfg.seeds) != 2 or lo is None or not 0 <= lo < hi:
        raise ValueError(f"seeds must be [first, last + 1) with 0 <= first < last + 1, got {list(cfg.seeds)}")
    if cfg.samples_per_seed < 1 or cfg.seeds_per_shard < 1 or cfg.workers < 0:
        raise ValueError(f"samples_per_seed and seeds_per_shard must be >= 1 and workers >= 0, got "
                         f"{cfg.samples_per_seed}, {cfg.seeds_per_shard}, {cfg.workers}")
    bad = [k for k in cfg.kinds if k not in KINDS]
    if bad or not cfg.kinds:
        raise ValueError(f"kinds must name label kinds from {', '.join(KINDS)}, got {list(cfg.kinds)}")
    tp, lp = _params(cfg)  # unknown tool / face: one-paragraph ValueError before anything is written
    dist = distributed.DistSettings.from_config(cfg.get("distributed"))
    topo = distributed.initialize(dist)
    piles, oset = _load(cfg)
    out = pathlib.Path(cfg.out)
    meta = {k: v for k, v in cfg.to_dict().items() if k not in _NOT_IN_META}
    meta["object_set"] = {"name": oset.name, "ids": list(oset.ids)}
    shards = sio.ShardedOutput(out, meta, path_keys=("piles", "objects_dir"), part=topo.part)
    n_seeds = hi - lo
    nshard = -(-n_seeds // cfg.seeds_per_shard)
    seeds_of = lambda k: list(range(lo + k * cfg.seeds_per_shard, min(hi, lo + (k + 1) * cfg.seeds_per_shard)))  # noqa: E731
    mine = distributed.process_shards(nshard, topo)
    todo = {kind: [k for k in mine if f"{kind}_{k:05d}.npz" not in shards.items or not (out / f"{kind}_{k:05d}.npz").exists()]
            for kind in cfg.kinds}
    n_todo = sum(len(seeds_of(k)) for ks in todo.values() for k in ks)
    t0 = time.perf_counter()
    if topo.num_processes > 1:
        print(f"process {topo.process_id} of {topo.num_processes}", flush=True)

    def write(kind, k, tasks, samples, status, ts, seconds=None):
        key = f"{kind}_{k:05d}.npz"
        sio.atomic_save_npz(out / key, **samples, **_task_arrays(tasks, status))
        wall = time.perf_counter() - ts
        shards.add(key, _record(kind, k, seeds_of(k), samples, status, wall if seconds is None else seconds, wall))

    with sio.progress(total=n_todo, desc="seeds", unit="seed") as bar:
        if todo.get("pose"):
            import jax

            from skills.reorientbot import labels as lb
            from skills.reorientbot import tasks as tk

            scene = lb._drop_scene(oset, tp, lp, cfg.backend)
            for k in todo["pose"]:
                ts = time.perf_counter()
                tasks = [tk.make_task(s, piles, oset, tp) for s in seeds_of(k)]
                samples, status = lb.pose_labels(tasks, oset, tp, lp, jax.random.fold_in(jax.random.PRNGKey(k), 1),
                                                 backend=cfg.backend, drop_scene=scene,
                                                 pad_to=cfg.seeds_per_shard * cfg.samples_per_seed)
                write("pose", k, tasks, samples, status, ts)
                bar.update(len(tasks))
        if todo.get("waypoint"):
            _waypoints(cfg, todo["waypoint"], seeds_of, write, bar)
    summary = {"out": str(out), "shards": nshard, "new_shards": sum(len(v) for v in todo.values()),
               "seconds": time.perf_counter() - t0}
    if topo.num_processes > 1 and topo.runtime:
        distributed.barrier("gen_reorient_labels:shards_written", topo, dist.timeout_s)
        if topo.process_id == 0:
            shards.merge()
        distributed.barrier("gen_reorient_labels:merged", topo, dist.timeout_s)
    shards.refresh()
    for kind in cfg.kinds:
        recs = [v for key, v in shards.items.items() if key.startswith(f"{kind}_")]
        n = sum(r["samples"] for r in recs)
        secs = sum(r["seconds"] for r in recs)
        status: dict = {}
        for r in recs:
            for s, c in r["status"].items():
                status[s] = status.get(s, 0) + c
        summary[kind] = {"samples": n, "positives": sum(r["positives"] for r in recs), "tasks": status,
                         "labels_per_s": round(n / max(secs, 1e-9), 3)}
        print(f"{kind}: {n} samples ({summary[kind]['positives']} positive) from {sum(status.values())} seeds "
              f"{status}; {summary[kind]['labels_per_s']} labels/s per process")
        if recs and n == 0 and len(recs) == nshard:
            raise ValueError(f"no {kind} labels: none of the {n_seeds} seeds gave a sample (tasks by status: {status}); "
                             f"the piles in {cfg.piles!r} need a ReorientBot target (thesis classes 2, 3, 5, 11, 12, 15) "
                             "with top-down visibility > 0.95: use another pile folder or more seeds")
    return summary


def _waypoints(cfg, ks, seeds_of, write, bar) -> None:
    """Waypoint shards ``ks``: seeds in worker processes (spawned, each with its own JAX), written shard by shard."""
    from skills.reorientbot import labels as lb

    seeds = [s for k in ks for s in seeds_of(k)]
    n = parallel.n_workers(cfg.workers, len(seeds), "waypoint seeds")
    with parallel.worker_pool(n, _WaypointSeed, cfg.to_dict(), ordered=True) as run:
        it = run(seeds)
        for k in ks:
            ts = time.perf_counter()
            got = []
            for _ in seeds_of(k):
                got.append(next(it))
                bar.update(1)
            write("waypoint", k, [g[0] for g in got], lb.concat([g[1] for g in got]), [g[2] for g in got], ts,
                  seconds=sum(g[3] for g in got))


if __name__ == "__main__":
    main()
