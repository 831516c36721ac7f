"""Benchmark the MoreFusion core: ``python -m experiments.bench_mfcore key=value ...`` (configs/bench_mfcore.yaml).

Workloads (all after compilation; median / min of ``repeats`` timed calls, each ``block_until_ready``):

* ``fuse``: ``mf.fusion.fuse_frame`` of one ``width x height`` depth + label frame into ``n_objects`` object
  grids (dim^3) + the background grid, for each of ``fuse_variants``: ``raymarch`` (rays of a ``ray_window``^2
  lattice over each grid's image footprint), ``raymarch_full`` (every pixel's ray through every grid),
  ``projective`` (voxel centres projected into the depth image). The frame is a synthetic tabletop seen
  from 1 m: a table plane and one box-shaped object per grid (each covering a patch of the image).
* ``extract``: ``mf.fusion.target_grids`` for all objects (vmapped).
* ``render``: ``mf.fusion.render_slot_labels`` (instance tracking masks at ``render_stride``).
* ``icc``: ``mf.icc.refine`` of ``n_objects`` objects x ``icc_iters`` iterations with ``n_points`` solid points
  each (real object point sets of ``objects``; early stopping off so every run does exactly icc_iters), and
  ``refine_batch`` over ``icc_batch`` scenes (per-scene time reported). The 1-scene row also gives
  ``ops_per_iter``: kernel-like HLO instructions of the compiled while-loop body per ICC iteration (see
  :func:`loop_ops`); with such tiny work a GPU's time follows it.

Targets of the issue, on one H100: ICC 10 objects x 30 iterations < 30 ms; fusing one 640 x 480 frame into
10 object grids < 5 ms. Prints a table and writes ``out``/bench_mfcore.json (+ table.md).
"""

from __future__ import annotations

import pathlib
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import harness
from mf import fusion, icc
from sim import io as sio


def _timeit(fn, repeats: int) -> dict:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())  # compile + first run
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return {"first_call_s": first, "median_ms": 1e3 * float(np.median(ts)), "min_ms": 1e3 * float(np.min(ts))}


def synthetic_frame(n_objects: int, width: int, height: int, dim: int):
    """Tabletop from 1 m, camera looking down (+z into the table). Objects: boxes of 8 cm height on a grid in the
    image. Returns depth (H, W), slot_label (H, W), K, T_world_cam, object centres (n, 3), pitches (n,)."""
    f = 0.5 * width / np.tan(np.radians(30))  # 60 deg horizontal fov
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)  # camera frame = world frame; the table is the plane z = 1
    depth = np.full((height, width), 1.0, np.float32)
    lab = np.full((height, width), fusion.BACKGROUND, np.int32)
    cols = int(np.ceil(np.sqrt(n_objects)))
    rows = int(np.ceil(n_objects / cols))
    v, u = np.mgrid[0:height, 0:width]
    centers, pitches = [], []
    for k in range(n_objects):
        r, c = divmod(k, cols)
        uc = (c + 0.5) * width / cols
        vc = (r + 0.5) * height / rows
        half = 0.3 * min(width / cols, height / rows)
        m = (np.abs(u - uc) < half) & (np.abs(v - vc) < half)
        depth[m] = 0.92
        lab[m] = k
        x = (uc - K[0, 2]) / f * 0.96
        y = (vc - K[1, 2]) / f * 0.96
        size = 2 * half / f * 0.92
        centers.append([x, y, 0.96])
        pitches.append(float(np.sqrt(2 * size**2 + 0.08**2)) * 1.2 / dim)
    depth[0, :4] = np.nan  # some missing depth
    return depth, lab, K, T, np.array(centers, np.float32), np.array(pitches, np.float32)


