"""ReorientBot labels recomputed independently for a few samples: the drop in native MuJoCo with a plain mj_step loop,
the IK solutions by MuJoCo's forward kinematics, collision flags by a fresh checker, transport paths re-checked
densely and their lengths summed again. A tiny hand-made pile (three objects resting on the table)."""

import mujoco
import numpy as np
import pytest

import jax
from sim import drops as sdrops
from sim import objects
from sim import robot as rb
from skills import planning as pl
from skills.reorientbot import grasps as gr
from skills.reorientbot import labels as lb
from skills.reorientbot import shelf
from skills.reorientbot import tasks as tk
from skills.safepicking import piles as sp

TP = tk.TaskParams()
LP = lb.LabelParams(samples=8)


@pytest.fixture(scope="module")
def setup():
    oset = objects.load_object_set("primitives")

    def rest(c, q, xy):
        R = gr.pose_matrix(np.r_[0, 0, 0, q])[:3, :3]
        return np.r_[xy, -np.min((shelf.object_vertices(oset.by_id(c)) @ R.T)[:, 2]) + 1e-4]

    cls = np.array([2, 5, 16], np.int32)  # cracker box and mustard (targets), wood block (distractor)
    quat = np.array([[0.707, 0, 0.707, 0], [0.653, 0.653, 0.271, 0.271], [1, 0, 0, 0]])
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    pos = np.stack([rest(c, q, xy) for c, q, xy in zip(cls, quat, [(-0.08, -0.05), (0.05, 0.08), (0.08, -0.08)])])
    piles = {0: sp.Pile(0, cls, quat, pos, np.ones(3, np.float32), True)}
    tasks = [tk.make_task(s, piles, oset, TP) for s in range(2)]
    pose, pstat = lb.pose_labels(tasks, oset, TP, LP, jax.random.PRNGKey(0), backend="mujoco")
    wp, wstat = lb.waypoint_labels(tasks[1], oset, TP, LP, jax.random.PRNGKey(1))
    return oset, piles, tasks, pose, pstat, wp, wstat


def test_tasks_follow_the_seed(setup):
    oset, piles, tasks, *_ = setup
    for t in tasks:
        assert t.status == 0 and t.thesis_id in tk.TARGET_THESIS_IDS and t.face_name in shelf.FACES
        assert piles[0].class_ids[t.target] in (2, 5)  # never the distractor
        again = tk.make_task(t.seed, piles, oset, TP)
        assert again.target == t.target and again.face == t.face
        np.testing.assert_array_equal(again.goal_pose, t.goal_pose)
        np.testing.assert_allclose(t.init_pose[:3], piles[0].pos[t.target] + [0.5, 0.0, 0.025])
    # no eligible target (visibility too low): an empty task, counted, no error
    low = {0: sp.Pile(0, piles[0].class_ids, piles[0].quat, piles[0].pos, np.full(3, 0.5, np.float32), True)}
    t = tk.make_task(0, low, oset, TP)
    assert tk.STATUS[t.status] == "no_target"
    d, st = lb.pose_labels([t], oset, TP, LP, jax.random.PRNGKey(0), backend="mujoco")
    assert d == {} and tk.STATUS[st[0]] == "no_target"
    with pytest.raises(ValueError, match="unknown shelf goal face 'top'; valid faces: front, right, left"):
        tk.TaskParams(faces=("top",))
    with pytest.raises(ValueError, match="unknown suction tool 'x'"):
        tk.TaskParams(tool="x")


def test_pose_label_shapes_and_definition(setup):
    *_, pose, pstat, _, _ = setup
    n = len(pose["label"])
    assert n == 2 * LP.samples and (pstat == 0).all()
    assert pose["q"].shape == (n, LP.approach_steps + 1, 7) and pose["grasp"].shape == (n, 6)
    np.testing.assert_array_equal(pose["label"], pose["settled"] & pose["ik_ok"] & pose["collision_free"])
    assert 0 < pose["label"].sum() < n  # both classes present at this size
    # grasp input: the point and the point 1 m along the tool z (= inward normal), object frame
    np.testing.assert_allclose(pose["grasp"][:, 3:] - pose["grasp"][:, :3], -pose["grasp_normal"], atol=1e-6)


