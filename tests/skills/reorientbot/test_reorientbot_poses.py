"""ReorientBot candidate reorientation poses: grid, orientations, resting height, cube pre-check."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mf import geometry as geo
from sim import objects
from skills.reorientbot import reorient_poses as rp
from skills.reorientbot import shelf

P = rp.ReorientGridParams()


@pytest.fixture(scope="module")
def target():
    obj = objects.load_object_set("primitives").by_id(5)  # mustard bottle (3 hulls)
    v = shelf.object_vertices(obj).astype(np.float32)
    return v, shelf.canonical_quaternion(5)


FAR = (jnp.asarray(np.eye(4)[None] + np.pad([[[0, 0, 0, 5.0]]], ((0, 0), (0, 3), (0, 0))), jnp.float32),
       jnp.full((1, 3), 0.05))  # one obstacle box 5 m away (same shapes as the pre-check tests: one compile)


@pytest.fixture(scope="module")
def candidates(target):
    v, q = target
    return rp.reorient_poses(v, q, P, jax.random.key(0), *FAR)


def test_shapes_grid_and_table_contact(target, candidates):
    v, _ = target
    poses, valid = map(np.asarray, candidates)
    assert poses.shape == (40960, 7) and valid.shape == (40960,) and valid.dtype == bool
    assert valid.all()  # no obstacles
    # grid: 10 x 8 cells covering exactly the stated region, end points included
    xy = poses[::512, :2]
    assert np.unique(np.round(xy[:, 0], 6)).size == 10 and np.unique(np.round(xy[:, 1], 6)).size == 8
    np.testing.assert_allclose(xy.min(0), [0.25, -0.55], atol=1e-6)
    np.testing.assert_allclose(xy.max(0), [0.75, -0.25], atol=1e-6)
    np.testing.assert_allclose(np.diff(np.unique(np.round(xy[:, 0], 6))), 0.5 / 9, atol=1e-6)
    # every pose in a cell shares its xy; orientations repeat across cells
    cell = poses.reshape(80, 512, 7)
    assert np.all(cell[:, :, :2] == cell[:, :1, :2])
    np.testing.assert_array_equal(cell[0, :, 3:], cell[-1, :, 3:])
    # unit quaternions; lowest hull vertex on the table (independent numpy recomputation)
    q = poses[:, 3:]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    R = np.asarray(geo.quat_to_mat(q[:512]), np.float64)
    zmin = np.einsum("mij,vj->mvi", R, v.astype(np.float64))[..., 2].min(1) + poses[:512, 2]
    assert np.max(np.abs(zmin - P.table_z)) < 1e-4


def test_euler_grid_matches_intrinsic_xyz(target):
    """Orientation (ia, ib, ic) = Rx(a) Ry(b) Rz(c) (intrinsic x-y-z) times the canonical rotation."""
    _, qc = target
    q = np.asarray(rp.orientations(jnp.asarray(qc, jnp.float32), P))
    assert q.shape == (512, 4)
    Rc = np.asarray(geo.quat_to_mat(qc), np.float64)
    ang = [-math.pi + k * math.pi / 4 for k in range(8)]

    def rx(t):
        return np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])

    def ry(t):
        return np.array([[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]])

    def rz(t):
        return np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])

    for j in (0, 1, 77, 200, 511):
        ia, ib, ic = j // 64, (j // 8) % 8, j % 8
        R = rx(ang[ia]) @ ry(ang[ib]) @ rz(ang[ic]) @ Rc
        np.testing.assert_allclose(np.asarray(geo.quat_to_mat(q[j]), np.float64), R, atol=1e-5)
    # the Euler grid is redundant: fewer distinct rotations than triples (but more than the 24 cube rotations)
    Rs = np.round(np.asarray(geo.quat_to_mat(q), np.float64), 4).reshape(512, 9)
    n_distinct = len({tuple(r) for r in Rs})
    assert 24 < n_distinct < 512


def test_deterministic_and_uniform_mode(target):
    v, qc = target
    a = rp.reorient_poses(v, qc, P, jax.random.key(3))
    b = rp.reorient_poses(v, qc, P, jax.random.key(3))
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
    pu = rp.ReorientGridParams(orientations="uniform", n_uniform=64, nx=2, ny=2)
    u1 = np.asarray(rp.reorient_poses(v, qc, pu, jax.random.key(1))[0])
    u2 = np.asarray(rp.reorient_poses(v, qc, pu, jax.random.key(1))[0])
    u3 = np.asarray(rp.reorient_poses(v, qc, pu, jax.random.key(2))[0])
    assert u1.shape == (4 * 64, 7)
    np.testing.assert_array_equal(u1, u2)
    assert np.abs(u1 - u3).max() > 0.1
    with pytest.raises(ValueError, match="needs a PRNG key"):
        rp.reorient_poses(v, qc, pu, None)
    with pytest.raises(ValueError, match="orientations"):
        rp.ReorientGridParams(orientations="random")
    with pytest.raises(ValueError, match=r"vertices must be \(V, 3\)"):
        rp.reorient_poses(v[:, :2], qc, pu, jax.random.key(1))
    with pytest.raises(ValueError, match="obstacles must be"):
        rp.reorient_poses(v, qc, pu, jax.random.key(1), jnp.zeros((2, 4, 4)), jnp.zeros((3, 3)))


def test_rest_heights_jit_matches_eager(target):
    v, _ = target
    q = geo.random_quat(jax.random.key(7), (16,))
    with jax.disable_jit():
        e = np.asarray(rp.rest_heights(jnp.asarray(v), q, 0.025, 0.01))
    j = np.asarray(jax.jit(rp.rest_heights, static_argnums=(2, 3))(jnp.asarray(v), q, 0.025, 0.01))
    np.testing.assert_allclose(e, j, atol=1e-6)


OBB = jax.jit(rp.obb_overlap)


def _box(center, yaw=0.0, half=(0.05, 0.05, 0.05)):
    T = np.eye(4)
    T[:3, :3] = np.asarray(geo.rot_z(jnp.float32(yaw)), np.float64)
    T[:3, 3] = center
    return jnp.asarray(T, jnp.float32), jnp.asarray(half, jnp.float32)


def test_obb_overlap_analytic():
    # unit squares, one rotated 45 deg: its corner reaches 1/sqrt(2) = 0.7071 from its centre
    Ta, ha = _box((0, 0, 0), 0.0, (0.5, 0.5, 0.5))
    for d, expect in ((1.20, True), (1.21, False), (0.0, True), (1.0, True)):
        Tb, hb = _box((d, 0, 0), math.pi / 4, (0.5, 0.5, 0.5))
        assert bool(OBB(Ta, ha, Tb, hb)) == expect, d
    # edge-edge separation only found by a cross-product axis: two boxes tilted about different axes
    T1 = np.eye(4)
    T1[:3, :3] = np.asarray(geo.rot_x(jnp.float32(math.pi / 4)), np.float64)
    T2 = np.eye(4)
    T2[:3, :3] = np.asarray(geo.rot_y(jnp.float32(math.pi / 4)), np.float64)
    h = jnp.array([1.0, 0.1, 0.1])
    h2 = jnp.array([0.1, 1.0, 0.1])
    for dz, expect in ((0.2, True), (0.45, False)):
        T2[:3, 3] = (0, 0, dz)
        got = OBB(jnp.asarray(T1, jnp.float32), h, jnp.asarray(T2, jnp.float32), h2)
        # brute force: points of box 2 inside box 1
        g = np.stack(np.meshgrid(*[np.linspace(-1, 1, 41)] * 3, indexing="ij"), -1).reshape(-1, 3) * np.asarray(h2)
        p = g @ T2[:3, :3].T + T2[:3, 3]
        inside = np.all(np.abs((p - T1[:3, 3]) @ T1[:3, :3]) <= np.asarray(h) + 1e-9, axis=1).any()
        assert bool(got) == expect == inside, dz


def test_obb_overlap_random_vs_sampling():
    """Property: overlap reported whenever sampled points of one box lie in the other; never for far-apart boxes."""
    key = jax.random.key(0)
    k1, k2, k3 = jax.random.split(key, 3)
    n = 200
    qa, qb = geo.random_quat(k1, (n,)), geo.random_quat(k2, (n,))
    cen = jax.random.uniform(k3, (n, 3), minval=-0.3, maxval=0.3)
    Ta = geo.se3_from_quat_pos(qa, jnp.zeros((n, 3)))
    Tb = geo.se3_from_quat_pos(qb, cen)
    ha = jnp.full((n, 3), 0.1)
    hb = jnp.broadcast_to(jnp.array([0.15, 0.05, 0.08]), (n, 3))
    got = np.asarray(OBB(Ta, ha, Tb, hb))
    g = np.stack(np.meshgrid(*[np.linspace(-1, 1, 9)] * 3, indexing="ij"), -1).reshape(-1, 3)
    Ta_, Tb_, hb_ = np.asarray(Ta, np.float64), np.asarray(Tb, np.float64), np.asarray(hb, np.float64)
    for i in range(n):
        p = (g * hb_[i]) @ Tb_[i, :3, :3].T + Tb_[i, :3, 3]
        inside = np.all(np.abs((p - Ta_[i, :3, 3]) @ Ta_[i, :3, :3]) <= 0.1, axis=1).any()
        if inside:
            assert got[i]
        if np.linalg.norm(Tb_[i, :3, 3]) > np.sqrt(3) * 0.1 + np.linalg.norm([0.15, 0.05, 0.08]):
            assert not got[i]
    assert 0 < got.sum() < n  # both outcomes occur


def test_cube_precheck_rejects_overlap_accepts_clear(target):
    v, qc = target
    side = float(np.ptp(v, 0).max())
    # an obstacle centred on cell (ix=0, iy=0) = (0.25, -0.55); one just clear of that cell's cube; one far away
    near, _ = _box((0.25, -0.55, 0.06))
    clear_x = 0.25 + side / 2 + 0.05 + 0.002  # cube half side + obstacle half side + 2 mm
    T_clear, _ = _box((clear_x, -0.55 + 0.5 * 0.3 / 7, 0.06))  # between cells iy=0 and iy=1, beside cell ix=0
    half = jnp.full((1, 3), 0.05)
    poses, ok = rp.reorient_poses(v, qc, P, None, near[None], half)
    ok = np.asarray(ok).reshape(80, 512)
    assert not ok[0].any()
    xy = np.asarray(rp.grid_xy(P))
    expect = ~np.all(np.abs(xy - [0.25, -0.55]) <= side / 2 + 0.05, axis=1)
    np.testing.assert_array_equal(ok[:, 0], expect)
    assert ok.all(axis=1).sum() == expect.sum() and (ok.all(1) | ~ok.any(1)).all()
    check = jax.jit(rp.cube_precheck, static_argnums=(2, 3))
    # a box clear of cell 0's cube by 2 mm: accepted for cell 0
    c = check(jnp.asarray(xy[:1]), jnp.float32(side), P.table_z, P.cube_height, T_clear[None], half)
    assert bool(c[0])
    # the same box moved 4 mm toward the cell: rejected
    T_in, _ = _box((clear_x - 0.004, -0.55 + 0.5 * 0.3 / 7, 0.06))
    c = check(jnp.asarray(xy[:1]), jnp.float32(side), P.table_z, P.cube_height, T_in[None], half)
    assert not bool(c[0])
    # above the 0.5 m cube: accepted
    T_hi, _ = _box((0.25, -0.55, P.table_z + P.cube_height + 0.06))
    c = check(jnp.asarray(xy[:1]), jnp.float32(side), P.table_z, P.cube_height, T_hi[None], half)
    assert bool(c[0])


def test_object_boxes_contain_vertices(target):
    v, _ = target
    poses = jnp.array([[0.4, -0.3, 0.1, *np.asarray(geo.random_quat(jax.random.key(5)))]], jnp.float32)
    T, h = rp.object_boxes(v, poses)
    Tp = np.asarray(geo.se3_from_quat_pos(poses[:, 3:], poses[:, :3]), np.float64)[0]
    pw = v @ Tp[:3, :3].T + Tp[:3, 3]
    local = (pw - np.asarray(T[0, :3, 3])) @ np.asarray(T[0, :3, :3], np.float64)
    assert np.all(np.abs(local) <= np.asarray(h[0]) + 1e-5)
    np.testing.assert_allclose(2 * np.asarray(h[0]), np.ptp(v, 0), atol=1e-6)
    assert rp.rest_margin(11) == 0.03 and rp.rest_margin(5) == 0.0
