"""ReorientBot shelf goal: geometry, tiling, goal / pre-place poses, MuJoCo contacts (primitives set: embedded)."""

import math

import jax
import mujoco
import numpy as np
import pytest

from mf import geometry as geo
from sim import objects, scene
from skills.reorientbot import shelf
from skills.reorientbot import tasks as tk
from skills.safepicking import piles as sp

CLASSES = (2, 3, 5, 15, 9, 14)  # cracker, sugar, mustard, drill (design table) + potted meat can, mug (derived)


@pytest.fixture(scope="module")
def oset():
    return objects.load_object_set("primitives")


def _world_vertices(verts, pose):
    R = np.asarray(geo.quat_to_mat(np.asarray(pose[3:], np.float32)), np.float64)
    return verts @ R.T + pose[:3]


def _in_box(pts, T, half, tol=1e-6):
    local = (pts - T[:3, 3]) @ T[:3, :3]
    return np.all(np.abs(local) <= half + tol, axis=-1)


def _aabb(verts, pose):
    v = _world_vertices(verts, pose)
    return v.min(0), v.max(0)


@pytest.mark.parametrize("cid", CLASSES)
@pytest.mark.parametrize("face", list(shelf.FACES))
def test_goal_inside_compartment_and_copies_disjoint(oset, cid, face):
    obj = oset.by_id(cid)
    L = shelf.shelf_layout(obj, face, key=jax.random.key(cid))
    v = shelf.object_vertices(obj)
    assert np.all(_in_box(_world_vertices(v, L.goal_pose), L.region_T, L.region_half))
    for p in L.copy_poses:
        assert np.all(_in_box(_world_vertices(v, p), L.region_T, L.region_half))
    # no hull vertex inside any board (boards are convex boxes, the object's hulls convex: a strict separation
    # of the AABBs is checked below; here the vertex test catches a wrong board placement)
    for p in [L.goal_pose, *L.copy_poses]:
        for Tb, hb in zip(L.board_T, L.board_half):
            assert not np.any(_in_box(_world_vertices(v, p), Tb, hb, tol=-1e-6))
    # copies and goal: world AABBs (the shelf is axis-aligned after its -90 deg yaw) separated by >= gap
    boxes = [_aabb(v, p) for p in [L.goal_pose, *L.copy_poses]]
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            sep = np.max(np.maximum(boxes[j][0] - boxes[i][1], boxes[i][0] - boxes[j][1]))
            assert sep >= 0.01 - 1e-6, (i, j, sep)
    # goal is in the front column; pre-place 0.3 m out of the opening (world -y)
    assert L.goal_slot[0] == L.grid[0] - 1
    np.testing.assert_allclose(L.preplace_pose[:3] - L.goal_pose[:3], [0.0, -0.3, 0.0], atol=1e-9)
    np.testing.assert_allclose(L.preplace_pose[3:], L.goal_pose[3:], atol=1e-12)
    # every copy has the goal's orientation
    for p in L.copy_poses:
        assert abs(abs(np.dot(p[3:], L.goal_pose[3:])) - 1.0) < 1e-6


