"""Tests for mf/geometry.py: analytic cases, float64 property tests, jit agreement, float32, shape errors."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation as ScipyRotation
from scipy import stats

from mf import geometry as geo

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True)
PI = math.pi


class _Jitted:
    """``G.name`` is ``jax.jit(geo.name)`` (cached): the tests run compiled code, which is much cheaper to
    build than op-by-op eager dispatch. ``test_jit_agrees_with_eager`` checks eager against jit."""

    _static = {"random_quat", "se3_identity", "normalize"}

    def __init__(self):
        self._cache = {}

    def __getattr__(self, name):
        fn = getattr(geo, name)
        if name in self._static:
            return fn
        if name not in self._cache:
            self._cache[name] = jax.jit(fn)
        return self._cache[name]


G = _Jitted()


def x64(f):
    """Run the test body with float64 enabled (restored afterwards)."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        with jax.enable_x64(True):
            return f(*args, **kwargs)

    return wrapper


def unit_quats():
    return st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1)


angles = st.floats(-PI, PI)
vec3 = st.lists(st.floats(-2, 2), min_size=3, max_size=3)
nonzero_vec3 = vec3.filter(lambda v: np.linalg.norm(v) > 1e-3)


def rand_T(rng, n=None, dtype=np.float64):
    shape = () if n is None else (n,)
    q = rng.normal(size=(*shape, 4))
    t = rng.normal(size=(*shape, 3))
    return G.se3_from_quat_pos(jnp.asarray(q, dtype), jnp.asarray(t, dtype))


def assert_rotation(R, atol):
    R = np.asarray(R)
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=atol)


RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------------
# analytic cases


