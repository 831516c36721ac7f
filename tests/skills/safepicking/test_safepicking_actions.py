"""SafePicking action table and world-frame motion semantics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mf import geometry as geo
from skills.safepicking import actions as A

DEG = np.pi / 180

def _pose(quat, pos):
    return geo.se3_from_quat_pos(jnp.asarray(quat, jnp.float32), jnp.asarray(pos, jnp.float32))

def test_table_size_uniqueness_values_and_order():
    M = A.MOTIONS
    assert M.shape == (486, 6) and M.dtype == np.float32
    assert A.N_Q == 972
    assert len({tuple(r) for r in M.tolist()}) == 486
    np.testing.assert_allclose(sorted(set(M[:, 0].tolist())), [-0.05, 0, 0.05], atol=1e-7)
    np.testing.assert_allclose(sorted(set(M[:, 2].tolist())), [0, 0.05], atol=1e-7)
    for c in (3, 4, 5):
        np.testing.assert_allclose(sorted(set(M[:, c].tolist())), [-22.5 * DEG, 0, 22.5 * DEG], atol=1e-7)
    assert np.all(M[:, 2] >= 0)  # never down
    np.testing.assert_array_equal(M[A.ZERO_MOTION], 0)
    assert A.ZERO_MOTION == 229
    # documented index formula
    for ix, iy, iz, ir, ip, iw in [(0, 0, 0, 0, 0, 0), (2, 1, 1, 0, 2, 1), (1, 1, 0, 1, 1, 1), (2, 2, 1, 2, 2, 2)]:
        i = ((((ix * 3 + iy) * 2 + iz) * 3 + ir) * 3 + ip) * 3 + iw
        want = [A.DXY[ix], A.DXY[iy], A.DZ[iz], A.ANGLES[ir], A.ANGLES[ip], A.ANGLES[iw]]
        np.testing.assert_allclose(M[i], want, atol=1e-7)
    with pytest.raises(ValueError):
        M[0, 0] = 1.0  # read-only

def test_index_round_trips():
    idx = np.asarray(A.motion_index(jnp.asarray(A.MOTIONS)))
    np.testing.assert_array_equal(idx, np.arange(486))
    noisy = A.MOTIONS + np.random.default_rng(0).normal(0, 1e-3, A.MOTIONS.shape).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(A.motion_index(noisy)), np.arange(486))
    flat = jnp.arange(972)
    m, f = A.unflat_index(flat)
    np.testing.assert_array_equal(np.asarray(A.flat_index(m, f)), np.arange(972))
    q = jnp.arange(972.0).reshape(486, 2)  # row-major layout: Q[m, f] == flat[2 m + f]
    assert float(q[m[7], f[7]]) == 7.0 and int(m[7]) == 3 and int(f[7]) == 1
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        A.motion_index(jnp.zeros(5))

def test_yaw_rotates_tip_about_world_z_position_unchanged():
    # tip pointing down (z_tip = -z_world), as at home; tip x axis along world +x
    R0 = geo.rot_x(jnp.pi)
    T0 = geo.se3_from_rot_trans(R0, jnp.asarray([0.136, 0.0, 0.704]))
    yaw = A.motion_index(jnp.asarray([0, 0, 0, 0, 0, 22.5 * DEG]))
    T1 = A.apply_motion_index(T0, yaw)
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3], atol=1e-7)
    c, s = np.cos(22.5 * DEG), np.sin(22.5 * DEG)
    np.testing.assert_allclose(T1[:3, 0], [c, s, 0], atol=1e-6)  # x axis turned about world z
    np.testing.assert_allclose(T1[:3, 2], [0, 0, -1], atol=1e-6)  # still pointing down
    # about *world* z, not the tip's z (which points down: that would turn the x axis the other way)
    T_local = T0 @ geo.se3_from_rot_trans(geo.rot_z(22.5 * DEG), jnp.zeros(3))
    assert float(T_local[1, 0]) < -0.3 and float(T1[1, 0]) > 0.3

def test_roll_and_pitch_about_world_axes():
    T0 = geo.se3_identity(dtype=jnp.float32)
    T1 = A.apply_action(T0, jnp.asarray([0, 0, 0, 22.5 * DEG, 0, 0]))
    np.testing.assert_allclose(T1[:3, :3], geo.rot_x(22.5 * DEG), atol=1e-6)
    # composition order: Rx Ry Rz (rotating xyz), not Rz Ry Rx
    m = jnp.asarray([0, 0, 0, 22.5 * DEG, -22.5 * DEG, 22.5 * DEG])
    T2 = A.apply_action(T0, m)
    want = geo.rot_x(m[3]) @ geo.rot_y(m[4]) @ geo.rot_z(m[5])
    np.testing.assert_allclose(T2[:3, :3], want, atol=1e-6)
    assert float(jnp.max(jnp.abs(T2[:3, :3] - geo.euler_to_mat(m[3:])))) > 1e-2

def test_pure_dz_raises_tip_regardless_of_orientation():
    key = jax.random.PRNGKey(0)
    q = geo.random_quat(key, (16,))
    p = jax.random.uniform(jax.random.PRNGKey(1), (16, 3))
    T0 = geo.se3_from_quat_pos(q, p)
    T1 = A.apply_action(T0, jnp.asarray([0, 0, 0.05, 0, 0, 0]))
    np.testing.assert_allclose(T1[:, :3, 3] - T0[:, :3, 3], np.tile([0, 0, 0.05], (16, 1)), atol=1e-6)
    np.testing.assert_allclose(T1[:, :3, :3], T0[:, :3, :3], atol=1e-7)

def test_apply_then_inverse_is_identity_and_quat_form_agrees():
    key = jax.random.PRNGKey(2)
    q = geo.random_quat(key, (486,))
    p = jax.random.uniform(jax.random.PRNGKey(3), (486, 3))
    T0 = geo.se3_from_quat_pos(q, p)
    M = jnp.asarray(A.MOTIONS)
    T1 = A.apply_action(T0, M)
    # inverse world-frame action: R = R_delta^T R', p = p' - d
    R_back = jnp.swapaxes(A.delta_rotation(M), -1, -2) @ T1[:, :3, :3]
    np.testing.assert_allclose(R_back, T0[:, :3, :3], atol=2e-6)
    np.testing.assert_allclose(T1[:, :3, 3] - M[:, :3], p, atol=1e-6)
    # (pos, quat) form
    p2, q2 = A.apply_action_quat_pos(p, q, M)
    np.testing.assert_allclose(p2, T1[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(geo.quat_to_mat(q2), T1[:, :3, :3], atol=2e-6)
    np.testing.assert_allclose(geo.quat_to_mat(A.delta_quat(M)), A.delta_rotation(M), atol=2e-6)
    # jit agrees
    np.testing.assert_allclose(jax.jit(A.apply_action)(T0, M), T1, atol=1e-6)

def test_shape_errors():
    with pytest.raises(ValueError, match="T_world_tip"):
        A.apply_action(jnp.zeros((3, 3)), jnp.zeros(6))
    with pytest.raises(ValueError, match="motion"):
        A.apply_action(jnp.eye(4), jnp.zeros(5))
    with pytest.raises(ValueError, match="batch dimensions"):
        A.apply_action(jnp.tile(jnp.eye(4), (3, 1, 1)), jnp.zeros((4, 6)))
