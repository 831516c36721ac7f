"""Suction switch, pick / place skills and the end-to-end demo (skills/suction.py, skills/pick_place.py,
experiments/demo_pick_place.py)."""

import json

import mujoco
import numpy as np
import pytest

from sim import objects as sobj
from sim import robot as rb
from skills import pick_place as pp
from skills import suction as sc
from skills.planning import body_pose


@pytest.fixture(scope="module")
def object_set():
    return sobj.load_object_set("primitives")


def _one_object_cell(object_set, name="009_gelatin_box", xy=(0.5, 0.05)):
    cls = object_set.by_name(name)
    z = -float(cls.visual_mesh.vertices[:, 2].min()) + 1e-3
    side = pp.Container("side", (0.25, 0.48))
    wc = pp.Workcell([cls], np.array([[1.0, 0, 0, 0]]), np.array([[xy[0], xy[1], z]]), [side], object_set,
                     cfg=pp.SkillConfig(n_candidates=16), seed=0)
    wc.step(0.3)
    return wc


def _tilted_down(p, tilt):
    """Tip pose at p with the cup axis tilted by ``tilt`` rad from straight down (about world x)."""
    c, s = np.cos(tilt), np.sin(tilt)
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = p
    return T


def test_suction_engages_only_within_20_degrees_and_holds_through_motion(object_set):
    wc = _one_object_cell(object_set)
    body = int(wc.info.body_ids[0])
    top = wc.data.xpos[body].copy()
    cls = object_set.by_id(int(wc.info.slot_class_ids[0]))
    top[2] = wc.data.xpos[body][2] + float(cls.visual_mesh.vertices[:, 2].max())
    q_home = wc.q()
    results = {}
    for tilt_deg in (0.0, 15.0, 30.0):
        T = _tilted_down(top - np.array([0, 0, 0.001]), np.deg2rad(tilt_deg))
        r = wc.ik_batch(T[None], q_home, free_axis=True)  # the axis tilt is constrained, its roll is free
        assert r.success[0], tilt_deg
        d = mujoco.MjData(wc.model)
        d.qpos[:] = wc.data.qpos
        rb.set_initial_arm_qpos(wc.model, d, r.q[0])  # kinematic placement; mj_forward finds the contacts
        s = sc.Suction(wc.model, wc.robot)
        s.arm()
        angles = s.contact_angle(d)
        assert body in angles and abs(np.degrees(angles[body]) - tilt_deg) < 2.0, (tilt_deg, angles)
        s(wc.model, d)
        results[tilt_deg] = s.attached == body
        s.release(d)
        assert not d.eq_active.any()
    assert results == {0.0: True, 15.0: True, 30.0: False}

    # full skill: pick, carry (object rigidly follows the cup), release in the container
    assert wc.pick(0)
    assert wc.suction.attached == body
    T_rel0 = wc.suction.attachment(wc.data).T_cup_obj
    dev = []

    def watch(m, d):
        if wc.suction.attached == body:
            dev.append(np.linalg.norm((np.linalg.inv(body_pose(d, wc.robot.cup_body)) @ body_pose(d, body))[:3, 3]
                                      - T_rel0[:3, 3]))

    wc.callbacks.append(watch)
    z_before = wc.data.xpos[body][2]
    assert wc.place_in("side")
    assert len(dev) > 100 and max(dev) < 3e-3  # held through the transport (mm-level compliance)
    assert wc.suction.attached == -1 and not wc.data.eq_active.any()
    # released: the object stays in the container while the cup went up
    gap = np.linalg.norm(wc.data.xpos[wc.robot.cup_body] - wc.data.xpos[body])
    assert gap > 0.08 and wc.containers["side"].contains(wc.data.xipos[body])
    assert wc.data.xpos[body][2] < z_before + 0.05
    kinds = [e["kind"] for e in wc.log]
    assert any(k.startswith("transport") for k in kinds) and all(
        e["planned"] for e in wc.log if e["kind"].startswith(("to_pregrasp", "transport")))
    with pytest.raises(ValueError, match="held object"):
        wc.place_in("side")
    with pytest.raises(ValueError, match="unknown container"):
        wc.suction.attach(wc.data, body)
        wc.place_in("nowhere")


def test_unreachable_object_is_a_clean_failure(object_set):
    wc = _one_object_cell(object_set, xy=(1.6, 0.0))  # 1.6 m away: out of reach
    assert not wc.pick(0)
    assert wc.log[-1]["kind"] == "pick" and not wc.log[-1]["success"]
    assert "no feasible grasp" in wc.log[-1]["message"]
    with pytest.raises(ValueError, match="suction welds"):
        sc.Suction(rb.robot_spec("i").compile(), rb.RobotIndex.from_model(rb.robot_spec("i").compile()))