@x64
def test_analytic_90_deg_about_z():
    s = math.sqrt(0.5)
    q = jnp.array([s, 0.0, 0.0, s])
    np.testing.assert_allclose(G.quat_to_mat(q), RZ90, atol=1e-15)
    np.testing.assert_allclose(G.rot_z(PI / 2), RZ90, atol=1e-15)
    np.testing.assert_allclose(G.euler_to_mat(jnp.array([0.0, 0.0, PI / 2])), RZ90, atol=1e-15)
    np.testing.assert_allclose(G.axis_angle_to_mat(jnp.array([0.0, 0.0, PI / 2])), RZ90, atol=1e-15)
    np.testing.assert_allclose(G.axis_angle_to_mat(jnp.array([0.0, 0.0, 3.0]), PI / 2), RZ90, atol=1e-15)
    np.testing.assert_allclose(G.mat_to_quat(jnp.asarray(RZ90)), [s, 0, 0, s], atol=1e-15)
    np.testing.assert_allclose(G.mat_to_euler(jnp.asarray(RZ90)), [0, 0, PI / 2], atol=1e-15)
    np.testing.assert_allclose(G.mat_to_axis_angle(jnp.asarray(RZ90)), [0, 0, PI / 2], atol=1e-15)
    np.testing.assert_allclose(G.quat_apply(q, jnp.array([1.0, 0.0, 0.0])), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(G.rotation_angle(jnp.asarray(RZ90)), PI / 2, atol=1e-15)
    # x then y rotations: Rx(90) maps y->z, Ry(90) maps z->x
    np.testing.assert_allclose(G.rot_x(PI / 2) @ jnp.array([0.0, 1.0, 0.0]), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(G.rot_y(PI / 2) @ jnp.array([0.0, 0.0, 1.0]), [1, 0, 0], atol=1e-15)
    # euler order: R = Rz(yaw) Ry(pitch) Rx(roll)
    rpy = jnp.array([0.1, 0.2, 0.3])
    np.testing.assert_allclose(
        G.euler_to_mat(rpy), G.rot_z(0.3) @ G.rot_y(0.2) @ G.rot_x(0.1), atol=1e-15
    )
    # 180 deg about x
    np.testing.assert_allclose(np.abs(G.mat_to_quat(jnp.diag(jnp.array([1.0, -1.0, -1.0])))), [0, 1, 0, 0], atol=1e-15)


@x64
def test_analytic_se3_and_camera():
    T = G.se3_from_rot_trans(jnp.asarray(RZ90), jnp.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(G.se3_apply(T, jnp.array([1.0, 0.0, 0.0])), [1, 3, 3], atol=1e-15)
    Ti = G.se3_inverse(T)
    np.testing.assert_allclose(G.se3_apply(Ti, jnp.array([1.0, 3.0, 3.0])), [1, 0, 0], atol=1e-15)
    K = jnp.array([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(G.project(K, jnp.array([0.1, -0.2, 2.0])), [345.0, 200.0], atol=1e-12)
    np.testing.assert_allclose(G.backproject(K, jnp.array([345.0, 200.0]), 2.0), [0.1, -0.2, 2.0], atol=1e-12)
    assert np.all(np.isnan(G.project(K, jnp.array([0.1, 0.2, -1.0]))))
    # look_at: camera at (0,0,1) looking down at the origin; image-up +y world
    T_wc = G.look_at(jnp.array([0.0, 0.0, 1.0]), jnp.zeros(3), up=jnp.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(G.se3_apply(T_wc, jnp.array([0.0, 0.0, 1.0])), [0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(T_wc[:3, 1], [0, -1, 0], atol=1e-15)  # camera y (down) is world -y
    assert_rotation(T_wc[:3, :3], 1e-12)


# ---------------------------------------------------------------------------------------------------
# quaternions


_q2m = G.quat_to_mat
_m2q = G.mat_to_quat


@SETTINGS
@given(unit_quats())
@x64
def test_quat_mat_round_trip(qv):
    q = jnp.asarray(qv, jnp.float64)
    q = q / jnp.linalg.norm(q)
    R = _q2m(q)
    assert_rotation(R, 1e-12)
    q2 = _m2q(R)
    assert q2[0] >= 0
    np.testing.assert_allclose(np.linalg.norm(q2), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.dot(q2, q)), 1.0, atol=1e-12)  # equal up to sign
    np.testing.assert_allclose(_q2m(q2), R, atol=1e-12)
    ref = ScipyRotation.from_quat(np.array(q)[[1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-12)


@SETTINGS
@given(unit_quats(), unit_quats(), vec3)
@x64
def test_quat_mul_matches_matrix_product(q1, q2, p):
    q1, q2, p = (jnp.asarray(v, jnp.float64) for v in (q1, q2, p))
    q1, q2 = q1 / jnp.linalg.norm(q1), q2 / jnp.linalg.norm(q2)
    q12 = G.quat_mul(q1, q2)
    np.testing.assert_allclose(G.quat_to_mat(q12), G.quat_to_mat(q1) @ G.quat_to_mat(q2), atol=1e-12)
    np.testing.assert_allclose(G.quat_apply(q1, p), G.quat_to_mat(q1) @ p, atol=1e-12)
    np.testing.assert_allclose(G.quat_mul(q1, G.quat_conj(q1)), [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(G.quat_mul(q1, G.quat_inv(2.0 * q1)), [0.5, 0, 0, 0], atol=1e-12)


@x64
def test_mat_to_quat_nearest_rotation_and_near_pi():
    rng = np.random.default_rng(0)
    # 180 degree rotations about random axes and rotations just below pi
    axes = rng.normal(size=(64, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    for angle in (PI, PI - 1e-9, 1e-9, 0.0):
        R = G.axis_angle_to_mat(jnp.asarray(axes * angle))
        ref = ScipyRotation.from_rotvec(axes * angle).as_matrix()
        np.testing.assert_allclose(R, ref, atol=1e-14)
        np.testing.assert_allclose(G.quat_to_mat(G.mat_to_quat(R)), R, atol=1e-13)
    # slightly non-orthogonal input -> quaternion of a nearby rotation, still unit
    R = np.asarray(G.quat_to_mat(jnp.asarray(rng.normal(size=(64, 4)))))
    noisy = R + 1e-6 * rng.normal(size=R.shape)
    q = G.mat_to_quat(jnp.asarray(noisy))
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(G.quat_to_mat(q), R, atol=1e-5)


@SETTINGS
@given(unit_quats(), unit_quats(), st.floats(0, 1))
@x64
def test_quat_slerp_constant_speed(q0, q1, t):
    q0, q1 = jnp.asarray(q0), jnp.asarray(q1)
    R0, R1 = G.quat_to_mat(q0), G.quat_to_mat(q1)
    qt = G.quat_slerp(q0, q1, t)
    np.testing.assert_allclose(np.linalg.norm(qt), 1.0, atol=1e-12)
    total = float(G.rotation_distance(R0, R1))
    Rt = G.quat_to_mat(qt)
    np.testing.assert_allclose(G.rotation_distance(R0, Rt), t * total, atol=1e-9)
    np.testing.assert_allclose(G.rotation_distance(Rt, R1), (1 - t) * total, atol=1e-9)
    np.testing.assert_allclose(G.quat_to_mat(G.quat_slerp(q0, q1, 0.0)), R0, atol=1e-12)
    np.testing.assert_allclose(G.quat_to_mat(G.quat_slerp(q0, q1, 1.0)), R1, atol=1e-12)


# ---------------------------------------------------------------------------------------------------
# Euler


_e2m = G.euler_to_mat
_m2e = G.mat_to_euler


@SETTINGS
@given(st.floats(-PI + 1e-6, PI - 1e-6), st.floats(-PI / 2 + 1e-6, PI / 2 - 1e-6), st.floats(-PI + 1e-6, PI - 1e-6))
@x64
def test_euler_round_trip(roll, pitch, yaw):
    rpy = jnp.array([roll, pitch, yaw])
    R = _e2m(rpy)
    assert_rotation(R, 1e-12)
    rpy2 = _m2e(R)
    np.testing.assert_allclose(rpy2, rpy, atol=1e-8)
    np.testing.assert_allclose(_e2m(rpy2), R, atol=1e-12)
    ref = ScipyRotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()  # extrinsic x, y, z
    np.testing.assert_allclose(R, ref, atol=1e-12)


@SETTINGS
@given(angles, st.sampled_from([PI / 2, -PI / 2]), angles, st.sampled_from([0.0, 1e-12, -1e-12, 1e-8, -1e-8]))
@x64
def test_euler_gimbal_lock(roll, pitch, yaw, delta):
    rpy = jnp.array([roll, pitch - np.sign(pitch) * abs(delta), yaw])
    R = _e2m(rpy)
    rpy2 = _m2e(R)
    np.testing.assert_allclose(_e2m(rpy2), R, atol=1e-12)  # always reproduces the matrix
    assert abs(float(rpy2[1])) <= PI / 2 + 1e-15
    if delta == 0.0:  # exact lock: roll = 0 convention
        assert float(rpy2[0]) == 0.0
        np.testing.assert_allclose(rpy2[1], pitch, atol=1e-12)


def test_euler_gimbal_lock_float32():
    for pitch in (PI / 2, -PI / 2):
        R = G.euler_to_mat(jnp.array([0.4, pitch, -1.1], jnp.float32))
        rpy = G.mat_to_euler(R)
        assert rpy.dtype == jnp.float32
        assert float(rpy[0]) == 0.0
        np.testing.assert_allclose(G.euler_to_mat(rpy), R, atol=1e-6)


# ---------------------------------------------------------------------------------------------------
# axis-angle


_aa2m = G.axis_angle_to_mat
_m2aa = G.mat_to_axis_angle


@SETTINGS
@given(nonzero_vec3, st.one_of(st.floats(0, PI - 1e-6), st.sampled_from([1e-12, 1e-7, 1e-4, PI - 1e-8])))
@x64
def test_axis_angle_round_trip(axis, angle):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    rv = jnp.asarray(axis * angle)
    R = _aa2m(rv)
    assert_rotation(R, 1e-12)
    np.testing.assert_allclose(R, ScipyRotation.from_rotvec(np.array(rv)).as_matrix(), atol=1e-12)
    rv2 = _m2aa(R)
    np.testing.assert_allclose(rv2, rv, atol=1e-7 if angle > PI - 1e-6 else 1e-10)
    np.testing.assert_allclose(_aa2m(rv2), R, atol=1e-12)
    np.testing.assert_allclose(G.rotation_angle(R), angle, atol=1e-7)


@x64
def test_axis_angle_at_pi_and_zero():
    rv = jnp.array([0.0, PI, 0.0])
    R = G.axis_angle_to_mat(rv)
    np.testing.assert_allclose(R, np.diag([-1.0, 1.0, -1.0]), atol=1e-15)
    rv2 = G.mat_to_axis_angle(R)
    np.testing.assert_allclose(np.abs(rv2), [0, PI, 0], atol=1e-12)
    np.testing.assert_allclose(G.mat_to_axis_angle(jnp.eye(3)), [0, 0, 0], atol=0)
    np.testing.assert_allclose(G.axis_angle_to_mat(jnp.zeros(3)), np.eye(3), atol=0)


@x64
def test_gradients_finite_difference():
    rv = jnp.array([0.3, -0.2, 0.5])
    check_grads(G.axis_angle_to_mat, (rv,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    check_grads(G.axis_angle_to_mat, (jnp.array([1e-5, 2e-5, -1e-5]),), order=1, modes=("rev",))
    check_grads(G.euler_to_mat, (jnp.array([0.1, 0.7, -2.0]),), order=1, modes=("rev",))
    R = G.axis_angle_to_mat(rv)
    check_grads(G.mat_to_quat, (R,), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
    check_grads(G.mat_to_axis_angle, (R,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    check_grads(G.mat_to_euler, (R,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    # exact rotations have degenerate lower eigenvalues in K(R): gradients must stay finite
    g = jax.grad(lambda R: jnp.sum(G.mat_to_quat(R) * jnp.array([1.0, 2.0, 3.0, 4.0])))(jnp.eye(3))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, [[0, -1.0, 0.75], [1.0, 0, -0.5], [-0.75, 0.5, 0]], atol=1e-12)


# ---------------------------------------------------------------------------------------------------
# SE(3)


@SETTINGS
@given(st.integers(0, 2**31 - 1))
@x64
def test_se3_group_axioms(seed):
    rng = np.random.default_rng(seed)
    T1, T2, T3 = rand_T(rng, 5), rand_T(rng, 5), rand_T(rng, 5)
    p = jnp.asarray(rng.normal(size=(5, 3)))
    I = G.se3_identity((5,), jnp.float64)
    c = G.se3_compose
    np.testing.assert_allclose(c(c(T1, T2), T3), c(T1, c(T2, T3)), atol=1e-12)
    np.testing.assert_allclose(c(T1, I), T1, atol=0)
    np.testing.assert_allclose(c(I, T1), T1, atol=0)
    np.testing.assert_allclose(c(T1, G.se3_inverse(T1)), I, atol=1e-12)
    np.testing.assert_allclose(c(G.se3_inverse(T1), T1), I, atol=1e-12)
    np.testing.assert_allclose(G.se3_inverse(T1), np.linalg.inv(np.asarray(T1)), atol=1e-12)
    np.testing.assert_allclose(G.se3_apply(c(T1, T2), p), G.se3_apply(T1, G.se3_apply(T2, p)), atol=1e-12)
    q, t = G.se3_to_quat_pos(T1)
    np.testing.assert_allclose(G.se3_from_quat_pos(q, t), T1, atol=1e-12)
    # one transform applied to many points (broadcast) and batched transforms with T[:, None]
    pts = jnp.asarray(rng.normal(size=(5, 7, 3)))
    out = G.se3_apply(T1[:, None], pts)
    ref = np.einsum("bij,bnj->bni", np.asarray(T1)[:, :3, :3], np.asarray(pts)) + np.asarray(T1)[:, None, :3, 3]
    np.testing.assert_allclose(out, ref, atol=1e-12)


# ---------------------------------------------------------------------------------------------------
# align_vectors


@SETTINGS
@given(nonzero_vec3, nonzero_vec3)
@x64
def test_align_vectors_property(a, b):
    a, b = jnp.asarray(a), jnp.asarray(b)
    R = G.align_vectors(a, b)
    ah, bh = a / jnp.linalg.norm(a), b / jnp.linalg.norm(b)
    assert_rotation(R, 1e-12)
    np.testing.assert_allclose(R @ ah, bh, atol=1e-12)
    # minimal: angle equals the angle between the vectors, axis perpendicular to both
    cosang = float(jnp.clip(jnp.dot(ah, bh), -1, 1))
    np.testing.assert_allclose(G.rotation_angle(R), math.acos(cosang), atol=1e-6)
    rv = np.asarray(G.mat_to_axis_angle(R))
    if np.linalg.norm(rv) > 1e-6 and cosang > -1 + 1e-6:
        np.testing.assert_allclose(np.dot(rv, ah), 0, atol=1e-9)
        np.testing.assert_allclose(np.dot(rv, bh), 0, atol=1e-9)


@x64
def test_align_vectors_degenerate():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(100, 3))
    ah = a / np.linalg.norm(a, axis=1, keepdims=True)
    for b, R_expect_angle in ((a * 3.0, 0.0), (-a, PI), (-a * 0.5, PI)):
        R = G.align_vectors(jnp.asarray(a), jnp.asarray(b))
        assert_rotation(R, 1e-12)
        np.testing.assert_allclose(np.einsum("nij,nj->ni", R, ah), b / np.linalg.norm(b, axis=1, keepdims=True), atol=1e-12)
        np.testing.assert_allclose(G.rotation_angle(R), R_expect_angle, atol=1e-7)
    # nearly antipodal keeps accuracy (float32 too)
    for dtype, tol in ((jnp.float64, 1e-12), (jnp.float32, 2e-6)):
        b = -ah + 1e-4 * rng.normal(size=ah.shape)
        bh = b / np.linalg.norm(b, axis=1, keepdims=True)
        R = G.align_vectors(jnp.asarray(ah, dtype), jnp.asarray(bh, dtype))
        assert R.dtype == dtype
        np.testing.assert_allclose(np.einsum("nij,nj->ni", R, ah), bh, atol=tol)


# ---------------------------------------------------------------------------------------------------
# camera


K_SKEW = np.array([[520.0, 1.5, 318.0], [0.0, 515.0, 243.0], [0.0, 0.0, 1.0]])


@SETTINGS
@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(0.05, 5.0))
@x64
def test_project_backproject_round_trip(x, y, z):
    K = jnp.asarray(K_SKEW)
    p = jnp.array([x, y, z])
    uv = G.project(K, p)
    np.testing.assert_allclose(G.backproject(K, uv, z), p, atol=1e-12)
    uvw = K_SKEW @ np.asarray(p)
    np.testing.assert_allclose(uv, uvw[:2] / uvw[2], atol=1e-9)


@x64
def test_depth_to_points_matches_formula():
    rng = np.random.default_rng(2)
    H, W = 6, 9
    depth = rng.uniform(0.3, 2.0, size=(H, W))
    depth[1, 2] = np.nan
    depth[3, 4] = 0.0
    pts = np.asarray(G.depth_to_points(jnp.asarray(depth), jnp.asarray(K_SKEW)))
    assert pts.shape == (H, W, 3)
    Kinv = np.linalg.inv(K_SKEW)
    for i in range(H):
        for j in range(W):
            if (i, j) in ((1, 2), (3, 4)):
                assert np.all(np.isnan(pts[i, j]))
            else:
                np.testing.assert_allclose(pts[i, j], depth[i, j] * Kinv @ [j, i, 1.0], atol=1e-12)
    # batched depth images with one K
    both = G.depth_to_points(jnp.stack([jnp.asarray(depth)] * 2), jnp.asarray(K_SKEW))
    np.testing.assert_array_equal(both[1], pts)


def _plane_depth(K, n, d, H, W):
    """z-depth of the plane {p: n.p = d} seen by a pinhole camera at the origin."""
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T  # z = 1
    return d / (rays @ n)


@x64
def test_normals_of_plane():
    K = np.array([[60.0, 0, 16.0], [0, 60.0, 12.0], [0, 0, 1.0]])
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    depth = _plane_depth(K, n, -1.0, 24, 32)  # n.p = -1 -> plane in front of the camera, n faces it
    assert np.all(depth > 0)
    depth[10, 10] = np.nan
    pts = G.depth_to_points(jnp.asarray(depth), jnp.asarray(K))
    nrm = np.asarray(G.organized_normals(pts))
    interior = np.ones((24, 32), bool)
    interior[0, :] = interior[-1, :] = interior[:, 0] = interior[:, -1] = False
    holes = np.zeros_like(interior)
    holes[9:12, 10] = holes[10, 9:12] = True  # the NaN pixel and its 4-neighbours
    ok = interior & ~holes
    np.testing.assert_allclose(nrm[ok], np.broadcast_to(n, nrm[ok].shape), atol=1e-9)
    assert np.all(np.isnan(nrm[~ok]))
    assert np.all(np.sum(nrm[ok] * np.asarray(pts)[ok], -1) < 0)  # oriented toward the camera
    # flipped plane normal gives the same oriented normals; a viewpoint behind the plane flips them
    nrm_far = np.asarray(G.organized_normals(pts, viewpoint=jnp.array([0.0, 0.0, 100.0])))
    np.testing.assert_allclose(nrm_far[ok], -nrm[ok], atol=1e-12)
    # depth discontinuity: max_dist masks normals at the step
    depth2 = np.where(np.arange(32)[None, :] < 16, 1.0, 2.0) * np.ones((24, 1))
    pts2 = G.depth_to_points(jnp.asarray(depth2), jnp.asarray(K))
    nrm2 = np.asarray(G.organized_normals(pts2, max_dist=0.1))
    assert np.all(np.isnan(nrm2[5, 15:17])) and np.all(np.isfinite(nrm2[5, 5]))
    np.testing.assert_allclose(nrm2[5, 5], [0, 0, -1], atol=1e-12)


# ---------------------------------------------------------------------------------------------------
# random_quat


def test_random_quat_uniform():
    q = G.random_quat(jax.random.PRNGKey(0), (8000,))
    assert q.shape == (8000, 4) and q.dtype == jnp.float32
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    assert np.all(q[:, 0] >= 0)
    R = np.asarray(G.quat_to_mat(q), np.float64)
    # E[R] = 0 for the uniform (Haar) distribution; std of each entry is 1/sqrt(3)
    assert np.abs(R.mean(0)).max() < 5 * (1 / math.sqrt(3)) / math.sqrt(8000)
    # angle CDF of a uniform rotation: (t - sin t) / pi
    angle_of_quat = jax.jit(lambda q: geo.rotation_angle(geo.quat_to_mat(q)))
    ang = np.asarray(angle_of_quat(q))
    ks = stats.kstest(ang, lambda t: (t - np.sin(t)) / np.pi)
    assert ks.pvalue > 1e-3, ks
    # a biased sampler (normalised uniform cube) fails the same test, so the test has power
    cube = np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (8000, 4), minval=-1, maxval=1))
    ang_b = np.asarray(angle_of_quat(jnp.asarray(cube)))
    assert stats.kstest(ang_b, lambda t: (t - np.sin(t)) / np.pi).pvalue < 1e-3
    k1, k2 = G.random_quat(jax.random.PRNGKey(3), 2), G.random_quat(jax.random.PRNGKey(3), (2,))
    np.testing.assert_array_equal(k1, k2)
    with jax.enable_x64(True):
        assert G.random_quat(jax.random.PRNGKey(0), (3, 2)).shape == (3, 2, 4)
        assert G.random_quat(jax.random.PRNGKey(0), (3,), dtype=jnp.float64).dtype == jnp.float64


# ---------------------------------------------------------------------------------------------------
# jit agreement, float32, vmap, errors


def _all_calls(dtype):
    rng = np.random.default_rng(5)
    a = lambda *s: jnp.asarray(rng.normal(size=s), dtype)  # noqa: E731
    q, p, T = a(6, 4), a(6, 3), G.se3_from_quat_pos(a(6, 4), a(6, 3))
    R = G.quat_to_mat(q)
    K = jnp.asarray(K_SKEW, dtype)
    depth = jnp.asarray(rng.uniform(0.5, 1.5, size=(5, 7)), dtype)
    return [
        (geo.quat_to_mat, (q,)),
        (geo.mat_to_quat, (R,)),
        (geo.quat_mul, (q, q[::-1])),
        (geo.quat_conj, (q,)),
        (geo.quat_apply, (q, p)),
        (geo.quat_slerp, (q, q[::-1], jnp.linspace(0, 1, 6).astype(dtype))),
        (geo.euler_to_mat, (p,)),
        (geo.mat_to_euler, (R,)),
        (geo.axis_angle_to_mat, (p,)),
        (geo.mat_to_axis_angle, (R,)),
        (geo.rotation_distance, (R, R[::-1])),
        (geo.se3_from_quat_pos, (q, p)),
        (geo.se3_to_quat_pos, (T,)),
        (geo.se3_compose, (T, T[::-1])),
        (geo.se3_inverse, (T,)),
        (geo.se3_apply, (T, p)),
        (geo.align_vectors, (p, p[::-1])),
        (geo.project, (K, p + jnp.asarray([0, 0, 5.0], dtype))),
        (geo.backproject, (K, p[:, :2] * 100, p[:, 2] + 3)),
        (geo.depth_to_points, (depth, K)),
        (geo.organized_normals, (G.depth_to_points(depth, K),)),
    ]


EAGER_CHECKED = {
    "mat_to_quat", "mat_to_euler", "mat_to_axis_angle", "axis_angle_to_mat", "se3_inverse", "align_vectors",
    "project", "depth_to_points", "organized_normals", "quat_slerp",
}


def test_jit_agrees_with_eager():
    # eager (op-by-op) dispatch is slow to warm up on CPU, so only the functions with branches/where logic
    for fn, args in _all_calls(jnp.float32):
        if fn.__name__ not in EAGER_CHECKED:
            continue
        eager = fn(*args)
        jitted = jax.jit(fn)(*args)
        for e, j in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
            np.testing.assert_allclose(e, j, atol=2e-5, err_msg=fn.__name__)
            assert np.isfinite(np.asarray(e)).any(), fn.__name__


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_follows_input(dtype):
    with jax.enable_x64(True):
        for fn, args in _all_calls(dtype):
            for leaf in jax.tree.leaves(jax.eval_shape(fn, *args)):
                assert leaf.dtype == dtype, (fn.__name__, leaf.dtype)


def test_float32_accuracy_and_vmap():
    q = G.random_quat(jax.random.PRNGKey(4), (500,))
    R = G.quat_to_mat(q)
    assert R.dtype == jnp.float32
    assert_rotation(R, 1e-5)
    q2 = G.mat_to_quat(R)
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, -1)), 1.0, atol=1e-5)
    np.testing.assert_allclose(jax.vmap(G.mat_to_quat)(R), q2, atol=1e-6)
    np.testing.assert_allclose(G.euler_to_mat(G.mat_to_euler(R)), R, atol=2e-6)
    np.testing.assert_allclose(G.axis_angle_to_mat(G.mat_to_axis_angle(R)), R, atol=2e-6)
    assert G.quat_to_mat(jnp.array([1, 0, 0, 0])).dtype == jnp.float32  # ints promoted


def test_shape_errors():
    with pytest.raises(ValueError, match="q must have shape"):
        G.quat_to_mat(jnp.zeros((3,)))
    with pytest.raises(ValueError, match=r"R must have shape \(\.\.\., 3, 3\)"):
        G.mat_to_quat(jnp.zeros((4, 4)))
    with pytest.raises(ValueError, match="rpy"):
        G.euler_to_mat(jnp.zeros((2,)))
    with pytest.raises(ValueError, match="T must have shape"):
        G.se3_apply(jnp.eye(3), jnp.zeros(3))
    with pytest.raises(ValueError, match="p must have shape"):
        G.se3_apply(jnp.eye(4), jnp.zeros((5, 2)))
    with pytest.raises(ValueError, match="do not broadcast"):
        G.se3_apply(jnp.zeros((4, 4, 4)), jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match="K must have shape"):
        G.project(jnp.eye(4), jnp.zeros(3))
    with pytest.raises(ValueError, match="depth must have shape"):
        G.depth_to_points(jnp.zeros(5), jnp.eye(3))
    with pytest.raises(ValueError, match="at least 3x3"):
        G.organized_normals(jnp.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="a must have shape"):
        G.align_vectors(jnp.zeros(2), jnp.zeros(3))
    with pytest.raises(ValueError, match="q1"):
        jax.jit(G.quat_mul)(jnp.zeros(3), jnp.zeros(4))  # static check also under jit
