"""SafePicking planned baselines (design section 3) on the same episodes as the learned policy: start from the
``State`` that ``PickingEnv.reset`` returned (same pile, target and grasp) and extract the target.

* :func:`idle`: no motion: the robot holds the grasped target still for ``IDLE_SECONDS`` (the control that measures
  the background, what the pile does by itself over an episode's duration; it extracts nothing).
* :func:`naive`: one movej straight to the home joints (5 s timeout).
* :func:`heuristic`: 5 IK waypoints of +0.05 m world z (orientation held, IK seeded from the current q, failures
  skipped), each a movej, then home.
* :func:`rrt_connect`: OMPL RRT-Connect (``skills.planning.plan``) in joint space from the current q to home, 96 %
  joint ranges, 1 s solve + simplification. The planner's world (:func:`planning_checker`) holds what the robot
  *estimates*: the floor and the non-target objects at the observation's ``*_init`` poses (pose noise and
  misdetection applied at reset, ``observation.detect``; the true poses up to float32 rounding at noise 0);
  misdetected objects are left out of its collision world; the grasped target is attached at its estimated pose
  in the tip frame (the tip pose itself is known), or not at all when the target was misdetected. The attached
  object may penetrate robot / obstacles by up to d, tried as d = 0, 0.01 .. 0.05 m (the grasped object starts in
  contact; :class:`TolerantChecker`); robot contacts count at distance 0; the first d that plans wins, all fail
  -> straight home. The waypoints run as movej in the real physics (true poses).

Each returns a dict: ``metrics`` {translation (m), max_speed (m/s)} of the non-target objects over the whole
motion (``motion.extraction_metrics``), ``trajectory`` (T, N, 3), ``reached`` (home reached), ``extracted``
(target above 0.2 m at the end), ``penetrations`` (``ContactMonitor``), ``dt``, ``duration`` (s of physics) and
method-specific keys.
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np

from skills import planning as pl
from skills.safepicking import motion as mo
from skills.safepicking import observation as ob
from skills.safepicking.env import Q_HOME, PickingEnv, State

NAIVE_TIMEOUT = 5.0  # s
IDLE_SECONDS = 3.0  # s held by ``idle``: about a heuristic extraction's duration (5 lifts and home)
RRT_TOLERANCES = (0.0, 0.01, 0.02, 0.03, 0.04, 0.05)  # m of penetration allowed to the attached object


def _finish(env: PickingEnv, state: State, moves: list, **extra) -> dict:
    traj = mo.join([m.trajectory for m in moves])
    z = float(env.data.xpos[env.info.body_ids[state.target]][2])
    return {"metrics": mo.extraction_metrics(traj, env.dt, state.target), "trajectory": traj,
            "reached": bool(moves[-1].reached), "extracted": z > 0.2, "penetrations": env.monitor.summary(),
            "dt": env.dt, "duration": (len(traj) - 1) * env.dt, **extra}


def idle(env: PickingEnv, state: State, duration: float = IDLE_SECONDS) -> dict:
    """The robot holds still ``duration`` s (``motion.hold``): the background of the metrics."""
    env.restore(state)
    env.monitor.reset()
    return _finish(env, state, [mo.hold(env.model, env.data, env.robot, env.info.qpos_adr, duration,
                                        callbacks=(env.suction, env.monitor))])


def naive(env: PickingEnv, state: State) -> dict:
    """Straight joint motion to home."""
    env.restore(state)
    env.monitor.reset()
    return _finish(env, state, [env.movej(Q_HOME, NAIVE_TIMEOUT)])


def heuristic(env: PickingEnv, state: State, n_up: int = 5, dz: float = 0.05) -> dict:
    """Straight-up waypoints (+dz world z, orientation held) then home."""
    env.restore(state)
    env.monitor.reset()
    moves, key, skipped = [], jax.random.PRNGKey(0), 0
    T = env.robot.T_world_tip(env.data)
    for _ in range(n_up):
        T = T.copy()
        T[2, 3] += dz
        key, k = jax.random.split(key)
        r = env._ik(T, k, env.robot.arm_q(env.data))
        if r.success:
            moves.append(env.movej(r.q, env.cfg.step_timeout))
        else:
            skipped += 1
    moves.append(env.movej(Q_HOME, env.cfg.lift_timeout))
    return _finish(env, state, moves, ik_skipped=skipped)


class TolerantChecker(pl.CollisionChecker):
    """``CollisionChecker`` (zero clearance) whose attached-object contacts count only when they penetrate deeper
    than ``tolerance`` m (the authors' negative distance margin); robot contacts count as usual."""

    def __init__(self, model, data, tolerance: float):
        super().__init__(model, data, clearance=0.0)
        if tolerance < 0:
            raise ValueError(f"tolerance must be >= 0 m, got {tolerance}")
        self.tolerance = float(tolerance)

    def _collisions(self, q, attached, allowed, first_only):
        cols = super()._collisions(q, attached, allowed, False)
        if attached is not None:
            cols = [c for c in cols if not (attached.body in (c.body1, c.body2) and c.dist > -self.tolerance)]
        return cols[:1] if first_only else cols


def estimated_poses(state: State) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(positions (N, 3) m, quats (N, 4) unit (w, x, y, z), detected (N,) bool)`` of the pile's N objects in the
    world as observed at reset (the ``*_init`` rows of ``state.obs``, ``observation.decode_poses``)."""
    o, N = state.obs, len(state.class_ids)
    pos, quat = ob.decode_poses(o.object_poses_init, o.origin_xy)
    return (np.asarray(pos, np.float64)[:N], np.asarray(quat, np.float64)[:N],
            np.asarray(o.object_valid_init, bool)[:N])


def planning_checker(env: PickingEnv, state: State, tolerance: float) -> tuple[TolerantChecker, pl.Attachment | None]:
    """The planner's collision world for the live state (``env.restore`` done): a :class:`TolerantChecker` whose
    objects sit at :func:`estimated_poses` (misdetected ones have collisions switched off) and the grasped target
    as an ``Attachment`` at its estimated pose in the tip frame (None when the target was misdetected)."""
    chk = TolerantChecker(env.model, env.data, tolerance)
    pos, quat, seen = estimated_poses(state)
    for s, a in enumerate(env.info.qpos_adr[: len(seen)]):
        if seen[s]:
            chk.data.qpos[a : a + 3], chk.data.qpos[a + 3 : a + 7] = pos[s], quat[s]
        else:
            g = chk.body_geoms(int(env.info.body_ids[s]))
            chk.model.geom_contype[g], chk.model.geom_conaffinity[g] = 0, 0
    mujoco.mj_kinematics(chk.model, chk.data)
    if not seen[state.target]:
        return chk, None
    body = int(env.info.body_ids[state.target])  # a free body: its frame is its qpos pose, set above
    T_tip_obj = np.linalg.inv(chk.robot.T_world_tip(chk.data)) @ pl.body_pose(chk.data, body)
    return chk, pl.Attachment(body, T_tip_obj)


def rrt_connect(env: PickingEnv, state: State, timeout: float = 1.0, seed: int = 1) -> dict:
    """RRT-Connect to home in the estimated world (:func:`planning_checker`) with growing penetration tolerance for
    the held object; straight home if all fail. Extra keys: planned, tolerance, attached (the target was
    detected), missed (objects left out of the planner's world)."""
    env.restore(state)
    env.monitor.reset()
    q0 = env.robot.arm_q(env.data)
    missed = int((~estimated_poses(state)[2]).sum())
    res, tol_used, att = None, None, None
    for tol in RRT_TOLERANCES:
        chk, att = planning_checker(env, state, tol)
        res = pl.plan(chk, q0, Q_HOME, attached=att, timeout=timeout, seed=seed)
        if res.success:
            tol_used = tol
            break
    info = {"attached": att is not None, "missed": missed}
    if res is None or not res.success:
        moves = [env.movej(Q_HOME, NAIVE_TIMEOUT)]
        return _finish(env, state, moves, planned=False, tolerance=None, message=res.message if res else "", **info)
    moves = [env.movej(q, env.cfg.lift_timeout) for q in res.path[1:]]
    return _finish(env, state, moves, planned=True, tolerance=tol_used, waypoints=int(len(res.path)),
                   planning_time=res.planning_time, **info)


METHODS = {"idle": idle, "naive": naive, "heuristic": heuristic, "rrt_connect": rrt_connect}