def bench_fusion(cfg) -> list[dict]:
    rows = []
    depth, lab, K, T, centers, pitches = synthetic_frame(cfg.n_objects, cfg.width, cfg.height, cfg.dim)
    variants = {"raymarch": ("raymarch", cfg.ray_window), "raymarch_full": ("raymarch", 0),
                "projective": ("projective", 0)}
    bad = [v for v in cfg.fuse_variants if v not in variants]
    if bad:
        raise ValueError(f"fuse_variants: unknown {bad}; valid: {sorted(variants)}")
    for mode in cfg.fuse_variants:
        free_space, window = variants[mode]
        p = fusion.FusionParams(dim=cfg.dim, max_objects=cfg.max_objects, bg_dim=cfg.bg_dim, free_space=free_space,
                                ray_samples=cfg.ray_samples, ray_stride=cfg.ray_stride, ray_window=window,
                                render_stride=cfg.render_stride)
        st = fusion.init_state(p, [-0.6, -0.5, 0.5], 1.2 / cfg.bg_dim)
        for k in range(cfg.n_objects):
            st = fusion.add_object(p, st, k, 1, centers[k], pitches[k])
        d, lb, Kj, Tj = (jnp.asarray(x) for x in (depth, lab, K, T))
        st = jax.device_put(st)
        r = _timeit(lambda: fusion.fuse_frame(p, st, d, lb, Kj, Tj), cfg.repeats)
        rows.append({"workload": "fuse", "variant": mode, "objects": cfg.n_objects, "dim": cfg.dim,
                     "image": f"{cfg.width}x{cfg.height}", **r})
        st2 = fusion.fuse_frame(p, st, d, lb, Kj, Tj)
        # sanity: every object grid got hits and free space
        g = np.asarray(st2.grids[: cfg.n_objects])
        rows[-1]["check_all_grids_hit"] = bool(np.all((g > 0).reshape(cfg.n_objects, -1).any(1)))
        rows[-1]["check_all_grids_free"] = bool(np.all((g < 0).reshape(cfg.n_objects, -1).any(1)))
        if mode == cfg.fuse_variants[0]:
            ext = jax.jit(lambda s: jax.vmap(lambda k: fusion.target_grids(p, s, k).no_entry)(
                jnp.arange(cfg.n_objects)))
            rows.append({"workload": "extract", "variant": "all objects", "objects": cfg.n_objects, "dim": cfg.dim,
                         "image": "-", **_timeit(lambda: ext(st2), cfg.repeats)})
            rows.append({"workload": "render", "variant": f"stride {cfg.render_stride}", "objects": cfg.n_objects,
                         "dim": cfg.dim, "image": f"{cfg.width}x{cfg.height}",
                         **_timeit(lambda: fusion.render_slot_labels(p, st2, Kj, Tj, cfg.height, cfg.width),
                                   cfg.repeats)})
    return rows


def icc_problem(cfg, seed: int = 0):
    """n_objects real object point sets on a grid with random overlaps; observed grids from the true poses."""
    from sim import objects

    oset = objects.load_object_set(cfg.objects, cfg.objects_dir)
    rng = np.random.default_rng(seed)
    D, n = cfg.dim, cfg.n_objects
    pts, sdf, msk, origins, pitches, T_true, T_init = [], [], [], [], [], [], []
    cols = int(np.ceil(np.sqrt(n)))
    for k in range(n):
        oc = oset.classes[k % len(oset)]
        p, s, m = icc.object_points_sdf(oc.solid_points, oc.surface_points, cfg.n_points, seed=k)
        pitch = oc.bbox_diagonal / D
        r, c = divmod(k, cols)
        center = np.array([0.15 * c, 0.15 * r, 0.1])
        T = np.eye(4, dtype=np.float32)
        T[:3, 3] = center
        T0 = T.copy()
        T0[:3, 3] += rng.normal(0, 0.01, 3)
        pts.append(p), sdf.append(s), msk.append(m), pitches.append(pitch), T_true.append(T), T_init.append(T0)
        origins.append(center - pitch * (D - 1) / 2)
    from mf import voxel

    target, no_entry = [], []
    for k in range(n):
        pw = pts[k][msk[k]] + T_true[k][:3, 3]
        _, cnt = voxel.average_voxelize(jnp.asarray(pw), jnp.ones((len(pw), 1)), jnp.asarray(origins[k], jnp.float32),
                                        pitches[k], D)
        occ = np.asarray(cnt) > 0
        target.append(occ.astype(np.float32))
        ne = np.zeros((D,) * 3, np.float32)
        ne[:, :, :2] = 1.0  # a table below
        no_entry.append(ne * (1 - occ))
    prob = icc.make_problem(np.stack(pts), np.stack(sdf), np.stack(msk), np.stack(target), np.stack(no_entry),
                            np.stack(origins), np.array(pitches))
    return prob, np.stack(T_init)


_HLO_FREE = {"parameter", "get-tuple-element", "tuple", "bitcast", "constant"}


