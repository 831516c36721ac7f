"""Scene builder: index maps, mass properties, bin walls, camera geometry, textures, errors."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import trimesh

from sim import objects, scene


@pytest.fixture(scope="module")
def prims():
    return objects.load_object_set("primitives")


def test_hull_mass_properties_box_analytic():
    a, b, c = 0.1, 0.06, 0.04
    box = trimesh.creation.box((a, b, c))
    box.apply_translation([0.01, -0.02, 0.03])
    # split the box into two halves along x: same COM and inertia as the whole box
    v = np.asarray(box.vertices)
    left = np.array([[x, y, z] for x in (-a / 2 + 0.01, 0.01) for y in (-b / 2 - 0.02, b / 2 - 0.02) for z in (-c / 2 + 0.03, c / 2 + 0.03)])
    right = left + [a / 2, 0, 0]
    for hulls in ([v], [left, right]):
        com, inertia = scene.hull_mass_properties(hulls, 0.3)
        np.testing.assert_allclose(com, [0.01, -0.02, 0.03], atol=1e-9)
        expected = 0.3 / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
        np.testing.assert_allclose(inertia, expected, rtol=1e-6, atol=1e-12)


def test_hull_mass_properties_errors():
    with pytest.raises(ValueError, match="mass"):
        scene.hull_mass_properties([np.random.rand(8, 3)], 0.0)
    with pytest.raises(ValueError, match="no collision hulls"):
        scene.hull_mass_properties([], 1.0)
    with pytest.raises(ValueError, match="hull 0"):
        scene.hull_mass_properties([np.zeros((3, 3))], 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        scene.hull_mass_properties([np.full((5, 3), np.nan)], 1.0)


def test_build_scene_index_maps(prims):
    classes = [prims.by_id(i) for i in prims.ids[:3]] + [prims.by_id(prims.ids[0])]  # a repeated class
    m, info = scene.build_scene(classes, bin=scene.BinSpec())
    assert info.n_slots == 4
    np.testing.assert_array_equal(info.slot_class_ids, [c.class_id for c in classes])
    assert m.nq == 7 * 4 and m.nv == 6 * 4 and m.nmocap == 1
    for s, cls in enumerate(classes):
        b = info.body_ids[s]
        assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) == f"obj_{s}"
        assert m.body_mass[b] == pytest.approx(cls.mass, rel=1e-9)
        geoms = np.nonzero(info.geom_slot == s)[0]
        coll = [g for g in geoms if info.geom_is_collision[g]]
        vis = [g for g in geoms if not info.geom_is_collision[g]]
        assert len(coll) == len(cls.hulls) and len(vis) == 1
        assert all(m.geom_group[g] == 3 and m.geom_rgba[g, 3] == 0 for g in coll)
        assert m.geom_contype[vis[0]] == 0 and m.geom_conaffinity[vis[0]] == 0 and m.geom_group[vis[0]] == 1
        assert m.jnt_type[m.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE
        assert m.jnt_qposadr[m.body_jntadr[b]] == info.qpos_adr[s]
        # body inertia = analytic hull inertia (principal values)
        _, inertia = scene.hull_mass_properties(cls.hulls, cls.mass)
        np.testing.assert_allclose(np.sort(m.body_inertia[b]), np.sort(np.linalg.eigvalsh(inertia)), rtol=1e-5)
    assert np.all(info.geom_slot[[info.floor_geom_id]] == -1)
    assert info.top_camera_id >= 0 and info.bin_mocap_id == 0
    # physics-only model: same qpos layout, no visual geoms
    m2, info2 = scene.build_scene(classes, bin=scene.BinSpec(), visual=False)
    np.testing.assert_array_equal(info2.qpos_adr, info.qpos_adr)
    assert np.all(info2.geom_is_collision[info2.geom_slot >= 0])
    # one convex hull per object
    m3, info3 = scene.build_scene(classes, collision="convex", visual=False)
    assert np.sum(info3.geom_is_collision) == 4 and info3.bin_mocap_id == -1


def test_bin_holds_and_release(prims):
    """A box sliding at 0.5 m/s towards +x stops at the bin wall; with the bin moved away it slides out."""
    cls = prims.by_id(prims.ids[1])
    bs = scene.BinSpec(half_size=(0.15, 0.15), height=0.2)
    m, info = scene.build_scene([cls], bin=bs, visual=False)
    d = mujoco.MjData(m)
    hull = np.concatenate(cls.hulls)
    z = -hull[:, 2].min() + 1e-4
    final_x = []
    for with_bin in (True, False):
        mujoco.mj_resetData(m, d)
        scene.set_object_poses(m, d, info, np.array([[1.0, 0, 0, 0]]), np.array([[0.0, 0.0, z]]))
        d.qvel[info.dof_adr[0]] = 1.5
        if not with_bin:
            d.mocap_pos[info.bin_mocap_id] = scene.BIN_AWAY
        for _ in range(500):
            mujoco.mj_step(m, d)
        final_x.append(d.qpos[info.qpos_adr[0]] + 0.5 * (hull[:, 0].max() + hull[:, 0].min()))
    half_x = 0.5 * (hull[:, 0].max() - hull[:, 0].min())
    assert final_x[0] <= bs.half_size[0] - half_x + 2e-3  # stopped by the inner wall face
    assert final_x[1] > bs.half_size[0] + 0.05  # left the footprint


def test_top_camera_projection_and_texture(prims):
    """Segmentation centroid of an object lying on the floor lands where the pinhole top camera predicts."""
    cls = prims.by_id(prims.ids[1])
    opts = scene.SceneOptions()
    m, info = scene.build_scene([cls], options=opts)
    d = mujoco.MjData(m)
    hull = np.concatenate(cls.hulls)
    ctr = 0.5 * (hull.max(0) + hull.min(0))
    target = np.array([0.08, -0.05])
    pos = np.array([target[0] - ctr[0], target[1] - ctr[1], -hull[:, 2].min()])
    scene.set_object_poses(m, d, info, np.array([[1.0, 0, 0, 0]]), pos[None])
    mujoco.mj_forward(m, d)
    W = H = 96
    with mujoco.Renderer(m, H, W) as r:
        r.enable_segmentation_rendering()
        r.update_scene(d, camera="top")
        seg = r.render()
        r.disable_segmentation_rendering()
        r.update_scene(d, camera="top")
        rgb = r.render()
    mask = (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (info.geom_slot[np.clip(seg[..., 0], 0, m.ngeom - 1)] == 0)
    assert mask.sum() > 20
    vs, us = np.nonzero(mask)
    f = 0.5 * H / np.tan(np.deg2rad(opts.top_camera_fovy) / 2)
    top_z = pos[2] + hull[:, 2].max()
    depth = opts.top_camera_height - top_z  # the camera sees the top face
    u_exp = (W - 1) / 2 + f * target[0] / depth
    v_exp = (H - 1) / 2 - f * target[1] / depth
    assert abs(us.mean() - u_exp) < 1.5 and abs(vs.mean() - v_exp) < 1.5
    # the object's pixels are not floor-coloured; textured classes show texture detail
    obj_rgb = rgb[mask].astype(float)
    floor_rgb = rgb[~mask].astype(float)
    assert np.abs(obj_rgb.mean(0) - floor_rgb.mean(0)).max() > 10
    if cls.texture is not None:
        assert obj_rgb.std(0).max() > 3


def test_scene_errors(prims):
    cls = prims.by_id(prims.ids[0])
    with pytest.raises(ValueError, match="integrator"):
        scene.SceneOptions(integrator="leapfrog")
    with pytest.raises(ValueError, match="timestep"):
        scene.SceneOptions(timestep=0.0)
    with pytest.raises(ValueError, match="half_size"):
        scene.BinSpec(half_size=(0.1, -0.1))
    with pytest.raises(ValueError, match="collision"):
        scene.build_scene([cls], collision="spheres")
    m, info = scene.build_scene([cls], visual=False)
    d = mujoco.MjData(m)
    with pytest.raises(ValueError, match="expected quat"):
        scene.set_object_poses(m, d, info, np.zeros((2, 4)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        scene.set_object_poses(m, d, info, np.array([[1.0, 0, 0, 0]]), np.full((1, 3), np.nan))
    with pytest.raises(ValueError, match="zero norm"):
        scene.set_object_poses(m, d, info, np.zeros((1, 4)), np.zeros((1, 3)))


def test_texture_orientation():
    """A plate whose texture is red in its top image rows and blue below, mapped with OBJ/trimesh uv
    (u along +x, v along +y, v=1 = image top): seen from the top camera (image up = world +y) the red
    half is on top, and a green column on the image's left stays on the left (no mirroring)."""
    a = 0.2
    v = np.array([[-a / 2, -a / 2, 0.01], [a / 2, -a / 2, 0.01], [a / 2, a / 2, 0.01], [-a / 2, a / 2, 0.01]])
    vv = np.concatenate([v, v - [0, 0, 0.01]])  # top face + (reversed) bottom face
    plate = trimesh.Trimesh(vv, [[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]], process=False)
    plate.visual = trimesh.visual.TextureVisuals(uv=(vv[:, :2] + a / 2) / a)
    tex = np.zeros((32, 32, 3), np.uint8)
    tex[:16] = (255, 0, 0)
    tex[16:] = (0, 0, 255)
    tex[:, :8] = (0, 255, 0)
    hull = vv
    cls = objects.make_object_class(1, "plate", plate, [hull], mass=0.1, symmetric=False, texture=tex)
    opts = scene.SceneOptions()
    m, info = scene.build_scene([cls], options=opts)
    d = mujoco.MjData(m)
    scene.set_object_poses(m, d, info, np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)))
    mujoco.mj_forward(m, d)
    with mujoco.Renderer(m, 64, 64) as r:
        r.update_scene(d, camera="top")
        rgb = r.render().astype(int)
    f = 32 / np.tan(np.deg2rad(opts.top_camera_fovy) / 2)
    half_px = f * (a / 2) / (opts.top_camera_height - 0.01)
    lo, hi = int(np.ceil(31.5 - half_px)) + 1, int(np.floor(31.5 + half_px)) - 1
    top, bottom = rgb[lo : lo + 4, 28:36], rgb[hi - 3 : hi + 1, 28:36]
    assert np.all(top[..., 0] > top[..., 2] + 60), top.mean((0, 1))
    assert np.all(bottom[..., 2] > bottom[..., 0] + 60), bottom.mean((0, 1))
    left = rgb[28:36, lo : lo + 2]
    assert np.all(left[..., 1] > left[..., 0] + 60) and np.all(left[..., 1] > left[..., 2] + 60), left.mean((0, 1))


