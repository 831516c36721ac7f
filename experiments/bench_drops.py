"""Benchmark batched reorientation drops (sim/drops/): MJX vs native MuJoCo, one lever at a time.

    python -m experiments.bench_drops                                   # CPU, tiny (defaults)
    python -m experiments.bench_drops batch=65536 native_drops=8192 quality_drops=2048 levers=all out=out/bench_drops_h100

For every lever (a named set of DropConfig overrides, see ``LEVERS``) it builds the drop scene, times the
first MJX call (compile + run) and a second call on fresh release poses of the same shape (run only; the
second call must not recompile), runs the native backend on ``native_drops`` drops with the same settings
on all cores, and checks quality on the first ``quality_drops`` drops against a high-accuracy native
reference (``reference`` overrides: small timestep, many iterations): finite, settled fraction, settled
speed, penetration, xy drift (object stays in its region) and the distribution of final heights (per-class
Wasserstein-1 distance, mm). Each lever's row is written to ``<out>/<lever>.json`` as soon as it finishes and
listed in ``<out>/manifest.json`` (resumable: a rerun skips finished levers); the table is printed and
written to ``<out>/table.md`` and ``<out>/summary.json``.

Each lever's compile call uses the timed call's class ids with other poses: lever ``warp`` (``impl="warp"``) runs
one MuJoCo Warp batch per class (padded to a bucket of its group size), so its programs depend on the class split.

The ``layout_*`` levers are a fixed-step micro-benchmark (no settle detection) of the layout choice: one
free body per environment with a class-batched model (ours) against one environment holding one body per
class (K bodies colliding only with the plane): drop-steps/s at the same number of drops.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import numpy as np

from experiments import harness
from experiments.config import combine_levers, from_mapping, lever_file

# prediction for each lever, written before measuring (the outcome and why go in experiments/README.md)
LEVERS: dict[str, tuple[dict, str]] = {
    "base": ({}, "reference point: defaults of DropConfig (iterations 4 / ls 2; ls 4 before)"),
    "iters2_ls4": ({"iterations": 2, "ls_iterations": 4}, "~1.4x faster than base; fails quality (jitter, sinks mm, not settled)"),
    "iters3_ls3": ({"iterations": 3, "ls_iterations": 3}, "~1.2x faster; borderline quality"),
    "iters4_ls2": ({"iterations": 4, "ls_iterations": 2}, "~1.2x faster; passes (line search barely matters at nv=6)"),
    "ls4": ({"ls_iterations": 4}, "the former default (line search 4): same quality as ls 2, slower"),
    "iters8_ls8": ({"iterations": 8, "ls_iterations": 8}, "~1.6x slower; same quality as base"),
    "cg": ({"solver": "cg"}, "similar or slower: CG needs more iterations than Newton at nv=6"),
    "elliptic": ({"cone": "elliptic"}, "fewer rows (3 vs 4 per contact) but cone projection: ~same speed"),
    "dt7.5ms": ({"timestep": 0.0075}, "~1.4x faster; passes"),
    "dt10ms": ({"timestep": 0.01}, "~1.8x faster; penetration grows, may fail settle quality"),
    "chunk10": ({"chunk_steps": 10}, "~same: earlier stop but more while-loop overhead"),
    "chunk40": ({"chunk_steps": 40}, "slightly slower: stops up to 0.2 s later"),
    "no_early_stop": ({"lin_tol": 0.0, "ang_tol": 0.0}, "slower by max_time / (time of slowest drop)"),
    "stop99": ({"stop_fraction": 0.99}, "faster at large batch: no waiting for the few cans rolling on their side"),
    "settle_speed": ({"settle_test": "speed"}, "max-speed settle test: chatter (light bricks, rounded boxes) never "
                     "settles: fewer settled (native YCB 94.5 vs 98.8 %), later stop, per-step speed reductions"),
    "stop97": ({"stop_fraction": 0.97}, "faster: ~1.2 % of drops (cans, mug on their side) roll > 2 s with condim 3"),
    "condim6_roll": ({"condim": 6, "friction": [0.8, 0.005, 0.002]},
                     "slower per step (10 rows per contact), rolling cans stop: settled 98.8 -> 99.8 % (native)"),
    "condim6_roll_stop99": ({"condim": 6, "friction": [0.8, 0.005, 0.002], "stop_fraction": 0.99},
                            "batch stops at ~1-1.5 s instead of 2 s: net faster than base"),
    "maxcon8": ({"max_contact_points": 8}, "faster for multi-hull sets (fewer constraint rows); passes"),
    "maxcon4": ({"max_contact_points": 4}, "faster still; may rock on multi-hull objects"),
    "no_warmstart": ({"disable": ["equality", "frictionloss", "limit", "actuation", "spring", "damper", "warmstart"]},
                     "slightly faster per step, needs more iterations: worse quality"),
    "no_disable": ({"disable": []}, "same speed: MJX skips absent constraint types anyway"),
    "implicitfast": ({"integrator": "implicitfast"}, "slower (extra factorisation); no quality gain without damping"),
    "sparse": ({"jacobian": "sparse"}, "slower on GPU at nv=6 (gathers), same result"),
    "hulls": ({"collision": "hulls"}, "slower: every drop pays for the largest part count (6 primitives, 8 ycb)"),
    "hulls_maxcon8": ({"collision": "hulls", "max_contact_points": 8}, "most of the gap to union closes"),
    "unionv32": ({"union_max_vertices": 32}, "~same speed (plane-convex is linear in vertices, cheap)"),
    "unionv16": ({"union_max_vertices": 16}, "~same speed; cans become 8-gons: rest poses change"),
    "stream": ({"_stream": True}, "refill each environment with the next drop once its drop is done (on device): no waiting "
               "for the slowest drop; ~2-3x the batched rate (mean settle 0.56 s of the 2 s batch), same per-drop results"),
    "stream_full": ({"_stream": "full"}, "stream carrying the whole MJX Data through the loops (stream carries qpos, "
                    "qvel, warmstart, time only): same results, more memory traffic per step"),
    "dt6ms": ({"timestep": 0.006}, "~1.2x fewer steps; penetration grows (7.5 ms failed on CPU)"),
    "tol2x": ({"lin_tol": 0.02, "ang_tol": 0.2}, "drops settle one or two chunks earlier; rest poses unchanged"),
    "maxt1.5": ({"max_time": 1.5}, "stream: rolling cans give up at 1.5 s (settled fraction -0.5 %)"),
    "warp": ({"impl": "warp"}, "MuJoCo Warp's per-class batches: its GPU collision and solver beat MJX-JAX's on one convex "
             "body; prediction 1.5-3x base (CPU: far slower, kernel launches per step)"),
    "layout_single": ({"_layout": "single"}, "cost ~ 1 drop per env-step"),
    "layout_multi": ({"_layout": "multi"}, "K bodies per env: dense nv=6K solver, cost >> K single drops"),
}


def lever(name: str) -> tuple[dict, str]:
    """Overrides and prediction of lever ``name``; ``a+b`` combines levers (later ones win)."""
    return combine_levers(LEVERS, name)


hardware = harness.hardware  # the record of every row (kept as a name for bench_mjx_levers / older callers)


def quality(r, ref, r_release_xy, drift_limit: float = 1.0) -> dict:
    """Quality of results ``r`` against the reference ``ref`` (same drops, first len(ref) rows).

    pass: all finite, settled fraction >= reference's - 0.02 (cans lying on their side roll for seconds
    in both), p99 penetration < 2 mm, xy drift < drift_limit m, per-class height W1 < 3 mm."""
    from scipy.stats import wasserstein_distance
    from scipy.spatial.transform import Rotation

    n = len(ref)
    q = r.take(np.arange(n))
    fin = q.finite
    w1 = []
    for c in np.unique(ref.class_id):
        a, b = q.pos[(q.class_id == c) & fin, 2], ref.pos[(ref.class_id == c) & ref.finite, 2]
        if len(a) and len(b):
            w1.append(wasserstein_distance(a, b))
    up = lambda x: Rotation.from_quat(np.where(np.isfinite(x.quat), x.quat, [1, 0, 0, 0]), scalar_first=True).inv().apply([0, 0, 1])
    same_face = np.einsum("ij,ij->i", up(q), up(ref)) > np.cos(np.radians(10))
    pen = np.nan_to_num(q.penetration, nan=1.0)
    drift = np.linalg.norm(np.nan_to_num(q.pos[:, :2] - r_release_xy[:n], nan=1e3), axis=1)
    out = {
        "finite": float(fin.mean()),
        "settled": float(r.settled.mean()),
        "settle_time_mean_s": float(np.nanmean(r.settle_time)) if r.settled.any() else float("nan"),
        "lin_speed_max": float(np.nanmax(np.where(r.settled, r.lin_speed, np.nan))) if r.settled.any() else float("nan"),
        "pen_p99_mm": float(np.percentile(pen, 99) * 1e3),
        "pen_max_mm": float(pen.max() * 1e3),
        "drift_max_m": float(drift.max()),
        "ref_settled": float(ref.settled.mean()),
        "height_w1_mm": float(np.mean(w1) * 1e3) if w1 else float("nan"),
        "height_dz_median_mm": float(np.nanmedian(np.abs(q.pos[:, 2] - ref.pos[:, 2])) * 1e3),
        "same_face": float(same_face.mean()),
    }
    out["pass"] = bool(
        out["finite"] == 1.0 and out["settled"] >= float(ref.settled.mean()) - 0.02 and out["pen_p99_mm"] < 2.0
        and out["drift_max_m"] < drift_limit and out["height_w1_mm"] < 3.0
    )
    return out


def requests(scene, n, seed, clearance, ids, cid=None):
    """n drops (class ids (n,), quat (n, 4), pos (n, 3)) of classes drawn uniformly from ``ids`` (or the given
    ``cid``) with release poses of ``seed``."""
    import jax

    from sim import drops

    if cid is None:
        rng = np.random.default_rng(seed)
        cid = np.asarray(ids)[rng.integers(0, len(ids), n)]  # mixed classes, uniform
    quat, pos = drops.sample_release_poses(jax.random.key(seed), scene, cid, clearance=tuple(clearance))
    return cid, quat, pos


def layout_rate(classes, dcfg, n_drops: int, n_steps: int, layout: str) -> dict:
    """Fixed-step drop-steps/s of one layout (no settle detection), n_drops drops of mixed classes."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from sim import drops

    k = len(classes)
    if layout == "single":
        scene = drops.make_drop_scene(classes, dcfg)
        gather, in_axes = drops.mjx_batched_model(scene)
        cidx = jnp.asarray(np.arange(n_drops) % k, jnp.int32)
        q0, p0 = drops.sample_release_poses(jax.random.key(0), scene, np.asarray(scene.class_ids)[np.asarray(cidx)])
        qpos0 = jnp.asarray(np.concatenate([p0, q0], 1), jnp.float32)
        vstep = jax.vmap(mjx.step, in_axes=(in_axes, 0))
        tmpl = scene.mjx_template

        @jax.jit
        def run(tables, qpos):
            mb = gather(tables, cidx)
            d0 = mjx.make_data(tmpl)
            d = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n_drops,) + x.shape), d0).replace(qpos=qpos)
            d, _ = jax.lax.scan(lambda d, _: (vstep(mb, d), None), d, None, length=n_steps)
            return d.qpos

        args = (scene.mjx_tables, qpos0)
        n_env = n_drops
    else:
        xml = multibody_mjcf(classes, dcfg)
        m = mujoco.MjModel.from_xml_string(xml)
        mx = mjx.put_model(m)
        n_env = max(1, n_drops // k)
        qpos0 = np.tile(m.qpos0, (n_env, 1)).astype(np.float32)
        vstep = jax.vmap(mjx.step, in_axes=(None, 0))

        @jax.jit
        def run(mx, qpos):
            d0 = mjx.make_data(mx)
            d = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n_env,) + x.shape), d0).replace(qpos=qpos)
            d, _ = jax.lax.scan(lambda d, _: (vstep(mx, d), None), d, None, length=n_steps)
            return d.qpos

        args = (mx, jnp.asarray(qpos0))
    t = time.perf_counter()
    jax.block_until_ready(run(*args))
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    out = jax.block_until_ready(run(*args))
    t_run = time.perf_counter() - t
    n_real = n_env * (k if layout == "multi" else 1)
    return {
        "layout": layout, "envs": n_env, "drops": n_real, "steps": n_steps, "compile_s": t_first - t_run,
        "run_s": t_run, "drop_steps_per_s": n_real * n_steps / t_run, "finite": bool(np.isfinite(np.asarray(out)).all()),
    }