def _release(oset, class_id, reo):
    """Release pose (7,) of a drop: the candidate lifted so its lowest hull vertex is release_gap above the table."""
    R = gr.pose_matrix(reo)[:3, :3]
    low = np.min((shelf.object_vertices(oset.by_id(class_id)) @ R.T)[:, 2]) + reo[2]
    out = np.array(reo, np.float64)
    out[2] += TP.table_z - low + LP.release_gap
    return out


def test_pose_label_drop_recomputed_with_plain_mj_step(setup):
    oset, _, _, pose, *_ = setup
    cfg = sdrops.DropConfig(table_z=TP.table_z, max_time=LP.drop_time)
    for s in [0, 5, 11]:
        cid = int(pose["class_id"][s])
        m = mujoco.MjModel.from_xml_string(sdrops.class_mjcf(oset.by_id(cid), cfg))
        d = mujoco.MjData(m)
        d.qpos[:] = _release(oset, cid, pose["reorient_pose"][s].astype(np.float64))
        for _ in range(int(round(LP.drop_time / cfg.timestep))):
            mujoco.mj_step(m, d)
        got = pose["settled_pose"][s].astype(np.float64)
        assert np.linalg.norm(d.qpos[:3] - got[:3]) < 3e-3, (s, d.qpos[:3], got[:3])
        dq = min(np.linalg.norm(d.qpos[3:] - got[3:]), np.linalg.norm(d.qpos[3:] + got[3:]))
        assert 4 * np.arcsin(min(dq / 2, 1.0)) < np.deg2rad(3.0)
        # at rest on the table: lowest hull vertex at table height
        R = gr.pose_matrix(got)[:3, :3]
        low = np.min((shelf.object_vertices(oset.by_id(cid)) @ R.T)[:, 2]) + got[2]
        assert abs(low - TP.table_z) < 3e-3


def _fk_tip(scene, q):
    d = mujoco.MjData(scene.model)
    d.qpos[scene.robot.qpos_adr] = q
    mujoco.mj_kinematics(scene.model, d)
    return scene.robot.T_world_tip(d)


def test_pose_label_ik_by_forward_kinematics_and_collisions_rechecked(setup):
    oset, _, tasks, pose, *_ = setup
    scenes = {t.seed: tk.TaskScene(t, oset, TP) for t in tasks}
    S = LP.approach_steps
    checked_pos = checked_neg = 0
    for s in range(len(pose["label"])):
        if not pose["ik_ok"][s]:
            continue
        sc = scenes[int(pose["seed"][s])]
        T = gr.pose_matrix(pose["settled_pose"][s].astype(np.float64))
        p = T[:3, :3] @ pose["grasp_point"][s] + T[:3, 3]
        n = T[:3, :3] @ pose["grasp_normal"][s]
        for k in range(S + 1):
            Tt = _fk_tip(sc, pose["q"][s, k].astype(np.float64))
            want = p + LP.pregrasp * (1 - k / S) * n
            assert np.linalg.norm(Tt[:3, 3] - want) < 1.5e-3, (s, k)
            assert np.arccos(np.clip(Tt[:3, 2] @ -n, -1, 1)) < np.deg2rad(1.5)
        # collisions re-checked with a fresh checker holding the settled object
        fresh = pl.CollisionChecker(sc.model, sc.data)
        a = sc.target_adr
        fresh.data.qpos[a : a + 7] = pose["settled_pose"][s]
        mujoco.mj_kinematics(fresh.model, fresh.data)
        contact = [(sc.robot.cup_body, sc.target_body)]
        free = all(fresh.is_valid(pose["q"][s, k].astype(np.float64), allowed=contact if k == S else ()) for k in range(S + 1))
        assert free == bool(pose["collision_free"][s])
        checked_pos += free
        checked_neg += not free
    assert checked_pos > 0


