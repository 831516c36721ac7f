"""MJX lever study for the PILE workload (sim/piles/): one lever at a time, each with its quality check.

    python -m experiments.bench_mjx_levers                                          # CPU, tiny (defaults)
    python -m experiments.bench_mjx_levers classes=[] objects_per_pile=10 batch=1024 native_piles=256 \
        drop_steps=400 settle_steps=400 levers=all out=out/bench_mjx_levers_h100               # H100 host

Every lever is a named set of overrides of ``sim.scene.SceneOptions`` (``options``), ``sim.piles.PileParams``
(``params``; its ``mjx_collision`` / ``mjx_pad`` go to ``sim.backends.MjxOptions``) and XLA compiler options (``compiler``), with a prediction written before measuring
(``LEVERS``). For each lever: build the pile generator, run MJX on one batch of piles (compile + run),
then on a second batch of the same shape (run only: the compiled program is reused, ``compile_s`` must
be 0; ``second_run=false`` runs once and subtracts the measured compile time), and native MuJoCo on ``native_piles`` piles of that second batch on all cores with the same
settings. Quality of the MJX piles against a native reference (base settings, same piles): all poses
finite, stable fraction, objects inside the region, p99 of the deepest penetration, and the per-class
distribution of final object heights (Wasserstein-1, mm). Rows go to ``<out>/<lever>.json`` as they finish
(resumable via ``manifest.json``), then ``table.md`` and ``summary.json``.

Env-steps/s counts pile-steps (one step of one pile, all its objects) the simulator executed, frozen
(settled) piles included for MJX (fixed shapes), excluded for native (it skips them).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import numpy as np

from experiments import harness
from experiments.config import combine_levers, lever_file

LEVERS: dict[str, tuple[dict, str]] = {
    "base": ({}, "reference: sim.scene.SceneOptions defaults (dt 4 ms, implicitfast, Newton 20/10), grouped collision (bucket)"),
    "mjx_driver": ({"params": {"mjx_collision": "mjx"}}, "MJX's own collision driver (one function per mesh pair): "
                   "same piles, compile several times longer (8 convex objects: 45 vs 7-10 functions)"),
    "pad_exact": ({"params": {"mjx_pad": "exact"}}, "fewest FLOPs per step, more groups (longer compile)"),
    "pad_ebucket": ({"params": {"mjx_pad": "ebucket"}}, "edge-count buckets: fewer SAT edge pairs than bucket, more groups"),
    "pad_max": ({"params": {"mjx_pad": "max"}}, "3 groups: fastest compile, ~1.5-2x more collision FLOPs"),
    "iters10_ls8": ({"options": {"iterations": 10, "ls_iterations": 8}}, "~1.3x faster than base, same quality"),
    "iters10_ls4": ({"options": {"iterations": 10, "ls_iterations": 4}}, "line search runs all ls_iterations under vmap: faster"),
    "iters4_ls4": ({"options": {"iterations": 4, "ls_iterations": 4}}, "~1.8x faster; stacked objects may creep (more unstable)"),
    "iters2_ls4": ({"options": {"iterations": 2, "ls_iterations": 4}}, "~2x faster; NaN poses within 200 steps (seen before)"),
    "tol1e-6": ({"options": {"tolerance": 1e-6}}, "earlier solver exit (vmapped while loop waits for the slowest env)"),
    "euler": ({"options": {"integrator": "euler"}}, "slightly faster (no implicit damping term), same quality"),
    "dt5ms": ({"options": {"timestep": 0.005}}, "~1.25x fewer steps per settled pile; passes"),
    "dt8ms": ({"options": {"timestep": 0.008}}, "~2x fewer steps; deeper penetration, maybe fails"),
    "elliptic": ({"options": {"cone": "elliptic"}}, "slower in MJX (cone projection), similar piles"),
    "cg": ({"options": {"solver": "cg"}}, "slower: CG needs more iterations than Newton"),
    "convex": ({"params": {"collision": "convex"}}, "much faster + faster compile for multi-hull sets; coarser piles"),
    "maxcon64": ({"options": {"max_contact_points": 64}}, "Newton cost ~ rows: 4-5x fewer rows; misses contacts if > 64 active"),
    "maxcon96": ({"options": {"max_contact_points": 96}}, "like maxcon64 with margin for 8-10 object piles"),
    "maxcon128": ({"options": {"max_contact_points": 128}}, "safe cap for multi-hull piles"),
    "maxpairs8": ({"options": {"max_geom_pairs": 8}}, "collision on the 8 closest pairs per group: fewer SAT tests"),
    "maxpairs16": ({"options": {"max_geom_pairs": 16}}, "collision on the 16 closest pairs per group"),
    "maxpairs64": ({"options": {"max_geom_pairs": 64}}, "faster collision (broadphase top-k), risk of missed pairs"),
    "stop98": ({"params": {"stop_fraction": 0.98}}, "phases stop when 98 % settled: no wait for rolling stragglers"),
    "stop95": ({"params": {"stop_fraction": 0.95}}, "phases stop at 95 %: faster, ~5 % unstable piles"),
    "retries0": ({"params": {"max_retries": 0}}, "no region retries: MJX re-steps the whole batch for a retry"),
    "chunk25": ({"params": {"chunk_steps": 25}}, "~same: earlier stop vs more host round trips"),
    "chunk100": ({"params": {"chunk_steps": 100}}, "fewer round trips, piles stop up to 100 steps later"),
    "xla_opt0": ({"compiler": {"xla_backend_optimization_level": 0}}, "faster compile, slower run"),
}


def lever(name: str) -> tuple[dict, str]:
    """Overrides and prediction of lever ``name``; ``a+b`` combines levers (later ones win)."""
    return combine_levers(LEVERS, name)


hardware = harness.hardware


def quality(res, ref) -> dict:
    from experiments.bench_piles import heights_w1

    n = len(ref.index)
    sub = dataclasses.replace(res, **{f.name: getattr(res, f.name)[:n] for f in dataclasses.fields(res)})
    finite = np.isfinite(res.pos).all((1, 2)) & np.isfinite(res.quat).all((1, 2))
    pen = np.where(finite, np.nan_to_num(res.max_penetration, nan=1.0), 1.0)  # NaN piles count as 1 m
    out = {
        "finite": float(finite.mean()),
        "stable": float(res.stable.mean()),
        "inside": float(res.inside.mean()),
        "pen_p99_mm": float(np.percentile(pen, 99) * 1e3),
        "height_w1_mm": heights_w1(sub.height, sub.class_ids, ref.height, ref.class_ids),
        "retries_mean": float(res.retries.mean()),
        "ref_stable": float(ref.stable.mean()),
    }
    out["pass"] = bool(
        out["finite"] == 1.0 and out["stable"] >= out["ref_stable"] - 0.05 and out["inside"] >= 0.98
        and out["pen_p99_mm"] < 5.0 and out["height_w1_mm"] < 5.0
    )
    return out


def make_params(cfg, over: dict):
    from sim import piles, scene

    opts = dict(timestep=cfg.timestep)
    opts.update(over.get("options", {}))
    base = dict(
        objects_per_pile=cfg.objects_per_pile, chunk_steps=cfg.chunk_steps, drop_steps=cfg.drop_steps,
        settle_steps=cfg.settle_steps, max_retries=cfg.max_retries, collision=cfg.collision,
        bin=scene.BinSpec(half_size=tuple(float(v) for v in cfg.bin_half_size)),
    )
    base.update({k: v for k, v in over.get("params", {}).items() if k not in _BACKEND_KEYS})
    return piles.PileParams(options=scene.SceneOptions(**opts), **base)


# lever keys that set how MJX-JAX computes (sim.backends.MjxOptions), not the piles
_BACKEND_KEYS = {"mjx_collision": "collision", "mjx_pad": "pad"}


def make_options(over: dict):
    """The lever's backend options: its ``mjx_collision`` / ``mjx_pad`` overrides as :class:`sim.backends.Options`."""
    from sim import backends

    mjx = {f: over.get("params", {})[k] for k, f in _BACKEND_KEYS.items() if k in over.get("params", {})}
    return backends.Options(mjx=backends.MjxOptions(**mjx))


