"""ReorientBot grasp sampling: organised normals and edges (analytic), pile grasps from a ray-cast wrist depth image
and goal-side grasps from the virtual pre-place camera lie on the object's mesh with outward normals."""

import mujoco
import numpy as np
import pytest
import trimesh

from sim import cameras, objects
from sim import scene as sim_scene
from skills.reorientbot import grasps as gr
from skills.reorientbot import shelf


@pytest.fixture(scope="module")
def oset():
    return objects.load_object_set("primitives")


def _plane_depth(K, W, H, n, d):
    """Depth of the plane n . x = d (camera frame) along every pixel ray."""
    r = gr.camera_rays(K, W, H)
    return d / (r @ n)


def test_organized_normals_of_a_tilted_plane_point_to_the_camera():
    K = cameras.intrinsics_from_fovy(50, 64, 48)
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)  # faces the camera (n . p < 0 for p on the plane in front)
    depth = _plane_depth(K, 64, 48, -n_true, 0.5)
    nm = gr.organized_normals(gr.organized_points(depth, K), offset=2)
    inner = nm[2:-2, 2:-2].reshape(-1, 3)
    np.testing.assert_allclose(inner, np.broadcast_to(n_true, inner.shape), atol=1e-6)
    assert np.isfinite(nm).all()  # borders: fewer neighbours but still two consecutive ones
    # batched over a leading dim, same result; NaN pixel -> NaN normal there
    d2 = np.stack([depth, depth])
    d2[1, 10, 10] = np.nan
    pts = np.stack([gr.organized_points(d, K) for d in d2])
    nb = gr.organized_normals(pts)
    np.testing.assert_allclose(nb[0], nm, atol=1e-12)
    assert np.isnan(nb[1, 10, 10]).all() and np.isfinite(nb[1, 20, 30]).all()


def test_edge_mask_marks_depth_steps_and_creases_only():
    K = cameras.intrinsics_from_fovy(50, 64, 48)
    depth = np.full((48, 64), 0.6)
    depth[:, 32:] = 0.5  # a 10 cm step between columns 31 and 32
    p = gr.GraspParams(dilate=1, dilate_iterations=0)
    nm = gr.organized_normals(gr.organized_points(depth, K))
    e = gr.edge_mask(depth, nm, p)
    cols = np.flatnonzero(e[24])
    assert cols.min() >= 28 and cols.max() <= 35 and e[:, 30:34].all()  # within offset px of the step
    assert not e[:, :26].any() and not e[:, 38:].any()
    # dilation grows the band by (k - 1) / 2 px each side
    e5 = gr.edge_mask(depth, nm, gr.GraspParams(dilate=5))
    assert np.flatnonzero(e5[24]).min() == cols.min() - 2 and np.flatnonzero(e5[24]).max() == cols.max() + 2
    # a crease (two planes at 90 deg, no depth jump at the fold) is found by the Laplacian of the normals
    v, u = np.mgrid[0:48, 0:64]
    pts = np.stack([(u - 31.5) * 0.01, (v - 23.5) * 0.01, 0.6 + 0.01 * np.abs(u - 31.5)], -1)
    nm = gr.organized_normals(pts)
    e = gr.edge_mask(pts[..., 2], nm, gr.GraspParams(dilate=1, dilate_iterations=0, depth_jump=1.0))
    assert e[24, 30:34].all() and not e[24, :26].any() and not e[24, 38:].any()
    # ... but a shallow one (2 x 22 deg) is no edge
    pts[..., 2] = 0.6 + 0.004 * np.abs(u - 31.5)
    e = gr.edge_mask(pts[..., 2], gr.organized_normals(pts), gr.GraspParams(dilate=1, dilate_iterations=0, depth_jump=1.0))
    assert not e[2:-2, 2:-2].any()


