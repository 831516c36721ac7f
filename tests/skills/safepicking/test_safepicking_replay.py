"""Prioritized replay: insertion at max priority, wrap-around, proportional sampling, IS weights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skills.safepicking import replay as R


def _item(i):
    return {"x": jnp.full((3,), float(i)), "a": jnp.asarray(i, jnp.int32), "m": jnp.asarray(i % 2 == 0)}


def test_init_add_and_wrap_around():
    buf = R.init(_item(0), capacity=5)
    assert buf.capacity == 5 and buf.data["x"].shape == (5, 3) and buf.data["m"].dtype == jnp.bool_
    assert int(buf.size) == 0 and float(buf.priority.sum()) == 0 and float(buf.max_priority) == 1.0
    add = jax.jit(R.add)
    for i in range(3):
        buf = add(buf, _item(i))
    assert int(buf.size) == 3 and int(buf.insert) == 3
    np.testing.assert_array_equal(buf.priority, [1, 1, 1, 0, 0])
    buf = R.update_priorities(buf, jnp.asarray([0, 1]), jnp.asarray([3.0, 0.5]))
    assert float(buf.max_priority) == 3.0
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[_item(i) for i in range(3, 7)])
    buf = jax.jit(R.add_batch)(buf, batch)  # 4 more: slots 3, 4, 0, 1
    assert int(buf.size) == 5 and int(buf.insert) == 2
    np.testing.assert_array_equal(buf.data["a"], [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(buf.data["x"][:, 0], [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(buf.data["m"], [False, True, True, False, True])
    np.testing.assert_array_equal(buf.priority, [3, 3, 1, 3, 3])  # new entries at the max recorded priority
    with pytest.raises(ValueError, match="capacity 5"):
        R.add_batch(buf, jax.tree_util.tree_map(lambda x: jnp.stack([x] * 6), _item(0)))
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        R.init(_item(0), 0)


def test_sampling_proportional_to_priority():
    buf = R.init(_item(0), capacity=10)
    for i in range(8):  # two empty slots stay at priority 0
        buf = R.add(buf, _item(i))
    p = jnp.asarray([1.0, 2.0, 3.0, 4.0, 0.5, 0.25, 5.0, 8.0])
    buf = R.update_priorities(buf, jnp.arange(8), p)
    n = 40000
    idx, items, prio = jax.jit(R.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), n)
    np.testing.assert_array_equal(items["a"], idx)
    np.testing.assert_allclose(prio, np.asarray(p)[np.asarray(idx)])
    counts = np.bincount(np.asarray(idx), minlength=10)
    assert counts[8] == 0 and counts[9] == 0
    expected = n * np.asarray(p) / float(p.sum())
    chi2 = float(((counts[:8] - expected) ** 2 / expected).sum())
    assert chi2 < 26.1, chi2  # 7 degrees of freedom: P(chi2 > 26.1) ~ 5e-4
    # and a wrong hypothesis (uniform) is rejected by the same statistic
    uni = np.full(8, n / 8)
    assert float(((counts[:8] - uni) ** 2 / uni).sum()) > 1000


def test_priority_and_importance_weight_formulas():
    loss = jnp.asarray([0.0, 1.0, 4.0, 0.25])
    p = R.priority_from_loss(loss)
    np.testing.assert_allclose(p, np.sqrt(np.asarray(loss) + 1e-12), rtol=1e-6)
    w = R.importance_weights(jnp.asarray([1.0, 4.0, 0.25, 16.0]))
    raw = 1 / np.sqrt([1.0, 4.0, 0.25, 16.0])
    np.testing.assert_allclose(w, raw / raw.max(), rtol=1e-6)
    assert float(w.max()) == pytest.approx(1.0)


def test_update_priorities_jit_matches_eager():
    buf = R.init(_item(0), capacity=6)
    buf = R.add_batch(buf, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[_item(i) for i in range(4)]))
    idx, prio = jnp.asarray([2, 0]), jnp.asarray([0.3, 7.0])
    a, b = R.update_priorities(buf, idx, prio), jax.jit(R.update_priorities)(buf, idx, prio)
    np.testing.assert_array_equal(a.priority, b.priority)
    np.testing.assert_allclose(a.priority, [7.0, 1.0, 0.3, 1.0, 0, 0], rtol=1e-6)
    assert float(a.max_priority) == 7.0


# ------------------------------------------------------------------------------------------------------------
# compact storage of SafePicking transitions (float16 heightmap, bit-packed mask, next_obs = step fields only)


def _transitions(n, seed=0):
    """n transitions of random observations whose next_obs comes from update_observation (as in the env)."""
    return R.random_transitions(jax.random.PRNGKey(seed), n)


def _assert_round_trip(got, want):
    h, h0 = np.asarray(got.obs.heightmap), np.asarray(want.obs.heightmap)
    assert h.dtype == np.float32 and h.shape == h0.shape
    assert np.all(np.abs(h - h0) <= 2.0 ** -11 * np.abs(h0)), np.abs(h - h0).max()  # float16 rounding
    assert np.abs(h - h0).max() > 0  # really stored at half precision
    for o, o0 in ((got.obs, want.obs), (got.next_obs, want.next_obs)):
        np.testing.assert_array_equal(o.maskmap, o0.maskmap)
        assert np.asarray(o.maskmap).dtype == bool
        for f in ("object_labels", "object_poses", "grasp_flags", "object_valid", "object_labels_init",
                  "object_poses_init", "grasp_flags_init", "object_valid_init", "ee_poses", "origin_xy"):
            np.testing.assert_array_equal(getattr(o, f), getattr(o0, f), err_msg=f)
    np.testing.assert_array_equal(got.next_obs.heightmap, got.obs.heightmap)
    for f in ("motion", "terminate", "reward", "done", "next_valid"):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)


def test_compact_round_trip_and_footprint():
    t = _transitions(6)
    _assert_round_trip(R.unpack(R.pack(t)), t)
    _assert_round_trip(jax.jit(lambda x: R.unpack(R.pack(x)))(t), t)  # jit vs no-jit
    buf = R.init(jax.tree_util.tree_map(lambda x: x[0], t), capacity=8)
    assert isinstance(buf.data, R.StoredTransition)
    assert buf.data.heightmap.dtype == jnp.float16 and buf.data.mask_bits.shape == (8, 128, 16)
    buf = jax.jit(R.add_batch)(buf, t)
    idx, items, _ = R.sample(buf, jax.random.PRNGKey(3), 64)
    _assert_round_trip(items, jax.tree_util.tree_map(lambda x: x[np.asarray(idx)], t))
    assert set(np.asarray(idx).tolist()) <= set(range(6))
    # bytes per transition, recomputed from the layout: small observation fields (f32, bool valid masks),
    # heightmap 128^2 x 2 B, mask 128^2 / 8 B, next poses (8 + 5) x 7 x 4 B, scalars, valid motions, priority
    small = 2 * (8 * 7 * 4 + 8 * 7 * 4 + 8 * 4 + 8) + 5 * 7 * 4 + 2 * 4
    one = jax.tree_util.tree_map(lambda x: x[0], t)
    assert R.bytes_per_transition(one) == small + 128 * 128 * 2 + 128 * 16 + 13 * 7 * 4 + 4 + 4 + 4 + 1 + 486 + 4
    assert R.bytes_per_transition(one, compact=False) == 2 * (small + 128 * 128 * 4 + 128 * 128) + 13 + 486 + 4
    assert not isinstance(R.init(one, 4, compact=False).data, R.StoredTransition)


def test_compact_rejects_next_obs_with_a_changed_static_field():
    import dataclasses

    t = _transitions(2)
    bad = dataclasses.replace(t, next_obs=dataclasses.replace(t.next_obs, heightmap=t.next_obs.heightmap + 0.01))
    with pytest.raises(ValueError, match="next_obs.heightmap differs"):
        R.pack(bad)
    buf = R.init(jax.tree_util.tree_map(lambda x: x[0], t), capacity=4)
    with pytest.raises(ValueError, match="update_observation"):
        R.add_batch(buf, bad)
    R.check_static({"x": 1})  # not a transition of Observations: nothing to check


def test_compact_sampling_draws_the_same_indices_as_plain_storage():
    t = _transitions(10, seed=1)
    one = jax.tree_util.tree_map(lambda x: x[0], t)
    p = jnp.asarray([1.0, 2.0, 0.1, 4.0, 0.5, 3.0, 0.25, 5.0, 1.5, 8.0])
    bufs = []
    for compact in (True, False):
        b = R.add_batch(R.init(one, capacity=12, compact=compact), t)
        bufs.append(R.update_priorities(b, jnp.arange(10), p))
    np.testing.assert_array_equal(bufs[0].priority, bufs[1].priority)
    for key in (jax.random.PRNGKey(0), jax.random.PRNGKey(11)):
        (i0, x0, p0), (i1, x1, p1) = (jax.jit(R.sample, static_argnums=2)(b, key, 300) for b in bufs)
        np.testing.assert_array_equal(i0, i1)  # the layout does not touch the draw
        np.testing.assert_array_equal(p0, p1)
        _assert_round_trip(x0, x1)
    # same draws => same distribution; the proportional law itself: test_sampling_proportional_to_priority
    assert set(np.asarray(i0).tolist()) <= set(range(10)) and len(set(np.asarray(i0).tolist())) == 10
