"""Generate settled piles: ``python -m experiments.gen_piles out=DIR n=INT objects=primitives|ycb
objects_dir=PATH backend=auto|mjx|mujoco seed=INT objects_per_pile=INT batch=INT ...`` (configs/gen_piles.yaml).

``backend=auto`` (default) runs the measured faster backend of this machine (:func:`sim.backends.resolve` with
``sim.piles.GPU_FASTER``; rates in experiments/README.md): MJX on MuJoCo Warp where JAX has a GPU and warp-lang is
installed, else native MuJoCo on all CPU cores. The backend each shard ran on is
in its manifest record. ``batch=0`` (default) picks the shard size by backend (:func:`sim.piles.default_batch`: on Warp
6144 piles per shard for per-pile composition, whose whole job is one stream, and 49152 for per-batch composition,
where each shard is its own stream; 32 on native) or, when resuming, the job's own; ``slots=0`` streams Warp's piles through 6144
worlds (:func:`sim.piles.default_slots`). Measuring (penetration, visibility renders) and pile sampling run in ``workers`` spawned processes,
the measuring while the simulation goes on (:class:`sim.piles.PileWorkers`); the manifest records each shard's
simulation and measure-wait seconds. With streaming and per-pile composition (one model for the whole job) the whole job is one stream: worlds
refill across shard boundaries (in groups of up to STREAM_MAX_PILES piles) and each shard is written as soon as its
piles are done.

Output folder ``out``:
* ``piles_{k:05d}.npz``: shard ``k`` = piles ``k*batch .. (k+1)*batch-1`` (the last one may be shorter),
  arrays of :class:`sim.piles.PileResult` (index, class_ids (B,N), quat (B,N,4) wxyz, pos (B,N,3) m,
  visibility (B,N), inside (B,N), stable (B,): at rest (``rest_*`` keys), replaced, retries, steps, max_speed,
  max_penetration, height, rest_checks, rest_translation (m), rest_rotation (deg)).
* ``manifest.json`` (``sim.io.ShardedOutput``): the config that defines the job + finished shards with a
  summary each (during a multi-process job: one part ``manifest.p{p}.json`` per process, merged on read and
  into ``manifest.json`` at the end). Shards are written atomically and recorded after they are complete, so an interrupted
  job rerun with the same arguments continues with the missing shards (no pile lost or duplicated);
  a larger ``n`` extends the job (pile i depends only on (seed, i)).
* Several processes (``distributed.*``, :mod:`sim.distributed`; one per GPU, hosts sharing the folder): process p
  of P simulates the shards k with k % P == p into the same folder; the output equals a one-process run pile for
  pile, and a resumed job (any P) skips the shards any process finished. Within one process, MJX-JAX
  (``mjx_collision=grouped`` / ``mjx``) splits each batch over ``mjx_devices`` local devices (0: all;
  ``sim.backends.MjxOptions.devices``); Warp runs on one device, so one process per GPU
  (``python -m sim.distributed launch N --one-gpu-each -- ...``) uses them all.
* ``contact_sheet.png``: top-down RGB renders of the first ``contact_sheet`` piles, labelled
  ``#index classes`` and ``stable`` / ``UNSTABLE``.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import time

import cv2
import numpy as np

from experiments import harness
from sim import distributed
from sim import io as sio
from sim import objects as sobj
from sim import backends, piles, scene
from sim.backends.warp import leave_gpu_memory_for_warp

# config keys that do not change the piles (left out of the manifest's job identity)
_NOT_IN_META = ("out", "n", "nthread", "contact_sheet", "sheet_tile", "compile_cache", "slots", "workers",
                "distributed", "mjx_devices")  # do not change piles


STREAM_MAX_PILES = 1 << 18  # piles of one streamed group of shards (host memory: specs and final states, ~1 GB)


def load_objects(cfg):
    """Object set named by the config (optionally restricted to ``cfg.classes``)."""
    if cfg.objects_dir is not None:
        d = pathlib.Path(str(cfg.objects_dir)).expanduser()
        if not d.is_dir():
            raise FileNotFoundError(f"objects_dir={cfg.objects_dir!r} does not exist or is not a folder")
        if not any(d.iterdir()):
            raise FileNotFoundError(f"objects_dir={cfg.objects_dir!r} is empty")
    oset = sobj.load_object_set(cfg.objects, cfg.objects_dir, cfg.cache_dir)
    if cfg.classes:
        chosen = []
        for c in cfg.classes:
            try:
                chosen.append(oset.by_id(int(c)) if str(c).isdigit() else oset.by_name(str(c)))
            except KeyError as e:
                raise ValueError(f"classes: {e.args[0]}") from None
        oset = sobj.ObjectSet(f"{oset.name}[{','.join(c.name for c in chosen)}]", tuple(chosen))
    return oset


def resume_batch(out: pathlib.Path) -> int:
    """The batch of the job already in folder ``out`` (its manifest), 0 if none: batch=0 resumes a job with the
    batch it started with, whatever the backend of this machine prefers (shard k holds piles k*batch ...)."""
    meta = sio.read_meta(out) if out.is_dir() else None
    try:
        return int((meta or {}).get("batch") or 0)
    except (ValueError, TypeError, AttributeError) as e:
        raise ValueError(f"{out}: unreadable manifest ({e}); use a new out folder") from None


def pile_params(cfg) -> piles.PileParams:
    return piles.PileParams(
        objects_per_pile=cfg.objects_per_pile,
        bin=scene.BinSpec(half_size=tuple(float(v) for v in cfg.bin_half_size), height=cfg.bin_height),
        region_margin=cfg.region_margin,
        chunk_steps=cfg.chunk_steps,
        drop_steps=cfg.drop_steps,
        settle_steps=cfg.settle_steps,
        speed_threshold=cfg.speed_threshold,
        rest_seconds=cfg.rest_seconds,
        rest_translation=cfg.rest_translation,
        rest_rotation_deg=cfg.rest_rotation_deg,
        max_retries=cfg.max_retries,
        collision=cfg.collision,
        options=scene.SceneOptions(timestep=cfg.timestep, cone=cfg.cone),
        render_size=cfg.render_size,
    )


def mjx_impl(mjx_collision: str) -> str:
    """The MJX implementation named by the CLI key ``mjx_collision``: auto | grouped / mjx (MJX-JAX) | warp."""
    if mjx_collision not in ("auto", "warp") + backends.MJX_COLLISIONS:
        raise ValueError(f"mjx_collision={mjx_collision!r} unknown; valid: auto, {', '.join(backends.MJX_COLLISIONS)}, warp")
    return mjx_collision if mjx_collision in ("auto", "warp") else "jax"


def backend_options(cfg) -> backends.Options:
    """The backend-only CLI keys (nthread, mjx_collision, mjx_pad, mjx_donate, mjx_devices, warp_contacts,
    warp_graph_mode; a key the script does not have keeps its default) as :class:`sim.backends.Options`."""
    mjx, warp = backends.MjxOptions(), backends.WarpOptions()
    coll = cfg.get("mjx_collision", "auto")
    return backends.Options(
        native=backends.NativeOptions(nthread=int(cfg.get("nthread", 0) or 0)),
        mjx=backends.MjxOptions(collision=coll if coll in backends.MJX_COLLISIONS else mjx.collision,
                                pad=cfg.get("mjx_pad", mjx.pad), donate=bool(cfg.get("mjx_donate", mjx.donate)),
                                devices=int(cfg.get("mjx_devices", mjx.devices))),
        warp=backends.WarpOptions(contacts=int(cfg.get("warp_contacts", warp.contacts)),
                                  graph_mode=cfg.get("warp_graph_mode", warp.graph_mode),
                                  donate=bool(cfg.get("mjx_donate", warp.donate))),
    )


def backend_record(impl, options: backends.Options) -> str:
    """The manifest's name of a shard's backend: mujoco | mjx/warp | mjx/<MJX-JAX collision>."""
    impl = backends.Impl(impl)
    if impl is backends.Impl.NATIVE:
        return "mujoco"
    return "mjx/warp" if impl is backends.Impl.WARP else f"mjx/{options.mjx.collision}"


def contact_sheet(imgs: np.ndarray, res: piles.PileResult, tile: int, cols: int = 4) -> np.ndarray:
    """Grid image (uint8 RGB) of the top-down renders ``imgs`` (P, tile, tile, 3) of the piles in ``res``, labelled."""
    rows = -(-len(imgs) // cols)
    sheet = np.full((rows * tile, cols * tile, 3), 255, np.uint8)
    for k, img in enumerate(imgs):
        img = np.ascontiguousarray(img)
        names = ",".join(str(int(c)) for c in res.class_ids[k])
        ok = bool(res.stable[k]) and bool(res.inside[k].all())
        cv2.putText(img, f"#{int(res.index[k])} [{names}]", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, "stable" if ok else "UNSTABLE", (4, tile - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 110, 0) if ok else (200, 0, 0), 1, cv2.LINE_AA)
        r, c = divmod(k, cols)
        sheet[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile] = img
    return sheet


def read_shards(out: pathlib.Path, keys) -> dict[str, np.ndarray]:
    """Concatenate the arrays of shard files ``keys`` (in order)."""
    parts = [dict(np.load(out / k)) for k in keys]
    return {f: np.concatenate([p[f] for p in parts]) for f in parts[0]} if parts else {}


def main(argv=None) -> dict:
    """``python -m experiments.gen_piles key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("gen_piles", run, argv, resumable=True)


