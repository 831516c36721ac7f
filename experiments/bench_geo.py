"""Benchmark mf.geometry / mf.metrics / mf.icp kernels (jitted, batched).

    python -m experiments.bench_geo                      # CPU, tiny (defaults)
    python -m experiments.bench_geo icp_batch=[1,16,64,256] icp_points=2048 adds_batch=[64,256] \
        adds_points=2048 rot_batch=1000000 depth_hw=[480,640] repeats=5 out=out/bench_geo_h100

For each workload it times the first call (compile + run) and the best of ``repeats`` further calls,
and checks the result (ICP: recovered pose error against the known transform; rotations: round-trip
error). Prints a table and writes ``<out>/summary.json`` and ``<out>/table.md``.
"""

from __future__ import annotations

import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import harness
from mf import geometry as geo
from mf import icp as icp_mod
from mf import metrics
from sim.io import atomic_write_bytes, atomic_write_json


def _time(fn, repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, first, best


def _object_clouds(rng, B, N):
    """B random asymmetric clouds (anisotropic Gaussian blobs, object frame, ~5 cm) and known poses."""
    scale = np.array([0.06, 0.035, 0.02])
    model = rng.normal(size=(B, N, 3)) * scale
    rv = rng.normal(size=(B, 3))
    rv *= np.deg2rad(5.0) / np.linalg.norm(rv, axis=1, keepdims=True)
    t = rng.normal(size=(B, 3))
    t *= 0.02 / np.linalg.norm(t, axis=1, keepdims=True)
    base = np.tile(np.eye(4), (B, 1, 1))
    base[:, :3, 3] = (0.0, 0.0, 0.7)
    delta = np.asarray(geo.se3_from_rot_trans(geo.axis_angle_to_mat(jnp.asarray(rv, jnp.float32)), jnp.asarray(t, jnp.float32)))
    T_true = base @ delta
    scene = np.einsum("bij,bnj->bni", T_true[:, :3, :3], model) + T_true[:, None, :3, 3]
    return model.astype(np.float32), scene.astype(np.float32), base.astype(np.float32), T_true


def main(argv=None) -> dict:
    """``python -m experiments.bench_geo key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("bench_geo", run, argv)


def run(cfg) -> dict:
    rng = np.random.default_rng(cfg.seed)
    out = pathlib.Path(cfg.out)
    rows = []
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"

    for B in cfg.icp_batch:
        N = cfg.icp_points
        model, scene, T0, T_true = _object_clouds(rng, B, N)
        mask = np.ones((B, N), bool)
        args = [jnp.asarray(x) for x in (T0, model, mask, scene, mask)]
        (T, info), first, best = _time(
            lambda: icp_mod.icp_batched(*args, max_iters=cfg.icp_iters, tol=0.0), cfg.repeats
        )
        terr = np.linalg.norm(np.asarray(T)[:, :3, 3] - T_true[:, :3, 3], axis=1)
        rows.append(dict(workload="icp_batched", batch=B, points=N, iters=cfg.icp_iters, first_s=first, best_s=best,
                         per_object_iter_us=best / (B * cfg.icp_iters) * 1e6, max_trans_err_mm=float(terr.max() * 1e3)))

    for B in cfg.adds_batch:
        N = cfg.adds_points
        model, _, T0, T_true = _object_clouds(rng, B, N)
        f = jax.jit(metrics.add_s)
        a = (jnp.asarray(T0), jnp.asarray(T_true, jnp.float32), jnp.asarray(model))
        e, first, best = _time(lambda: f(*a), cfg.repeats)
        rows.append(dict(workload="add_s", batch=B, points=N, first_s=first, best_s=best,
                         per_object_us=best / B * 1e6, mean_adds_mm=float(np.mean(e) * 1e3)))

    q = geo.random_quat(jax.random.PRNGKey(cfg.seed), (cfg.rot_batch,))
    R = jax.jit(geo.quat_to_mat)(q)
    for name, fn, arg in (("quat_to_mat", geo.quat_to_mat, q), ("mat_to_quat", geo.mat_to_quat, R),
                          ("mat_to_euler", geo.mat_to_euler, R)):
        f = jax.jit(fn)
        res, first, best = _time(lambda: f(arg), cfg.repeats)
        if name == "mat_to_quat":
            err = float(jnp.max(jnp.abs(jnp.abs(jnp.sum(res * q, -1)) - 1)))
        elif name == "mat_to_euler":
            err = float(jnp.max(jnp.abs(geo.euler_to_mat(res) - R)))
        else:
            err = float(jnp.max(jnp.abs(jnp.swapaxes(res, -1, -2) @ res - jnp.eye(3))))
        rows.append(dict(workload=name, batch=cfg.rot_batch, first_s=first, best_s=best,
                         per_item_ns=best / cfg.rot_batch * 1e9, max_err=err))

    H, W = cfg.depth_hw
    K = jnp.asarray([[0.8 * W, 0, (W - 1) / 2], [0, 0.8 * W, (H - 1) / 2], [0, 0, 1.0]], jnp.float32)
    depth = jnp.asarray(rng.uniform(0.5, 1.5, size=(H, W)), jnp.float32)
    f = jax.jit(lambda d: geo.organized_normals(geo.depth_to_points(d, K)))
    _, first, best = _time(lambda: f(depth), cfg.repeats)
    rows.append(dict(workload="depth_to_points+normals", batch=1, points=H * W, first_s=first, best_s=best))

    keys = ["workload", "batch", "points", "first_s", "best_s"]
    table = harness.table(rows, keys, extra=True)
    print(f"device: {device}  jax {jax.__version__}  host {platform.node()}")
    print(table)
    atomic_write_bytes(out / "table.md", (f"device: {device}\n\n" + table + "\n").encode())
    summary = {"device": device, "jax": jax.__version__, "hardware": harness.hardware(), "config": cfg.to_dict(), "rows": rows}
    atomic_write_json(out / "summary.json", summary)
    print(f"wrote {out / 'summary.json'} and {out / 'table.md'}")
    return summary


if __name__ == "__main__":
    main()
