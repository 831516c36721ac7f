"""MJX-JAX drop loops: the chunked settle loop (batch) and the streaming loop, each fused into one jit.

``drop_mjx`` runs a batch through :func:`settle_loop` (``lax.while_loop`` over ``lax.scan`` chunks; settled drops
frozen); :func:`drop_mjx_stream` streams N drops through S environments, refilling a finished environment with the
next queued drop on the device. The per-class model is gathered from the scene's tables and vmapped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from sim.backends.mjx_jax import local_devices, select_rows
from sim.drops.common import _check_inputs, _result
from sim.drops.config import DropConfig, DropResult, chunk_motion
from sim.drops.model import DropScene, mjx_batched_model


def _mjx_setup(scene: DropScene):
    """What both MJX drop loops need: (config, Data template, model gather, chunks per drop, steps per chunk,
    chunk time s, step vmapped over environments with a batched model)."""
    cfg = scene.config
    gather, in_axes = mjx_batched_model(scene)
    vstep = jax.vmap(mjx.step, in_axes=(in_axes, 0))
    return cfg, scene.mjx_template, gather, cfg.n_chunks, cfg.chunk_steps, cfg.chunk_steps * cfg.timestep, vstep


def settle_loop(cfg: DropConfig, d, advance, freeze, real=None, extra=None):
    """Chunked settle loop of a batch of B drops (inside jit), shared by the MJX-JAX and the Warp paths.

    d: batched MJX Data (qpos (B, 7)). advance(d) -> (d after one chunk, None or (lin, ang) (B,) max speeds over
    the chunk for settle_test="speed"). freeze(settled (B,), new, old) -> Data keeping old on settled rows.
    real (B,) bool: rows counted by ``stop_fraction`` (None: all). Stops after ``n_chunks`` chunks or once the
    fraction of settled or non-finite real drops reaches ``stop_fraction``. Returns (qpos (B, 7), settled (B,),
    settle time (B,) s (NaN if never), lin (B,) m/s, ang (B,) rad/s of the last simulated chunk, finite (B,),
    simulated time s), plus ``extra(final Data)`` when given."""
    b = d.qpos.shape[0]
    chunk_time = cfg.chunk_steps * cfg.timestep
    real = jnp.ones((b,), bool) if real is None else real
    n_real = jnp.maximum(jnp.sum(real.astype(jnp.float32)), 1.0)

    def body(carry):
        d, settled, t_settle, k, lin_prev, ang_prev = carry
        d_new, speeds = advance(d)
        lin, ang = chunk_motion(d.qpos, d_new.qpos, chunk_time, jnp) if speeds is None else speeds
        finite = jnp.all(jnp.isfinite(d_new.qpos), axis=1) & jnp.all(jnp.isfinite(d_new.qvel), axis=1)
        now = (lin < cfg.lin_tol) & (ang < cfg.ang_tol) & finite
        d = freeze(settled, d_new, d)  # settled drops are frozen: keep their state and last-chunk speeds
        lin, ang = jnp.where(settled, lin_prev, lin), jnp.where(settled, ang_prev, ang)
        t_now = (k + 1).astype(jnp.float32) * chunk_time
        t_settle = jnp.where(now & ~settled, t_now, t_settle)
        return d, settled | now, t_settle, k + 1, lin, ang

    def cond(carry):
        d, settled, _, k, _, _ = carry
        done = (settled | ~jnp.all(jnp.isfinite(d.qpos), axis=1)) & real
        return (k < cfg.n_chunks) & (jnp.sum(done.astype(jnp.float32)) / n_real < cfg.stop_fraction)

    z = jnp.zeros((b,), jnp.float32)
    init = (d, jnp.zeros((b,), bool), jnp.full((b,), jnp.nan, jnp.float32), jnp.int32(0), z, z)
    d, settled, t_settle, k, lin, ang = jax.lax.while_loop(cond, body, init)
    finite = jnp.all(jnp.isfinite(d.qpos), axis=1) & jnp.all(jnp.isfinite(d.qvel), axis=1)
    out = (d.qpos, settled, t_settle, lin, ang, finite, k.astype(jnp.float32) * chunk_time)
    return out if extra is None else out + (extra(d),)


def build_mjx_fn(scene: DropScene):
    cfg, template, gather, _, chunk, _, vstep = _mjx_setup(scene)

    def run(tables, cidx, quat, pos):
        # cidx (B,) int32 rows; quat (B,4); pos (B,3)
        b = cidx.shape[0]
        mb = gather(tables, cidx)
        d0 = mjx.make_data(template, impl=cfg.impl)
        d = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), d0)
        d = d.replace(qpos=jnp.concatenate([pos, quat], axis=1).astype(d0.qpos.dtype))

        def one_step(d, _):
            d = vstep(mb, d)
            if cfg.settle_test == "displacement":
                return d, None
            return d, (jnp.linalg.norm(d.qvel[:, :3], axis=1), jnp.linalg.norm(d.qvel[:, 3:6], axis=1))

        def advance(d):  # one chunk; speeds (B,) each, max over the chunk (settle_test="speed"), else None
            d_new, speeds = jax.lax.scan(one_step, d, None, length=chunk)
            return d_new, None if speeds is None else (speeds[0].max(0), speeds[1].max(0))

        return settle_loop(cfg, d, advance, lambda settled, new, old: select_rows(~settled, new, old))

    return jax.jit(run)


def drop_mjx(scene: DropScene, class_ids, quat, pos, pad_to: int | None = None, devices: int = 1) -> DropResult:
    """Settle B drops with MJX (see :func:`drop` for arguments). ``pad_to``: pad the batch to this size
    with copies of the first drop (results stripped) so varying batch sizes share one compile.
    impl="warp" (:func:`sim.drops.warp_loops.drop_warp`): one batch per class; ``pad_to`` pads every class group to that size.
    ``devices`` (MJX-JAX): split the batch over the first that many local devices (0: all), a NamedSharding on the
    drop axis (the batch padded as by ``pad_to`` to a multiple of them; the class tables replicated), so XLA runs a
    slice per device in the same settle loop; Warp runs on one device."""
    cidx, quat, pos = _check_inputs(scene, class_ids, quat, pos)
    b = len(cidx)
    if pad_to is not None and pad_to < b:
        raise ValueError(f"pad_to={pad_to} is smaller than the batch ({b})")
    if scene.config.impl == "warp":
        from sim.drops.warp_loops import drop_warp

        return drop_warp(scene, cidx, quat, pos, pad_to)
    devs = local_devices(devices)
    size = -(-(pad_to or b) // len(devs)) * len(devs)
    if size > b:
        extra = size - b
        cidx = np.concatenate([cidx, np.repeat(cidx[:1], extra)])
        quat = np.concatenate([quat, np.repeat(quat[:1], extra, axis=0)])
        pos = np.concatenate([pos, np.repeat(pos[:1], extra, axis=0)])
    tables, args = scene.mjx_tables, (jnp.asarray(cidx), jnp.asarray(quat, jnp.float32), jnp.asarray(pos, jnp.float32))
    if len(devs) > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.asarray(devs), ("drops",))
        rows = NamedSharding(mesh, PartitionSpec("drops"))
        tables = jax.device_put(tables, NamedSharding(mesh, PartitionSpec()))
        args = tuple(jax.device_put(a, rows) for a in args)
    out = scene._mjx_fn(tables, *args)
    qpos, settled, t_settle, lin, ang, finite, sim_time = (np.asarray(x) for x in jax.block_until_ready(out))
    qpos = qpos[:b].astype(np.float64)
    return _result(scene, cidx[:b], qpos, settled[:b], t_settle[:b], lin[:b], ang[:b], finite[:b], sim_time)


def stream_fn(scene: DropScene, carry: str = "slim"):
    """jit of the streaming drop loop (see :func:`drop_mjx_stream`); shapes (N drops, S slots) are static.

    carry="slim": the loops carry only the state MJX reads from the previous step (qpos, qvel, qacc_warmstart,
    time) and rebuild the rest of ``Data`` from a constant template each step (everything else is recomputed
    by ``mjx.step``), so far less memory moves per step; "full" carries the whole ``Data``."""
    if carry not in ("slim", "full"):
        raise ValueError(f"carry must be 'slim' or 'full', got {carry!r}")
    cfg, template, gather, n_chunks, chunk, chunk_time, vstep = _mjx_setup(scene)
    slim = carry == "slim"

    def run(tables, cidx_all, qpos_all, n_slots):
        n = cidx_all.shape[0]
        s = n_slots
        d0 = mjx.make_data(template, impl=cfg.impl)
        fresh = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (s,) + x.shape), d0)

        def pack(d):
            return (d.qpos, d.qvel, d.qacc_warmstart, d.time) if slim else d

        def unpack(st):
            return fresh.replace(qpos=st[0], qvel=st[1], qacc_warmstart=st[2], time=st[3]) if slim else st

        def qpos_qvel(st):
            return (st[0], st[1]) if slim else (st.qpos, st.qvel)

        first = jnp.arange(s, dtype=jnp.int32)
        slot_drop = jnp.where(first < n, first, -1)
        st = pack(fresh.replace(qpos=qpos_all[jnp.clip(first, 0, n - 1)].astype(d0.qpos.dtype)))
        z = jnp.zeros((n,), jnp.float32)
        out = dict(qpos=jnp.zeros((n, qpos_all.shape[1]), d0.qpos.dtype), settled=jnp.zeros((n,), bool),
                   t_settle=jnp.full((n,), jnp.nan, jnp.float32), lin=z, ang=z, finite=jnp.zeros((n,), bool), t_sim=z)

        def body(carry):
            st, slot_drop, k, nxt, out, n_steps = carry
            live = slot_drop >= 0
            mb = gather(tables, cidx_all[jnp.clip(slot_drop, 0, n - 1)])

            def one_step(sst, _):
                dd = vstep(mb, unpack(sst))
                if cfg.settle_test == "displacement":
                    return pack(dd), None
                return pack(dd), (jnp.linalg.norm(dd.qvel[:, :3], axis=1), jnp.linalg.norm(dd.qvel[:, 3:6], axis=1))

            st_new, speeds = jax.lax.scan(one_step, st, None, length=chunk)
            (qpos0, _), (qpos1, qvel1) = qpos_qvel(st), qpos_qvel(st_new)
            if cfg.settle_test == "displacement":
                lin, ang = chunk_motion(qpos0, qpos1, chunk_time, jnp)
            else:
                lin, ang = speeds[0].max(0), speeds[1].max(0)
            finite = jnp.all(jnp.isfinite(qpos1), axis=1) & jnp.all(jnp.isfinite(qvel1), axis=1)
            k = k + 1
            settled = (lin < cfg.lin_tol) & (ang < cfg.ang_tol) & finite
            done = live & (settled | ~finite | (k >= n_chunks))
            # finished drops: write their result (slots without a drop write out of bounds: dropped)
            idx = jnp.where(done, slot_drop, n)
            t_now = k.astype(jnp.float32) * chunk_time
            out = dict(
                qpos=out["qpos"].at[idx].set(qpos1, mode="drop"),
                settled=out["settled"].at[idx].set(settled, mode="drop"),
                t_settle=out["t_settle"].at[idx].set(jnp.where(settled, t_now, jnp.nan), mode="drop"),
                lin=out["lin"].at[idx].set(lin, mode="drop"), ang=out["ang"].at[idx].set(ang, mode="drop"),
                finite=out["finite"].at[idx].set(finite, mode="drop"), t_sim=out["t_sim"].at[idx].set(t_now, mode="drop"))
            # refill finished slots with the next drops of the queue
            new = nxt + jnp.cumsum(done.astype(jnp.int32)) - 1
            refill = done & (new < n)
            slot_drop = jnp.where(refill, new, jnp.where(done, -1, slot_drop))
            nxt = jnp.minimum(nxt + jnp.sum(done.astype(jnp.int32)), n)
            init = pack(fresh.replace(qpos=qpos_all[jnp.clip(new, 0, n - 1)].astype(d0.qpos.dtype)))
            st = jax.tree_util.tree_map(
                lambda a, b: jnp.where(refill.reshape((s,) + (1,) * (a.ndim - 1)), a, b), init, st_new)
            k = jnp.where(done, 0, k)
            return st, slot_drop, k, nxt, out, n_steps + chunk

        def cond(carry):
            return jnp.any(carry[1] >= 0)

        init = (st, slot_drop, jnp.zeros((s,), jnp.int32), jnp.int32(min(s, n)), out, jnp.int32(0))
        _, _, _, _, out, n_steps = jax.lax.while_loop(cond, body, init)
        return out, n_steps

    return jax.jit(run, static_argnums=(3,))


def drop_mjx_stream(scene: DropScene, class_ids, quat, pos, slots: int, carry: str = "slim") -> DropResult:
    """Settle N drops with MJX through ``slots`` parallel environments, refilling each environment with the
    next queued drop as soon as its drop is done (settled, non-finite or at ``max_time``), all on the device.

    Same per-drop semantics as :func:`drop_mjx` with ``stop_fraction=1`` (settle test per chunk, a drop ends at
    its first settled chunk or after ``max_time``), but the device never waits for the slowest drop of a batch:
    every simulated step belongs to a drop that is still moving (until the queue runs dry at the end).
    ``stop_fraction`` does not apply. ``sim_time`` is the simulated time of the whole stream (s). ``carry``:
    "slim" (loops carry qpos, qvel, qacc_warmstart, time only) or "full" (the whole MJX ``Data``); same results."""
    if scene.config.impl == "warp":
        raise NotImplementedError(
            "drop_mjx_stream is not wired for DropConfig.impl='warp' (Warp needs one model per class, the stream refills "
            "environments with any class); use the batched drop_mjx / drop(..., slots=None)")
    cidx, quat, pos = _check_inputs(scene, class_ids, quat, pos)
    if slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    if carry not in ("slim", "full"):
        raise ValueError(f"carry must be 'slim' or 'full', got {carry!r}")
    n = len(cidx)
    qpos = np.concatenate([pos, quat], axis=1)
    fn = scene._stream if carry == "slim" else scene._stream_full
    out, n_steps = fn(scene.mjx_tables, jnp.asarray(cidx), jnp.asarray(qpos, jnp.float32), int(min(slots, n)))
    out = {k: np.asarray(v) for k, v in jax.block_until_ready(out).items()}
    sim_time = np.float32(int(n_steps) * scene.config.timestep)
    res = _result(scene, cidx, out["qpos"].astype(np.float64), out["settled"], out["t_settle"], out["lin"], out["ang"],
                  out["finite"], sim_time)
    return res