def loop_ops(hlo_text: str) -> dict:
    """Kernel-like instructions (fusions, scatters, dots, copies, ...; not parameters, tuples, bitcasts, constants)
    of an optimized HLO module's entry and of its while-loop bodies (nested calls counted inside), from
    ``jax.jit(f).lower(...).compile().as_text()``. On a GPU, with tiny work, time follows the loop body's count."""
    comps, cur = {}, None
    for line in hlo_text.splitlines():
        m = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m:
            cur = comps.setdefault(m.group(2), [])
            comps["ENTRY"] = m.group(2) if m.group(1) else comps.get("ENTRY")
        elif line.startswith("}"):
            cur = None
        elif cur is not None:
            mm = re.match(r"\s*(?:ROOT )?%?[\w.\-]+ = .*?\s([a-z][a-z0-9\-]*)\((.*)$", line)
            if mm:
                cur.append((mm.group(1), mm.group(2)))
    bodies = []

    def count(name):
        n = 0
        for op, rest in comps.get(name, []):
            if op == "while":
                bodies.append(count(re.search(r"body=%?([\w.\-]+)", rest).group(1)))
            elif op == "call":
                n += count(re.search(r"to_apply=%?([\w.\-]+)", rest).group(1))
            elif op not in _HLO_FREE:
                n += 1
        return n

    entry = count(comps["ENTRY"])
    return {"entry_ops": entry, "loop_body_ops": bodies}


def bench_icc(cfg) -> list[dict]:
    prob, T0 = icc_problem(cfg)
    p = icc.ICCParams(dim=cfg.dim, n_iters=cfg.icc_iters, patience=0)
    rows = []
    r = _timeit(lambda: icc.refine(p, prob, T0), cfg.repeats)
    res = icc.refine(p, prob, T0)
    ops = loop_ops(icc._refine_jit.lower(p, prob, jnp.asarray(T0, jnp.float32)).compile().as_text())
    per_trip = min(getattr(p, "unroll", 1), max(p.n_iters, 1))  # iterations per while-loop trip
    rows.append({"workload": "icc", "variant": "1 scene", "objects": cfg.n_objects, "dim": cfg.dim,
                 "image": "-", "iters": int(res.n_iters), "points": cfg.n_points, **r,
                 "loss_init": float(res.loss_init), "loss_final": float(res.loss_final),
                 "ops_per_iter": round(sum(ops["loop_body_ops"]) / per_trip, 1), "iters_per_loop_trip": per_trip})
    for b in cfg.icc_batch:
        if b <= 1:
            continue
        probs = jax.tree_util.tree_map(lambda x: jnp.stack([x] * b), prob)
        Ts = jnp.stack([jnp.asarray(T0)] * b)
        r = _timeit(lambda: icc.refine_batch(p, probs, Ts), cfg.repeats)
        r["per_scene_ms"] = r["median_ms"] / b
        rows.append({"workload": "icc", "variant": f"vmap {b} scenes", "objects": cfg.n_objects, "dim": cfg.dim,
                     "image": "-", "iters": cfg.icc_iters, "points": cfg.n_points, **r})
    return rows


def format_rows(rows: list[dict]) -> str:
    cols = ["workload", "variant", "objects", "dim", "image", "median_ms", "min_ms", "first_call_s"]
    return harness.table(rows, cols, extra=True)


def main(argv=None) -> dict:
    """``python -m experiments.bench_mfcore key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("bench_mfcore", run, argv)


def run(cfg) -> dict:
    if cfg.n_objects > cfg.max_objects:
        raise ValueError(f"n_objects={cfg.n_objects} > max_objects={cfg.max_objects}")
    hw = harness.hardware()
    rows = []
    if "fuse" in cfg.workloads:
        rows += bench_fusion(cfg)
    if "icc" in cfg.workloads:
        rows += bench_icc(cfg)
    table = format_rows(rows)
    head = f"hardware: {hw}"
    print(head)
    print(table)
    out = pathlib.Path(cfg.out)
    result = {"hardware": hw, "config": cfg.to_dict(), "rows": rows}
    sio.atomic_write_json(out / "bench_mfcore.json", result)
    sio.atomic_write_bytes(out / "table.md", (head + "\n\n" + table + "\n").encode())
    print(f"wrote {out / 'bench_mfcore.json'} and {out / 'table.md'}")
    return result


if __name__ == "__main__":
    main()
