"""Benchmark pile generation on both backends: ``python -m experiments.bench_piles key=value ...``
(configs/bench_piles.yaml; GPU: ``batches=[256,1024,4096]``).

For every batch size B the SAME B pile specs (seed) are settled with the same criterion by each backend
(``sim.piles.PileGenerator.run``, no rendering). Reported per (backend, B):

* ``piles_per_s`` = B / wall time of the physics pipeline (drop, settle, region retries, host-side settle
  checks; after compilation; quality measurement not timed);
* ``env_steps_per_s`` = sum over piles of the physics steps the pile needed / wall time (same count
  on both backends for the same piles), and ``raw_env_steps_per_s`` = steps the backend actually
  computed / wall (MJX steps all B piles every chunk, settled ones frozen);
* ``compile_s`` (MJX: trace + XLA compile of the chunk program, plus ``put_model_s``);
* ``good_piles_per_s``: piles that end stable with every object inside, per second;
* quality at the end, so speed is compared at equal quality: fraction finite, fraction stable, fraction of
  piles with all objects inside, max object speed (m/s), max and p99 penetration, mean object-centre
  height (m; ``mean_height_inside``: of the objects inside the region), mean replaced objects per pile;
* per B, the ratio ``mjx / mujoco`` of piles/s (and good piles/s), whether the mean heights of the objects
  inside the region agree within ``height_tolerance`` (the issue's statistical agreement check; run it with
  B >= 32) and the per-class Wasserstein-1 distance of those heights (mm, same piles). Objects outside are left
  out because one object launched off the floor (native YCB piles with the pyramidal cone, 5 of 1024 piles on
  the H100 host) moves the mean of thousands of heights by centimetres;
* MJX rows: ``trace_s`` (part of ``compile_s``), the grouped collision plan and XLA's cost estimate;
* the at-rest check (``rest_seconds``, ``rest_translation``, ``rest_rotation_deg``: a pile is stable only once
  simulated ``rest_seconds`` further it moved less): ``rest_seconds`` of the row, ``rest_checks_mean`` (checks
  per pile), and the independent recomputation of what the check promises (:func:`verify_rest`): each stable pile
  loaded at rest into a fresh native ``MjData`` and stepped ``verify_seconds`` with plain ``mj_step`` (the first
  ``verify_piles`` stable piles; 0: off): ``moved_max_mm`` / ``turned_max_deg`` (largest object motion over them),
  ``stable_moved`` (how many moved at least ``rest_translation`` or ``rest_rotation_deg``) and ``verified``.
  ``rest_baseline`` adds, per backend and batch, a row without the check (``rest_seconds=0``: the speed bound seen
  once, the old criterion) on the same piles, and the ratios ``rest_cost``: steps per pile and piles/s with /
  without the check.

Solver and MJX settings (``iterations``, ``ls_iterations``, ``stop_fraction``, ``mjx_collision``, ``mjx_pad``,
``max_contact_points``, ``max_geom_pairs``) are config keys; both backends get the same physics settings.

``count_contacts`` (> 0) records on the native backend, every that many steps, each pile's peak number of
contacts and constraint rows (``peak_contacts_max`` / ``_p99``, ``peak_rows_max``): what MuJoCo Warp's fixed
buffers must hold (``warp_contacts``). It makes the native row slow, so its timing is marked ``timing_valid: false``.

``mjx_slots`` (> 0) streams each MJX batch through that many worlds (``PileGenerator.simulate_stream``: a world
whose pile has finished takes the next one, so MJX does not keep stepping frozen piles; same per-pile results).
``native_piles`` (> 0) settles only the first ``native_piles`` piles of each batch on the native backend: its
piles/s does not depend on the batch (threads take piles one by one), so large MJX batches are compared with a
native rate measured on a prefix of the same piles without waiting minutes for native on all of them; the height
agreement uses that prefix on both backends.

Runs whose estimated time (previous batch size of that backend: its compile time + its run time scaled
linearly in B) would exceed ``time_budget_s`` are skipped and listed as such. Each batch size compiles
its own MJX program. Writes ``out`` (JSON) atomically and prints a table.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pathlib
import platform
import time

import mujoco
import numpy as np

from experiments import gen_piles, harness
from sim import io as sio
from sim import backends, piles, scene
from sim.backends.warp import leave_gpu_memory_for_warp

FAST_XLA = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _device() -> str:
    try:
        import jax

        d = jax.devices()[0]
        return f"{d.platform}:{getattr(d, 'device_kind', '')}"
    except Exception as e:  # noqa: BLE001 - report, the mujoco backend still runs
        return f"no jax ({type(e).__name__})"


def run_one(gen: piles.PileGenerator, spec: piles.PileSpec, backend: str, cfg, mjx_impl=None) -> dict:
    """One timed run of ``spec`` on ``backend`` ("mujoco" or "mjx", the latter on implementation ``mjx_impl``)."""
    B = len(spec)
    impl = backends.Impl.NATIVE if backend == "mujoco" else mjx_impl
    row = {"backend": backend, "batch": B}
    compile_s = put_s = 0.0
    slots = min(cfg.mjx_slots, B) if backend == "mjx" and cfg.mjx_slots > 0 else None  # stream through fewer worlds
    if backend == "mjx":
        t = time.perf_counter()
        sim = gen.make_sim(impl, slots or B, compiler_options=FAST_XLA if cfg.xla_fast_compile else None)
        put_s = time.perf_counter() - t
        sim.compile(gen.params.chunk_steps)  # compile once, outside the timed run
        compile_s = sim.compile_s
        row.update(trace_s=sim.trace_s, collision_plan=sim.plan.summary() if sim.plan is not None else None, **sim.cost)
    else:
        sim = gen.make_sim(impl, B, nthread=cfg.nthread or None, contacts_every=cfg.count_contacts)
    try:
        t = time.perf_counter()
        spec_f, qpos, diag = gen.simulate(spec, backend=impl, sim=sim, slots=slots)  # timed: physics incl. retries
        wall = time.perf_counter() - t
        raw = sim.raw_steps
    finally:
        sim.close()
    res = gen.measure(spec_f, qpos, diag, render=False)  # quality checks, not timed
    row.update(
        wall_s=wall,
        compile_s=compile_s,
        put_model_s=put_s,
        piles_per_s=B / wall,
        good_piles_per_s=float((res.stable & res.inside.all(1)).sum()) / wall,  # stable with every object inside
        env_steps_per_s=float(res.steps.sum()) / wall,
        raw_env_steps_per_s=raw / wall,
        steps_mean=float(res.steps.mean()),
        stable_fraction=float(res.stable.mean()),
        inside_fraction=float(res.inside.all(1).mean()),
        max_speed=float(res.max_speed.max()),
        max_penetration=float(res.max_penetration.max()),
        pen_p99_mm=float(np.percentile(np.nan_to_num(res.max_penetration, nan=1.0), 99) * 1e3),
        finite_fraction=float((np.isfinite(res.pos).all((1, 2)) & np.isfinite(res.quat).all((1, 2))).mean()),
        mean_height=float(res.height.mean()),
        mean_height_inside=float(res.height[res.inside].mean()) if res.inside.any() else float("nan"),
        replaced_mean=float(res.replaced.mean()),
        rest_seconds=gen.params.rest_seconds,
        rest_checks_mean=float(res.rest_checks.mean()),
        nthread=(sim.nthread if backend == "mujoco" else None),
        slots=slots,
    )
    if slots:  # streaming: the loop's own host work per chunk (reads, settle checks, one refill), beside stepping;
        # steady_piles_per_s: the rate without the stream's start and end (a long gen_piles job streams as one)
        row.update(host_s=gen.stats["host_s"], host_fraction=gen.stats["host_s"] / wall,
                   steady_piles_per_s=piles.steady_piles_per_s(gen.stats["timeline"], slots))
    if cfg.verify_piles > 0:  # independent recomputation of the at-rest promise (not timed)
        row.update(verify_rest(gen, res, cfg.verify_seconds, cfg.verify_piles))
    if backend == "mujoco" and cfg.count_contacts:  # sizes Warp's buffers (warp_contacts); timing is off
        row.update(peak_contacts_max=int(sim.peak_contacts.max()), peak_contacts_p99=float(np.percentile(sim.peak_contacts, 99)),
                   peak_rows_max=int(sim.peak_rows.max()), timing_valid=False)
    return row, res


def verify_rest(gen: piles.PileGenerator, res: piles.PileResult, seconds: float, n_max: int) -> dict:
    """What the at-rest check promises, recomputed without the pile driver: the first ``n_max`` stable piles of
    ``res``, each loaded at its result poses (bin away, zero velocity) into a fresh native ``MjData`` and stepped
    ``seconds`` with ``mj_step``. Largest object translation (mm) / rotation (deg, ``mju_subQuat``) and the number
    of piles that moved at least the params' rest tolerances."""
    m, info, p = gen.physics, gen.info, gen.params
    d = mujoco.MjData(m)
    rows = np.flatnonzero(res.stable)[:n_max]
    moved, turned = np.zeros(len(rows)), np.zeros(len(rows))
    for i, b in enumerate(rows):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = gen.full_qpos(res.class_ids[b : b + 1], res.quat[b : b + 1].astype(np.float64),
                                  res.pos[b : b + 1].astype(np.float64))[0]
        d.mocap_pos[info.bin_mocap_id] = scene.BIN_AWAY
        q0 = d.qpos.copy()
        for _ in range(int(round(seconds / m.opt.timestep))):
            mujoco.mj_step(m, d)
        dq = np.zeros(3)
        for s in gen._slots(res.class_ids[b]):
            a = int(info.qpos_adr[s])
            mujoco.mju_subQuat(dq, d.qpos[a + 3 : a + 7], q0[a + 3 : a + 7])
            moved[i] = max(moved[i], float(np.linalg.norm(d.qpos[a : a + 3] - q0[a : a + 3])))
            turned[i] = max(turned[i], float(np.degrees(np.linalg.norm(dq))))
    bad = (moved >= p.rest_translation) | (turned >= p.rest_rotation_deg)
    return {"verified": int(len(rows)), "stable_moved": int(bad.sum()),
            "moved_max_mm": float(moved.max() * 1e3) if len(rows) else None,
            "turned_max_deg": float(turned.max()) if len(rows) else None}