def test_waypoint_labels_recomputed(setup):
    oset, _, tasks, _, _, wp, wstat = setup
    t = tasks[1]
    sc = tk.TaskScene(t, oset, TP)
    n = len(wp["graspable"])
    assert wstat == 0 and n == LP.samples
    g, p, r = wp["graspable"], wp["placable"], wp["reorientable"]
    assert np.all(p <= g) and np.all(r <= p) and r.sum() > 0
    assert np.isfinite(wp["length"]).tolist() == r.astype(bool).tolist()
    off = wp["path_offset"]
    assert off[0] == 0 and off[-1] == len(wp["transport"]) and len(off) == n + 1
    T_init = gr.pose_matrix(t.init_pose)
    verts = shelf.object_vertices(oset.by_id(t.class_id))
    placed = 0
    for s in range(n):
        qg = wp["q_grasp"][s].astype(np.float64)
        Tg = _fk_tip(sc, qg)
        pw = T_init[:3, :3] @ wp["grasp_point"][s] + T_init[:3, 3]
        nw = T_init[:3, :3] @ wp["grasp_normal"][s]
        if g[s]:  # grasp IK by forward kinematics, collision-free (cup on the target allowed)
            assert np.linalg.norm(Tg[:3, 3] - pw) < 1.5e-3 and np.arccos(np.clip(Tg[:3, 2] @ -nw, -1, 1)) < np.deg2rad(1.5)
            assert sc.checker.is_valid(qg, allowed=[(sc.robot.cup_body, sc.target_body)])
        if p[s]:  # the object held at the grasp lands within the place tolerance of the reorientation pose, upright
            # as planned (1 deg), its lowest hull vertex at most max_penetration into the table
            T_obj = _fk_tip(sc, wp["q_place"][s].astype(np.float64)) @ np.linalg.inv(Tg) @ T_init
            want = gr.pose_matrix(wp["reorient_pose"][s].astype(np.float64))
            assert np.linalg.norm(T_obj[:3, 3] - want[:3, 3]) < LP.place_tolerance + 3e-3
            assert np.arccos(np.clip((np.trace(want[:3, :3].T @ T_obj[:3, :3]) - 1) / 2, -1, 1)) < np.deg2rad(2.0)
            low = np.min(verts @ T_obj[:3, :3].T + T_obj[:3, 3], axis=0)[2]
            assert TP.table_z - low < LP.max_penetration + 1e-3
            placed += 1
        if not r[s]:
            assert off[s + 1] == off[s]
            continue
        path = wp["transport"][off[s] : off[s + 1]].astype(np.float64)
        np.testing.assert_allclose(path[-1], wp["q_place"][s], atol=1e-6)
        # the pre-place (end of the RRT path) is preplace_height above the place reached
        above = _fk_tip(sc, path[-1])[:3, 3] + [0, 0, LP.preplace_height]
        np.testing.assert_allclose(_fk_tip(sc, path[-2])[:3, 3], above, atol=1.5e-3)
        # the first waypoint is the post-grasp: the grasp lifted straight up or (retreat) backed out along the cup
        # and raised, the latter only where the tip does not end lower than it started
        np.testing.assert_allclose(path[0], wp["q_post"][s], atol=1e-6)
        if wp["retreat"][s]:
            assert LP.retreat_clearance - LP.lift * Tg[2, 2] >= 0.0
            want = Tg[:3, 3] - LP.lift * Tg[:3, 2] + [0, 0, LP.retreat_clearance]
        else:
            want = Tg[:3, 3] + [0, 0, LP.lift]
        np.testing.assert_allclose(_fk_tip(sc, path[0])[:3, 3], want, atol=1.5e-3)
        # dense re-check (5 mrad) with the attached object; the held object may touch the table only at the end
        att = pl.Attachment(sc.target_body, np.linalg.inv(Tg) @ T_init)
        fresh = pl.CollisionChecker(sc.model, sc.data)
        ok, bad = fresh.motion_valid(path[:-1], att, resolution=0.005)
        assert ok, (s, bad)
        ok, _ = fresh.motion_valid(path[-2:], att, allowed=[(sc.target_body, 0)], resolution=0.005)
        assert ok
        np.testing.assert_allclose(wp["length"][s], np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)), rtol=1e-5)
    assert placed >= r.sum()