def test_shelf_geometry_and_frame(oset):
    p = shelf.ShelfParams()
    L = shelf.shelf_layout(oset.by_id(2), "front", p)
    assert L.board_T.shape == (15, 4, 4) and L.board_half.shape == (15, 3)
    # top compartment: centre at shelf-frame z = 0.01 + 2 * 0.31 + 0.15 = 0.78, world (0, 0.7, 0.025 + 0.78)
    np.testing.assert_allclose(L.region_T[:3, 3], [0.0, 0.7, 0.805], atol=1e-12)
    np.testing.assert_allclose(L.region_half, [0.125, 0.3, 0.15])
    # shelf x (opening) -> world -y; back board behind the region (world +y), bottom board below it
    np.testing.assert_allclose(L.T_world_shelf[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)
    names = list(L.board_names)
    back = L.board_T[names.index("c2_back")][:3, 3]
    np.testing.assert_allclose(back, [0.0, 0.825, 0.805], atol=1e-12)
    bottom = L.board_T[names.index("c2_bottom")]
    np.testing.assert_allclose(bottom[:3, 3], [0.0, 0.7, 0.655], atol=1e-12)
    # goal rests clearance (2 mm) above the bottom board's top face (0.655 + 0.005)
    v = shelf.object_vertices(oset.by_id(2))
    assert abs(_world_vertices(v, L.goal_pose)[:, 2].min() - (0.66 + p.clearance)) < 1e-6


def test_canonical_orientations(oset):
    q = shelf.canonical_quaternion(3)
    np.testing.assert_allclose(q, [math.cos(math.radians(2.5)), 0, 0, math.sin(math.radians(2.5))], atol=1e-6)
    # drill: roll-pitch-yaw (0, 90, 90) deg -> object x axis points down (-z): the YCB frame's chuck (-x) up
    R = np.asarray(geo.quat_to_mat(shelf.canonical_quaternion(15)))
    np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-6)
    # the primitive drill's chuck is toward +x: turned 180 deg about y first, so its +x goes up, -y (handle) to +x
    R = np.asarray(geo.quat_to_mat(shelf.canonical_quaternion(15, shelf.object_vertices(oset.by_id(15)))))
    np.testing.assert_allclose(R[:, 0], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(R[:, 1], [-1, 0, 0], atol=1e-6)
    # derived: potted meat can (extents 0.097, 0.05, 0.082): object z stays up, the shorter horizontal axis (y)
    # toward the opening (+x); the mug (handle along x: x extent 0.1125 > y 0.08 > z 0.095) also stands on its base
    for cid in (9, 14):
        v = shelf.object_vertices(oset.by_id(cid))
        R = np.asarray(geo.quat_to_mat(shelf.canonical_quaternion(cid, v)), np.float64)
        assert abs(np.linalg.det(R) - 1) < 1e-5
        np.testing.assert_allclose(R[:, 2], [0, 0, 1], atol=1e-6)
        ext = np.ptp(v @ R.T, axis=0)
        assert ext[0] == pytest.approx(np.ptp(v[:, :2], 0).min(), abs=1e-6)
        assert ext[2] == pytest.approx(np.ptp(v[:, 2]), abs=1e-6)
    with pytest.raises(ValueError, match="canonical orientation"):
        shelf.canonical_quaternion(9)


def _settle_on_plane(obj, quat, seconds=1.5):
    """Native MuJoCo, independent of the module: the class's hulls as one free body dropped 1 mm above a plane at
    ``quat``; returns (settled quaternion, linear speed m/s, angular speed rad/s)."""
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.002
    g = spec.worldbody.add_geom()
    g.type, g.size, g.friction = mujoco.mjtGeom.mjGEOM_PLANE, [1.0, 1.0, 0.1], [0.7, 0.005, 0.0001]
    b = spec.worldbody.add_body()
    b.add_freejoint()
    for k, h in enumerate(obj.hulls):
        m = spec.add_mesh()
        m.name, m.uservert = f"h{k}", np.asarray(h, np.float64).reshape(-1).tolist()
        gg = b.add_geom()
        gg.type, gg.meshname, gg.friction = mujoco.mjtGeom.mjGEOM_MESH, m.name, [0.7, 0.005, 0.0001]
    model = spec.compile()
    data = mujoco.MjData(model)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, np.float64))
    low = (np.concatenate(obj.hulls) @ R.reshape(3, 3).T)[:, 2].min()
    data.qpos[:3], data.qpos[3:7] = [0.0, 0.0, 0.001 - low], quat
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    return data.qpos[3:7].copy(), float(np.linalg.norm(data.qvel[:3])), float(np.linalg.norm(data.qvel[3:]))


def _check_canonical_rests_upright(oset, set_name, chuck_axis):
    """Every class's canonical pose rests (settled, slow) with its designated up axis within 15 deg of world z:
    object z (YCB frames), the drill's chuck axis ``chuck_axis`` (object frame). The design's target classes and
    their stand-ins move by less than 10 deg."""
    targets = {sp.CLASS_MAP[set_name][t] for t in tk.TARGET_THESIS_IDS}
    for obj in oset:
        q0 = shelf.canonical_quaternion(obj.class_id, shelf.object_vertices(obj))
        q1, v, w = _settle_on_plane(obj, q0)
        assert v < 0.01 and w < 0.1, (obj.name, v, w)
        up = np.asarray(chuck_axis if obj.class_id == 15 else (0.0, 0.0, 1.0), np.float64)
        R0, R1 = np.zeros(9), np.zeros(9)
        mujoco.mju_quat2Mat(R0, q0)
        mujoco.mju_quat2Mat(R1, q1)
        for R in (R0, R1):
            z = R.reshape(3, 3) @ up
            assert z[2] > math.cos(math.radians(15)), (obj.name, z)
        tilt = math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q0, q1))))))
        if obj.class_id in targets:
            assert tilt < 10, (obj.name, tilt)


