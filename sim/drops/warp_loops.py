"""MuJoCo Warp drop loops (``DropConfig.impl="warp"``): one Warp model and one batch per class, each running the
chunked settle loop of :mod:`sim.drops.mjx_loops` on Warp's Data (only per-world leaves are frozen)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from sim.backends.mjx_jax import select_rows
from sim.backends.warp import check_buffer_overflows, make_warp_data, put_warp_model, require_warp, warp_memory_errors
from sim.drops.common import _result
from sim.drops.config import DropResult
from sim.drops.model import DropScene
from sim.drops.mjx_loops import settle_loop


def warp_model(model: mujoco.MjModel):
    """MJX model of one class with impl="warp". Solver-limit overflow prints are off (iterations /
    ls_iterations are meant to be small and hit their limit every step); buffer overflows still print."""
    require_warp("DropConfig.impl='warp'")
    return put_warp_model(model)


def _warp_bucket(n: int) -> int:
    """Batch size a class group of n drops is padded to: next power of two up to 16, then the next multiple
    of 1/8 of the power of two below n (< 12.5 % padding; class groups of a mixed batch differ by a few %
    and mostly share a bucket, so a new class split rarely recompiles)."""
    if n < 1:
        raise ValueError(f"class group size must be >= 1, got {n}")
    if n <= 16:
        return 1 << (n - 1).bit_length()
    step = 1 << (n.bit_length() - 4)
    return -(-n // step) * step


def _warp_fn(scene: DropScene, c: int, bp: int):
    """(jitted settle loop, batched Data template) of class row ``c`` at batch size ``bp``, cached on the scene."""
    key = (int(c), int(bp))
    if key not in scene._warp_fns:
        scene._warp_fns[key] = _build_warp_fn(scene, *key)
    return scene._warp_fns[key]


def _build_warp_fn(scene: DropScene, c: int, bp: int):
    require_warp("DropConfig.impl='warp'")
    cfg = scene.config
    chunk, wc = cfg.chunk_steps, cfg.warp_contacts
    d_b, batched = make_warp_data(scene.native_models[c], bp, wc, cfg.efc_rows_per_contact)  # only per-world leaves
    # are batched, and only those may be frozen

    def chunk_env(mx, d):  # one environment (under vmap): chunk steps, per-step speeds for settle_test="speed"
        def one_step(d, _):
            d = mjx.step(mx, d)
            if cfg.settle_test == "displacement":
                return d, None
            return d, (jnp.linalg.norm(d.qvel[:3]), jnp.linalg.norm(d.qvel[3:6]))

        return jax.lax.scan(one_step, d, None, length=chunk)

    vchunk = jax.vmap(chunk_env, in_axes=(None, 0))

    def run(mx, d, qpos, real):
        # qpos (Bp, 7) = (pos, quat wxyz); real (Bp,) bool: False on padding rows (not counted by stop_fraction)
        d = d.replace(qpos=qpos.astype(d.qpos.dtype))

        def advance(d):  # speeds: (Bp, chunk) each -> max over the chunk
            d_new, speeds = vchunk(mx, d)
            return d_new, None if speeds is None else (speeds[0].max(1), speeds[1].max(1))

        def freeze(settled, new, old):  # per-world leaves only; the shared contact buffer is the new one
            return select_rows(~settled, new, old, batched)

        return settle_loop(cfg, d, advance, freeze, real, extra=lambda d: d._impl.overflow)  # + Warp's overflow bits

    return jax.jit(run), d_b


def drop_warp(scene: DropScene, cidx: np.ndarray, quat: np.ndarray, pos: np.ndarray, pad_to: int | None) -> DropResult:
    """impl="warp": settle checked drops (cidx (B,) rows, quat (B,4), pos (B,3)) one class group at a time.

    Each group is padded (copies of its first drop) to ``pad_to`` or :func:`_warp_bucket`; ``stop_fraction``
    applies per group; ``sim_time`` is the longest group's simulated time."""
    if not scene.warp_models:
        raise ValueError("this drop scene has no Warp models (built with mjx_backend=False or impl='jax')")
    b = len(cidx)
    qpos = np.concatenate([pos, quat], axis=1)  # (B, 7)
    out_q = np.full((b, 7), np.nan)
    settled, finite = np.zeros(b, bool), np.zeros(b, bool)
    t_settle, lin, ang = np.full(b, np.nan), np.zeros(b), np.zeros(b)
    sim_time = 0.0
    for c in np.unique(cidx):
        rows = np.flatnonzero(cidx == c)  # (n,) original order
        n = rows.size
        bp = pad_to if pad_to is not None else _warp_bucket(n)
        take = np.concatenate([rows, np.repeat(rows[:1], bp - n)])  # (bp,)
        fn, d = _warp_fn(scene, c, bp)
        real = np.arange(bp) < n
        with warp_memory_errors(f"{bp} drops of class row {c}"):
            res = jax.block_until_ready(fn(scene.warp_models[c], d, jnp.asarray(qpos[take], jnp.float32), jnp.asarray(real)))
        q, st, ts, ln, an, fin, t, ov = (np.asarray(x) for x in res)
        check_buffer_overflows(ov[:n], f"drops of class row {c}",
                               f"DropConfig.warp_contacts (now {scene.config.warp_contacts} per drop)")
        out_q[rows] = q[:n]
        settled[rows], t_settle[rows], lin[rows], ang[rows], finite[rows] = st[:n], ts[:n], ln[:n], an[:n], fin[:n]
        sim_time = max(sim_time, float(t))
    return _result(scene, cidx, out_q, settled, t_settle, lin, ang, finite, np.float32(sim_time))
