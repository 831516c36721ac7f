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
