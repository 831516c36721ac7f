"""Pure-JAX Panda kinematics (skills/kinematics.py): FK vs MuJoCo, Jacobian, IK, capsule collision checks."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim import robot as rb
from skills import kinematics as kin


@pytest.fixture(scope="module")
def params():
    return kin.make_params("i")


def _random_q(key, n, p):
    return jax.random.uniform(key, (n, 7), minval=p.lower, maxval=p.upper)


@pytest.mark.parametrize("tool", ["i", "l"])
def test_fk_matches_mujoco_model(tool):
    T_base = np.eye(4)
    T_base[:3, 3] = (0.1, -0.2, 0.05)
    T_base[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, T_base[:3, :3].reshape(-1))
    m, d = rb.compile_with_q(rb.robot_spec(tool, base_pos=T_base[:3, 3], base_quat=quat))
    idx = rb.RobotIndex.from_model(m)
    p = kin.make_params(tool, T_base)
    qs = np.asarray(_random_q(jax.random.PRNGKey(0), 40, p))
    Ts = np.asarray(kin.link_poses(p, qs))
    assert Ts.shape == (40, 10, 4, 4)
    for k, q in enumerate(qs):
        d.qpos[idx.qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(Ts[k, -1], idx.T_world_tip(d), atol=2e-6)
        np.testing.assert_allclose(Ts[k, -2], idx.T_world_flange(d), atol=2e-6)
        for i in range(8):
            np.testing.assert_allclose(Ts[k, i, :3, 3], d.xpos[idx.body_ids[i]], atol=2e-6)


def test_fk_jit_matches_eager_and_batches(params):
    q = _random_q(jax.random.PRNGKey(1), 6, params).reshape(2, 3, 7)
    eager = kin.tip_pose(params, q)
    jitted = jax.jit(kin.tip_pose)(params, q)
    np.testing.assert_allclose(eager, jitted, atol=1e-6)
    np.testing.assert_allclose(eager[1, 2], kin.tip_pose(params, q[1, 2]), atol=1e-6)


def test_jacobian_matches_finite_differences():
    p = kin.make_params("l")
    jax.config.update("jax_enable_x64", True)
    try:
        p64 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, p)
        q = jnp.array([0.3, -0.5, 0.2, -2.0, 0.4, 1.8, -0.6], dtype=jnp.float64)
        J = np.asarray(kin.jacobian(p64, q))
        eps = 1e-6
        T0 = np.asarray(kin.tip_pose(p64, q))
        for j in range(7):
            Tj = np.asarray(kin.tip_pose(p64, q.at[j].add(eps)))
            np.testing.assert_allclose((Tj[:3, 3] - T0[:3, 3]) / eps, J[:3, j], atol=1e-5)
            dR = (Tj[:3, :3] - T0[:3, :3]) / eps @ T0[:3, :3].T  # skew(omega)
            np.testing.assert_allclose([dR[2, 1], dR[0, 2], dR[1, 0]], J[3:, j], atol=1e-5)
    finally:
        jax.config.update("jax_enable_x64", False)


def test_spd_solve_matches_numpy():
    A = np.random.default_rng(0).normal(size=(5, 7, 7))
    A = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(7)
    b = np.random.default_rng(1).normal(size=(5, 7))
    x = np.asarray(kin._spd_solve(jnp.asarray(A), jnp.asarray(b)))
    np.testing.assert_allclose(x, np.linalg.solve(A, b[..., None])[..., 0], rtol=2e-3, atol=2e-3)


def test_ik_reaches_random_reachable_targets_and_fails_cleanly(params):
    # 508 reachable targets (FK of random configurations) + 4 unreachable ones (2 m away), one compile
    n = 512
    q_true = _random_q(jax.random.PRNGKey(2), n, params)
    T = kin.tip_pose(params, q_true)
    far = jnp.eye(4).at[:3, 3].set(jnp.array([2.0, 0.0, 0.5]))
    T = T.at[-4:].set(far)
    mid = jnp.broadcast_to(0.5 * (params.lower + params.upper), (n, 7))
    res = kin.ik_two_stage(params, T, jax.random.PRNGKey(3), q_init=mid)  # 4 restarts, 16 more for failures
    assert res.q.shape == (n, 7) and res.success.shape == (n,)
    pe, re = kin.pose_errors(params, res.q, T)
    ok = (np.asarray(pe) <= 1e-3) & (np.asarray(re) <= np.deg2rad(1.0))
    np.testing.assert_array_equal(ok, np.asarray(res.success))  # reported success is the real error
    assert ok[:-4].mean() > 0.99, ok[:-4].mean()
    assert not ok[-4:].any() and np.all(np.asarray(res.pos_err[-4:]) > 0.9)  # unreachable: clean failure
    assert bool(jnp.all(kin.within_limits(params, res.q)))
    # seeded from the true solution (same shapes: no recompile): returns (nearly) it
    res2 = kin.ik_two_stage(params, T, jax.random.PRNGKey(6), q_init=q_true)
    assert bool(jnp.all(res2.success[:-4]))
    assert float(jnp.max(jnp.abs(res2.q[:-4] - q_true[:-4]))) < 0.05
    with pytest.raises(ValueError, match="4, 4"):
        kin.ik(params, jnp.eye(3), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="flat batch"):
        kin.ik_two_stage(params, T[0], jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"\[\.\.\., 7\]"):
        kin.link_poses(params, jnp.zeros(6))


def test_ik_free_axis(params):
    q_true = _random_q(jax.random.PRNGKey(4), 128, params)
    T = kin.tip_pose(params, q_true)
    # rotate targets about their own z axis: the free-axis solve must still succeed on the tool axis
    c, s = np.cos(1.0), np.sin(1.0)
    Rz = jnp.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], jnp.float32)
    res = kin.ik(params, T @ Rz, jax.random.PRNGKey(5), free_axis=True)
    Tq = kin.tip_pose(params, res.q)
    assert float(res.success.mean()) > 0.98
    ang = np.degrees(np.arccos(np.clip(np.sum(np.asarray(Tq[:, :3, 2] * T[:, :3, 2]), -1), -1, 1)))
    assert np.all(ang[np.asarray(res.success)] < 1.0)
    pos = np.linalg.norm(np.asarray(Tq[:, :3, 3] - T[:, :3, 3]), axis=-1)
    assert np.all(pos[np.asarray(res.success)] < 1e-3)


def test_collision_distance_analytic(params):
    q = jnp.asarray(rb.Q_HOME, jnp.float32)
    T = kin.tip_pose(params, q)
    tip, z = np.asarray(T[:3, 3]), np.asarray(T[:3, 2])
    # a sphere of radius 2 cm centred 5 cm ahead of the cup along its axis: clearance 3 cm
    scene = kin.make_scene(spheres=[[*(tip + 0.05 * z), 0.02]], floor_z=None)
    np.testing.assert_allclose(float(kin.collision_distance(params, q, scene)), 0.03, atol=1e-5)
    # a box whose face is 1 cm ahead of the cup
    Tb = np.eye(4)
    Tb[:3, 3] = tip + 0.11 * z
    box = kin.make_scene(boxes=[(Tb, (0.1, 0.1, 0.1))], floor_z=None)
    np.testing.assert_allclose(float(kin.collision_distance(params, q, box)), 0.01, atol=1e-5)
    assert bool(kin.in_collision(params, q, box, margin=0.02)) and not bool(kin.in_collision(params, q, box))
    # floor at 0.2 m: base + link1 (z 0..0.333) are ignored; the lowest tested part at home is the joint-2
    # housing, a horizontal capsule of radius 0.065 at z = 0.333
    floor = kin.make_scene(floor_z=0.2)
    np.testing.assert_allclose(float(kin.collision_distance(params, q, floor)), 0.333 - 0.065 - 0.2, atol=1e-5)
    # batched + jit
    qs = jnp.stack([q, q])
    np.testing.assert_allclose(jax.jit(kin.collision_distance)(params, qs, box), [0.01, 0.01], atol=1e-5)
    with pytest.raises(ValueError, match="spheres"):
        kin.make_scene(spheres=[[0, 0, np.nan, 0.1]])


_seg_box_jit = jax.jit(kin._seg_box_dist)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-0.5, 0.5), min_size=6, max_size=6),
    st.lists(st.floats(0.01, 0.2), min_size=3, max_size=3),
)
def test_segment_box_distance_vs_sampling(seg, half):
    p0, p1, h = np.array(seg[:3]), np.array(seg[3:]), np.array(half)
    d = float(_seg_box_jit(jnp.asarray(p0, jnp.float32), jnp.asarray(p1, jnp.float32), jnp.asarray(h, jnp.float32)))
    t = np.linspace(0, 1, 4001)[:, None]
    x = p0 + t * (p1 - p0)
    ref = np.linalg.norm(x - np.clip(x, -h, h), axis=1).min()
    # ref over-estimates the true distance by at most the sampling step; d must not report more clearance
    assert d <= ref + 1e-3, (d, ref)
    assert d >= ref - 1e-3, (d, ref)


def test_ik_fixed_batch_chunks_pad_and_match_direct_calls(params):
    # 5 reachable targets in chunks of 4 (the second padded): the same numbers as calling ik on each padded chunk
    q_true = _random_q(jax.random.PRNGKey(7), 5, params)
    T = np.asarray(kin.tip_pose(params, q_true))
    keys = jax.random.split(jax.random.PRNGKey(8), kin.n_chunks(5, 4))
    q0 = np.asarray(0.5 * (params.lower + params.upper))
    r = kin.ik_fixed_batch(params, T, keys, q0, batch_size=4, free_axis=True)
    assert isinstance(r.q, np.ndarray) and r.q.shape == (5, 7) and r.success.shape == (5,)
    T2 = np.concatenate([T[4:], np.repeat(T[4:], 3, 0)]).astype(np.float32)
    q4 = jnp.broadcast_to(q0, (4, 7))
    direct = [kin.ik(params, jnp.asarray(T[:4], jnp.float32), keys[0], q_init=q4, free_axis=True),
              kin.ik(params, jnp.asarray(T2), keys[1], q_init=q4, free_axis=True)]
    both = lambda f: np.concatenate([np.asarray(f(direct[0])), np.asarray(f(direct[1]))[:1]])
    np.testing.assert_allclose(r.q, both(lambda x: x.q), atol=1e-6)
    np.testing.assert_array_equal(r.success, both(lambda x: x.success))
    assert r.success.sum() >= 4  # FK targets are reachable
    pe, re = kin.pose_errors(params, jnp.asarray(r.q), jnp.asarray(T, jnp.float32), free_axis=True)
    np.testing.assert_array_equal((np.asarray(pe) <= 1e-3) & (np.asarray(re) <= np.deg2rad(1.0)), r.success)
    with pytest.raises(ValueError, match="need 2 PRNG keys"):
        kin.ik_fixed_batch(params, T, keys[0], q0, batch_size=4)
    with pytest.raises(ValueError, match="flat batch"):
        kin.ik_fixed_batch(params, T[0], keys[0], q0, batch_size=4)
    with pytest.raises(ValueError, match="n >= 1"):
        kin.n_chunks(0, 4)