def multibody_mjcf(classes, dcfg) -> str:
    """One env with one free body per class, each on its own patch; objects collide only with the plane."""
    from sim.drops.model import _fmt, collision_hulls
    from sim.scene import hull_mass_properties

    fr = _fmt(dcfg.friction)
    assets, bodies = [], []
    for b, c in enumerate(classes):
        com, inertia = hull_mass_properties(c.hulls, float(c.mass))
        full = _fmt([inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]])
        geoms = []
        for i, h in enumerate(collision_hulls(c, dcfg)):
            assets.append(f'<mesh name="m{b}_{i}" vertex="{_fmt(h)}"/>')
            geoms.append(f'<geom type="mesh" mesh="m{b}_{i}" contype="1" conaffinity="0" condim="{dcfg.condim}" friction="{fr}"/>')
        z = 0.05 + float(np.linalg.norm(np.ptp(np.concatenate(c.hulls), axis=0)))
        bodies.append(
            f'<body pos="{b * 0.5} 0 {z}"><freejoint/><inertial pos="{_fmt(com)}" mass="{c.mass}" fullinertia="{full}"/>'
            + "".join(geoms) + "</body>"
        )
    flags = " ".join(f'{f}="disable"' for f in dcfg.disable)
    return f"""<mujoco><compiler inertiafromgeom="false"/>
<option timestep="{dcfg.timestep}" iterations="{dcfg.iterations}" ls_iterations="{dcfg.ls_iterations}"
 solver="{'Newton' if dcfg.solver == 'newton' else 'CG'}" cone="{dcfg.cone}" jacobian="{dcfg.jacobian}"><flag {flags}/></option>
<custom><numeric name="max_contact_points" data="{dcfg.max_contact_points}"/></custom>
<asset>{''.join(assets)}</asset>
<worldbody><geom type="plane" size="0 0 1" contype="0" conaffinity="1" condim="{dcfg.condim}" friction="{fr}"/>{''.join(bodies)}</worldbody></mujoco>"""


