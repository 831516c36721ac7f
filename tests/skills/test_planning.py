"""OMPL RRT-Connect planning with MuJoCo collision checks, time parameterisation, trajectory execution."""

import mujoco
import numpy as np
import pytest

from sim import robot as rb
from skills import planning as pl

Q_LEFT = np.array([0.9, 0.5, 0.0, -1.5, 0.0, 2.0, 0.8])
Q_RIGHT = np.array([-0.9, 0.5, 0.0, -1.5, 0.0, 2.0, 0.8])


def _wall_scene(q0=Q_LEFT, free_box=None):
    """Robot + a wall in front of it between Q_LEFT and Q_RIGHT (+ an optional free box: pos)."""
    spec = rb.robot_spec("i")
    b = spec.worldbody.add_body(name="wall", pos=[0.5, 0.0, 0.25])
    b.add_geom(name="wall", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.3, 0.25])
    if free_box is not None:
        fb = spec.worldbody.add_body(name="free_box", pos=list(free_box))
        fb.add_freejoint()
        fb.add_geom(name="free_box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03], mass=0.05)
    return rb.compile_with_q(spec, q0)


def test_planning_bounds():
    lo, hi = pl.planning_bounds()
    np.testing.assert_allclose(hi - lo, 0.96 * (rb.JOINT_UPPER - rb.JOINT_LOWER))
    np.testing.assert_allclose(lo + hi, rb.JOINT_LOWER + rb.JOINT_UPPER)


def test_time_parameterization_analytic():
    path = np.zeros((3, 7))
    path[1, 0] = 1.2  # 1.2 rad on joint 1: 1 s cruise at 1.2 rad/s + ramps of 0.24 s (accel 5)
    path[2, 0], path[2, 3] = 1.2, 0.05  # short segment: triangle profile, 2 sqrt(0.05 / 5) = 0.2 s
    traj = pl.time_parameterize(path, speed=1.2, accel=5.0)
    np.testing.assert_allclose(traj.times, [0.0, 1.0 + 0.24, 1.24 + 0.2], atol=1e-9)
    t = np.linspace(0, traj.duration, 2001)
    q, qd = traj.sample(t)
    assert np.abs(qd).max() <= 1.2 + 1e-9
    np.testing.assert_allclose(q[0], path[0]), np.testing.assert_allclose(q[-1], path[-1], atol=1e-12)
    np.testing.assert_allclose(traj.sample(traj.times[1])[0], path[1], atol=1e-12)
    # velocity is the derivative of position
    np.testing.assert_allclose(np.gradient(q[:, 0], t), qd[:, 0], atol=2e-2)
    # stays on the straight segments
    assert np.all(q[t <= traj.times[1], 3] == 0)
    with pytest.raises(ValueError, match="velocity limits"):
        pl.time_parameterize(path, speed=3.0)
    with pytest.raises(ValueError, match="shape"):
        pl.time_parameterize(np.zeros((3, 6)))


def test_plan_around_wall_is_collision_free_dense():
    m, d = _wall_scene()
    checker = pl.CollisionChecker(m, d, clearance=0.01)
    # the straight joint-space line hits the wall
    assert not checker.motion_valid(np.stack([Q_LEFT, Q_RIGHT]), resolution=0.02)[0]
    res = pl.plan(checker, Q_LEFT, Q_RIGHT, timeout=10.0, seed=3)
    assert res.success, res.message
    assert res.planning_time < 10.0 and res.n_checks > 0
    np.testing.assert_allclose(res.path[0], Q_LEFT), np.testing.assert_allclose(res.path[-1], Q_RIGHT)
    lo, hi = pl.planning_bounds()
    assert np.all(res.path >= lo - 1e-9) and np.all(res.path <= hi + 1e-9)
    # independent dense re-check with a fresh checker (zero clearance) at 0.005 rad steps
    fresh = pl.CollisionChecker(m, d)
    ok, bad = fresh.motion_valid(res.path, resolution=0.005)
    assert ok, bad


def test_plan_bad_requests():
    m, d = _wall_scene()
    checker = pl.CollisionChecker(m, d)
    q_in_wall = np.array([0.0, 0.9, 0.0, -1.0, 0.0, 1.8, 0.8])  # arm reaches through the wall
    assert checker.collisions(q_in_wall)
    res = pl.plan(checker, q_in_wall, Q_RIGHT, timeout=1.0)
    assert not res.success and "start state in collision" in res.message and "wall" in res.message
    assert res.path.shape == (0, 7)
    res = pl.plan(checker, Q_LEFT, q_in_wall, timeout=1.0)
    assert not res.success and "goal state in collision" in res.message
    q_edge = Q_RIGHT.copy()
    q_edge[0] = 0.99 * rb.JOINT_UPPER[0]  # legal for the hardware, outside the 96% planning bounds
    res = pl.plan(checker, Q_LEFT, q_edge, timeout=1.0)
    assert not res.success and "outside the planning bounds" in res.message
    q_bad = Q_RIGHT.copy()
    q_bad[3] = 0.3  # joint 4 must be negative
    with pytest.raises(ValueError, match="joint 4"):
        pl.plan(checker, Q_LEFT, q_bad)


def test_execute_tracks_and_reports_object_motion():
    # a free box resting where the arm sweeps: executing the straight (unplanned) line pushes it
    m, d = _wall_scene(free_box=(0.3, 0.45, 0.03))
    box = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "free_box")
    for _ in range(100):
        mujoco.mj_step(m, d)
    q_low = np.array([0.0, 0.75, 0.0, -1.8, 0.0, 2.55, 0.8])
    checker = pl.CollisionChecker(m, d)
    assert checker.is_valid(Q_LEFT)
    # sweep the cup sideways at 3 cm height through the box (both ends collision-free, the middle is not)
    q_a = np.array([0.886, 0.319, -0.009, -2.49, 0.008, 2.81, 0.8])
    q_b = np.array([1.02, 0.649, 0.06, -1.871, -0.062, 2.519, 0.8])
    assert checker.is_valid(q_a) and checker.is_valid(q_b)
    assert checker.motion_valid(np.stack([Q_LEFT, q_a]), resolution=0.01)[0]
    assert not checker.motion_valid(np.stack([q_a, q_b]), resolution=0.01)[0]
    pl.execute(m, d, pl.time_parameterize(np.stack([Q_LEFT, q_a])))
    path = np.stack([q_a, q_b])
    traj = pl.time_parameterize(path)
    res = pl.execute(m, d, traj)
    assert res.object_motion["free_box"][0] > 0.01  # pushed
    # a collision-free motion away from everything leaves the box alone and tracks the servo targets
    T_box = d.xpos[box].copy()
    back = pl.time_parameterize(np.stack([rb.RobotIndex.from_model(m).arm_q(d), Q_LEFT]))
    res2 = pl.execute(m, d, back, settle=0.5)
    assert res2.max_tracking_error < 0.05 and res2.final_error < 5e-3
    assert res2.max_velocity < 1.2 * 1.25
    assert res2.object_motion["free_box"][0] < 2e-3
    np.testing.assert_allclose(d.xpos[box], T_box, atol=2e-3)
    with pytest.raises(ValueError, match="starts .* away"):
        pl.execute(m, d, pl.time_parameterize(np.stack([q_low, Q_LEFT])))
