"""MJX-JAX backend: ``jit(vmap(chunk))`` with ``chunk = lax.scan(mjx.step, nsteps)`` over the whole batch.

Inactive worlds are frozen with ``where`` (fixed shapes: one compiled program whatever the active set), so a world's
result does not depend on its batch mates. Compiled programs are cached per (model, implementation variant, batch,
nsteps, compiler options) in this process, so a second simulator of the same model and batch does not compile
again. :class:`MjxSim` is also the base of :class:`sim.backends.warp.WarpSim` (same chunk program, Warp's model and
Data). Step-building primitives for callers with fused loops of their own (``sim.drops``): :func:`select_rows`.

Several local devices (``MjxOptions.devices``, :func:`local_devices`): the worlds are split over them with a
``jax.sharding.NamedSharding`` on the world axis of the batched Data (model replicated), so XLA runs one slice of the
batch per device in the same program; the batch is padded with idle (never active) worlds to a multiple of the
device count. A world's result does not depend on the layout (its row of the program is the same computation).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import time

import mujoco
import numpy as np

from sim.backends import require_jax
from sim.backends.grouped_collision import GroupedCollision, patched_collision
from sim.backends.options import MjxOptions

log = logging.getLogger(__name__)  # compile times of the MJX programs (INFO)

_PROGRAMS: dict = {}  # ((model key, variant), batch, nsteps, compiler options) -> (mjx.Model, program, plan)


def model_key(model: mujoco.MjModel) -> str:
    """SHA-1 of the saved model: the identity of a compiled program's model."""
    buf = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return hashlib.sha1(buf.tobytes()).hexdigest()


def cost_per_env(compiled, batch: int) -> dict:
    """XLA's cost estimate of a compiled chunk program per world: MFLOP and MB accessed of ONE pass (XLA counts every
    loop body once: one physics step, one solver and one line-search iteration)."""
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return {"xla_mflop_per_env": float(ca.get("flops", 0.0)) / 1e6 / batch,
                "xla_mb_per_env": float(ca.get("bytes accessed", 0.0)) / 1e6 / batch}
    except Exception:  # noqa: BLE001 - optional diagnostics
        return {}


def local_devices(count: int = 0) -> list:
    """The first ``count`` devices of this process (0: all of them); ValueError naming the fix if it has fewer."""
    import jax

    devs = jax.local_devices()
    if count > len(devs):
        raise ValueError(f"mjx_devices={count}: this process has {len(devs)} JAX device(s) ({devs[0].platform}); use "
                         f"0 (all) or a count up to {len(devs)}")
    return devs[: count or len(devs)]


def select_rows(mask, new, old, batched=None):
    """Tree of ``new`` where ``mask`` (B,) is set and ``old`` elsewhere, leaf by leaf (inside jit). ``batched``: a
    same-structure tree of bools, False on leaves without the batch axis (Warp's shared buffers: ``new`` kept)."""
    import jax
    import jax.numpy as jnp

    def sel(n, o, bt=True):
        return jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o) if bt else n

    if batched is None:
        return jax.tree.map(sel, new, old)
    return jax.tree.map(sel, new, old, batched)