def run_lever(name, cfg, oset, ref, specs) -> dict:
    from sim import piles

    over, prediction = lever(name)
    params = make_params(cfg, over)
    copts = over.get("compiler") or None
    row = {"lever": name, "prediction": prediction, "overrides": over, "batch": cfg.batch}
    t = time.perf_counter()
    gen = piles.PileGenerator(oset, params, make_options(over))
    row["build_s"] = time.perf_counter() - t
    spec1, spec2 = specs
    if cfg.second_run:  # compile on spec1, time spec2 (same shape: must not compile again)
        t = time.perf_counter()
        gen.run(spec1, backend="jax", render=False, compiler_options=copts)
        row["first_s"] = time.perf_counter() - t
        row["compile_s"] = gen.stats.get("compile_s", float("nan"))
        row["trace_s"] = gen.stats.get("trace_s", float("nan"))
        row["collision_plan"] = gen.stats.get("collision_plan")
        row["xla_mflop_per_env"] = gen.stats.get("xla_mflop_per_env")
        res = gen.run(spec2, backend="jax", render=False, compiler_options=copts)
        row["recompile_s"] = gen.stats.get("compile_s", 0.0)
        row["sim_s"] = gen.stats["sim_s"]
    else:  # one run; its compile time (measured by the simulator) is subtracted
        res = gen.run(spec2, backend="jax", render=False, compiler_options=copts)
        row["compile_s"] = gen.stats.get("compile_s", float("nan"))
        row["trace_s"] = gen.stats.get("trace_s", float("nan"))
        row["collision_plan"] = gen.stats.get("collision_plan")
        row["xla_mflop_per_env"] = gen.stats.get("xla_mflop_per_env")
        row["recompile_s"] = 0.0
        row["sim_s"] = gen.stats["sim_s"] - row["compile_s"]
    row["piles_per_s"] = cfg.batch / row["sim_s"]
    row["env_steps_per_s"] = gen.stats["raw_steps"] / row["sim_s"]
    row["quality"] = quality(res, ref)
    nn = min(cfg.native_piles, cfg.batch)
    if nn > 0:
        sub = spec2.take(np.arange(nn))
        gen.run(sub, backend="mujoco", render=False, nthread=cfg.nthread or None)
        row["native_sim_s"] = gen.stats["sim_s"]
        row["native_piles_per_s"] = nn / gen.stats["sim_s"]
        row["native_env_steps_per_s"] = gen.stats["raw_steps"] / gen.stats["sim_s"]
        row["speedup"] = row["piles_per_s"] / row["native_piles_per_s"]
    return row


