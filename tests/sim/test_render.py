"""Renderer and camera tests: real MuJoCo rendering (EGL/OSMesa), analytic geometry checks."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import trimesh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sim import cameras, render

W, H = 160, 120  # small images keep the CPU tests fast; the K convention is size independent

BOX_XML = """
<mujoco>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 .1" rgba=".5 .5 .5 1"/>
    <body name="obj_0" pos="0.1 0.05 0.1"><freejoint/><geom type="box" size=".05 .1 .1" rgba="1 0 0 1"/></body>
    <body name="obj_1" pos="-0.15 0 0.05"><freejoint/><geom type="sphere" size=".05" rgba="0 1 0 1"/></body>
    <body name="obj_2" pos="0.1 0.05 0.23"><freejoint/><geom type="box" size=".02 .02 .02" rgba="0 0 1 1"/></body>
    <body name="obj_3" pos="0 0 0.5"><freejoint/><geom type="box" size=".02 .02 .02" rgba="1 1 0 1" group="3"/></body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def box_scene():
    m = mujoco.MjModel.from_xml_string(BOX_XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    r = render.Renderer(m, W, H)
    yield m, d, r
    r.close()


def box_sdf(p, center, half):
    q = np.abs(p - center) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def to_world(depth, K, T):
    P = render.depth_to_points(depth, K)
    return P @ T[:3, :3].T + T[:3, 3]


@pytest.mark.parametrize(
    "K",
    [
        cameras.intrinsics_from_fovy(45.0, W, H),
        np.array([[150.0, 0, 70.0], [0, 130.0, 50.0], [0, 0, 1]]),  # asymmetric, fx != fy
    ],
)
def test_depth_backprojects_onto_surfaces(box_scene, K):
    m, d, r = box_scene
    T = cameras.look_at([0.35, -0.3, 0.7], [0, 0, 0.05])
    out = r.render(d, K, T)
    inst = render.label_from_geoms(out.geom_id, render.geom_instance_map(m))
    Pw = to_world(out.depth, K, T)
    assert (inst == 1).sum() > 200 and (inst == 2).sum() > 50
    err_box = np.abs(box_sdf(Pw[inst == 1], np.array([0.1, 0.05, 0.1]), np.array([0.05, 0.1, 0.1])))
    err_sph = np.abs(np.linalg.norm(Pw[inst == 2] - [-0.15, 0, 0.05], axis=-1) - 0.05)
    floor = Pw[(inst == 0) & ~np.isnan(out.depth)]
    assert np.median(err_box) < 2e-4 and np.percentile(err_box, 99) < 2e-3
    assert np.median(err_sph) < 1e-3  # sphere is tessellated
    assert np.median(np.abs(floor[:, 2])) < 2e-4
    # group-3 geom (collision-only) is not drawn
    assert not np.any(inst == 4)


def test_top_down_depth_exact_and_background_nan():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="box" size=".1 .1 .05" pos="0 0 0.05"/></worldbody></mujoco>'
    )
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    K = cameras.intrinsics_from_fovy(45.0, W, H)
    with render.Renderer(m, W, H) as r:
        out = r.render(d, K, cameras.top_down_camera([0, 0, 0], 0.8))
    hit = out.geom_id >= 0
    assert 0 < hit.sum() < hit.size
    np.testing.assert_array_equal(np.isnan(out.depth), ~hit)  # NaN exactly where nothing is hit
    np.testing.assert_allclose(out.depth[hit], 0.7, atol=1e-5)  # box top at z = 0.1, camera at 0.8
    # the box top is a square of side 0.2 m at 0.7 m: its pixel footprint is analytic
    f = K[0, 0]
    side_px = 0.2 / 0.7 * f
    assert abs(hit.sum() - side_px**2) < 4 * side_px + 4