class MjxSim:
    """:class:`sim.backends.Sim` on MJX-JAX. ``compile_s``: seconds this instance spent tracing + compiling
    (``trace_s`` of it tracing); ``plan``: the grouped collision plan (None with MJX's own driver). ``devices``: the
    local devices the worlds are split over; ``rows``: worlds simulated (``batch`` padded to a multiple of them)."""

    impl = "jax"

    def __init__(self, model: mujoco.MjModel, batch: int, options: MjxOptions = MjxOptions()):
        jax, mjx = require_jax()
        import jax.numpy as jnp

        self.jax, self.jnp, self.mjx, self.batch, self.options = jax, jnp, mjx, int(batch), options
        self.donate = bool(options.donate)
        self.devices = self._devices()
        self.rows = -(-self.batch // len(self.devices)) * len(self.devices)
        self.key = (model_key(model), self._variant())
        self.copts = options.compiler_dict
        hit = next((v for k, v in _PROGRAMS.items() if k[0] == self.key), None)
        self.mx, self.plan = (hit[0], hit[2]) if hit is not None else self._put_model(model)
        self.d, self.batched = self._make_data(model)
        self._shard = None  # (replicated, world-axis, Data) shardings with several devices
        if len(self.devices) > 1:
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            mesh = Mesh(np.asarray(self.devices), ("worlds",))
            repl, rows = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh, PartitionSpec("worlds"))
            self._shard = (repl, rows, jax.tree.map(lambda bt: rows if bt else repl, self.batched))
            self.mx, self.d = jax.device_put(self.mx, repl), jax.device_put(self.d, self._shard[2])
        self.raw_steps = 0
        self.compile_s = 0.0
        self.trace_s = 0.0
        self.cost: dict = {}
        self._set = None

    # ---- what an implementation changes
    def _devices(self) -> list:
        return local_devices(self.options.devices)

    def _variant(self) -> tuple:
        o = self.options
        return ("jax", o.collision, o.pad if o.collision == "grouped" else "", self.donate, len(self.devices))

    def _put_model(self, model):
        mx = self.mjx.put_model(model)
        return mx, (GroupedCollision(model, mx, self.options.pad) if self.options.collision == "grouped" else None)

    def _make_data(self, model):
        with patched_collision(self.plan):
            d0 = self.mjx.make_data(self.mx)
        jax, jnp = self.jax, self.jnp
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (self.rows,) + x.shape), d0), jax.tree.map(lambda x: True, d0)

    def _tracing(self):
        return patched_collision(self.plan)

    def _warm_up(self, compiled) -> None:
        """Run once after compiling (Warp builds its kernels on the first run); nothing for MJX-JAX."""

    def _errors(self):
        return contextlib.nullcontext()

    def _sync(self) -> None:
        """Wait for the chunk inside :meth:`_errors` (Warp); nothing for MJX-JAX (reads wait for it)."""

    def _check(self) -> None:
        """Check the batch after a chunk (Warp: buffer overflows); nothing for MJX-JAX."""

    # ---- the chunk program
    def _put_rows(self, x):
        """Host array with the world axis first onto the devices (split over them with several)."""
        return self.jnp.asarray(x) if self._shard is None else self.jax.device_put(x, self._shard[1])

    def _program(self, nsteps: int):
        key = (self.key, self.rows, nsteps, tuple(sorted(self.copts.items())))
        if key not in _PROGRAMS:
            jax, jnp, mjx, batched = self.jax, self.jnp, self.mjx, self.batched

            def chunk(mx, d, active):
                d_new, _ = jax.lax.scan(lambda d, _: (mjx.step(mx, d), None), d, None, length=nsteps)
                return jax.tree.map(lambda a, b, bt: jnp.where(active, a, b) if bt else a, d_new, d, batched)

            t = time.perf_counter()
            shard = {} if self._shard is None else dict(in_shardings=(self._shard[0], self._shard[2], self._shard[1]),
                                                        out_shardings=self._shard[2])
            fn = jax.jit(jax.vmap(chunk, in_axes=(None, 0, 0)), donate_argnums=(1,) if self.donate else (), **shard)
            with self._tracing():
                lowered = fn.lower(self.mx, self.d, self._put_rows(np.ones(self.rows, bool)))
            self.trace_s += time.perf_counter() - t
            compiled = lowered.compile(compiler_options=self.copts or None)
            self.compile_s += time.perf_counter() - t
            tw = time.perf_counter()
            self._warm_up(compiled)
            self.compile_s += time.perf_counter() - tw
            log.info("MJX program for %d worlds x %d steps on %d device(s) (%s): traced + compiled in %.1f s",
                     self.rows, nsteps, len(self.devices), self.key[1][:2], time.perf_counter() - t)
            _PROGRAMS[key] = (self.mx, compiled, self.plan)
            self.cost = cost_per_env(compiled, self.rows // len(self.devices))  # XLA's estimate is per device
        return _PROGRAMS[key][1]

    def compile(self, nsteps: int) -> None:
        self._program(nsteps)

    def set_state(self, rows, qpos, qvel, mocap_pos):
        """Restart worlds ``rows`` at qpos, qvel, mocap_pos, at rest in time (time and solver warm start zeroed).

        One full-batch masked update, compiled once: a scatter per row count would compile again for every new
        count (streaming refills a different number of worlds each chunk)."""
        jax, jnp, d = self.jax, self.jnp, self.d
        rows = np.asarray(rows, np.int64).reshape(-1)
        mask = np.zeros(self.rows, bool)
        mask[rows] = True
        new = []
        for x, v in ((d.qpos, qpos), (d.qvel, qvel), (d.mocap_pos, mocap_pos)):
            a = np.zeros(x.shape, x.dtype)
            a[rows] = np.asarray(v, np.float64).reshape((len(rows),) + tuple(x.shape[1:]))
            new.append(a)
        if self._set is None:  # only these five fields go through it (a whole-Data program copies every buffer)
            def put(mask, new, qpos, qvel, mocap_pos, warm, t):
                old = (qpos, qvel, mocap_pos, warm, t)
                return select_rows(mask, (*new, jnp.zeros_like(warm), jnp.zeros_like(t)), old)

            self._set = jax.jit(put) if self._shard is None else jax.jit(put, out_shardings=self._shard[1])
        mask, new = self._put_rows(mask), tuple(self._put_rows(a) for a in new)
        qpos, qvel, mocap_pos, warm, t = self._set(mask, new, d.qpos, d.qvel, d.mocap_pos, d.qacc_warmstart, d.time)
        self.d = d.replace(qpos=qpos, qvel=qvel, mocap_pos=mocap_pos, qacc_warmstart=warm, time=t)

    def advance(self, nsteps: int, active: np.ndarray):
        act = np.zeros(self.rows, bool)  # padding worlds stay idle
        act[: self.batch] = np.asarray(active, bool).reshape(self.batch)
        with self._errors():
            self.d = self._program(nsteps)(self.mx, self.d, self._put_rows(act))
            self._sync()
        self._check()
        self.raw_steps += self.rows * nsteps

    def get(self):
        qpos, qvel = self.jax.device_get((self.d.qpos, self.d.qvel))
        return np.asarray(qpos[: self.batch], np.float64), np.asarray(qvel[: self.batch], np.float64)

    def stats(self) -> dict:
        st = {"raw_steps": float(self.raw_steps), "compile_s": float(self.compile_s), "trace_s": float(self.trace_s),
              "devices": len(self.devices)}
        if self.plan is not None:
            st["collision_plan"] = self.plan.summary()
        st.update(self.cost or {})
        return st

    def close(self):
        pass