def fmt_table(rows, hw) -> str:
    lines = [
        f"Hardware: {hw['device']} ({hw['n_devices']} device(s)), CPU {hw['cpu']} x{hw['cpu_cores']} cores; "
        f"jax {hw['jax']}, mujoco {hw['mujoco']}; {hw['date']}",
        "",
        "| lever | batch | MJX piles/s | env-steps/s | native piles/s | x native | compile s (trace) | groups | "
        "XLA MFLOP/env | stable | inside | pen p99 mm | height W1 mm | pass | prediction |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['lever']} | | | | | | | | | | | | | ERROR: {r['error'][:120]} | {r['prediction']} |")
            continue
        q = r["quality"]
        lines.append(
            f"| {r['lever']} | {r['batch']} | {r['piles_per_s']:.4g} | {r['env_steps_per_s']:.4g} | "
            f"{r.get('native_piles_per_s', float('nan')):.4g} | {r.get('speedup', float('nan')):.2f} | {r['compile_s']:.1f} "
            f"({r.get('trace_s', float('nan')):.1f}) | {(r.get('collision_plan') or {}).get('groups', 'mjx')} | "
            f"{r.get('xla_mflop_per_env') or float('nan'):.3g} | {q['stable']:.3f} | {q['inside']:.3f} | {q['pen_p99_mm']:.2f} | {q['height_w1_mm']:.2f} | "
            f"{'yes' if q['pass'] else 'NO'}{' (recompiled!)' if r['recompile_s'] > 0 else ''} | {r['prediction']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> dict:
    """``python -m experiments.bench_mjx_levers key=value ...`` (``argv``: a list raises instead of exiting). The
    harness sets XLA_FLAGS (``xla_flags``) and the compile cache (``compile_cache``) before JAX starts."""
    return harness.main("bench_mjx_levers", run, argv, resumable=True)


def run(cfg) -> dict:
    from tqdm import tqdm

    from sim import objects, piles
    from sim.io import ShardedOutput, atomic_write_bytes, atomic_write_json, progress

    levers = list(LEVERS) if list(cfg.levers) == ["all"] else list(cfg.levers)
    for lv in levers:
        lever(lv)  # raises ValueError naming unknown levers
    oset = objects.load_object_set(cfg.objects, cfg.objects_dir, cfg.cache_dir)
    if cfg.classes:
        oset = objects.ObjectSet(f"{oset.name}{list(cfg.classes)}", tuple(oset.by_id(int(i)) for i in cfg.classes))
    if cfg.composition == "per_batch":  # model with only one class combination (no parked slots), as bench_piles
        oset = piles.batch_composition(oset, cfg.objects_per_pile, cfg.seed, 0)
    elif cfg.composition != "per_pile":
        raise ValueError(f"composition={cfg.composition!r} unknown; valid: per_pile, per_batch")
    hw = hardware()
    meta = {k: v for k, v in cfg.to_dict().items() if k not in ("levers", "out", "nthread", "compile_cache")}
    meta["device"] = hw["device"]
    out = ShardedOutput(cfg.out, meta, path_keys=("objects_dir", "cache_dir"))
    base_params = make_params(cfg, {})
    specs = (piles.sample_pile_specs(oset, cfg.batch, cfg.seed, base_params),
             piles.sample_pile_specs(oset, cfg.batch, cfg.seed + 1, base_params))
    print(f"bench_mjx_levers on {hw['device']} ({hw['cpu_cores']} CPU cores): {len(oset)} classes, "
          f"{cfg.objects_per_pile} objects/pile, batch {cfg.batch}, levers {levers}", flush=True)
    nq = min(cfg.quality_piles, cfg.batch)
    t = time.perf_counter()
    gen = piles.PileGenerator(oset, base_params)
    ref = gen.run(specs[1].take(np.arange(nq)), backend="mujoco", render=False, nthread=cfg.nthread or None)
    print(f"reference: {nq} native piles in {time.perf_counter() - t:.1f}s, stable {ref.stable.mean():.3f}", flush=True)
    for name in progress(levers, desc="levers"):
        if name in out.done:
            continue
        try:
            row = run_lever(name, cfg, oset, ref, specs)
        except Exception as e:  # a lever that does not run (unsupported option, OOM) is a result too
            row = {"lever": name, "prediction": lever(name)[1], "error": f"{type(e).__name__}: {e}"[:500]}
        row["hardware"] = hw
        atomic_write_json(lever_file(cfg.out, name), row)
        out.add(name, {"piles_per_s": row.get("piles_per_s"), "pass": row.get("quality", {}).get("pass"), "error": row.get("error")})
        tqdm.write(json.dumps({k: v for k, v in row.items() if k not in ("hardware",)}, default=float))
    rows = [json.loads(lever_file(cfg.out, n).read_text()) for n in out.items]
    table = fmt_table(rows, hw)
    print(table)
    atomic_write_bytes(pathlib.Path(cfg.out) / "table.md", (table + "\n").encode())
    summary = {"hardware": hw, "config": cfg.to_dict(), "rows": rows}
    atomic_write_json(pathlib.Path(cfg.out) / "summary.json", summary)
    return summary


if __name__ == "__main__":
    main()