def test_opencv_convention_projection(box_scene):
    """A sphere's mask centroid sits where K @ T_cam_world @ centre projects (u right, v down)."""
    m, d, r = box_scene
    K = cameras.intrinsics_from_fovy(45.0, W, H)
    for eye in ([0.0, -0.6, 0.6], [0.5, 0.2, 0.5], [-0.15, 0.0, 0.8]):
        T = cameras.look_at(eye, [0, 0, 0.05])
        (mask,) = r.render_alone(d, K, T, [np.nonzero(render.geom_instance_map(m) == 2)[0]])
        c_w = np.array([-0.15, 0, 0.05, 1.0])
        c_cam = (np.linalg.inv(T) @ c_w)[:3]
        uv = (K @ c_cam)[:2] / c_cam[2]
        v, u = np.nonzero(mask)
        assert len(u) > 30
        # a sphere's image is an ellipse whose centroid is slightly off the projected centre (< 1 px here)
        assert np.hypot(u.mean() - uv[0], v.mean() - uv[1]) < 1.0
    # image right = camera +x: a point at +x in camera frame has larger u
    T = cameras.top_down_camera([0, 0, 0], 1.0)  # image up = world +x, right = world -y
    out = r.render(d, K, T)
    inst = render.label_from_geoms(out.geom_id, render.geom_instance_map(m))
    v1, u1 = np.nonzero(inst == 1)  # box at x = +0.1
    v2, u2 = np.nonzero(inst == 2)  # sphere at x = -0.15
    assert v1.mean() < v2.mean()  # +x is up in the image


