"""SafePicking joint motions in native MuJoCo ("movej") with per-physics-step object trajectories, and the
extraction metrics computed from those trajectories.

movej (design section 1): every physics step moves the joint reference ``ref`` by ``speed * timestep`` rad along
``unit(q_goal - ref)`` (joint-space norm; the authors' 0.005 rad per 1/240 s step = 1.2 rad/s) until it reaches
``q_goal``; the position servos (``sim.robot``) track ``ref``. The motion is done when every joint is within
``tol`` (0.01 rad) of ``q_goal`` and the reference has arrived, or fails at ``timeout`` s. Difference from the
authors (PyBullet sets the target to ``q_measured + 0.005 unit(...)``): we advance a reference instead of the
measured joints, so the commanded joint speed is exactly ``speed`` whatever the servo lag.

Every physics step calls ``callbacks`` (suction switch, ``skills.execution.ContactMonitor``) and appends the world
positions of the object bodies (body-frame origins, from qpos) to the trajectory, so path lengths and speeds can
be recomputed from what is returned. ``qpos_adr``: the objects' free-joint qpos addresses
(``SceneInfo.qpos_adr``); ``data`` is mj_forward-ed at the end, so its poses match the final state. Units: rad, rad/s, s, m.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class MoveResult:
    """reached: joints within tol of the goal before the timeout; steps: physics steps run; duration: s;
    trajectory: (steps + 1, S, 3) object positions (m, world), row 0 before the first step; error: max |q - q_goal|
    (rad) at the end."""

    reached: bool
    steps: int
    duration: float
    trajectory: np.ndarray
    error: float


def object_positions(data: mujoco.MjData, qpos_adr: np.ndarray) -> np.ndarray:
    """(S, 3) world positions of the free bodies whose free joints start at ``qpos_adr`` (their body-frame
    origins; read from qpos, so they are the state after the last step, not its kinematics before it)."""
    return data.qpos[np.asarray(qpos_adr)[:, None] + np.arange(3)].copy()


def movej(model: mujoco.MjModel, data: mujoco.MjData, robot, q_goal, qpos_adr: np.ndarray, *, speed: float = 1.2,
          timeout: float = 4.0, tol: float = 0.01, callbacks: Sequence[Callable] = (),
          stop: Callable[[], bool] | None = None) -> MoveResult:
    """Joint motion of ``robot`` (``sim.robot.RobotIndex``) to ``q_goal`` (7,) rad at ``speed`` rad/s (module doc).
    ``stop()`` True after a step ends the motion early (reached = False)."""
    q_goal = np.asarray(q_goal, np.float64)
    if q_goal.shape != (7,) or not np.all(np.isfinite(q_goal)):
        raise ValueError(f"q_goal must be a finite (7,) joint vector (rad), got {q_goal}")
    if not speed > 0 or not timeout > 0:
        raise ValueError(f"speed (rad/s) and timeout (s) must be > 0, got {speed}, {timeout}")
    dt = model.opt.timestep
    inc = speed * dt
    ref = robot.arm_q(data)
    traj = [object_positions(data, qpos_adr)]
    n_max = int(np.ceil(timeout / dt))
    reached = False
    n = 0
    for n in range(1, n_max + 1):
        d = q_goal - ref
        dist = float(np.linalg.norm(d))
        ref = q_goal.copy() if dist <= inc else ref + inc * d / dist
        data.ctrl[robot.actuator_ids] = ref
        mujoco.mj_step(model, data)
        for cb in callbacks:
            cb(model, data)
        traj.append(object_positions(data, qpos_adr))
        if dist <= inc and np.max(np.abs(robot.arm_q(data) - q_goal)) < tol:
            reached = True
            break
        if stop is not None and stop():
            break
    mujoco.mj_forward(model, data)  # poses (xpos, site_xpos) of the final qpos
    err = float(np.max(np.abs(robot.arm_q(data) - q_goal)))
    return MoveResult(reached, n, n * dt, np.stack(traj), err)


def hold(model: mujoco.MjModel, data: mujoco.MjData, robot, qpos_adr: np.ndarray, duration: float,
         callbacks: Sequence[Callable] = ()) -> MoveResult:
    """The robot holds still (servo references at the current joints) for ``duration`` s of physics; same record
    as :func:`movej` (reached = True, error = max |q - q_start| rad at the end): what the objects do with no robot
    motion (the evaluation's background, ``baselines.idle``)."""
    if not duration > 0:
        raise ValueError(f"duration must be > 0 s, got {duration}")
    q0 = robot.arm_q(data).copy()
    data.ctrl[robot.actuator_ids] = q0
    traj = [object_positions(data, qpos_adr)]
    n = int(np.ceil(duration / model.opt.timestep - 1e-9))
    for _ in range(n):
        mujoco.mj_step(model, data)
        for cb in callbacks:
            cb(model, data)
        traj.append(object_positions(data, qpos_adr))
    mujoco.mj_forward(model, data)
    return MoveResult(True, n, n * model.opt.timestep, np.stack(traj), float(np.max(np.abs(robot.arm_q(data) - q0))))


def path_lengths(trajectory: np.ndarray) -> np.ndarray:
    """(S,) summed per-step translation (m) of each object along ``trajectory`` (T, S, 3)."""
    t = np.asarray(trajectory)
    if t.ndim != 3 or t.shape[-1] != 3:
        raise ValueError(f"trajectory must be (T, S, 3), got {t.shape}")
    return np.linalg.norm(np.diff(t, axis=0), axis=-1).sum(0) if len(t) > 1 else np.zeros(t.shape[1])


def peak_speeds(trajectory: np.ndarray, dt: float) -> np.ndarray:
    """(S,) largest per-step speed |dp| / dt (m/s) of each object along ``trajectory`` (T, S, 3)."""
    t = np.asarray(trajectory)
    if len(t) < 2:
        return np.zeros(t.shape[1])
    return np.linalg.norm(np.diff(t, axis=0), axis=-1).max(0) / dt


def join(trajectories: Sequence[np.ndarray]) -> np.ndarray:
    """One trajectory of consecutive ones (each starts where the previous ended: its row 0 is dropped)."""
    parts = [t for t in trajectories if t is not None and len(t)]
    if not parts:
        raise ValueError("join: no trajectories")
    return np.concatenate([parts[0]] + [t[1:] for t in parts[1:]], 0)


def extraction_metrics(trajectory: np.ndarray, dt: float, target: int) -> dict[str, float]:
    """Metrics of an extraction (design section 4), non-target objects only: ``translation`` (sum of path lengths,
    m) and ``max_speed`` (sum of per-object peak speeds, m/s)."""
    keep = np.arange(np.asarray(trajectory).shape[1]) != int(target)
    return {"translation": float(path_lengths(trajectory)[keep].sum()),
            "max_speed": float(peak_speeds(trajectory, dt)[keep].sum())}
