"""Joint-space motion planning (OMPL RRT-Connect) with native MuJoCo collision checks, time parameterisation
and trajectory execution in MuJoCo.

* ``CollisionChecker``: wraps a private copy of an MjModel/MjData holding the scene (object poses copied from a
  live MjData with ``sync``). ``check(q, attached)`` sets the arm joints (and an attached object rigidly at
  its grasp pose), runs ``mj_kinematics`` + ``mj_collision`` and reports robot-vs-scene, robot self-collision
  and attached-object-vs-everything contacts closer than ``clearance`` (m). Contacts among the other
  objects are ignored (they rest on each other).
* ``plan``: OMPL RRT-Connect in a 7-D real vector space whose bounds are 96% of the joint ranges, the motion
  checked at ``resolution`` rad steps, followed by OMPL's path simplification and a dense re-check.
* ``time_parameterize`` -> ``Trajectory``: the piecewise-linear joint path at a constant speed of the fastest
  joint (default 1.2 rad/s, must be below Franka's velocity limits) with short acceleration ramps at waypoints.
* ``execute``: runs a trajectory on the position servos in MuJoCo (real physics), with per-step callbacks
  (suction, video) and reports tracking error and the motion of every free object.

Units: rad, rad/s, s, m. Bad requests (wrong shapes, NaN, joints outside the hardware limits) raise
ValueError; infeasible ones (start/goal in collision, no path found) return a failed ``PlanResult``.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from typing import Callable, Iterable, Sequence

import mujoco
import numpy as np

from sim import robot as rb

PLANNING_RANGE_FRACTION = 0.96


def planning_bounds(fraction: float = PLANNING_RANGE_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """(lower (7,), upper (7,)) rad: the central ``fraction`` of each joint range."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    mid, half = 0.5 * (rb.JOINT_LOWER + rb.JOINT_UPPER), 0.5 * (rb.JOINT_UPPER - rb.JOINT_LOWER)
    return mid - fraction * half, mid + fraction * half


@dataclasses.dataclass(frozen=True)
class Attachment:
    """An object held by suction: body id and its pose in the cup (tip) frame, T_cup_obj (4, 4)."""

    body: int
    T_cup_obj: np.ndarray


@dataclasses.dataclass(frozen=True)
class Collision:
    geom1: str
    geom2: str
    dist: float  # m, negative = penetration
    body1: int = -1
    body2: int = -1


def body_pose(data: mujoco.MjData, b: int) -> np.ndarray:
    """T_world_body (4, 4) of body ``b`` (from ``data.xpos`` / ``data.xmat``)."""
    T = np.eye(4)
    T[:3, :3] = data.xmat[b].reshape(3, 3)
    T[:3, 3] = data.xpos[b]
    return T


def _quat_of(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(-1))
    return q