def test_render_alone_visibility(box_scene):
    m, d, r = box_scene
    K = cameras.intrinsics_from_fovy(45.0, W, H)
    T = cameras.top_down_camera([0.1, 0.05, 0], 0.9)
    gmap = render.geom_instance_map(m)
    out = r.render(d, K, T)
    inst = render.label_from_geoms(out.geom_id, gmap)
    sets = [np.nonzero(gmap == k)[0] for k in (1, 2, 3)]
    alone = r.render_alone(d, K, T, sets)
    vis = [(inst == k).sum() / a.sum() for k, a in zip((1, 2, 3), alone)]
    np.testing.assert_array_equal(r.alone_pixel_counts(d, K, T, sets), [a.sum() for a in alone])
    # reading back only a box around each silhouette gives the same counts; a box that misses it gives 0
    boxes = []
    for a in alone:
        v, u = np.nonzero(a)
        boxes.append((v.min() - 1, u.min() - 1, v.max() + 2, u.max() + 2))
    np.testing.assert_array_equal(r.alone_pixel_counts(d, K, T, sets, boxes=boxes), [a.sum() for a in alone])
    y0, x0, y1, x1 = boxes[0]
    half = [(y0, x0, (y0 + y1) // 2, x1)] + boxes[1:]
    assert 0 < r.alone_pixel_counts(d, K, T, sets, boxes=half)[0] < alone[0].sum()
    assert r.alone_pixel_counts(d, K, T, sets[:1], boxes=[(0, 0, 0, 0)])[0] == 0
    assert vis[1] == pytest.approx(1.0)  # sphere unoccluded
    assert vis[2] == pytest.approx(1.0)  # small box on top of the big box
    assert 0.7 < vis[0] < 0.99  # big box partly covered by the small one
    # the small box's footprint is inside the big box's alone silhouette
    assert np.all(alone[0][inst == 3])
    # rendering again after render_alone is unchanged (scene restored)
    out2 = r.render(d, K, T)
    np.testing.assert_array_equal(out2.geom_id, out.geom_id)


def test_mesh_depth_on_surface_at_pose():
    """Visual mesh at a ground-truth pose: back-projected depth lies on the (posed) mesh surface."""
    mesh = trimesh.creation.annulus(r_min=0.02, r_max=0.05, height=0.08, sections=24)
    spec = mujoco.MjSpec()
    spec.visual.global_.offwidth, spec.visual.global_.offheight = 640, 480
    me = spec.add_mesh()
    me.name = "ring"
    me.uservert = mesh.vertices.reshape(-1).tolist()
    me.userface = mesh.faces.reshape(-1).tolist()
    b = spec.worldbody.add_body()
    b.name = "obj_0"
    b.add_freejoint()
    g = b.add_geom()
    g.type = mujoco.mjtGeom.mjGEOM_MESH
    g.meshname = "ring"
    m = spec.compile()
    d = mujoco.MjData(m)
    quat = np.array([0.9, 0.3, -0.2, 0.25])
    quat /= np.linalg.norm(quat)
    d.qpos[:7] = [0.02, -0.01, 0.1, *quat]
    mujoco.mj_forward(m, d)
    T_world_obj = np.eye(4)
    T_world_obj[:3, :3] = d.xmat[1].reshape(3, 3)
    T_world_obj[:3, 3] = d.xpos[1]
    K = cameras.intrinsics_from_fovy(45.0, 320, 240)
    T = cameras.spherical_look_at([0, 0, 0.1], 0.5, np.deg2rad(60), 0.7)
    with render.Renderer(m, 320, 240) as r:
        out = r.render(d, K, T)
    hit = out.geom_id >= 0
    P_obj = (np.linalg.inv(T_world_obj) @ np.c_[to_world(out.depth, K, T)[hit], np.ones(hit.sum())].T).T[:, :3]
    dist = np.abs(trimesh.proximity.signed_distance(mesh, P_obj))
    assert hit.sum() > 500
    assert np.median(dist) < 2e-3 and np.median(dist) < 3e-4


def test_bad_inputs(box_scene):
    m, d, r = box_scene
    K = cameras.intrinsics_from_fovy(45.0, W, H)
    with pytest.raises(ValueError, match="sees nothing"):
        r.render(d, K, cameras.look_at([0, 0, 1], [0, 0, 2], up=[0, 1, 0]))  # looking at the sky
    out = r.render(d, K, cameras.look_at([0, 0, 1], [0, 0, 2], up=[0, 1, 0]), allow_empty=True)
    assert np.all(np.isnan(out.depth)) and np.all(out.geom_id == -1)
    with pytest.raises(ValueError, match="K"):
        r.render(d, np.eye(2), np.eye(4))
    with pytest.raises(ValueError, match="focal"):
        r.render(d, np.diag([0.0, 1.0, 1.0]), np.eye(4))
    T_bad = np.eye(4)
    T_bad[:3, :3] *= 2
    with pytest.raises(ValueError, match="rotation"):
        r.render(d, K, T_bad)
    T_nan = np.eye(4)
    T_nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        r.render(d, K, T_nan)
    with pytest.raises(ValueError, match="nothing requested"):
        r.render(d, K, np.eye(4), rgb=False, depth=False, segmentation=False)
    with pytest.raises(ValueError, match="znear"):
        render.Renderer(m, W, H, znear=1.0, zfar=0.5)


# ------------------------------------------------------------------------------------------------------
# cameras
# ------------------------------------------------------------------------------------------------------


def test_intrinsics_from_fovy():
    K = cameras.intrinsics_from_fovy(45.0, 640, 480)
    assert K[0, 0] == K[1, 1] == pytest.approx(240 / np.tan(np.deg2rad(22.5)))
    assert (K[0, 2], K[1, 2]) == (319.5, 239.5)
    with pytest.raises(ValueError):
        cameras.intrinsics_from_fovy(0.0)


vec = st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3).map(np.array)


@settings(max_examples=60, deadline=None)
@given(eye=vec, target=vec)
def test_look_at_properties(eye, target):
    d = target - eye
    assume(np.linalg.norm(d) > 1e-3 and np.linalg.norm(np.cross(d, [0, 0, 1])) > 1e-3 * np.linalg.norm(d))
    T = cameras.look_at(eye, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # target on the optical axis, in front
    p = (np.linalg.inv(T) @ np.r_[target, 1])[:3]
    np.testing.assert_allclose(p[:2], 0, atol=1e-9)
    assert p[2] == pytest.approx(np.linalg.norm(target - eye))
    # world up points up in the image (camera -y) or is perpendicular
    assert R[2, 1] <= 1e-9


def test_look_at_degenerate():
    with pytest.raises(ValueError, match="coincide"):
        cameras.look_at([0, 0, 1], [0, 0, 1])
    with pytest.raises(ValueError, match="parallel"):
        cameras.look_at([0, 0, 1], [0, 0, 0])  # straight down with world-z up
    cameras.look_at([0, 0, 1], [0, 0, 0], up=[1, 0, 0])


@settings(max_examples=40, deadline=None)
@given(el=st.floats(0.0, np.pi / 2), az=st.floats(-10, 10), dist=st.floats(0.1, 3))
def test_spherical_look_at(el, az, dist):
    T = cameras.spherical_look_at([0.1, 0.2, 0.3], dist, el, az)
    off = T[:3, 3] - [0.1, 0.2, 0.3]
    assert np.linalg.norm(off) == pytest.approx(dist)
    assert np.arcsin(np.clip(off[2] / dist, -1, 1)) == pytest.approx(el, abs=1e-6)
    np.testing.assert_allclose(T[:3, 2], -off / dist, atol=1e-9)


def test_random_trajectory():
    rng = np.random.default_rng(0)
    bmin, bmax = np.array([-0.1, -0.1, 0.0]), np.array([0.1, 0.1, 0.1])
    Ts = cameras.random_trajectory(rng, bmin, bmax, n_frames=15, distance=1.0)
    assert Ts.shape == (15, 4, 4)
    for T in Ts:
        cameras.check_pose(T)
        # the optical axis passes through a point 1 m ahead that lies inside the box
        tgt = T[:3, 3] + T[:3, 2]
        assert np.all(tgt >= bmin - 1e-9) and np.all(tgt <= bmax + 1e-9)
        el = np.degrees(np.arcsin(-T[2, 2]))
        assert 45 - 1e-6 <= el <= 90 + 1e-6
    # smooth: successive cameras move little compared with the 1 m radius
    steps = np.linalg.norm(np.diff(Ts[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.35
    ang = [np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)) for a, b in zip(Ts[:-1], Ts[1:])]
    assert max(ang) < np.deg2rad(30)
    # deterministic given the generator state
    Ts2 = cameras.random_trajectory(np.random.default_rng(0), bmin, bmax)
    np.testing.assert_array_equal(Ts, Ts2)
    with pytest.raises(ValueError):
        cameras.random_trajectory(rng, bmax, bmin)
    with pytest.raises(ValueError):
        cameras.random_trajectory(rng, bmin, bmax, n_frames=0)


def test_top_down_camera():
    T = cameras.top_down_camera([0.1, 0.2, 0.0], 1.2)
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 1.2])
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(T[:3, 1], [-1, 0, 0], atol=1e-12)  # image down = world -x


@pytest.mark.ycb
def test_ycb_textured_depth_on_mesh_surface(ycb_dir):
    """YCB visual meshes (textured) at ground-truth poses: depth back-projected through K lies on the mesh."""
    from sim import objects

    oset = objects.load_object_set("ycb", ycb_dir)
    names = ["003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle"]
    clss = [oset.by_name(n) for n in names]
    rng = np.random.default_rng(0)
    Ts = []
    for k, c in enumerate(clss):
        T = np.eye(4)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q)
        T[:3, :3] = R.reshape(3, 3)
        T[:3, 3] = [0.15 * (k - 1), 0.0, 0.1] - T[:3, :3] @ c.visual_mesh.bounds.mean(0)
        Ts.append(T)
    K = cameras.intrinsics_from_fovy(45.0, 320, 240)
    with render.ObjectSceneRenderer(oset, 320, 240) as r:
        r.set_objects([c.class_id for c in clss], np.stack(Ts))
        fr = r.render_frame(K, cameras.spherical_look_at([0, 0, 0.1], 0.8, np.deg2rad(70), 0.4))
    P = render.depth_to_points(fr["depth"], K)
    for j, c in enumerate(clss):
        mask = fr["instance_label"] == j + 1
        assert mask.sum() > 200
        T = fr["Ts_cad2cam"][j]
        p_obj = (P[mask] - T[:3, 3]) @ T[:3, :3]
        dist = np.abs(trimesh.proximity.closest_point(c.visual_mesh, p_obj[::7])[1])
        assert np.median(dist) < 2e-3, (c.name, np.median(dist))
        # textured: the object's pixels are not one flat colour
        assert fr["rgb"][mask].std(0).max() > 10