def run(cfg) -> dict:
    if cfg.n < 1 or cfg.batch < 0:
        raise ValueError(f"n must be >= 1 and batch >= 1 (or 0: by backend), got n={cfg.n}, batch={cfg.batch}")
    if cfg.slots < -1 or cfg.workers < 0:
        raise ValueError(f"slots must be >= 1, 0 (by backend) or -1 (batch mode), and workers >= 0; got "
                         f"slots={cfg.slots}, workers={cfg.workers}")
    if cfg.backend in ("auto", "mjx") and cfg.mjx_collision in ("auto", "warp"):
        leave_gpu_memory_for_warp()  # before JAX's first device use
    dist = distributed.DistSettings.from_config(cfg.get("distributed"))
    topo = distributed.initialize(dist)  # before JAX's first device use
    if topo.num_processes > 1:
        print(f"process {topo.process_id} of {topo.num_processes}" + ("" if topo.runtime else " (no runtime)"), flush=True)
    impl, why, platform = backends.resolve(cfg.backend, mjx_impl(cfg.mjx_collision), gpu_faster=piles.GPU_FASTER)
    options = backend_options(cfg)
    record = backend_record(impl, options)
    print(f"backend: {record} [{why}]", flush=True)
    if cfg.composition not in ("per_pile", "per_batch"):
        raise ValueError(f"composition={cfg.composition!r} unknown; valid: per_pile, per_batch")
    oset = load_objects(cfg)
    params = pile_params(cfg)
    gens: dict[tuple, piles.PileGenerator] = {}

    def generator(k: int) -> piles.PileGenerator:
        """Generator for shard k: the whole set (per_pile) or the shard's composition (per_batch)."""
        sub = oset if cfg.composition == "per_pile" else piles.batch_composition(oset, cfg.objects_per_pile, cfg.seed, k)
        if sub.ids not in gens:
            gens[sub.ids] = piles.PileGenerator(sub, params, options)
        return gens[sub.ids]

    generator(0)  # validates the set / params before any output is written
    out = pathlib.Path(cfg.out)
    batch = cfg.batch or resume_batch(out) or piles.default_batch(impl, platform, cfg.composition)
    if not cfg.batch:
        print(f"batch: {batch} piles per shard (batch=0: the job's own, or the measured best for {record})", flush=True)
    cfg = cfg.replace(batch=batch)  # the manifest records the resolved batch
    slots = piles.default_slots(impl, platform) if cfg.slots == 0 else (None if cfg.slots < 0 else cfg.slots)
    if slots:
        print(f"slots: each shard streams through {slots} worlds" + (" (slots=0: by backend)" if not cfg.slots else ""), flush=True)
    meta = {k: v for k, v in cfg.to_dict().items() if k not in _NOT_IN_META}
    meta["object_set"] = {"name": oset.name, "ids": list(oset.ids), "names": list(oset.names)}
    shards = sio.ShardedOutput(out, meta, path_keys=("objects_dir", "cache_dir"), part=topo.part)
    nshard = -(-cfg.n // cfg.batch)
    keys = [f"piles_{k:05d}.npz" for k in range(nshard)]
    counts = [min(cfg.batch, cfg.n - k * cfg.batch) for k in range(nshard)]
    # a shard is done when recorded with (at least) its full count and its file exists; a short last
    # shard is redone when n grows
    todo = [
        k
        for k in distributed.process_shards(nshard, topo)
        if (shards.items.get(keys[k]) or {}).get("count", 0) < counts[k] or not (out / keys[k]).exists()
    ]
    mine = distributed.process_shards(nshard, topo)
    nthread = cfg.nthread or None
    n_todo = sum(counts[k] for k in todo)
    workers = cfg.workers or (min(os.cpu_count() or 1, 16) if n_todo > 256 else 1)

    def sample(gen, k: int) -> piles.PileSpec:  # shard k's piles (in the worker processes if there are any)
        if pool is not None:
            return pool.sample_specs(gen, counts[k], cfg.seed, start=k * cfg.batch)
        return piles.sample_pile_specs(gen.object_set, counts[k], cfg.seed, params, start=k * cfg.batch)
    t0 = time.perf_counter()
    pending: list[dict] = []  # measured shards whose visibility renders while the simulation goes on
    streamed = bool(slots) and cfg.composition == "per_pile"  # the whole job as streams (see below)
    written = [0]  # shards written by this run

    def finish(p: dict) -> None:  # wait for its renders, then write the shard and record it
        tw = time.perf_counter()
        res = p["res"] if p["job"] is None else p["job"].get()
        wait_s = time.perf_counter() - tw
        sio.atomic_save_npz(out / keys[p["k"]], **res.arrays())
        shards.add(
            keys[p["k"]],
            {
                "start": p["start"],
                "count": p["b"],
                "stable": int(res.stable.sum()),
                "all_inside": int(res.inside.all(1).sum()),
                "replaced": int(res.replaced.sum()),
                "max_penetration_m": float(res.max_penetration.max()),
                "seconds": round(p["sim_s"] + wait_s, 3),  # simulation (+ measuring in-process) + waiting for workers
                "sim_seconds": round(p["sim_s"], 3),  # streamed job: since the previous shard's piles were done
                "measure_wait_seconds": round(wait_s, 3),  # waiting for the workers' measurements and renders
                "backend": record,
            },
        )
        if not streamed:  # a streamed job's bar counts settled piles as they finish (on_chunk)
            bar.update(p["b"])
        written[0] += 1
        bar.set_postfix(shards=f"{written[0]}/{len(todo)}", stable=f"{res.stable.mean():.2f}", steps=int(res.steps.mean()))

    def measured(k, gen, spec_f, qpos, diag, sim_s) -> None:  # shard k's piles are done: measure (in the workers)
        if pool is None:
            res, job = gen.measure(spec_f, qpos, diag, render=cfg.render), None
        else:
            res, job = None, pool.measure(gen, spec_f, qpos, diag, render=cfg.render)
        pending.append({"k": k, "start": k * cfg.batch, "b": counts[k], "res": res, "job": job, "sim_s": sim_s})

    def finish_ready(block: bool) -> None:
        for p in [p for p in pending if block or p["job"] is None or p["job"].ready()]:
            finish(p)
            pending.remove(p)

    # a worker's error re-raises at its shard's finish(); leaving the block then stops the other renders
    with piles.PileWorkers(oset, params, workers) if workers > 1 else contextlib.nullcontext() as pool, \
            sio.progress(total=sum(counts[k] for k in mine), initial=sum(counts[k] for k in mine) - n_todo, desc="piles",
                         unit="pile") as bar:
        if streamed and todo:
            # one stream per group of shards (one model for the whole job): worlds refill across shard boundaries,
            # so only a group's last piles leave worlds idle; each shard is measured and written as soon as all its
            # piles are done. Groups of at most STREAM_MAX_PILES piles bound the host memory of a long job.
            gen = generator(0)
            per = max(1, STREAM_MAX_PILES // cfg.batch)
            for g0 in range(0, len(todo), per):
                group = todo[g0 : g0 + per]
                spec = piles.PileSpec.concat([sample(gen, k) for k in group])
                offs = np.cumsum([0] + [counts[k] for k in group])
                waiting, last, seen = list(range(len(group))), [time.perf_counter()], [0]

                def on_chunk(spec_now, qpos, diag, finished, group=group, offs=offs, waiting=waiting, last=last, seen=seen):
                    n = int(finished.sum())
                    bar.update(n - seen[0])
                    seen[0] = n
                    while waiting and finished[offs[waiting[0]] : offs[waiting[0] + 1]].all():  # shards in order
                        i = waiting.pop(0)
                        a, e = offs[i], offs[i + 1]
                        now = time.perf_counter()
                        measured(group[i], gen, spec_now.take(np.arange(a, e)), qpos[a:e].copy(),
                                 {f: v[a:e].copy() for f, v in diag.items()}, now - last[0])
                        last[0] = now
                    finish_ready(block=False)

                gen.simulate(spec, backend=impl, nthread=nthread, slots=slots, on_chunk=on_chunk)
                if waiting:
                    raise RuntimeError(f"gen_piles: the stream ended with shards {[group[i] for i in waiting]} unfinished")
        else:  # shard by shard (per-batch compositions have one model per shard); renders overlap the next shard
            for k in todo:
                ts = time.perf_counter()
                gen = generator(k)
                spec = sample(gen, k)
                spec_f, qpos, diag = gen.simulate(spec, backend=impl, nthread=nthread, slots=slots)
                finish_ready(block=True)  # the previous shard, whose renders ran during this simulation
                measured(k, gen, spec_f, qpos, diag, time.perf_counter() - ts)
                finish_ready(block=False)  # rendered in-process (no pool): written now
        finish_ready(block=True)
    summary = {"out": str(out), "shards": nshard, "new_shards": len(todo), "seconds": time.perf_counter() - t0}
    if topo.num_processes > 1:
        summary.update(process_id=topo.process_id, num_processes=topo.num_processes)
        if not topo.runtime:  # independent processes: this one's shards only; a later run merges the parts
            keys = [keys[k] for k in mine]
        else:
            distributed.barrier("gen_piles:shards_written", topo, dist.timeout_s)
            if topo.process_id == 0:
                shards.merge()
            distributed.barrier("gen_piles:merged", topo, dist.timeout_s)
            if topo.process_id != 0:
                return summary
    if cfg.contact_sheet > 0 and topo.process_id == 0 and (topo.runtime or topo.num_processes == 1):
        m = min(cfg.contact_sheet, cfg.n)
        imgs, parts = [], []
        for k in range(-(-m // cfg.batch)):
            arr = read_shards(out, keys[k : k + 1])
            take = min(cfg.batch, m - k * cfg.batch)
            part = piles.PileResult(**{f: v[:take] for f, v in arr.items()})
            imgs.append(generator(k).render_rgb(part, range(take), size=cfg.sheet_tile))
            parts.append(arr)
        res = piles.PileResult(**{f: np.concatenate([a[f] for a in parts])[:m] for f in parts[0]})
        sheet = contact_sheet(np.concatenate(imgs), res, cfg.sheet_tile)
        ok, png = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        sio.atomic_write_bytes(out / "contact_sheet.png", png.tobytes())
        summary["contact_sheet"] = str(out / "contact_sheet.png")
    if not keys:  # a process of a split job with no shard of its own
        print(f"0 piles in {out}: process {topo.process_id} of {topo.num_processes} has no shard of the {nshard}")
        return summary
    arr = {f: v[: cfg.n] for f, v in read_shards(out, keys).items()}
    summary.update(
        piles=int(len(arr["index"])),
        stable_fraction=float(arr["stable"].mean()),
        inside_fraction=float(arr["inside"].all(1).mean()),
        max_penetration_m=float(arr["max_penetration"].max()),
    )
    print(
        f"{summary['piles']} piles in {out} ({len(todo)} new shards, {summary['seconds']:.1f} s): "
        f"stable {summary['stable_fraction']:.2%}, all inside {summary['inside_fraction']:.2%}, "
        f"max penetration {summary['max_penetration_m'] * 1e3:.2f} mm"
    )
    return summary


if __name__ == "__main__":
    main()