class CollisionChecker:
    """Native MuJoCo validity checks for the arm in a scene (see module doc). Not thread-safe.

    model/data: the simulation; the checker keeps its own copies (``data`` supplies object poses).
    clearance: m; contacts with distance below it count (robot and attached geoms get this margin).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, prefix: str = "panda/", clearance: float = 0.0):
        if clearance < 0:
            raise ValueError(f"clearance must be >= 0, got {clearance}")
        self.model = copy.deepcopy(model)
        self.data = mujoco.MjData(self.model)
        self.robot = rb.RobotIndex.from_model(self.model, prefix)
        self.clearance = float(clearance)
        self._is_robot = np.zeros(self.model.ngeom, bool)
        self._is_robot[self.robot.geom_ids] = True
        self._is_tool = np.zeros(self.model.nbody, bool)
        self._is_tool[self.robot.body_ids[-2:]] = True  # flange, cup
        self._bodyid = self.model.geom_bodyid.copy()
        self.model.geom_margin[self.robot.geom_ids] = self.clearance
        self._base_margin = self.model.geom_margin.copy()
        self.n_checks = 0
        self.sync(data)

    def sync(self, data: mujoco.MjData) -> None:
        """Copy the current state (object poses, arm joints) from a live MjData."""
        self.data.qpos[:] = data.qpos
        self.data.mocap_pos[:] = data.mocap_pos
        self.data.mocap_quat[:] = data.mocap_quat
        mujoco.mj_kinematics(self.model, self.data)

    def body_geoms(self, body: int) -> np.ndarray:
        return np.flatnonzero(self.model.geom_bodyid == body)

    def _place(self, q: np.ndarray, attached: Attachment | None) -> None:
        self.data.qpos[self.robot.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        if attached is not None:
            T = self.robot.T_world_tip(self.data) @ attached.T_cup_obj
            j = self.model.body_jntadr[attached.body]
            if j < 0 or self.model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
                raise ValueError(f"attached body {attached.body} has no free joint")
            a = self.model.jnt_qposadr[j]
            self.data.qpos[a : a + 3] = T[:3, 3]
            self.data.qpos[a + 3 : a + 7] = _quat_of(T[:3, :3])
            mujoco.mj_kinematics(self.model, self.data)

    def collisions(
        self, q, attached: Attachment | None = None, allowed: Iterable[tuple[int, int]] = (), first_only: bool = False
    ) -> list[Collision]:
        """Colliding pairs at arm configuration ``q`` (7,) rad. ``allowed``: body-id pairs to ignore."""
        q = np.asarray(q, dtype=float)
        self.robot.check_q(q)
        return self._collisions(q, attached, tuple(allowed), first_only)

    def _collisions(self, q: np.ndarray, attached: Attachment | None, allowed: tuple, first_only: bool):
        m, d = self.model, self.data
        saved = None
        if attached is not None:
            att = self.body_geoms(attached.body)
            m.geom_margin[att] = self.clearance
            a = m.jnt_qposadr[m.body_jntadr[attached.body]]
            saved = (a, d.qpos[a : a + 7].copy())
        try:
            self._place(q, attached)
            mujoco.mj_collision(m, d)
        finally:
            if saved is not None:
                m.geom_margin[:] = self._base_margin
                d.qpos[saved[0] : saved[0] + 7] = saved[1]
        self.n_checks += 1
        if d.ncon == 0:
            return []
        g = d.contact.geom[: d.ncon]
        dist = d.contact.dist[: d.ncon]
        r = self._is_robot[g]  # (n, 2)
        att = np.zeros_like(r) if attached is None else (self._bodyid[g] == attached.body)
        keep = r.any(1) | att.any(1)
        if attached is not None:  # held object against the tool that holds it
            tool = self._is_tool[self._bodyid[g]]
            keep &= ~((att[:, 0] & tool[:, 1]) | (att[:, 1] & tool[:, 0]))
        # self-collision uses zero clearance (neighbouring links are close by design)
        keep &= dist < np.where(r.all(1), 0.0, self.clearance)
        idx = np.flatnonzero(keep)
        if len(idx) and allowed:
            pairs = {frozenset(p) for p in allowed}
            b = self._bodyid[g]
            idx = [i for i in idx if frozenset((int(b[i, 0]), int(b[i, 1]))) not in pairs]
        out = []
        for i in idx:
            g1, g2 = int(g[i, 0]), int(g[i, 1])
            out.append(Collision(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g1) or str(g1),
                                 mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g2) or str(g2), float(dist[i]),
                                 int(self._bodyid[g1]), int(self._bodyid[g2])))
            if first_only:
                break
        return out

    def is_valid(self, q, attached: Attachment | None = None, allowed: Iterable[tuple[int, int]] = ()) -> bool:
        return not self.collisions(q, attached, allowed, first_only=True)

    def _is_valid_fast(self, q: np.ndarray, attached, allowed: tuple) -> bool:
        """is_valid without input checks (q known to be a finite (7,) array within the limits)."""
        return not self._collisions(q, attached, allowed, True)

    def motion_valid(self, path: np.ndarray, attached=None, allowed=(), resolution: float = 0.01) -> tuple[bool, int]:
        """Densely check a piecewise-linear path (N, 7) at <= ``resolution`` rad steps; (ok, index of first bad
        waypoint segment or -1)."""
        path = _check_path(path)
        for i in range(len(path) - 1):
            n = max(1, int(np.ceil(np.max(np.abs(path[i + 1] - path[i])) / resolution)))
            for t in np.linspace(0, 1, n + 1)[(0 if i == 0 else 1):]:
                if not self.is_valid(path[i] + t * (path[i + 1] - path[i]), attached, allowed):
                    return False, i
        return True, -1


def _check_path(path) -> np.ndarray:
    path = np.asarray(path, dtype=float)
    if path.ndim != 2 or path.shape[1] != rb.NUM_JOINTS or len(path) < 1:
        raise ValueError(f"path must have shape (N >= 1, 7), got {path.shape}")
    if not np.all(np.isfinite(path)):
        raise ValueError("path has NaN/inf")
    return path


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """success; path (N, 7) rad waypoints (start first, goal last; empty (0, 7) on failure); planning_time s
    (RRT-Connect + simplification); message: why it failed (or "ok"); n_checks: validity checks used."""

    success: bool
    path: np.ndarray
    planning_time: float
    message: str
    n_checks: int = 0


def _fail(msg: str, t0: float, n: int = 0) -> PlanResult:
    return PlanResult(False, np.zeros((0, 7)), time.perf_counter() - t0, msg, n)


_OMPL_SEEDED = False


def plan(
    checker: CollisionChecker,
    q_start,
    q_goal,
    attached: Attachment | None = None,
    allowed: Sequence[tuple[int, int]] = (),
    timeout: float = 5.0,
    resolution: float = 0.015,
    simplify_time: float = 0.5,
    seed: int | None = None,
    range_fraction: float = PLANNING_RANGE_FRACTION,
) -> PlanResult:
    """Collision-free joint path from q_start (7,) to q_goal (7,) with OMPL RRT-Connect.

    timeout: s for RRT-Connect; resolution: rad, max joint step between checked states along an edge;
    seed: OMPL's global seed (only honoured on the first call in a process, an OMPL limitation).
    """
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    global _OMPL_SEEDED
    t0 = time.perf_counter()
    q_start = np.asarray(q_start, dtype=float)
    q_goal = np.asarray(q_goal, dtype=float)
    checker.robot.check_q(q_start)  # hardware limits: ValueError
    checker.robot.check_q(q_goal)
    if timeout <= 0 or resolution <= 0:
        raise ValueError(f"timeout and resolution must be > 0, got {timeout}, {resolution}")
    lo, hi = planning_bounds(range_fraction)
    for name, q in (("start", q_start), ("goal", q_goal)):
        bad = np.flatnonzero((q < lo) | (q > hi))
        if len(bad):
            j = bad[0]
            return _fail(f"{name} joint {j + 1} = {q[j]:.4f} outside the planning bounds [{lo[j]:.4f}, {hi[j]:.4f}]"
                         f" ({range_fraction:.0%} of the range)", t0)
    n0 = checker.n_checks
    for name, q in (("start", q_start), ("goal", q_goal)):
        cols = checker.collisions(q, attached, allowed)
        if cols:
            c = cols[0]
            return _fail(f"{name} state in collision: {c.geom1} vs {c.geom2} (dist {c.dist:.4f} m)", t0,
                         checker.n_checks - n0)
    if np.max(np.abs(q_goal - q_start)) < 1e-9:
        return PlanResult(True, np.stack([q_start, q_goal]), time.perf_counter() - t0, "ok", checker.n_checks - n0)

    ou.setLogLevel(ou.LOG_WARN)
    if seed is not None and not _OMPL_SEEDED:
        ou.RNG.setSeed(int(seed))
        _OMPL_SEEDED = True
    space = ob.RealVectorStateSpace(rb.NUM_JOINTS)
    bounds = ob.RealVectorBounds(rb.NUM_JOINTS)
    for j in range(rb.NUM_JOINTS):
        bounds.setLow(j, float(lo[j]))
        bounds.setHigh(j, float(hi[j]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    si = ss.getSpaceInformation()
    allowed_t = tuple(allowed)
    buf = np.empty(rb.NUM_JOINTS)

    def valid(s) -> bool:
        for j in range(rb.NUM_JOINTS):
            buf[j] = s[j]
        return bool(checker._is_valid_fast(buf, attached, allowed_t))

    ss.setStateValidityChecker(valid)
    si.setStateValidityCheckingResolution(resolution / space.getMaximumExtent())
    start, goal = si.allocState(), si.allocState()
    for j in range(rb.NUM_JOINTS):
        start[j], goal[j] = float(q_start[j]), float(q_goal[j])
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(og.RRTConnect(si))
    solved = ss.solve(float(timeout))
    if not (solved and ss.haveExactSolutionPath()):
        return _fail(f"RRT-Connect found no path within {timeout:.1f} s", t0, checker.n_checks - n0)
    if simplify_time > 0:
        ss.simplifySolution(float(simplify_time))
    p = ss.getSolutionPath()
    path = np.array([[p.getState(i)[j] for j in range(rb.NUM_JOINTS)] for i in range(p.getStateCount())])
    path[0], path[-1] = q_start, q_goal
    dt = time.perf_counter() - t0
    ok, bad = checker.motion_valid(path, attached, allowed_t, resolution=resolution)
    if not ok:  # cannot happen unless the checker is non-deterministic; never return an unchecked path
        return PlanResult(False, np.zeros((0, 7)), dt, f"dense re-check failed on segment {bad}", checker.n_checks - n0)
    return PlanResult(True, path, dt, "ok", checker.n_checks - n0)


# --- time parameterisation ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Joint trajectory along a piecewise-linear path (N, 7) rad, stopping at each waypoint: on every segment
    the fastest joint accelerates at ``accel`` rad/s^2 to ``speed`` rad/s, cruises, and decelerates
    (trapezoid; triangle for short segments), so the executed path stays on the planned straight segments.
    times: (N,) s waypoint arrival times."""

    path: np.ndarray
    times: np.ndarray
    speed: float
    accel: float

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def sample(self, t) -> tuple[np.ndarray, np.ndarray]:
        """(q [..., 7] rad, qdot [..., 7] rad/s) at times t [...] s (clamped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        if len(self.path) == 1:
            return np.broadcast_to(self.path[0], t.shape + (7,)).copy(), np.zeros(t.shape + (7,))
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.path) - 2)
        dq = self.path[i + 1] - self.path[i]
        D = np.max(np.abs(dq), axis=-1)
        tau = t - self.times[i]
        T = self.times[i + 1] - self.times[i]
        v, a = self.speed, self.accel
        vpk = np.minimum(v, np.sqrt(np.maximum(D, 0) * a))  # peak speed (triangle if D < v^2/a)
        ta = vpk / a
        s = np.where(tau < ta, 0.5 * a * tau**2,
                     np.where(tau > T - ta, D - 0.5 * a * np.maximum(T - tau, 0) ** 2, 0.5 * a * ta**2 + vpk * (tau - ta)))
        sd = np.where(tau < ta, a * tau, np.where(tau > T - ta, a * np.maximum(T - tau, 0), vpk))
        frac = np.where(D > 0, s / np.maximum(D, 1e-12), 1.0)
        rate = np.where(D > 0, sd / np.maximum(D, 1e-12), 0.0)
        return self.path[i] + frac[..., None] * dq, rate[..., None] * dq


def time_parameterize(path, speed: float = 1.2, accel: float = 5.0) -> Trajectory:
    """Trajectory over ``path`` (N, 7): the fastest joint of each segment moves at ``speed`` rad/s (the others
    proportionally slower), with ``accel`` rad/s^2 ramps at the waypoints. ``speed`` must not exceed any
    joint's velocity limit (Franka: 2.175-2.61 rad/s)."""
    path = _check_path(path)
    if not 0 < speed <= float(np.min(rb.VELOCITY_LIMITS)):
        raise ValueError(f"speed {speed} rad/s must be in (0, {np.min(rb.VELOCITY_LIMITS)}] (Franka velocity limits)")
    if accel <= 0:
        raise ValueError(f"accel must be > 0, got {accel}")
    D = np.max(np.abs(np.diff(path, axis=0)), axis=1) if len(path) > 1 else np.zeros(0)
    T = np.where(D >= speed**2 / accel, D / speed + speed / accel, 2 * np.sqrt(D / accel))
    return Trajectory(path=path, times=np.concatenate([[0.0], np.cumsum(T)]), speed=float(speed), accel=float(accel))


