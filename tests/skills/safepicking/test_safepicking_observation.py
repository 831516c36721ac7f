"""SafePicking observation: layout checks, ee history, misdetection thresholds, pose-noise statistics."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skills.safepicking import observation as O


@jax.jit
def _pile(key):
    """Random world positions (8, 3) and unit quaternions (8, 4) (drawn flat: fast to compile)."""
    k1, k2 = jax.random.split(key)
    pos = jax.random.uniform(k1, (24,)).reshape(8, 3)
    quat = jax.random.normal(k2, (32,)).reshape(8, 4)
    return pos, quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)


def test_layout_shapes_and_encoding():
    obs = O.random_observation(jax.random.PRNGKey(0), (2,))
    assert obs.batch_shape == (2,)
    for name, tail in O.Observation.trailing_shapes().items():
        assert getattr(obs, name).shape == (2, *tail), name
    assert obs.object_labels.shape == (2, 8, 7) and obs.ee_poses.shape == (2, 5, 7)
    np.testing.assert_array_equal(np.asarray(obs.object_labels).sum(-1), 1)
    np.testing.assert_array_equal(np.asarray(obs.grasp_flags).sum(-1), 1)
    # noise-free: init == current
    for f in ("object_labels", "object_poses", "grasp_flags", "object_valid"):
        np.testing.assert_array_equal(getattr(obs, f), getattr(obs, f + "_init"))
    # quaternions w >= 0 and unit; ee history: zeros then the post-grasp tip, which sits at the origin xy
    q = np.asarray(obs.object_poses[..., 3:])
    assert np.all(q[..., 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1, atol=1e-6)
    np.testing.assert_array_equal(obs.ee_poses[:, :4], 0)
    np.testing.assert_allclose(obs.ee_poses[:, -1, :2], 0, atol=1e-7)


def test_class_one_hot_order_and_errors():
    oh = O.class_one_hot(jnp.asarray([2, 16, 11]))
    np.testing.assert_array_equal(np.argmax(oh, -1), [0, 6, 3])
    with pytest.raises(ValueError, match=r"class id\(s\) \[4\]"):
        O.class_one_hot(jnp.asarray([2, 4]))
    assert float(jax.jit(O.class_one_hot)(jnp.asarray([4])).sum()) == 0  # traced: zero row, no error


def test_relative_xy_absolute_z():
    p = jnp.asarray([[0.6, 0.1, 0.2]])
    q = jnp.asarray([[0.0, 0.0, 0.0, -1.0]])  # w = 0, canonical sign keeps it; then check a flip
    row = O.encode_poses(p, q, jnp.asarray([0.5, -0.1]))
    np.testing.assert_allclose(row[0, :3], [0.1, 0.2, 0.2], atol=1e-7)
    row2 = O.encode_poses(p, jnp.asarray([[-0.5, 0.5, -0.5, 0.5]]), jnp.zeros(2))
    np.testing.assert_allclose(row2[0, 3:], [0.5, -0.5, 0.5, -0.5], atol=1e-7)


def test_shape_check_names_field():
    obs = O.random_observation(jax.random.PRNGKey(1), (2,))
    with pytest.raises(ValueError, match=r"Observation.heightmap must have shape \(\.\.\., 128, 128\)"):
        dataclasses.replace(obs, heightmap=jnp.zeros((2, 64, 64))).check()
    with pytest.raises(ValueError, match="object_poses_init has batch shape"):
        dataclasses.replace(obs, object_poses_init=jnp.zeros((3, 8, 7))).check()


def test_ee_history_push_newest_last():
    h = O.init_ee_history(jnp.full(7, 1.0))
    for i in range(2, 8):
        h = O.push_ee_history(h, jnp.full(7, float(i)))
    np.testing.assert_array_equal(h[:, 0], [3, 4, 5, 6, 7])
    h = O.push_ee_history(O.init_ee_history(jnp.full(7, 1.0)), jnp.full(7, 2.0))
    np.testing.assert_array_equal(h[:, 0], [0, 0, 0, 1, 2])


def test_update_observation_keeps_init_and_static_maps():
    key = jax.random.PRNGKey(2)
    obs = jax.tree_util.tree_map(lambda x: x[0], O.random_observation(key, (2,), noise_scale=1.0,
                                                                       miss_threshold=0.5))
    pos, quat = _pile(jax.random.PRNGKey(3))
    tip = jnp.asarray([0.5, 0.0, 0.6])
    new = jax.jit(O.update_observation)(obs, pos, quat, tip, jnp.asarray([0.0, 1, 0, 0]))
    for f in ("object_poses_init", "object_labels_init", "object_valid_init", "heightmap", "maskmap"):
        np.testing.assert_array_equal(getattr(new, f), getattr(obs, f))
    np.testing.assert_allclose(new.object_poses[:, :3], pos - jnp.asarray([*obs.origin_xy, 0]), atol=1e-6)
    np.testing.assert_array_equal(new.ee_poses[:-1], obs.ee_poses[1:])
    np.testing.assert_allclose(new.ee_poses[-1, :3], tip - jnp.asarray([*obs.origin_xy, 0]), atol=1e-6)


def test_misdetection_thresholds():
    labels = O.class_one_hot(jnp.asarray(O.CLASS_IDS + (2,)))
    poses = jnp.ones((8, 7))
    flags = jax.nn.one_hot(1, 8)
    vis = jnp.asarray([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.9, 1.0])
    for miss in (0.0, 0.25, 0.4, 1.0, 1.01):
        l, p, f, v = O.detect(jax.random.PRNGKey(0), labels, poses, flags, jnp.ones(8, bool), vis, 0.0, miss)
        want = ~(np.asarray(vis) < miss)  # visibility == miss is detected
        np.testing.assert_array_equal(v, want)
        np.testing.assert_array_equal(np.asarray(l).sum(-1), want.astype(np.float32))
        np.testing.assert_array_equal(np.asarray(p)[~want], 0)
        np.testing.assert_array_equal(np.asarray(p)[want], 1)  # s = 0: no noise
        assert float(f[1]) == float(want[1])  # the target can be missed too
    # already-invalid rows stay invalid
    _, _, _, v = O.detect(jax.random.PRNGKey(0), labels, poses, flags, jnp.arange(8) < 4, vis, 0.0, 0.0)
    np.testing.assert_array_equal(v, np.arange(8) < 4)


def test_pose_noise_statistics_and_independence_of_visibility():
    n, s = 4000, 2.0
    key = jax.random.PRNGKey(4)
    labels = jnp.tile(O.class_one_hot(jnp.full(8, 5)), (n, 1, 1))
    poses = jnp.tile(jnp.asarray([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0]), (n, 8, 1))
    vis = jnp.tile(jnp.linspace(0.5, 1.0, 8), (n, 1))
    _, p, _, v = O.detect(key, labels, poses, jnp.zeros((n, 8)), jnp.ones((n, 8), bool), vis, s, 0.3)
    assert bool(jnp.all(v))
    d = np.asarray(p - poses).reshape(-1, 7)  # 32000 samples per component
    want = np.asarray([0.01 * s] * 3 + [0.03 * s] * 4)
    np.testing.assert_allclose(d.std(0), want, rtol=0.03)
    np.testing.assert_allclose(d.mean(0), 0, atol=3 * want.max() / np.sqrt(len(d)) * 2)
    # not renormalised
    assert np.abs(np.linalg.norm(np.asarray(p[..., 3:]), axis=-1) - 1).max() > 1e-2
    # the noise std does not depend on visibility (per object column)
    per_obj = np.asarray(p - poses)[..., 0].std(0)
    np.testing.assert_allclose(per_obj, 0.01 * s, rtol=0.1)
    # broadcast noise scale per batch element
    scales = jnp.where(jnp.arange(n) < n // 2, 0.0, 1.0)
    _, p2, _, _ = O.detect(key, labels, poses, jnp.zeros((n, 8)), jnp.ones((n, 8), bool), vis, scales, 0.0)
    np.testing.assert_array_equal(p2[: n // 2], poses[: n // 2])
    assert float(jnp.abs(p2[n // 2:] - poses[n // 2:]).max()) > 0


def test_noise_params_share_one_uniform():
    s, miss = O.sample_noise_params(jax.random.PRNGKey(5), (10000,))
    s, miss = np.asarray(s), np.asarray(miss)
    assert s.min() >= 1 and s.max() < 5 and miss.min() >= 0.2 and miss.max() < 1.0
    np.testing.assert_allclose((s - 1) / 4, (miss - 0.2) / 0.8, atol=1e-6)
    np.testing.assert_allclose(s.mean(), 3.0, atol=0.05)
    np.testing.assert_allclose(s.std(), 4 / np.sqrt(12), rtol=0.03)


def test_key_determinism():
    k1, k2 = jax.random.PRNGKey(7), jax.random.PRNGKey(8)
    a = O.random_observation(k1, (2,), noise_scale=1.0, miss_threshold=0.5)
    b = O.random_observation(k1, (2,), noise_scale=1.0, miss_threshold=0.5)
    c = O.random_observation(k2, (2,), noise_scale=1.0, miss_threshold=0.5)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert float(jnp.abs(a.object_poses_init - c.object_poses_init).max()) > 0
    # detect: jit vs no-jit
    args = (k2, a.object_labels, a.object_poses, a.grasp_flags, a.object_valid, jnp.linspace(0, 1, 8), 2.0, 0.5)
    for x, y in zip(O.detect(*args), jax.jit(O.detect)(*args)):
        np.testing.assert_allclose(x, y, atol=1e-6)


def test_decode_poses_inverts_encode_and_normalises():
    k1, k2 = jax.random.split(jax.random.PRNGKey(4))
    pos = jax.random.uniform(k1, (3, 8, 3), minval=0.2, maxval=0.8)
    q = jax.random.normal(k2, (3, 8, 4))
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    origin = jnp.asarray([[0.5, -0.1], [0.4, 0.0], [0.6, 0.1]])
    rows = O.encode_poses(pos, q, origin[:, None, :])
    p2, q2 = jax.jit(O.decode_poses)(rows, origin[:, None, :])
    np.testing.assert_allclose(p2, pos, atol=1e-6)
    np.testing.assert_allclose(np.abs((np.asarray(q2) * np.asarray(q)).sum(-1)), 1.0, atol=1e-6)  # same rotation
    _, q3 = O.decode_poses(rows.at[..., 3:].multiply(1.3), origin[:, None, :])  # unnormalised (noise) -> unit
    np.testing.assert_allclose(np.linalg.norm(q3, axis=-1), 1.0, atol=1e-6)
    _, q0 = O.decode_poses(jnp.zeros((7,)), jnp.zeros((2,)))  # a misdetected (zero) row
    np.testing.assert_array_equal(q0, [1.0, 0.0, 0.0, 0.0])
