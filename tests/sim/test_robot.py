"""Robot model (sim/robot.py): kinematics vs the Panda reference tree, tools, servos, bad input."""

import mujoco
import numpy as np
import pytest

from sim import robot as rb

Q_README = np.array([0, -np.pi / 4, 0, -np.pi / 2, 0, np.pi / 4, np.pi / 4])


def _site_pose(m, d, name):
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
    T = np.eye(4)
    T[:3, :3] = d.site_xmat[i].reshape(3, 3)
    T[:3, 3] = d.site_xpos[i]
    return T


@pytest.mark.parametrize("tool", ["i", "l"])
def test_flange_matches_reference_tree(panda_ref, tool):
    ref = mujoco.MjModel.from_xml_path(str(panda_ref))
    dref = mujoco.MjData(ref)
    m, d = rb.compile_with_q(rb.robot_spec(tool))
    idx = rb.RobotIndex.from_model(m)
    ref_q = np.array([ref.jnt_qposadr[mujoco.mj_name2id(ref, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i}")] for i in range(1, 8)])
    rng = np.random.default_rng(0)
    worst_pos, worst_rot = 0.0, 0.0
    for q in rng.uniform(rb.JOINT_LOWER, rb.JOINT_UPPER, size=(200, 7)):
        dref.qpos[ref_q] = q
        mujoco.mj_kinematics(ref, dref)
        d.qpos[idx.qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        Tr, Tm = _site_pose(ref, dref, "flange"), idx.T_world_flange(d)
        worst_pos = max(worst_pos, np.linalg.norm(Tr[:3, 3] - Tm[:3, 3]))
        worst_rot = max(worst_rot, np.abs(Tr[:3, :3] - Tm[:3, :3]).max())
        for i in range(1, 8):  # every link frame too
            br = mujoco.mj_name2id(ref, mujoco.mjtObj.mjOBJ_BODY, f"link{i}")
            bm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"panda/link{i}")
            np.testing.assert_allclose(d.xpos[bm], dref.xpos[br], atol=1e-6)
            np.testing.assert_allclose(d.xmat[bm], dref.xmat[br], atol=1e-6)
    assert worst_pos < 1e-5 and worst_rot < 1e-5, (worst_pos, worst_rot)


def test_joint_ranges_match_reference(panda_ref):
    ref = mujoco.MjModel.from_xml_path(str(panda_ref))
    m = rb.robot_spec("i").compile()
    for i in range(1, 8):
        jr = ref.jnt_range[mujoco.mj_name2id(ref, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i}")]
        jm = m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"panda/joint{i}")]
        np.testing.assert_allclose(jm, jr, atol=1e-6)
    assert np.all(rb.VELOCITY_LIMITS >= 2.1) and np.all(rb.VELOCITY_LIMITS <= 2.62)


def test_readme_configuration_and_tools():
    for tool, tip_in_flange in [("i", (0, 0, 0.134)), ("l", (0.07, 0, 0.12))]:
        m, d = rb.compile_with_q(rb.robot_spec(tool), Q_README)
        idx = rb.RobotIndex.from_model(m)
        Tf = idx.T_world_flange(d)
        np.testing.assert_allclose(Tf[:3, 3], [0.1361, 0.0, 0.8376], atol=1e-4)
        np.testing.assert_allclose(Tf[:3, 2], [0, 0, -1], atol=1e-9)  # z axis down
        Tt = idx.T_world_tip(d)
        np.testing.assert_allclose(np.linalg.inv(Tf) @ Tt[:, 3], list(tip_in_flange) + [1], atol=1e-9)
        np.testing.assert_allclose(Tt[:3, 2], Tf[:3, 2], atol=1e-9)  # cup points along the flange axis
    # the I tool tip: README says about (0.136, 0, 0.704)
    m, d = rb.compile_with_q(rb.robot_spec("i"), Q_README)
    np.testing.assert_allclose(rb.RobotIndex.from_model(m).T_world_tip(d)[:3, 3], [0.1361, 0, 0.7036], atol=2e-4)


def test_home_has_no_self_collision_and_random_rate_is_moderate():
    m, d = rb.compile_with_q(rb.robot_spec("i"))
    mujoco.mj_collision(m, d)
    assert d.ncon == 0
    rng = np.random.default_rng(1)
    hits = 0
    for q in rng.uniform(rb.JOINT_LOWER, rb.JOINT_UPPER, size=(300, 7)):
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        hits += any(c.dist < 0 for c in d.contact[: d.ncon])
    # the arm folds into itself/the floor for some random configurations, but not for most
    assert 5 < hits < 150, hits


def test_position_servo_tracks_target():
    m, d = rb.compile_with_q(rb.robot_spec("i"))
    idx = rb.RobotIndex.from_model(m)
    target = rb.Q_HOME + np.array([0.3, 0.2, -0.2, 0.3, 0.4, -0.3, 0.5])
    d.ctrl[idx.actuator_ids] = target
    for _ in range(int(2.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(idx.arm_q(d), target, atol=5e-3)
    assert np.abs(d.qvel[idx.dof_adr]).max() < 1e-2


def test_composes_with_other_bodies_and_welds():
    spec = rb.robot_spec("l")
    b = spec.worldbody.add_body(name="box", pos=[0.5, 0, 0.05])
    b.add_freejoint()
    b.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.05])
    names = rb.add_suction_welds(spec, ["box"])
    m, d = rb.compile_with_q(spec)
    idx = rb.RobotIndex.from_model(m)
    box = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "box")
    assert names == ["panda/suction/box"] and idx.welds == {box: m.eq(names[0]).id}
    assert not d.eq_active[idx.welds[box]]
    assert len(idx.geom_ids) >= len(rb.LINK_CAPSULES) + 3


def test_bad_input():
    with pytest.raises(ValueError, match="unknown suction tool"):
        rb.robot_spec("x")
    with pytest.raises(ValueError, match="base pose"):
        rb.robot_spec("i", base_pos=(0, 0))
    m, d = rb.compile_with_q(rb.robot_spec("i"))
    idx = rb.RobotIndex.from_model(m)
    with pytest.raises(ValueError, match="joint 4 .* violates"):
        idx.check_q(np.array([0, 0, 0, 0.5, 0, 1, 0]))
    with pytest.raises(ValueError, match="shape"):
        idx.check_q(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        idx.check_q(np.full(7, np.nan))
    with pytest.raises(ValueError, match="no .* named"):
        rb.RobotIndex.from_model(m, prefix="other/")
