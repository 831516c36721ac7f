"""SafePicking DQN: schedules and formulas, epsilon-greedy over valid motions, one update on a fixed batch with a
real Q network, priorities written back, jit vs no-jit, and a 2-step chain MDP where the learned greedy policy
beats a random one."""

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from skills.safepicking import dqn as D
from skills.safepicking import observation as O
from skills.safepicking import qnet as Q
from skills.safepicking import replay as R

M = 4  # motions of the toy problems (the DQN code takes M from the Q shape)


class TinyQ(nn.Module):
    @nn.compact
    def __call__(self, x):
        h = nn.relu(nn.Dense(32)(x))
        h = nn.relu(nn.Dense(32)(h))
        return nn.Dense(M * 2)(h).reshape(x.shape[0], M, 2)


def tiny_params(d_in, seed=0):
    shapes = jax.eval_shape(lambda: TinyQ().init(jax.random.PRNGKey(0), jnp.zeros((1, d_in))))
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(
        lambda s: jnp.asarray(rng.normal(0, 1 / np.sqrt(s.shape[0]), s.shape) if s.ndim == 2 else np.zeros(s.shape),
                              jnp.float32), shapes)


def _tiny_q_all(params, obs, key=None, train=False):
    return TinyQ().apply(params, obs)


tiny_q_fn = D.gather_motion(_tiny_q_all)  # the dqn protocol's motion argument, by gathering


# ------------------------------------------------------------------------------------------------------------
# config, schedules, arithmetic


def test_config_defaults_and_errors():
    cfg = D.DQNConfig()
    assert (cfg.gamma, cfg.learning_rate, cfg.tau, cfg.batch_size, cfg.replay_capacity) == (0.9, 1e-3, 0.005, 128,
                                                                                         50_000)
    assert (cfg.warmup_transitions, cfg.replay_ratio, cfg.epsilon_decay_iterations) == (1000, 16.0, 5000)
    assert D.DQNConfig.from_dict({"gamma": 0.5}).gamma == 0.5
    with pytest.raises(ValueError, match=r"unknown DQNConfig key\(s\) \['gama'\]; valid keys: .*'gamma'"):
        D.DQNConfig.from_dict({"gama": 0.5})
    with pytest.raises(ValueError, match="tau must be in"):
        D.DQNConfig(tau=0.0)


def test_epsilon_schedule():
    cfg = D.DQNConfig()
    it = jnp.asarray([0, 1, 2500, 5000, 6000, 100_000])
    want = [1.0, 1.0 - 0.99 / 5000, 0.505, 0.01, 0.01, 0.01]
    np.testing.assert_allclose(D.epsilon(cfg, it), want, rtol=1e-6)


def test_replay_ratio_arithmetic():
    cfg = D.DQNConfig()
    assert D.updates_per_transition(cfg) == 0.125
    assert D.updates_due(cfg, 999, 0) == 0 and D.updates_due(cfg, 1000, 0) == 0
    assert D.updates_due(cfg, 1007, 0) == 0 and D.updates_due(cfg, 1008, 0) == 1
    assert D.updates_due(cfg, 1000 + 8 * 250, 100) == 150
    assert D.updates_due(cfg, 1000 + 8 * 250, 300) == 0  # learner ahead: wait
    # the released checkpoints' iterations correspond to ~0.68M transitions
    assert D.updates_due(cfg, 1000 + 84_500 * 8, 0) == 84_500


def test_soft_update_formula():
    target = {"a": jnp.asarray([0.0, 10.0]), "b": jnp.asarray(1.0)}
    online = {"a": jnp.asarray([1.0, 2.0]), "b": jnp.asarray(3.0)}
    out = D.soft_update(target, online, 0.005)
    np.testing.assert_allclose(out["a"], [0.005, 0.995 * 10 + 0.005 * 2], rtol=1e-6)
    np.testing.assert_allclose(out["b"], 0.995 + 0.015, rtol=1e-6)