def test_canonical_rests_upright_primitives(oset):
    _check_canonical_rests_upright(oset, "primitives", (1.0, 0.0, 0.0))  # the primitive drill's chuck is toward +x


def test_canonical_rests_upright_ycb(ycb_dir):
    _check_canonical_rests_upright(objects.load_object_set("ycb", str(ycb_dir)), "ycb", (-1.0, 0.0, 0.0))


def test_bad_face_and_too_large(oset):
    with pytest.raises(ValueError, match="valid faces: front, right, left"):
        shelf.shelf_layout(oset.by_id(2), "back")
    with pytest.raises(ValueError, match="does not fit"):
        shelf.shelf_layout(oset.by_id(2), "front", shelf.ShelfParams(height=0.15))


def test_goal_choice_follows_key(oset):
    obj = oset.by_id(3)
    slots = {shelf.shelf_layout(obj, "front", key=jax.random.key(s)).goal_slot for s in range(12)}
    L = shelf.shelf_layout(obj, "front")
    assert len(slots) > 1 and all(ix == L.grid[0] - 1 for ix, _ in slots)
    assert shelf.shelf_layout(obj, "front", key=jax.random.key(4)).goal_slot == \
        shelf.shelf_layout(obj, "front", key=jax.random.key(4)).goal_slot
    # the copies kept are exactly the slots before the goal in row-major order
    a = shelf.shelf_layout(obj, "front", key=jax.random.key(0))
    assert len(a.copy_poses) == a.goal_slot[1] * a.grid[0] + a.goal_slot[0]


@pytest.mark.parametrize("cid,face", [(2, "front"), (5, "right"), (15, "left")])
def test_mujoco_goal_collision_free(oset, cid, face):
    obj = oset.by_id(cid)
    L = shelf.shelf_layout(obj, face, key=jax.random.key(1))
    spec, ids = scene.scene_spec([obj], visual=False)
    names = shelf.add_shelf_to_spec(spec, L, obj, free_copies=True, visual=False)
    model, info = scene.compile_scene(spec, ids)
    data = mujoco.MjData(model)
    scene.set_object_poses(model, data, info, L.goal_pose[None, 3:], L.goal_pose[None, :3])
    mujoco.mj_forward(model, data)
    target = set(np.flatnonzero(info.geom_slot == 0))
    shelf_geoms = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names["boards"]}
    copy_bodies = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in names["copies"]}
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        assert c.dist > -5e-4, (model.geom(g1).name, model.geom(g2).name, c.dist)
    # sanity of the check itself: moving the target 2 cm down into the bottom board gives penetration
    pos = L.goal_pose[:3] - np.array([0.0, 0.0, 0.02])
    scene.set_object_poses(model, data, info, L.goal_pose[None, 3:], pos[None])
    mujoco.mj_forward(model, data)
    pen = [c.dist for c in data.contact[: data.ncon]
           if {int(c.geom1), int(c.geom2)} & target and {int(c.geom1), int(c.geom2)} & shelf_geoms]
    assert pen and min(pen) < -5e-3
    # the free copies start at their layout poses and the copies' bodies exist with the ghost
    assert len(copy_bodies) == len(L.copy_poses) and names["ghost"] == "shelf_goal"
    for i, n in enumerate(names["copies"]):
        j = model.joint(f"{n}_joint")
        np.testing.assert_allclose(model.qpos0[j.qposadr[0] : j.qposadr[0] + 3], L.copy_poses[i, :3], atol=1e-9)


def test_copies_settle_in_place(oset):
    """Free copies under gravity for 0.5 s stay put (< 5 mm): the layout rests on the board without overlaps."""
    obj = oset.by_id(3)
    L = shelf.shelf_layout(obj, "front", key=jax.random.key(2))
    spec, ids = scene.scene_spec([], visual=False)
    names = shelf.add_shelf_to_spec(spec, L, obj, free_copies=True, visual=False, ghost=False)
    model, _ = scene.compile_scene(spec, ids)
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=int(0.5 / model.opt.timestep))
    for i, n in enumerate(names["copies"]):
        a = model.joint(f"{n}_joint").qposadr[0]
        assert np.linalg.norm(data.qpos[a : a + 3] - L.copy_poses[i, :3]) < 5e-3