def _n_compiled(scene):
    """Number of compiled variants of the scene's MJX drop function(s) (None if JAX hides it); impl="warp": of all
    its per-(class, bucket) settle loops."""
    if scene.config.impl == "warp":
        counts = [_n_compiled_fn(fn) for fn, _ in scene._warp_fns.values()]
        return None if None in counts else sum(counts)
    return _n_compiled_fn(scene._mjx_fn)


def _n_compiled_fn(fn):
    try:
        return int(fn._cache_size())
    except AttributeError:
        return None


def run_lever(name, cfg, classes, base_dcfg, ids, ref_cache) -> dict:
    from sim import drops

    over, prediction = lever(name)
    over = dict(over)
    layout = over.pop("_layout", None)
    stream = over.pop("_stream", None)
    d = dataclasses.asdict(base_dcfg)
    d.update(over)
    dcfg = from_mapping(drops.DropConfig, d, prefix="drop.")
    row = {"lever": name, "prediction": prediction, "overrides": lever(name)[0]}
    if layout is not None:
        row.update(layout_rate(classes, dcfg, cfg.layout_drops, cfg.layout_steps, layout))
        row["rate"] = row["drop_steps_per_s"]
        return row
    t = time.perf_counter()
    scene = drops.make_drop_scene(classes, dcfg)
    row["build_s"] = time.perf_counter() - t
    if stream and dcfg.impl == "warp":
        raise NotImplementedError("lever combines streaming with impl='warp': drop_mjx_stream is not wired for Warp")
    if stream:  # cfg.stream_factor x batch drops through batch refilled environments
        n = cfg.batch * cfg.stream_factor
        carry = "full" if stream == "full" else "slim"
        call = lambda c, q, p: drops.drop_mjx_stream(scene, c, q, p, slots=cfg.batch, carry=carry)  # noqa: E731
        compiled = lambda: _n_compiled_fn(scene._stream if carry == "slim" else scene._stream_full)  # noqa: E731
    else:
        n = cfg.batch
        call = lambda c, q, p: drops.drop_mjx(scene, c, q, p)  # noqa: E731
        compiled = lambda: _n_compiled(scene)  # noqa: E731
    cid1, q1, p1 = (x[:n] for x in ref_cache["warmup"])  # compile call: same classes, other poses
    cid2, q2, p2 = (x[:n] for x in ref_cache["requests"])
    t = time.perf_counter()
    call(cid1, q1, p1)
    t_first = time.perf_counter() - t
    n_first = compiled()  # programs the first call needed (warp: one per class group)
    runs = []
    for _ in range(max(1, cfg.repeats)):
        t = time.perf_counter()
        r = call(cid2, q2, p2)
        runs.append(time.perf_counter() - t)
    t_run = min(runs)
    row.update(
        batch=n, slots=cfg.batch, compile_s=max(0.0, t_first - t_run), run_s=t_run, sim_time_s=float(r.sim_time),
        env_s_per_drop=float(r.sim_time) * (cfg.batch if stream else n) / n,  # simulated env-seconds per drop
        rate=n / t_run, settled_rate=float(r.settled.sum()) / t_run,
        recompiled=compiled() != n_first,
    )
    # native, same settings, all cores
    nn = min(cfg.native_drops, n)
    if nn > 0:
        t = time.perf_counter()
        rn = drops.drop_native(scene, cid2[:nn], q2[:nn], p2[:nn], nthread=cfg.nthread or None)
        tn = time.perf_counter() - t
        row.update(native_drops=nn, native_run_s=tn, native_rate=nn / tn, native_settled=float(rn.settled.mean()),
                   speedup=row["rate"] / (nn / tn))
    row["quality"] = quality(r, ref_cache["ref"], p2[:, :2], cfg.drift_limit)
    if nn > 0:
        row["native_quality"] = quality(rn, ref_cache["ref"].take(np.arange(min(nn, len(ref_cache["ref"])))), p2[:, :2], cfg.drift_limit)
    return row