def test_td_target_max_over_target_network():
    q_next = jnp.asarray([[[0.0, 1.0], [3.0, -1.0]], [[5.0, 0.0], [0.0, 0.0]]])  # (B=2, M=2, 2)
    y = D.td_target(q_next, jnp.asarray([1.0, 2.0]), jnp.asarray([False, True]), 0.9)
    np.testing.assert_allclose(y, [1 + 0.9 * 3, 2.0], rtol=1e-6)
    y = D.td_target(q_next, jnp.asarray([1.0, 2.0]), jnp.asarray([False, False]), 0.9,
                    jnp.asarray([[True, False], [False, False]]))
    np.testing.assert_allclose(y, [1 + 0.9 * 1, 2.0], rtol=1e-6)  # valid-only max; none valid -> 0


# ------------------------------------------------------------------------------------------------------------
# acting


def test_greedy_and_exploration_respect_valid_mask():
    n = 4000
    cfg = D.DQNConfig()
    valid = jnp.tile(jnp.asarray([True, False, True, True, False, True]), (n, 1))
    q = jax.random.normal(jax.random.PRNGKey(0), (n * 12,)).reshape(n, 6, 2)
    q = q.at[:, 1].set(100.0).at[:, 4].set(50.0)  # invalid motions score best
    last = jnp.arange(n) % 4 == 0
    select = jax.jit(functools.partial(D.select_action, cfg=cfg))
    for eps in (0.0, 0.5, 1.0):
        m, f = select(jax.random.PRNGKey(1), q, valid, last, eps)
        assert not bool(jnp.any((m == 1) | (m == 4)))
        assert bool(jnp.all(f[last] == 1))
    gm, gf = D.greedy_action(q, valid, last)
    qm = np.where(np.asarray(valid)[..., None], np.asarray(q), -np.inf)
    qm[np.asarray(last), :, 0] = -np.inf
    best = qm.reshape(n, -1).argmax(-1)
    np.testing.assert_array_equal(gm, best // 2)
    np.testing.assert_array_equal(gf, best % 2)
    # exploration: uniform over the 4 valid motions, flag probability 0.2 away from the last step
    m, f = select(jax.random.PRNGKey(2), q, valid, last, 1.0)
    counts = np.bincount(np.asarray(m), minlength=6)[[0, 2, 3, 5]]
    chi2 = float(((counts - n / 4) ** 2 / (n / 4)).sum())
    assert chi2 < 16.3, chi2  # 3 dof, P ~ 1e-3
    rate = float(jnp.mean(f[~last]))
    assert abs(rate - 0.2) < 0.03, rate
    # no-jit agrees
    m2, f2 = D.select_action(jax.random.PRNGKey(2), q, valid, last, 1.0, cfg)
    np.testing.assert_array_equal(m, m2)
    np.testing.assert_array_equal(f, f2)


# ------------------------------------------------------------------------------------------------------------
# learning with the real network on observations


@pytest.fixture(scope="module")
def conv_setup():
    net = Q.make_qnet("conv_net")
    obs = O.random_observation(jax.random.PRNGKey(0), (4,))
    nxt = O.random_observation(jax.random.PRNGKey(1), (4,))
    params = Q.init_params(net, jax.random.PRNGKey(2), obs)
    batch = D.Transition(obs=obs, motion=jnp.asarray([0, 229, 485, 17], jnp.int32),
                         terminate=jnp.asarray([0, 1, 0, 1], jnp.int32), reward=jnp.asarray([-1.0, 1.0, 0.5, 2.0]),
                         done=jnp.asarray([False, True, False, True]), next_obs=nxt,
                         next_valid=jnp.ones((4, 486), bool))
    return Q.make_q_fn(net), params, batch


def test_update_on_observations_lowers_td_error_and_moves_target(conv_setup):
    q_fn, params, batch = conv_setup
    cfg = D.DQNConfig(batch_size=4)
    state = D.init_state(params, cfg)
    w = R.importance_weights(jnp.asarray([1.0, 0.5, 2.0, 1.5]))
    upd = jax.jit(functools.partial(D.update, q_fn=q_fn, cfg=cfg))
    new, huber0, m0 = upd(state, batch, w, None)
    np.testing.assert_allclose(m0["loss"], np.mean(np.asarray(w) * np.asarray(huber0)), rtol=1e-5)
    assert int(new.step) == 1
    # the loss of the next update is the TD loss at the updated online and target networks, on the same batch
    _, _, m1 = upd(new, batch, w, None)
    assert float(m1["loss"]) < float(m0["loss"]) - 1e-4, (float(m0["loss"]), float(m1["loss"]))
    # Polyak: target = 0.995 target + 0.005 new online
    want = jax.tree_util.tree_map(lambda t, p: 0.995 * t + 0.005 * p, state.target_params, new.params)
    for a, b in zip(jax.tree_util.tree_leaves(new.target_params), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8)


# ------------------------------------------------------------------------------------------------------------
# toy problems with a tiny MLP


def test_learner_step_jit_matches_eager_and_writes_priorities():
    cfg = D.DQNConfig(batch_size=8, replay_capacity=16)
    ks = jax.random.split(jax.random.PRNGKey(5), 4)
    obs = jax.random.normal(ks[0], (60,)).reshape(10, 6)
    data = D.Transition(obs=obs, motion=jnp.arange(10, dtype=jnp.int32) % M,
                        terminate=jnp.arange(10, dtype=jnp.int32) % 2, reward=jax.random.normal(ks[1], (10,)),
                        done=jnp.arange(10) % 3 == 0, next_obs=obs[::-1], next_valid=jnp.ones((10, M), bool))
    buf = R.add_batch(R.init(jax.tree_util.tree_map(lambda x: x[0], data), cfg.replay_capacity), data)
    buf = R.update_priorities(buf, jnp.arange(10), jnp.linspace(0.2, 2.0, 10))
    state = D.init_state(tiny_params(6), cfg)
    a = D.learner_step(state, buf, ks[2], tiny_q_fn, cfg)
    b = jax.jit(functools.partial(D.learner_step, q_fn=tiny_q_fn, cfg=cfg))(state, buf, ks[2])
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    _, new_buf, metrics = b
    # independent recomputation on the same draw: Huber TD errors, IS-weighted loss, new priorities
    idx, items, prio = R.sample(buf, jax.random.split(ks[2])[0], 8)
    idx, prio = np.asarray(idx), np.asarray(prio)
    q = np.asarray(tiny_q_fn(state.params, items.obs))[np.arange(8), np.asarray(items.motion),
                                                        np.asarray(items.terminate)]
    qn = np.asarray(tiny_q_fn(state.params, items.next_obs)).reshape(8, -1).max(-1)
    y = np.asarray(items.reward) + 0.9 * (1 - np.asarray(items.done)) * qn
    d = np.abs(q - y)
    huber = np.where(d <= 1, 0.5 * d ** 2, d - 0.5)
    w = prio ** -0.5 / (prio ** -0.5).max()
    np.testing.assert_allclose(metrics["loss"], np.mean(w * huber), rtol=1e-4)
    np.testing.assert_allclose(new_buf.priority[idx], np.sqrt(huber + 1e-12), rtol=1e-4, atol=1e-6)
    untouched = np.setdiff1d(np.arange(16), idx)
    np.testing.assert_allclose(new_buf.priority[untouched], np.asarray(buf.priority)[untouched])
    assert float(new_buf.max_priority) == pytest.approx(max(2.0, float(np.sqrt(huber + 1e-12).max())))


# 2-step chain MDP. States: 0 (start), 1 (good), 2 (bad); motion 3 is never valid. Step 0 from state 0:
# motion 1 -> state 1 (cost 0), motions 0, 2 -> state 2 (cost 0.2); terminating at step 0 costs 0.5 more.
# Step 1 (last, flag forced): reward 1 (terminate bonus) + [0, 0, 1] in state 1, + [0, -0.5, -0.5] in state 2.
# Optimal return 2 (motion 1, then motion 2).
VALID = jnp.asarray([True, True, True, False])
C0 = jnp.asarray([-0.2, 0.0, -0.2, -0.2])
R1 = jnp.asarray([[0.0, 0.0, 1.0, 0.0], [0.0, -0.5, -0.5, 0.0]])


def _obs(state, key):
    return jnp.concatenate([jax.nn.one_hot(state, 3), 0.05 * jax.random.normal(key, (state.shape[0] * 3,)).reshape(
        -1, 3)], -1)


@functools.partial(jax.jit, static_argnums=(2,))
def _episodes(key, params, n, eps):
    """n episodes with epsilon-greedy actions from tiny_q_fn(params) -> (step-0 and step-1 transitions, returns)."""
    cfg = D.DQNConfig()
    ks = jax.random.split(key, 5)
    s0 = jnp.zeros((n,), jnp.int32)
    o0 = _obs(s0, ks[0])
    valid = jnp.tile(VALID, (n, 1))
    m0, f0 = D.select_action(ks[1], tiny_q_fn(params, o0), valid, jnp.zeros(n, bool), eps, cfg)
    r0 = C0[m0] - 0.5 * f0
    done0 = f0 == 1
    s1 = jnp.where(m0 == 1, 1, 2)
    o1 = _obs(s1, ks[2])
    m1, f1 = D.select_action(ks[3], tiny_q_fn(params, o1), valid, jnp.ones(n, bool), eps, cfg)
    r1 = 1.0 + R1[s1 - 1, m1]
    t0 = D.Transition(o0, m0, f0, r0, done0, o1, valid)
    t1 = D.Transition(o1, m1, f1, r1, jnp.ones(n, bool), o1, valid)
    return t0, t1, r0 + jnp.where(done0, 0.0, r1)


def test_chain_mdp_greedy_beats_random():
    cfg = D.DQNConfig(batch_size=64, replay_capacity=4096)
    params = tiny_params(6, seed=1)
    t0, t1, ret_random = _episodes(jax.random.PRNGKey(6), params, 1000, 1.0)
    keep = ~np.asarray(t0.done)  # step-1 transitions exist only for episodes that did not terminate at step 0
    t1 = jax.tree_util.tree_map(lambda x: x[keep], t1)
    assert np.all(np.asarray(t1.terminate) == 1)
    buf = R.init(jax.tree_util.tree_map(lambda x: x[0], t0), cfg.replay_capacity)
    buf = R.add_batch(R.add_batch(buf, t0), t1)
    assert int(buf.size) == 1000 + int(keep.sum())

    @jax.jit
    def train(state, buf, key):
        def body(carry, k):
            s, b = carry
            s, b, metrics = D.learner_step(s, b, k, tiny_q_fn, cfg)
            return (s, b), metrics["loss"]
        return jax.lax.scan(body, (state, buf), jax.random.split(key, 1500))

    (state, buf), losses = train(D.init_state(params, cfg), buf, jax.random.PRNGKey(7))
    assert float(losses[-100:].mean()) < 0.2 * float(losses[:100].mean())
    assert float(buf.priority[: int(buf.size)].min()) > 0  # sampled slots got fresh priorities (never 0)
    _, _, ret_greedy = _episodes(jax.random.PRNGKey(8), state.params, 1000, 0.0)
    _, _, ret_random = _episodes(jax.random.PRNGKey(9), params, 1000, 1.0)
    g, r = float(ret_greedy.mean()), float(ret_random.mean())
    assert g > 1.95 and g > r + 0.5, (g, r)
    # the learned Q values approach the Bellman solution at the start state
    q0 = np.asarray(tiny_q_fn(state.params, _obs(jnp.zeros(64, jnp.int32), jax.random.PRNGKey(10)))).mean(0)
    np.testing.assert_allclose(q0[1, 0], 0.9 * 2.0, atol=0.1)
    np.testing.assert_allclose(q0[0, 0], -0.2 + 0.9 * 1.0, atol=0.1)
    np.testing.assert_allclose(q0[1, 1], -0.5, atol=0.1)  # terminating at step 0
