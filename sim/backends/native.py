"""Native MuJoCo backend: worlds kept on the host, stepped with ``mujoco.rollout`` on all CPU cores."""

from __future__ import annotations

import os

import mujoco
import numpy as np

from sim.backends.options import NativeOptions


class RolloutPool:
    """``mujoco.rollout`` on ``nthread`` threads (one persistent C++ thread pool; the module function for one
    thread). Use as a context manager or call :meth:`close`."""

    def __init__(self, nthread: int):
        from mujoco import rollout

        self.nthread = int(nthread)
        self.r = rollout.Rollout(nthread=self.nthread) if self.nthread > 1 else None
        self._rollout = rollout.rollout

    def __enter__(self) -> "RolloutPool":
        return self

    def rollout(self, m, datas, state0, nstep: int, **kw):
        """(states (n, nstep, nstate), sensordata) of ``state0`` (n, nstate) rolled ``nstep`` steps on ``datas``."""
        if self.r is None:
            return self._rollout(m, datas[:1], state0, nstep=nstep, **kw)
        return self.r.rollout(m, datas, state0, nstep=nstep, **kw)

    def close(self) -> None:
        if self.r is not None:
            self.r.close()
            self.r = None

    def __exit__(self, *exc) -> None:
        self.close()


def threads(nthread: int | None) -> int:
    """``nthread`` or, for 0 / None, all CPU cores."""
    return int(nthread or os.cpu_count() or 1)


class NativeSim:
    """:class:`sim.backends.Sim` on native MuJoCo: FULLPHYSICS states of the ``batch`` worlds on the host; mocap
    positions are not part of that state, so rollout takes them as a constant "control" per world."""

    def __init__(self, model: mujoco.MjModel, batch: int, options: NativeOptions = NativeOptions()):
        self.m, self.batch, self.options = model, int(batch), options
        self.contacts_every = options.contacts_every
        self.peak_contacts, self.peak_rows = np.zeros(batch, np.int64), np.zeros(batch, np.int64)
        self.nthread = threads(options.nthread)
        self.datas = [mujoco.MjData(model) for _ in range(self.nthread)]
        self.pool = RolloutPool(self.nthread)
        self.max_rollout = options.max_rollout
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
        self.nstate = mujoco.mj_stateSize(model, self.spec)
        d = mujoco.MjData(model)
        self.state = np.zeros((batch, self.nstate))
        mujoco.mj_getState(model, d, self.state[0], self.spec)
        self.state[:] = self.state[0]
        self._off = {}  # offsets of components inside the FULLPHYSICS state vector (components are in bit order)
        for bit in (mujoco.mjtState.mjSTATE_QPOS, mujoco.mjtState.mjSTATE_QVEL):
            lower = self.spec & (bit.value - 1)
            self._off[bit.name] = (mujoco.mj_stateSize(model, lower), mujoco.mj_stateSize(model, bit.value))
        self.ctrl_spec = mujoco.mjtState.mjSTATE_MOCAP_POS.value
        self.mocap = np.tile(np.asarray(d.mocap_pos).reshape(1, -1), (batch, 1))
        self.raw_steps = 0

    def _sl(self, name):
        o, n = self._off[name]
        return slice(o, o + n)

    def set_state(self, rows, qpos, qvel, mocap_pos):
        rows = np.asarray(rows, np.int64).reshape(-1)
        self.state[rows] = 0.0  # time and the rest of the physics state (warm start, activations) start fresh
        self.state[rows, self._sl("mjSTATE_QPOS")] = qpos
        self.state[rows, self._sl("mjSTATE_QVEL")] = qvel
        self.mocap[rows] = np.asarray(mocap_pos).reshape(len(rows), -1)

    def advance(self, nsteps: int, active: np.ndarray):
        rows = np.nonzero(active)[0]
        for k in range(0, len(rows), self.max_rollout):
            r = rows[k : k + self.max_rollout]
            out, _ = self.pool.rollout(self.m, self.datas, self.state[r], nsteps, control=self.mocap[r][:, None, :],
                                       control_spec=self.ctrl_spec)
            self.state[r] = out[:, -1]
            self.raw_steps += len(r) * nsteps
            if self.contacts_every:
                self._count_contacts(r, out)

    def _count_contacts(self, rows: np.ndarray, traj: np.ndarray):
        """Peak contacts / rows of worlds ``rows`` over states ``traj`` (len(rows), nsteps, nstate)."""
        d = self.datas[0]
        for i, b in enumerate(rows):
            for t in range(self.contacts_every - 1, traj.shape[1], self.contacts_every):
                mujoco.mj_setState(self.m, d, traj[i, t], self.spec)
                d.mocap_pos[:] = self.mocap[b].reshape(-1, 3)
                mujoco.mj_forward(self.m, d)
                self.peak_contacts[b] = max(self.peak_contacts[b], d.ncon)
                self.peak_rows[b] = max(self.peak_rows[b], d.nefc)

    def get(self):
        return self.state[:, self._sl("mjSTATE_QPOS")].copy(), self.state[:, self._sl("mjSTATE_QVEL")].copy()

    def compile(self, nsteps: int) -> None:
        """Nothing to build: native MuJoCo runs its C code."""

    def stats(self) -> dict:
        return {"raw_steps": float(self.raw_steps), "compile_s": 0.0, "trace_s": 0.0}

    def close(self):
        self.pool.close()