# --- execution ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExecResult:
    """duration s; max_tracking_error rad (max over steps/joints of |q - q_ref|, excluding the settle phase);
    final_error rad; object_motion: {body name: (translation m, rotation rad)} for every free body;
    max_velocity rad/s observed on the arm joints."""

    duration: float
    max_tracking_error: float
    final_error: float
    object_motion: dict
    max_velocity: float
    stopped: bool = False  # the stop condition ended the motion early


def free_body_poses(model: mujoco.MjModel, data: mujoco.MjData) -> dict[int, np.ndarray]:
    """{body id: T_world_body (4, 4)} for every body with a free joint."""
    out = {}
    for j in np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE):
        b = int(model.jnt_bodyid[j])
        out[b] = body_pose(data, b)
    return out


def pose_change(T0: np.ndarray, T1: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation angle rad) between two poses (4, 4)."""
    dR = T0[:3, :3].T @ T1[:3, :3]
    ang = float(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(T1[:3, 3] - T0[:3, 3])), ang


def execute(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    traj: Trajectory,
    prefix: str = "panda/",
    settle: float = 0.3,
    callbacks: Sequence[Callable[[mujoco.MjModel, mujoco.MjData], None]] = (),
    start_tol: float = 0.05,
    stop: Callable[[], bool] | None = None,
) -> ExecResult:
    """Track ``traj`` with the position servos (velocity feed-forward), stepping the physics in place on
    ``data``; then hold the last waypoint for ``settle`` s. Each callback is called after every physics step.
    ``stop()``, if given, is polled after each step; when it returns True the servos hold the current joint
    positions and the settle phase starts (e.g. suction engaged during an approach).
    Raises ValueError if the trajectory does not start within ``start_tol`` rad of the current joints."""
    robot = rb.RobotIndex.from_model(model, prefix)
    for q in traj.path:
        robot.check_q(q)
    q_now = data.qpos[robot.qpos_adr]
    if np.max(np.abs(q_now - traj.path[0])) > start_tol:
        raise ValueError(f"trajectory starts {np.max(np.abs(q_now - traj.path[0])):.4f} rad away from the current "
                         f"joints (tolerance {start_tol} rad)")
    T_start = free_body_poses(model, data)
    dt = model.opt.timestep
    n = int(np.ceil(traj.duration / dt))
    # velocity feed-forward: a position servo's force is kp (ctrl - q) - kv qdot, so ctrl = q_ref + kv/kp qdot_ref
    kp = model.actuator_gainprm[robot.actuator_ids, 0]
    kv = -model.actuator_biasprm[robot.actuator_ids, 2]
    lead = kv / np.maximum(kp, 1e-9)
    lo, hi = model.actuator_ctrlrange[robot.actuator_ids].T
    max_err, max_vel = 0.0, 0.0
    hold = None
    k, n_total, t_run = 0, n + int(np.ceil(settle / dt)), traj.duration
    while k < n_total:
        t = (k + 1) * dt
        if hold is None:
            q_ref, qd_ref = traj.sample(min(t, traj.duration))
            data.ctrl[robot.actuator_ids] = np.clip(q_ref + lead * qd_ref, lo, hi)
        mujoco.mj_step(model, data)
        for cb in callbacks:
            cb(model, data)
        if k < n and hold is None:
            max_err = max(max_err, float(np.max(np.abs(data.qpos[robot.qpos_adr] - q_ref))))
        max_vel = max(max_vel, float(np.max(np.abs(data.qvel[robot.dof_adr]))))
        if hold is None and k < n and stop is not None and stop():
            hold = data.qpos[robot.qpos_adr].copy()
            data.ctrl[robot.actuator_ids] = hold
            t_run = t
            n_total = k + 1 + int(np.ceil(settle / dt))
        k += 1
    target = traj.path[-1] if hold is None else hold
    T_end = free_body_poses(model, data)
    motion = {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or str(b): pose_change(T_start[b], T_end[b]) for b in T_start
    }
    return ExecResult(
        duration=float(t_run + settle),
        max_tracking_error=max_err,
        final_error=float(np.max(np.abs(data.qpos[robot.qpos_adr] - target))),
        object_motion=motion,
        max_velocity=max_vel,
        stopped=hold is not None,
    )
