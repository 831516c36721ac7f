"""SafePicking heightmap: analytic boxes, numpy reference of the point version, jit / vmap, plane tables
against MuJoCo's hulls, and the ray version against a MuJoCo depth + segmentation render."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mf import geometry as geo
from sim import _primitives, cameras, objects, render, scene
from skills.safepicking import heightmap as hm

C, S = hm.CELLS, hm.CELL  # 128 cells of 4 mm
CENTER = np.array([0.031, -0.017])  # off the origin, so a centring error shows


def box_class(half, class_id=1, name="box"):
    return types.SimpleNamespace(class_id=class_id, name=name, hulls=(_primitives.box_part(-np.asarray(half), half),))


def pose(pos, quat=(1.0, 0.0, 0.0, 0.0)):
    return np.concatenate([np.asarray(pos, float), np.asarray(quat, float) / np.linalg.norm(quat)])


def grid_xy():
    xs, ys = hm.cell_centers(CENTER, C, S)
    X, Y = np.meshgrid(np.asarray(xs, np.float64), np.asarray(ys, np.float64))  # rows y, columns x
    return X, Y


_ray_jit = jax.jit(hm.heightmap_from_hulls, static_argnames=("cells", "floor"))  # eager path: test_ray_jit_and_vmap


def ray_hm(planes, poses, target, **kw):
    return _ray_jit(jnp.asarray(planes), jnp.asarray(poses, jnp.float32), target, CENTER, **kw)


@pytest.fixture(scope="module")
def box_table():
    return hm.hull_table([box_class((0.05, 0.03, 0.02), 1), box_class((0.02, 0.04, 0.06), 2)])


# ------------------------------------------------------------------------------------------------
# grid layout and analytic boxes (ray version)


def test_grid_layout():
    xs, ys = hm.cell_centers(CENTER, C, S)
    assert xs.shape == ys.shape == (C,)
    np.testing.assert_allclose(float(xs[0]), CENTER[0] - 0.256 + 0.002, atol=1e-6)
    np.testing.assert_allclose(float(ys[-1]), CENTER[1] + 0.256 - 0.002, atol=1e-6)
    np.testing.assert_allclose(np.diff(np.asarray(xs)), S, atol=1e-6)


def test_box_top_face_exact_cells(box_table):
    planes = box_table.planes_for([1])
    p = pose((CENTER[0] + 0.0123, CENTER[1] - 0.0311, 0.02))
    h, m = ray_hm(planes, p[None], 0)
    X, Y = grid_xy()
    inside = (np.abs(X - p[0]) < 0.05) & (np.abs(Y - p[1]) < 0.03)
    assert inside.sum() == 25 * 15  # 0.1 m x 0.06 m of 4 mm cells (no centre on an edge)
    np.testing.assert_allclose(np.asarray(h)[inside], 0.04 + 0.05, atol=1e-6)
    np.testing.assert_allclose(np.asarray(h)[~inside], 0.05, atol=1e-7)  # the floor
    np.testing.assert_array_equal(np.asarray(m), inside)
    h2, m2 = ray_hm(planes, p[None], 0, floor=False)
    np.testing.assert_array_equal(np.asarray(h2)[~inside], 0.0)  # no floor: empty cells read 0
    assert not np.asarray(ray_hm(planes, p[None], -1)[1]).any()  # no target
    assert box_table.planes.shape == (2, 1, 6, 4)  # coplanar hull triangles merged: 6 faces
    # other grid sizes: 32 cells of 1 cm, same box, same rule
    h3, m3 = ray_hm(planes, p[None], 0, cells=32, cell=0.01)
    xs, ys = (np.asarray(a, np.float64) for a in hm.cell_centers(CENTER, 32, 0.01))
    X3, Y3 = np.meshgrid(xs, ys)
    inside3 = (np.abs(X3 - p[0]) < 0.05) & (np.abs(Y3 - p[1]) < 0.03)
    assert h3.shape == (32, 32) and inside3.sum() == 10 * 6
    np.testing.assert_array_equal(np.asarray(m3), inside3)


def brute_top(half, T, X, Y, dz=1e-4):
    """Independent top z of a box (half extents, pose T (4, 4)) on vertical lines: dense z samples."""
    zs = np.arange(0.0, 0.17, dz)
    P = np.stack(np.broadcast_arrays(X[..., None], Y[..., None], zs), -1)  # (..., Z, 3)
    q = (P - T[:3, 3]) @ T[:3, :3]  # object frame
    inside = np.all(np.abs(q) <= half, -1)
    return np.where(inside.any(-1), np.where(inside, zs, -np.inf).max(-1), -np.inf)


@pytest.mark.parametrize("rpy", [(0.0, 0.0, np.deg2rad(30.0)), (np.deg2rad(20.0), np.deg2rad(-35.0), np.deg2rad(50.0))])
def test_rotated_box_matches_dense_sampling(box_table, rpy):
    half = np.array([0.05, 0.03, 0.02])
    q = np.asarray(geo.mat_to_quat(geo.euler_to_mat(jnp.asarray(rpy))))
    p = pose((CENTER[0] - 0.02, CENTER[1] + 0.04, 0.08), q)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(geo.quat_to_mat(jnp.asarray(q)), np.float64), p[:3]
    X, Y = grid_xy()
    near = (np.abs(X - p[0]) < 0.07) & (np.abs(Y - p[1]) < 0.07)  # the box's reach: sample only there
    ref = np.full(X.shape, -np.inf)
    ref[near] = brute_top(half, T, X[near], Y[near])
    h, m = ray_hm(box_table.planes_for([1]), p[None], 0)
    hit = np.isfinite(ref)
    assert not hit[~near[:, :]].any() and hit[near].mean() < 0.9
    assert hit.sum() > 200
    np.testing.assert_allclose(np.asarray(h)[hit], ref[hit] + 0.05, atol=2e-4)  # dz of the sampling
    np.testing.assert_allclose(np.asarray(h)[~hit], 0.05, atol=1e-7)
    # the mask is the hit set, up to cells whose centre is within a sampling step of an edge
    assert np.sum(np.asarray(m) != hit) <= 2


def test_mask_marks_only_target_top(box_table):
    # box 1 lying on the floor; box 2 (taller) standing partly on top of it; box 1 again elsewhere
    planes = box_table.planes_for([1, 2, 1])
    poses = np.stack([
        pose((CENTER[0], CENTER[1], 0.02)),
        pose((CENTER[0] + 0.051, CENTER[1], 0.1)),  # covers x in [c+0.031, c+0.071]: overlaps box 0's +x end
        pose((CENTER[0] - 0.15, CENTER[1] + 0.1, 0.02)),
    ])
    X, Y = grid_xy()
    x, y = X - CENTER[0], Y - CENTER[1]
    foot0 = (np.abs(x) < 0.05) & (np.abs(y) < 0.03)
    foot1 = (np.abs(x - 0.051) < 0.02) & (np.abs(y) < 0.04)
    foot2 = (np.abs(x + 0.15) < 0.05) & (np.abs(y - 0.1) < 0.03)
    for target, want in [(0, foot0 & ~foot1), (1, foot1), (2, foot2)]:
        h, m = ray_hm(planes, poses, target)
        np.testing.assert_array_equal(np.asarray(m), want)
    h = np.asarray(h)
    np.testing.assert_allclose(h[foot1], 0.16 + 0.05, atol=1e-6)
    np.testing.assert_allclose(h[foot0 & ~foot1], 0.04 + 0.05, atol=1e-6)
    # absent objects are left out
    h, m = ray_hm(planes, poses, 1, object_valid=np.array([True, False, True]))
    assert not np.asarray(m).any()
    np.testing.assert_allclose(np.asarray(h)[foot0], 0.09, atol=1e-6)


def test_orientation_rows_y_columns_x(box_table):
    """Asymmetric layout: a box at +x of the centre lands in high columns, one at +y in high rows."""
    planes = box_table.planes_for([1, 1])
    poses = np.stack([pose((CENTER[0] + 0.15, CENTER[1], 0.02)), pose((CENTER[0], CENTER[1] + 0.2, 0.05))])
    h, _ = ray_hm(planes, poses, 0)
    h = np.asarray(h)
    assert h[64, int((0.256 + 0.15) / S)] == pytest.approx(0.09, abs=1e-6)  # row 64, column 101
    assert h[int((0.256 + 0.2) / S), 64] == pytest.approx(0.12, abs=1e-6)  # row 114, column 64
    assert h[int((0.256 - 0.2) / S), 64] == pytest.approx(0.05, abs=1e-7)  # the mirror cell is floor
    assert h[64, int((0.256 - 0.15) / S)] == pytest.approx(0.05, abs=1e-7)
    # same for the point version: a single point at (+0.1, +0.05) from the centre
    pt = np.array([[CENTER[0] + 0.1 + 0.001, CENTER[1] + 0.05 + 0.001, 0.2]], np.float32)
    hp, mp = hm.heightmap_from_points(pt, np.array([3]), 3, CENTER)
    i, j = int((0.256 + 0.05) / S), int((0.256 + 0.1) / S)
    assert np.asarray(hp)[i, j] == pytest.approx(0.25, abs=1e-6) and np.asarray(mp)[i, j]
    assert np.count_nonzero(np.asarray(hp)) == 1 and np.count_nonzero(np.asarray(mp)) == 1


def test_window_drops_tops_outside(box_table):
    planes = box_table.planes_for([2])
    h, m = ray_hm(planes, pose((CENTER[0], CENTER[1], 0.46))[None], 0)  # top at 0.52 >= 0.5
    X, Y = grid_xy()
    inside = (np.abs(X - CENTER[0]) < 0.02) & (np.abs(Y - CENTER[1]) < 0.04)
    assert np.all(np.asarray(h)[inside] == 0) and not np.asarray(m).any()


# ------------------------------------------------------------------------------------------------
# point version: numpy reference, jit, bad input


def numpy_heightmap(points, labels, target, center, cells=C, cell=S, z_window=hm.Z_WINDOW, offset=hm.OFFSET):
    """Reference: per-point loop in float64 on points kept away from cell edges."""
    top = np.full((cells, cells), -np.inf)
    top_t = np.full((cells, cells), -np.inf)
    o = np.asarray(center) - cells * cell / 2
    for p, lab in zip(points.reshape(-1, 3), labels.reshape(-1)):
        if not np.all(np.isfinite(p)) or not (z_window[0] <= p[2] < z_window[1]):
            continue
        j, i = np.floor((p[:2] - o) / cell).astype(int)
        if not (0 <= i < cells and 0 <= j < cells):
            continue
        top[i, j] = max(top[i, j], p[2])
        if lab == target:
            top_t[i, j] = max(top_t[i, j], p[2])
    full = np.isfinite(top)
    return np.where(full, top + offset, 0.0), full & (top_t >= top)


def random_cloud(rng, n=4000):
    cell_ij = rng.integers(-10, C + 10, (n, 2))  # some outside the grid
    o = CENTER - C * S / 2
    xy = o + (cell_ij + rng.uniform(0.1, 0.9, (n, 2))) * S  # 0.4 mm or more from any cell edge
    z = rng.uniform(-0.1, 0.6, n)  # some outside the window
    pts = np.concatenate([xy, z[:, None]], 1).astype(np.float32)
    pts[rng.random(n) < 0.05] = np.nan
    labels = rng.integers(0, 4, n)
    # many points share few cells, so maxima and ties of labels matter
    pts[: n // 2, :2] = pts[rng.integers(0, 20, n // 2), :2]
    return pts, labels


def test_points_match_numpy_reference_and_jit():
    rng = np.random.default_rng(0)
    pts, labels = random_cloud(rng)
    h_ref, m_ref = numpy_heightmap(pts.astype(np.float64), labels, 2, CENTER)
    h, m = hm.heightmap_from_points(pts, labels, 2, CENTER)
    assert h.shape == (C, C) and h.dtype == jnp.float32 and m.dtype == jnp.bool_
    np.testing.assert_allclose(np.asarray(h), h_ref, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m), m_ref)
    assert m_ref.sum() > 50 and (h_ref > 0).sum() > 1000
    f = jax.jit(hm.heightmap_from_points, static_argnames=("cells",))
    hj, mj = f(pts, labels, jnp.int32(2), jnp.asarray(CENTER))
    np.testing.assert_allclose(np.asarray(hj), np.asarray(h), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(mj), np.asarray(m))
    # organised (H, W, 3) input gives the same grid
    ho, mo = hm.heightmap_from_points(pts.reshape(40, 100, 3), labels.reshape(40, 100), 2, CENTER)
    np.testing.assert_allclose(np.asarray(ho), np.asarray(h), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(mo), np.asarray(m))


def test_points_bad_input_messages():
    with pytest.raises(ValueError, match="points_world must have shape"):
        hm.heightmap_from_points(np.zeros((5, 2)), np.zeros(5, int), 1, CENTER)
    with pytest.raises(ValueError, match="labels must have"):
        hm.heightmap_from_points(np.zeros((5, 3)), np.zeros(4, int), 1, CENTER)
    with pytest.raises(ValueError, match="center_xy"):
        hm.heightmap_from_points(np.zeros((5, 3)), np.zeros(5, int), 1, np.zeros(3))
    with pytest.raises(ValueError, match="poses must have shape"):
        hm.heightmap_from_hulls(np.zeros((2, 1, 6, 4)), np.zeros((3, 7)), 0, CENTER)


def test_depth_wrapper_equals_points():
    rng = np.random.default_rng(1)
    K = cameras.intrinsics_from_fovy(42.0, 32, 24)
    T = np.asarray(cameras.top_down_camera(np.array([CENTER[0], CENTER[1], 0.0]), 0.7))
    depth = rng.uniform(0.3, 0.7, (24, 32)).astype(np.float32)
    depth[0, :5] = np.nan
    labels = rng.integers(0, 3, (24, 32))
    h, m = hm.heightmap_from_depth(depth, K, T, labels, 1, CENTER)
    pts = render.depth_to_points(depth, K) @ T[:3, :3].T + T[:3, 3]
    h2, m2 = hm.heightmap_from_points(pts, labels, 1, CENTER)
    np.testing.assert_allclose(np.asarray(h), np.asarray(h2), atol=1e-5)
    assert np.asarray(m == m2).mean() > 0.99  # float32 rounding may move a point across a cell edge


# ------------------------------------------------------------------------------------------------
# plane tables, jit / vmap of the ray version


@pytest.fixture(scope="module")
def prims():
    return objects.load_object_set("primitives")


def test_plane_tables_are_mujoco_hulls(prims):
    classes = [prims.by_id(i) for i in (5, 14, 15)]  # mustard (3 hulls), mug (5), drill (4)
    verts = hm.collision_hull_vertices(classes)
    table = hm.hull_table(classes)
    K, H, P, _ = table.planes.shape
    assert (K, H) == (3, 5)
    for k, cls in enumerate(classes):
        assert len(verts[k]) == len(cls.hulls)
        for h, v in enumerate(verts[k]):
            pl = np.asarray(table.planes[k, h], np.float64)
            real = np.any(pl[:, :3] != 0, axis=1)
            s = v @ pl[real, :3].T - pl[real, 3]  # (V, F) signed distance, <= 0 inside
            assert s.max() < 1e-6  # every hull vertex inside every plane
            assert np.all((np.abs(s) < 1e-6).sum(0) >= 3)  # each plane is a facet (>= 3 vertices on it)
            np.testing.assert_allclose(np.linalg.norm(pl[real, :3], axis=1), 1, atol=1e-6)
            # MuJoCo's hull is the hull of the class's vertices (same point set up to float32)
            assert len(v) == len(cls.hulls[h]) and np.abs(v[:, None] - cls.hulls[h][None]).sum(-1).min(1).max() < 1e-5
        assert np.all(np.asarray(table.planes[k, len(cls.hulls):, :, 3]) == -1)  # padding hulls: no hit
    convex = hm.collision_hull_vertices(classes, "convex")
    assert all(len(c) == 1 and 4 <= len(c[0]) <= 32 for c in convex)
    with pytest.raises(ValueError, match="not in the hull table"):
        table.rows([1])
    with pytest.raises(ValueError, match="max_hulls"):
        hm.hull_table(classes, max_hulls=2)


def random_scene(rng, M=8):
    pos = np.c_[rng.uniform(-0.15, 0.15, (M, 2)) + CENTER, rng.uniform(0.03, 0.2, M)]
    q = rng.normal(size=(M, 4))
    return np.c_[pos, q / np.linalg.norm(q, axis=1, keepdims=True)].astype(np.float32)


def test_ray_jit_and_vmap(prims):
    ids = [2, 3, 5, 10, 14, 15, 16, 21]
    table = hm.hull_table(prims)
    planes = table.planes_for(ids)
    rng = np.random.default_rng(0)
    B = 2
    poses = np.stack([random_scene(rng) for _ in range(B)])
    targets = jnp.asarray([0, 7])
    centers = jnp.asarray(np.stack([CENTER, CENTER - 0.03]), jnp.float32)
    f = jax.jit(hm.heightmap_from_hulls, static_argnames=("cells",))
    outs = [hm.heightmap_from_hulls(planes, poses[b], targets[b], centers[b]) for b in range(B)]
    for b in range(B):
        hj, mj = f(planes, poses[b], targets[b], centers[b])
        # steep faces amplify float32 rounding by 1 / n_z: 1e-5 m
        np.testing.assert_allclose(np.asarray(hj), np.asarray(outs[b][0]), atol=1e-5)
        assert np.mean(np.asarray(mj) != np.asarray(outs[b][1])) < 1e-3
        assert np.asarray(outs[b][1]).sum() > 20  # the target is seen
    hv, mv = jax.jit(jax.vmap(hm.heightmap_from_hulls, in_axes=(None, 0, 0, 0)))(planes, poses, targets, centers)
    assert hv.shape == (B, C, C) and mv.shape == (B, C, C)
    for b in range(B):
        np.testing.assert_allclose(np.asarray(hv[b]), np.asarray(outs[b][0]), atol=1e-5)
        assert np.mean(np.asarray(mv[b]) != np.asarray(outs[b][1])) < 1e-3


# ------------------------------------------------------------------------------------------------
# ray version against a rendered depth + segmentation image


def test_ray_matches_rendered_heightmap(prims):
    """Four primitives (lying boxes, a can, a drill) rendered from 0.7 m straight above the grid centre with
    the wrist camera's intrinsics (320 x 240, 42 deg vertical field of view), collision hulls drawn.

    Tolerances: on cells that both versions see as the top of the same object, >= 90% within 5 mm (the
    render's cell maximum spans the whole cell, the ray samples its centre, and slanted faces differ by
    their slope times half a cell); floor cells within 1 mm; target-mask IoU >= 0.9 (the render also sees
    a little of the sides under perspective and marks partly covered edge cells).
    """
    ids = [2, 7, 4, 15]  # cracker box, pudding box, tomato soup can, drill
    classes = [prims.by_id(i) for i in ids]
    model, info = scene.build_scene(classes, visual=False)
    model.geom_rgba[info.geom_is_collision, 3] = 1.0  # draw the hulls (scene hulls are invisible)
    data = mujoco.MjData(model)
    quat = lambda rpy: np.asarray(geo.mat_to_quat(geo.euler_to_mat(jnp.asarray(rpy))))  # noqa: E731
    poses = np.stack([  # lying cracker box (top 0.07 m), flat pudding box, upright can, drill; no overlaps
        pose((CENTER[0] + 0.05, CENTER[1] + 0.03, 0.035), quat([0.0, np.pi / 2, 0.3])),
        pose((CENTER[0] - 0.16, CENTER[1] + 0.12, 0.0175), quat([0.0, 0.0, 0.7])),
        pose((CENTER[0] + 0.15, CENTER[1] - 0.12, 0.0505)),
        pose((CENTER[0] - 0.1, CENTER[1] - 0.17, 0.0285), quat([0.0, 0.0, -0.4])),
    ])
    scene.set_object_poses(model, data, info, poses[:, 3:], poses[:, :3])
    mujoco.mj_forward(model, data)
    K = cameras.intrinsics_from_fovy(42.0, 320, 240)
    T = np.asarray(cameras.top_down_camera(np.array([CENTER[0], CENTER[1], 0.0]), 0.7))
    with render.Renderer(model, 320, 240, geom_groups=(0, 3)) as r:
        out = r.render(data, K, T, rgb=False)
    labels = render.label_from_geoms(out.geom_id, np.where(info.geom_slot >= 0, info.geom_slot + 1, 0))
    assert set(np.unique(labels)) == {0, 1, 2, 3, 4}
    planes = hm.hull_table(classes).planes_for(ids)
    ray = jax.jit(lambda target: hm.heightmap_from_hulls(planes, poses, target, CENTER))
    pts = jax.jit(lambda target: hm.heightmap_from_depth(out.depth, K, T, labels, target, CENTER))
    h_ray = np.asarray(ray(0)[0])
    h_pts = np.asarray(pts(1)[0])
    empty = h_pts == 0  # floor hidden behind object edges (perspective occlusion): no pixel falls there
    assert empty.mean() < 0.1 and np.mean(h_ray[empty] == np.float32(0.05)) > 0.99
    both_obj = np.zeros((C, C), bool)
    any_ray = np.zeros((C, C), bool)
    ious = []
    for s in range(len(ids)):
        m_ray = np.asarray(ray(s)[1])
        m_pts = np.asarray(pts(s + 1)[1])
        ious.append((m_ray & m_pts).sum() / (m_ray | m_pts).sum())
        both_obj |= m_ray & m_pts
        any_ray |= m_ray
    err = np.abs(h_ray - h_pts)
    floor_pts = np.asarray(pts(0)[1])  # the cell's top point is floor
    floor = floor_pts & ~any_ray & (h_ray == np.float32(0.05))
    frac = (err[both_obj] <= 0.005).mean()
    print(f"IoU per object {np.round(ious, 3)}; object cells {both_obj.sum()}, within 5 mm {frac:.3f}, "
          f"median error {np.median(err[both_obj]) * 1e3:.2f} mm; floor cells {floor.sum()} max error "
          f"{err[floor].max() * 1e3:.2f} mm; empty cells {empty.sum()}")
    assert both_obj.sum() > 1500
    assert frac >= 0.9
    assert err[floor].max() <= 0.001 and floor.sum() > 8000
    assert ious[0] >= 0.9  # the target
    assert min(ious) >= 0.85
