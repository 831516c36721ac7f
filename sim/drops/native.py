"""Native MuJoCo drops on all CPU cores (``mujoco.rollout``), with the same chunking, freezing and stop rule."""

from __future__ import annotations

import mujoco
import numpy as np

from sim.backends.native import RolloutPool, threads
from sim.drops.common import _check_inputs, _result
from sim.drops.config import DropResult, chunk_motion
from sim.drops.model import DropScene


def drop_native(scene: DropScene, class_ids, quat, pos, nthread: int | None = None) -> DropResult:
    """Settle B drops with native MuJoCo on ``nthread`` threads (default: all cores) via mujoco.rollout.

    Same chunked settle test, freezing and stop rule as MJX; a settled drop stops being simulated.
    """
    cidx, quat, pos = _check_inputs(scene, class_ids, quat, pos)
    cfg = scene.config
    b = len(cidx)
    nthread = threads(nthread)
    qpos = np.concatenate([pos, quat], axis=1)
    qvel = np.zeros((b, 6))
    settled = np.zeros(b, bool)
    t_settle = np.full(b, np.nan)
    lin = np.zeros(b)
    ang = np.zeros(b)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    k_max = 0
    models = scene.native_models
    nstate = [mujoco.mj_stateSize(m, spec) for m in models]
    active = np.ones(b, bool)
    k = 0
    with RolloutPool(nthread) as pool:
        datas = {}
        while k < cfg.n_chunks and active.any() and np.mean(~active) < cfg.stop_fraction:
            for c in np.unique(cidx[active]):
                rows = np.flatnonzero(active & (cidx == c))
                m = models[c]
                if c not in datas:
                    datas[c] = [mujoco.MjData(m) for _ in range(nthread)]
                nq, nv = m.nq, m.nv
                state0 = np.zeros((rows.size, nstate[c]))
                state0[:, 0] = k * cfg.chunk_steps * cfg.timestep
                state0[:, 1:1 + nq] = qpos[rows]
                state0[:, 1 + nq:1 + nq + nv] = qvel[rows]
                traj, _ = pool.rollout(m, datas[c], state0, nstep=cfg.chunk_steps)
                if cfg.settle_test == "displacement":
                    lin[rows], ang[rows] = chunk_motion(qpos[rows], traj[:, -1, 1:1 + nq], cfg.chunk_steps * cfg.timestep)
                else:
                    v = traj[:, :, 1 + nq:1 + nq + nv]
                    lin[rows] = np.linalg.norm(v[:, :, :3], axis=2).max(1)
                    ang[rows] = np.linalg.norm(v[:, :, 3:6], axis=2).max(1)
                qpos[rows] = traj[:, -1, 1:1 + nq]
                qvel[rows] = traj[:, -1, 1 + nq:1 + nq + nv]
            k += 1
            rows = np.flatnonzero(active)
            fin = np.all(np.isfinite(qpos[rows]), 1) & np.all(np.isfinite(qvel[rows]), 1)
            ok = (lin[rows] < cfg.lin_tol) & (ang[rows] < cfg.ang_tol) & fin
            settled[rows[ok]] = True
            t_settle[rows[ok]] = k * cfg.chunk_steps * cfg.timestep
            active[rows[ok | ~fin]] = False
    k_max = k
    finite = np.all(np.isfinite(qpos), 1) & np.all(np.isfinite(qvel), 1)
    return _result(scene, cidx, qpos, settled, t_settle, lin, ang, finite,
                   np.float32(k_max * cfg.chunk_steps * cfg.timestep))