def _creep_on_slope(cls, noslip: int, slope_deg: float = 15.0) -> float:
    """m the box ``cls`` moves over 2 s resting on a slope (gravity tilted), after 0.4 s to load the contacts."""
    m, info = scene.build_scene([cls], options=scene.SceneOptions(noslip_iterations=noslip), visual=False)
    assert m.opt.noslip_iterations == noslip
    a = np.deg2rad(slope_deg)
    m.opt.gravity[:] = 9.81 * np.array([np.sin(a), 0.0, -np.cos(a)])
    d = mujoco.MjData(m)
    hull = np.concatenate(cls.hulls)
    scene.set_object_poses(m, d, info, np.array([[1.0, 0, 0, 0]]), np.array([[0.0, 0.0, -hull[:, 2].min()]]))
    for _ in range(100):
        mujoco.mj_step(m, d)
    x0 = d.qpos[:3].copy()
    for _ in range(500):
        mujoco.mj_step(m, d)
    return float(np.linalg.norm(d.qpos[:2] - x0[:2]))


def test_noslip_stops_creep_on_a_slope(prims):
    """A box resting on a 15 deg slope (tan 15 deg < friction 0.8) should not move: soft contacts let it creep,
    the noslip passes (``SceneOptions.noslip_iterations``) hold it; a 45 deg slope (tan > 0.8) still slides."""
    box = prims.by_id(16)  # 036_wood_block
    soft, held = _creep_on_slope(box, 0), _creep_on_slope(box, 10)
    assert held < 1e-4 and held < 0.1 * soft, (soft, held)
    a = np.deg2rad(45.0)
    slide = 0.5 * 9.81 * (np.sin(a) - 0.8 * np.cos(a)) * (2.4**2 - 0.4**2)  # m, Coulomb sliding from t = 0.4 to 2.4 s
    assert 0.5 * slide < _creep_on_slope(box, 10, 45.0) < 2 * slide  # friction still lets it slide


def test_noslip_option_errors():
    with pytest.raises(ValueError, match="noslip_iterations"):
        scene.SceneOptions(noslip_iterations=-1)