def test_tip_poses_axis_along_inward_normal():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(20, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = rng.normal(size=(20, 3))
    yaw = rng.uniform(-np.pi, np.pi, 20)
    T0, T = gr.tip_poses(p, n), gr.tip_poses(p, n, yaw)
    for A in (T0, T):
        np.testing.assert_allclose(A[:, :3, 2], -n, atol=1e-12)
        np.testing.assert_allclose(A[:, :3, 3], p, atol=1e-12)
        np.testing.assert_allclose(A[:, :3, :3] @ np.swapaxes(A[:, :3, :3], 1, 2), np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(A[:, :3, :3]), 1.0, atol=1e-12)
    cosyaw = np.sum(T0[:, :3, 0] * T[:, :3, 0], 1)
    np.testing.assert_allclose(cosyaw, np.cos(yaw), atol=1e-9)


def test_pose_matrix_round_trip():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(10, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    p7 = np.concatenate([rng.normal(size=(10, 3)), q], 1)
    np.testing.assert_allclose(gr.pose7_of(gr.pose_matrix(p7)), p7, atol=1e-12)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, q[0])
    np.testing.assert_allclose(gr.pose_matrix(p7[0])[:3, :3], R.reshape(3, 3), atol=1e-12)


def _mesh_check(obj, T_world_obj, points_w, normals_w, eye):
    """Distances of world points to the object's mesh, cosines to its face normals and to the eye direction."""
    m = obj.geometry_mesh.copy()
    m.apply_transform(T_world_obj)
    _, dist, fid = trimesh.proximity.closest_point(m, points_w)
    cos_face = np.sum(m.face_normals[fid] * normals_w, 1)
    to_eye = eye - points_w
    cos_eye = np.sum(normals_w * to_eye, 1) / np.linalg.norm(to_eye, axis=1)
    return dist, cos_face, cos_eye


def test_pile_grasps_on_target_surface_with_outward_normals(oset):
    classes = [oset.by_id(2), oset.by_id(5), oset.by_id(3)]  # cracker box, mustard (lying), sugar box
    model, info = sim_scene.build_scene(classes, visual=True)
    data = mujoco.MjData(model)
    poses = np.array([[0.45, -0.05, 0.0, 1, 0, 0, 0], [0.52, 0.08, 0.0, 0.653, 0.653, 0.271, 0.271],
                      [0.58, -0.06, 0.0, 1, 0, 0, 0]], np.float64)
    for s, c in enumerate(classes):  # rest each on the floor
        R = gr.pose_matrix(poses[s])[:3, :3]
        poses[s, 2] = -np.min((shelf.object_vertices(c) @ R.T)[:, 2]) + 1e-4
    sim_scene.set_object_poses(model, data, info, poses[:, 3:], poses[:, :3])
    mujoco.mj_kinematics(model, data)
    K = cameras.intrinsics_from_fovy(54, 320, 240)
    eye = np.array([0.5, 0.0, 0.7])
    T_wc = cameras.look_at(eye, [0.5, 0.0, 0.0], up=(1.0, 0.0, 0.0))
    depth, gid = gr.raycast_depth(model, data, K, T_wc, 320, 240)
    assert np.isfinite(depth).all()  # the floor fills the background
    for s, c in enumerate(classes):
        mask = info.geom_slot[np.maximum(gid, 0)] == s
        mask &= gid >= 0
        g = gr.pile_grasps(depth, mask, K, T_wc, np.random.default_rng(s), class_id=c.class_id)
        assert 20 <= len(g) <= 100, (c.name, len(g))
        assert mask[g.pixels[:, 0], g.pixels[:, 1]].all()
        dist, cos_face, cos_eye = _mesh_check(c, gr.pose_matrix(poses[s]), g.points, g.normals, eye)
        assert dist.max() < 2e-3, (c.name, dist.max())
        assert (cos_eye > 0).all()  # toward the camera
        assert np.mean(cos_face > 0.9) > 0.95, (c.name, np.sort(cos_face)[:5])  # the surface's outward normal
        np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0, atol=1e-9)
    # shuffled by the generator: same seed same grasps, another seed other order
    mask = (gid >= 0) & (info.geom_slot[np.maximum(gid, 0)] == 0)
    a = gr.pile_grasps(depth, mask, K, T_wc, np.random.default_rng(7))
    b = gr.pile_grasps(depth, mask, K, T_wc, np.random.default_rng(7))
    c = gr.pile_grasps(depth, mask, K, T_wc, np.random.default_rng(8))
    np.testing.assert_array_equal(a.pixels, b.pixels)
    assert not np.array_equal(a.pixels, c.pixels)
    # no target pixel: empty set, no error
    e = gr.pile_grasps(depth, np.zeros_like(mask), K, T_wc, np.random.default_rng(0))
    assert len(e) == 0 and e.points.shape == (0, 3)


@pytest.mark.parametrize("cid,face", [(5, "front"), (2, "right"), (15, "left")])
def test_goal_grasps_on_surface_facing_the_preplace_camera(oset, cid, face):
    obj = oset.by_id(cid)
    lay = shelf.shelf_layout(obj, face)
    g = gr.goal_grasps(obj, lay.goal_pose, lay.preplace_pose, np.random.default_rng(0))
    assert g.frame == "object" and len(g) == 32
    T_wo = gr.pose_matrix(lay.goal_pose)
    pw = g.points @ T_wo[:3, :3].T + T_wo[:3, 3]
    nw = g.normals @ T_wo[:3, :3].T
    dist, cos_face, cos_eye = _mesh_check(obj, T_wo, pw, nw, lay.preplace_pose[:3])
    assert dist.max() < 2e-3
    assert (cos_eye > 0).all() and np.mean(cos_face > 0.9) > 0.95
    # the camera is 0.3 m out of the opening (world -y): grasps are on the object's -y side
    assert np.all(pw[:, 1] < lay.goal_pose[1] + 0.02)
    assert np.mean(nw[:, 1] < 0) > 0.9