def test_waypoint_post_grasp_is_the_planners(setup):
    """The labels' post-grasp is the planner's: the labels' grasp configurations, and three hand-made ones at the
    reorientation spot (cup down, horizontal low beside an object: no straight lift, tilted up), go through the
    planner's grasp approach (``planner._grasp_approach`` on the task's planning scene, its own PRNG keys) and give
    the labels' post-grasp feasibility and fallback flags; where solved, both post-grasp tips (MuJoCo forward
    kinematics) agree within the IK tolerance. The hand-made ones take the labels' call with their parameters."""
    from skills import kinematics as kin
    from skills.reorientbot import planner as P
    from skills.reorientbot import reorient_ik as rik
    from tests.skills.reorientbot.test_reorientbot_planner import _frame

    oset, _, tasks, _, _, wp, _ = setup
    task = tasks[1]
    scene = P.ReorientScene(task, oset, TP)
    sc = tk.TaskScene(task, oset, TP)
    p = P.PlannerParams()
    assert (p.lift, p.retreat_clearance) == (LP.lift, LP.retreat_clearance)
    T = np.stack([_frame([0.5, -0.4, 0.25], [0, 0, -1]), _frame([0.471, -0.464, 0.05], [0.71, -0.7, 0.0]),
                  _frame([0.471, -0.464, 0.05], [0.66, -0.66, 0.35])])
    q_hand, ok_hand = scene.ik(T, rb.Q_HOME, False, p.ik_batch)
    assert ok_hand.all()
    kp = kin.make_params(TP.tool, range_fraction=pl.PLANNING_RANGE_FRACTION)
    T_hand = np.asarray(kin.tip_pose(kp, q_hand.astype(np.float32)), np.float64)
    q_l, ok_l, re_l = rik.post_grasp(kp, T_hand, q_hand, jax.random.PRNGKey(5), LP.lift, LP.retreat_clearance,
                                     LP.ik_batch)
    q_g = np.concatenate([wp["q_grasp"].astype(np.float64), q_hand])
    label_ok = np.concatenate([wp["post_ok"].astype(bool), ok_l])
    label_re = np.concatenate([wp["retreat"].astype(bool), re_l])
    label_q = np.concatenate([wp["q_post"].astype(np.float64), q_l])
    _, _, _, q_post, post_ok, retreat, _ = P._grasp_approach(scene, q_g, p)
    np.testing.assert_array_equal(post_ok, label_ok)
    np.testing.assert_array_equal(retreat, label_re)
    assert label_re[-2] and not label_re[-3] and not label_re[-1]  # the fallback happened where it should
    for s in np.flatnonzero(label_ok):
        a, b = _fk_tip(sc, q_post[s]), _fk_tip(sc, label_q[s])
        assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 2.5e-3, s
        assert np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)) < np.deg2rad(2.5), s


def test_pose_labels_on_mjx_rest_on_the_table(setup):
    """The same pose labels with the drops on MJX (JAX, the GPU path; padded batch): settled poses rest on the table,
    the label keeps its definition, and resting poses agree with native MuJoCo for most drops (drops are chaotic)."""
    oset, _, tasks, pose, *_ = setup
    lp = lb.LabelParams(samples=4)
    d, st = lb.pose_labels(tasks[:1], oset, TP, lp, jax.random.PRNGKey(0), backend="mjx", pad_to=8)
    assert (st == 0).all() and len(d["label"]) == 4 and d["settled"].all()
    np.testing.assert_array_equal(d["label"], d["settled"] & d["ik_ok"] & d["collision_free"])
    for s in range(4):
        got = d["settled_pose"][s].astype(np.float64)
        R = gr.pose_matrix(got)[:3, :3]
        low = np.min((shelf.object_vertices(oset.by_id(int(d["class_id"][s]))) @ R.T)[:, 2]) + got[2]
        assert abs(low - TP.table_z) < 3e-3
    n, _ = lb.pose_labels(tasks[:1], oset, TP, lp, jax.random.PRNGKey(0), backend="mujoco")
    np.testing.assert_allclose(n["reorient_pose"], d["reorient_pose"])  # same candidates
    close = np.linalg.norm(n["settled_pose"][:, :3] - d["settled_pose"][:, :3], axis=1) < 5e-3
    assert close.sum() >= 2