def _batch_label(r: dict) -> str:
    slots = r.get("slots", r["batch"])
    return f"{r['batch']}" if slots == r["batch"] else f"{r['batch']} ({slots} slots)"


def fmt_table(rows: list[dict], hw: dict) -> str:
    lines = [
        f"Hardware: {hw['device']} ({hw['n_devices']} device(s)), CPU {hw['cpu']} x{hw['cpu_cores']} cores; "
        f"jax {hw['jax']}, mujoco {hw['mujoco']}; {hw['date']}",
        "",
        "| lever | batch | drops/s | settled/s | native/s | x native | compile s | sim s | settled | pen p99 mm | "
        "height W1 mm | same face | pass | prediction |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['lever']} | | | | | | | | | | | | ERROR: {r['error'][:120]} | {r['prediction']} |")
            continue
        if "layout" in r:
            lines.append(
                f"| {r['lever']} | {r['drops']} drops x {r['steps']} steps | {r['drop_steps_per_s']:.3g} drop-steps/s | | | | "
                f"{r['compile_s']:.1f} | | | | | | {'ok' if r['finite'] else 'NaN'} | {r['prediction']} |"
            )
            continue
        q = r["quality"]
        lines.append(
            f"| {r['lever']} | {_batch_label(r)} | {r['rate']:.4g} | {r['settled_rate']:.4g} | {r.get('native_rate', float('nan')):.4g} | "
            f"{r.get('speedup', float('nan')):.2f} | {r['compile_s']:.1f} | {r['sim_time_s']:.2f} | {q['settled']:.3f} | "
            f"{q['pen_p99_mm']:.2f} | {q['height_w1_mm']:.2f} | {q['same_face']:.2f} | {'yes' if q['pass'] else 'NO'}"
            f"{' (recompiled!)' if r['recompiled'] else ''} | {r['prediction']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> dict:
    """``python -m experiments.bench_drops key=value ...`` (``argv``: a list raises instead of exiting). The harness
    sets XLA_FLAGS (``xla_flags``) and the compile cache (``compile_cache``) before JAX starts."""
    return harness.main("bench_drops", run, argv, resumable=True)


def run(cfg) -> dict:
    from tqdm import tqdm

    from sim import drops, objects
    from sim.backends.warp import leave_gpu_memory_for_warp

    levers = list(LEVERS) if list(cfg.levers) == ["all"] else list(cfg.levers)
    if any("warp" in lv for lv in levers) or cfg.drop.impl == "warp":
        leave_gpu_memory_for_warp()  # before JAX's first device use
    from sim.io import ShardedOutput, atomic_write_bytes, atomic_write_json, progress

    for lv in levers:
        if not lv.startswith("batch"):
            lever(lv)  # raises ValueError naming unknown levers
    sweep = [int(b) for b in cfg.batch_sweep]
    oset = objects.load_object_set(cfg.objects, cfg.objects_dir, cfg.cache_dir)
    classes = [oset.by_id(int(i)) for i in cfg.classes] if cfg.classes else list(oset)
    ids = [c.class_id for c in classes]
    base = cfg.drop  # a drops.DropConfig (configs/bench_drops.py types the group with it)
    hw = hardware()
    meta = {k: v for k, v in cfg.to_dict().items()
            if k not in ("levers", "batch_sweep", "out", "repeats", "layout_drops", "layout_steps", "compile_cache", "nthread")}
    meta["device"] = hw["device"]
    out = ShardedOutput(cfg.out, meta, path_keys=("objects_dir", "cache_dir"))
    print(f"bench_drops on {hw['device']} ({hw['cpu_cores']} CPU cores): {len(classes)} classes of {cfg.objects}, "
          f"batch {cfg.batch}, levers {levers}, sweep {sweep}", flush=True)

    # shared: request set for timing/quality, and the high-accuracy native reference on its first rows
    base_scene = drops.make_drop_scene(classes, base, mjx_backend=False)
    n_stream = cfg.batch * cfg.stream_factor if any("_stream" in lever(lv)[0] for lv in levers if not lv.startswith("batch")) else 0
    n_max = max([cfg.batch, n_stream] + sweep)
    req2 = requests(base_scene, n_max, cfg.seed + 1, cfg.clearance, ids)  # row i is the same for every batch size
    # compile call: the same classes (impl="warp" compiles one program per class group size), other poses
    req1 = requests(base_scene, n_max, cfg.seed, cfg.clearance, ids, cid=req2[0])
    nq = min(cfg.quality_drops, cfg.batch)
    ref_d = dataclasses.asdict(base)
    ref_d.update(cfg.reference.to_dict())
    ref_scene = drops.make_drop_scene(classes, from_mapping(drops.DropConfig, ref_d, prefix="reference."), mjx_backend=False)
    t = time.perf_counter()
    ref = drops.drop_native(ref_scene, req2[0][:nq], req2[1][:nq], req2[2][:nq], nthread=cfg.nthread or None)
    print(f"reference: {nq} native drops ({cfg.reference.to_dict()}) in {time.perf_counter() - t:.1f}s, "
          f"settled {ref.settled.mean():.3f}", flush=True)
    ref_cache = {"scene": base_scene, "warmup": req1, "requests": req2, "ref": ref}

    todo = [lv for lv in levers] + [f"batch{b}" for b in sweep]
    for name in progress(todo, desc="levers"):
        if name in out.done:
            continue
        if name.startswith("batch"):
            b = int(name[5:])
            run_cfg = cfg.replace(batch=b)
            run_ref = dict(ref_cache, ref=ref.take(np.arange(min(nq, b))))
            LEVERS.setdefault(name, ({}, "batch sweep: rate flat once the device is full"))
        else:
            run_cfg, run_ref = cfg, ref_cache
        try:
            row = run_lever(name, run_cfg, classes, base, ids, run_ref)
        except Exception as e:  # a lever that does not run (unsupported option, OOM) is a result too
            row = {"lever": name, "prediction": lever(name)[1], "error": f"{type(e).__name__}: {e}"[:500]}
        row["hardware"] = hw
        atomic_write_json(lever_file(cfg.out, name), row)
        out.add(name, {k: row[k] for k in ("rate", "compile_s", "error") if k in row})
        tqdm.write(json.dumps({k: v for k, v in row.items() if k not in ("hardware", "overrides")}, default=float))
    rows = [json.loads(lever_file(cfg.out, n).read_text()) for n in out.items]
    table = fmt_table(rows, hw)
    print(table)
    atomic_write_bytes(pathlib.Path(cfg.out) / "table.md", (table + "\n").encode())
    summary = {"hardware": hw, "config": cfg.to_dict(), "rows": rows}
    atomic_write_json(pathlib.Path(cfg.out) / "summary.json", summary)
    return summary


if __name__ == "__main__":
    main()