def heights_w1(h_a, c_a, h_b, c_b) -> float:
    """Mean over the classes of b of the Wasserstein-1 distance (mm) between the object heights h_a (m) of
    classes c_a and h_b of classes c_b (same-shape arrays each; NaN heights left out)."""
    from scipy.stats import wasserstein_distance

    w = []
    for c in np.unique(c_b):
        x, y = h_a[(c_a == c) & np.isfinite(h_a)], h_b[(c_b == c) & np.isfinite(h_b)]
        if len(x) and len(y):
            w.append(wasserstein_distance(x, y))
    return float(np.mean(w) * 1e3) if w else float("nan")


def physics_params(cfg):
    """gen_piles' PileParams plus this benchmark's solver settings (the same for both backends; the backend-only keys
    ``mjx_*`` / ``warp_*`` go to ``gen_piles.backend_options``)."""
    p = gen_piles.pile_params(cfg)
    opts = dataclasses.replace(p.options, iterations=cfg.iterations, ls_iterations=cfg.ls_iterations,
                               max_contact_points=cfg.max_contact_points, max_geom_pairs=cfg.max_geom_pairs)
    return dataclasses.replace(p, options=opts, stop_fraction=cfg.stop_fraction)


def main(argv=None) -> dict:
    """``python -m experiments.bench_piles key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("bench_piles", run, argv)


def run(cfg) -> dict:
    for b in cfg.backends:
        if b not in ("mujoco", "mjx"):
            raise ValueError(f"backends: unknown backend {b!r}; valid: mujoco, mjx")
    if not cfg.batches or min(cfg.batches) < 1:
        raise ValueError(f"batches must be a non-empty list of sizes >= 1, got {cfg.batches}")
    # MJX compile times as they happen (sim.backends.mjx_jax logs each program): a cut-off run still shows where it was
    logging.basicConfig(format="[%(name)s %(asctime)s] %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("sim.backends.mjx_jax").setLevel(logging.INFO)
    mjx_impl = None
    if "mjx" in cfg.backends:
        if cfg.mjx_collision in ("auto", "warp"):
            leave_gpu_memory_for_warp()  # before JAX's first device use (4096 piles ran out of memory without it)
        mjx_impl = backends.resolve("mjx", gen_piles.mjx_impl(cfg.mjx_collision)).impl
    if cfg.verify_piles < 0 or (cfg.verify_piles > 0 and not cfg.verify_seconds > 0):
        raise ValueError(f"verify_piles must be >= 0 (0: off) and verify_seconds > 0 s; got {cfg.verify_piles}, "
                         f"{cfg.verify_seconds}")
    if cfg.composition not in ("per_pile", "per_batch"):
        raise ValueError(f"composition={cfg.composition!r} unknown; valid: per_pile, per_batch")
    oset = gen_piles.load_objects(cfg)
    params = physics_params(cfg)
    if cfg.composition == "per_batch":  # one class combination: model holds only the pile's objects
        oset = piles.batch_composition(oset, cfg.objects_per_pile, cfg.seed, 0)
    gen = piles.PileGenerator(oset, params, gen_piles.backend_options(cfg))
    gen0 = (piles.PileGenerator(oset, dataclasses.replace(params, rest_seconds=0.0), gen.options)
            if cfg.rest_baseline else None)
    t_start = time.perf_counter()
    rows, ratios, last, rest_cost = [], [], {}, []
    for B in cfg.batches:
        spec = piles.sample_pile_specs(oset, B, cfg.seed, params)
        by_backend, results = {}, {}
        for backend in cfg.backends:
            # native on a prefix of the same piles when native_piles caps it (its per-pile rate does not need the batch)
            n_run = min(B, cfg.native_piles) if backend == "mujoco" and cfg.native_piles > 0 else B
            elapsed = time.perf_counter() - t_start
            if backend in last:
                pb, pt, pc = last[backend]
                est = pc + pt * n_run / pb  # a new batch size compiles again (MJX)
                if elapsed + est > cfg.time_budget_s:
                    rows.append({"backend": backend, "batch": B, "skipped": f"estimated {est:.0f} s exceeds the time budget"})
                    print(f"skip {backend} B={B}: estimated {est:.0f} s, {elapsed:.0f} s of {cfg.time_budget_s} s used", flush=True)
                    continue
            print(f"run {backend} B={B} ...", flush=True)
            row, res = run_one(gen, spec if n_run == B else spec.take(np.arange(n_run)), backend, cfg, mjx_impl)
            row.update(batch=B, piles=n_run)
            results[backend] = res
            last[backend] = (n_run, row["wall_s"], row["compile_s"] + row["put_model_s"])
            rows.append(row)
            by_backend[backend] = row
            print(format_table({"rows": [row], "ratios": []}).splitlines()[-1], flush=True)
            if gen0 is not None and params.rest_seconds > 0:  # the same piles without the at-rest check
                print(f"run {backend} B={B} rest_seconds=0 ...", flush=True)
                row0, _ = run_one(gen0, spec if n_run == B else spec.take(np.arange(n_run)), backend, cfg, mjx_impl)
                row0.update(batch=B, piles=n_run)
                rows.append(row0)
                print(format_table({"rows": [row0], "ratios": []}).splitlines()[-1], flush=True)
                rest_cost.append({
                    "backend": backend, "batch": B, "piles": n_run,
                    "steps_per_pile": [row["steps_mean"], row0["steps_mean"]],  # with / without the check
                    "extra_steps_per_pile": row["steps_mean"] - row0["steps_mean"],
                    "steps_ratio": row["steps_mean"] / row0["steps_mean"],
                    "piles_per_s_ratio": row["piles_per_s"] / row0["piles_per_s"],
                    "stable_fraction": [row["stable_fraction"], row0["stable_fraction"]],
                    "stable_moved": [row.get("stable_moved"), row0.get("stable_moved")],
                })
            sio.atomic_write_json(pathlib.Path(cfg.out), {"config": cfg.to_dict(), "rows": rows, "partial": True})
        if "mujoco" in by_backend and "mjx" in by_backend:
            a, b = by_backend["mjx"], by_backend["mujoco"]
            # heights compared on the piles both backends settled (the first n), objects inside the region only: an
            # object that left the bin can roll or (native YCB, pyramidal cone) be launched far away, and one such
            # outlier moves the mean of 8k heights by centimetres
            n = b["piles"]
            ra, rb = results["mjx"], results["mujoco"]
            ia, ib = ra.inside[:n], rb.inside
            ha, hb = ra.height[:n][ia], rb.height[ib]
            dh = abs(float(ha.mean()) - float(hb.mean())) if ha.size and hb.size else float("nan")
            ratios.append(
                {
                    "batch": B,
                    "piles_per_s_mjx_over_mujoco": a["piles_per_s"] / b["piles_per_s"],
                    # streamed MJX without the stream's start and end, against the same native rate
                    "steady_piles_per_s_mjx_over_mujoco": (a["steady_piles_per_s"] / b["piles_per_s"]
                                                           if a.get("steady_piles_per_s") else None),
                    "good_piles_per_s_mjx_over_mujoco": (a["good_piles_per_s"] / b["good_piles_per_s"] if b["good_piles_per_s"] > 0 else float("nan")),
                    "env_steps_per_s_mjx_over_mujoco": a["env_steps_per_s"] / b["env_steps_per_s"],
                    "mean_height_diff_m": dh,
                    "height_w1_mm": heights_w1(ha, ra.class_ids[:n][ia], hb, rb.class_ids[ib]),
                    "native_piles": n,
                    "heights_agree": bool(dh < cfg.height_tolerance),  # NaN (nothing inside) does not agree
                    # quality on the same piles (native may have run only the first n of the batch)
                    "stable_same_piles": [float(ra.stable[:n].mean()), float(rb.stable.mean())],
                    "inside_same_piles": [float(ra.inside[:n].all(1).mean()), float(rb.inside.all(1).mean())],
                }
            )
    result = {
        "config": cfg.to_dict(),
        "object_set": {"name": oset.name, "ids": list(oset.ids), "hulls": int(sum(len(c.hulls) for c in oset.classes))},
        "host": {"cpu_count": os.cpu_count(), "machine": platform.machine(), "jax_device": _device()},
        "hardware": harness.hardware(),
        "physics_model": {"nbody": gen.physics.nbody, "nv": gen.physics.nv, "ngeom": gen.physics.ngeom, "nmesh": gen.physics.nmesh},
        "rows": rows,
        "ratios": ratios,
        "rest_cost": rest_cost,
        "total_s": time.perf_counter() - t_start,
    }
    out = pathlib.Path(cfg.out)
    sio.atomic_write_json(out, result)
    print(format_table(result))
    print(f"wrote {out}")
    return result


def format_table(result: dict) -> str:
    cols = [
        ("backend", "{}"), ("batch", "{}"), ("piles", "{}"), ("piles_per_s", "{:.2f}"), ("good_piles_per_s", "{:.2f}"), ("env_steps_per_s", "{:.0f}"),
        ("raw_env_steps_per_s", "{:.0f}"), ("compile_s", "{:.1f}"), ("trace_s", "{:.1f}"), ("wall_s", "{:.1f}"),
        ("stable_fraction", "{:.2f}"), ("rest_seconds", "{:g}"), ("rest_checks_mean", "{:.2f}"), ("stable_moved", "{}"),
        ("verified", "{}"), ("moved_max_mm", "{:.2f}"), ("turned_max_deg", "{:.2f}"),
        ("inside_fraction", "{:.2f}"), ("max_speed", "{:.1e}"), ("max_penetration", "{:.1e}"), ("mean_height", "{:.4f}"),
    ]
    lines = [" | ".join(c for c, _ in cols)]
    for r in result["rows"]:
        if "skipped" in r:
            lines.append(f"{r['backend']} | {r['batch']} | skipped: {r['skipped']}")
        else:
            lines.append(" | ".join(f.format(r[c]) if r.get(c) is not None else "-" for c, f in cols))
    for q in result["ratios"]:
        lines.append(
            f"B={q['batch']}: mjx/mujoco piles/s = {q['piles_per_s_mjx_over_mujoco']:.3f} (good piles "
            f"{q['good_piles_per_s_mjx_over_mujoco']:.3f}), env-steps/s = "
            f"{q['env_steps_per_s_mjx_over_mujoco']:.3f}, |mean height diff| = {q['mean_height_diff_m'] * 100:.2f} cm, "
            f"height W1 {q['height_w1_mm']:.2f} mm "
            f"({'agree' if q['heights_agree'] else 'DISAGREE'})"
            + (f"; steady stream {q['steady_piles_per_s_mjx_over_mujoco']:.3f}x"
               if q.get("steady_piles_per_s_mjx_over_mujoco") else "")
            + (f"; same {q['native_piles']} piles: stable {q['stable_same_piles'][0]:.3f} / {q['stable_same_piles'][1]:.3f}, "
               f"all inside {q['inside_same_piles'][0]:.3f} / {q['inside_same_piles'][1]:.3f} (mjx / mujoco)"
               if "stable_same_piles" in q else "")
        )
    for c in result.get("rest_cost", []):
        lines.append(
            f"{c['backend']} B={c['batch']}: at-rest check {c['extra_steps_per_pile']:+.0f} steps per pile "
            f"({c['steps_ratio']:.2f}x), piles/s {c['piles_per_s_ratio']:.2f}x, stable {c['stable_fraction'][0]:.2f} "
            f"(without {c['stable_fraction'][1]:.2f}), stable piles that moved {c['stable_moved'][0]} (without "
            f"{c['stable_moved'][1]})")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