def test_demo_end_to_end_small(tmp_path):
    from experiments import demo_pick_place as demo

    out = tmp_path / "demo"
    summary = demo.main([f"out={out}", "n_objects=3", "width=96", "height=72", "fps=5", "max_frames=40",
                         "n_candidates=16"])
    assert summary["n_piles"] == 1 and summary["n_success"] == 1
    log = json.loads((out / "pile_0" / "log.json").read_text())
    assert log["success"] and log["n_plans"] >= 3 and all(t > 0 for t in log["planning_times"])
    assert (out / "pile_0" / "video.gif").stat().st_size > 1000
    assert len(list((out / "pile_0").glob("key_*.png"))) >= 4
    assert json.loads((out / "summary.json").read_text())["planning_time_median_s"] > 0


def test_release_poses_cover_the_floor_farthest_spot_first():
    from skills import containers as ct

    cont = ct.Container("c", (0.3, -0.4), half_size=(0.12, 0.1))
    # a held box 6 x 4 cm, 5 cm tall, hanging 2.5 to 7.5 cm below the tip (cup frame z points down)
    g = np.stack(np.meshgrid([-0.03, 0.03], [-0.02, 0.02], [0.025, 0.075], indexing="ij"), -1).reshape(-1, 3)
    occupied = np.array([[0.3 + 0.1, -0.4 + 0.08]])
    T_place, T_pre = ct.release_poses(cont, g, occupied, drop=0.03)
    assert T_place.shape == T_pre.shape == (4 * 9, 4, 4)
    np.testing.assert_allclose(T_place[:, :3, :3], np.broadcast_to(np.diag([1.0, -1, -1]), (36, 3, 3)), atol=0)
    np.testing.assert_allclose(T_pre[:, 2, 3] - T_place[:, 2, 3], 0.12, atol=1e-12)
    np.testing.assert_allclose(T_pre[:, :2, 3], T_place[:, :2, 3], atol=0)
    # lowest release: object bottom (tip z - 7.5 cm) 3 cm over the 1 cm floor plate; heights +0, 6, 12, 20 cm
    np.testing.assert_allclose(np.unique(np.round(T_place[:, 2, 3], 9)),
                               0.01 + 0.03 + 0.075 + np.array([0, 0.06, 0.12, 0.2]))
    # the footprint (radius 3.6 cm about the cup axis) stays 1 cm inside the walls (spots rounded to 0.1 mm)
    r = np.hypot(0.03, 0.02)
    off = np.abs(T_place[:, :2, 3] - cont.center)
    assert np.all(off <= np.array(cont.half_size) - r - 0.01 + 5e-5)
    np.testing.assert_allclose(off.max(0), np.array(cont.half_size) - r - 0.01, atol=5e-5)
    d = np.linalg.norm(T_place[:9, :2, 3] - occupied, axis=1)  # the first 9: one height, farthest spot first
    assert np.all(np.diff(d) <= 1e-12)
    np.testing.assert_allclose(d[0], np.linalg.norm([0.1 + 0.12 - r - 0.01, 0.08 + 0.1 - r - 0.01]), atol=1e-4)
    assert all(cont.contains(T[:3, 3] - [0, 0, 0.075]) for T in T_place[:9])


def test_contact_monitor_reports_the_penetration_the_physics_sees(object_set):
    wc = _one_object_cell(object_set)
    body = int(wc.info.body_ids[0])
    cls = object_set.by_id(int(wc.info.slot_class_ids[0]))
    top_z = wc.data.xpos[body][2] + float(cls.visual_mesh.vertices[:, 2].max())  # box top face (object upright)
    name = lambda b: mujoco.mj_id2name(wc.model, mujoco.mjtObj.mjOBJ_BODY, b)
    pair = "|".join(name(b) for b in sorted((body, int(wc.robot.cup_body))))
    mon = wc.exec.monitor
    states = []
    for depth in (0.004, 0.0004):
        T = _tilted_down(np.append(wc.data.xpos[body][:2], top_z - depth), 0.0)
        r = wc.ik_batch(T[None], wc.q(), free_axis=True)
        assert r.success[0]
        d = mujoco.MjData(wc.model)
        d.qpos[:] = wc.data.qpos
        rb.set_initial_arm_qpos(wc.model, d, r.q[0])
        # the cup sphere's lowest point is the tip site (cup axis vertical): its depth below the top face
        tip = d.site_xpos[wc.robot.tip_site]
        assert d.site_xmat[wc.robot.tip_site].reshape(3, 3)[2, 2] < -0.9998
        expect = top_z - tip[2]
        mon.reset()
        mon(wc.model, d)
        got = mon.summary()
        states.append(d)
        if expect > 1.2e-3:
            assert abs(got[pair] - expect) < 2e-4, (got, expect)
        else:
            assert pair not in got, got  # shallower than min_depth (1 mm)
    d = states[0]  # 4 mm deep, reported above
    wc.suction.attach(d, body)  # held: the object against the cup holding it is no penetration to report
    mon.reset()
    mon(wc.model, d)
    assert pair not in mon.summary()
    wc.suction.release(d)
    mon.reset()
    mon(wc.model, d)
    assert pair in mon.summary()
