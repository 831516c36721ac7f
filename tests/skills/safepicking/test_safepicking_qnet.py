"""SafePicking Q networks: output shapes, parameter counts, key-padding masking, dropout, jit vs no-jit,
and one transformer layer recomputed in NumPy (PyTorch post-LN semantics)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skills.safepicking import observation as O
from skills.safepicking import qnet as Q

OBS = O.random_observation(jax.random.PRNGKey(0), (2,), noise_scale=1.0, miss_threshold=0.4)
KEY = jax.random.PRNGKey(1)


@pytest.fixture(scope="module")
def fusion():
    net = Q.make_qnet("fusion_net")
    params = Q.init_params(net, KEY, OBS)
    return net, params, jax.jit(Q.make_q_fn(net), static_argnums=3)


@pytest.mark.parametrize("model,n_params", [("fusion_net", 70686), ("openloop_pose_net", 36066),
                                            ("closedloop_pose_net", 35170), ("conv_net", 36030)])
def test_output_shapes_and_parameter_counts(model, n_params):
    net = Q.make_qnet(model)
    params = Q.init_params(net, KEY, OBS)
    # conv 30,460 + image FC 2,080 + token FC (56 -> 32) 1,824 + fuse FC 2,080 + 4 x 8,544 transformer + out 66
    assert Q.count_params(params) == n_params
    out = jax.eval_shape(lambda p, o: net.apply(p, o), params, OBS)
    assert out.shape == (2, 486, 2) and out.dtype == jnp.float32
    if model == "fusion_net":
        assert abs(n_params - 70_700) / 70_700 < 0.05
    # deterministic in the key
    again = Q.init_params(net, KEY, OBS)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(a, b)


def test_init_statistics_match_lecun():
    params = Q.init_params(Q.make_qnet("fusion_net"), KEY, OBS)["params"]
    k = np.asarray(params["transformer"]["layer0"]["attn"]["query"]["kernel"])  # (32, 4, 8), fan_in 32
    assert k.shape == (32, 4, 8)
    np.testing.assert_allclose(k.std() * np.sqrt(32), 1.0, rtol=0.1)
    c = np.asarray(params["conv"]["conv5"]["kernel"])  # fan_in 3 * 3 * 32
    np.testing.assert_allclose(c.std() * np.sqrt(288), 1.0, rtol=0.05)
    np.testing.assert_array_equal(params["transformer"]["layer0"]["norm1"]["scale"], 1)


def test_bad_inputs_name_the_problem():
    with pytest.raises(ValueError, match="unknown Q-network model 'pose_net'"):
        Q.QNetConfig(model="pose_net")
    net = Q.make_qnet("conv_net")
    one = jax.tree_util.tree_map(lambda x: x[0], OBS)
    with pytest.raises(ValueError, match=r"batch shape \(B,\)"):
        Q.init_params(net, KEY, one)
    with pytest.raises(ValueError, match="Observation.maskmap"):
        Q.init_params(net, KEY, dataclasses.replace(OBS, maskmap=jnp.zeros((2, 64, 64))))


def test_masked_object_does_not_change_q(fusion):
    net, params, q_fn = fusion
    valid = OBS.object_valid_init.at[:, 3].set(False).at[1, 5].set(False)
    obs = dataclasses.replace(OBS, object_valid_init=valid)
    q0 = q_fn(params, obs, None, False)
    rnd = jax.random.normal(jax.random.PRNGKey(5), (2, 8, 7))
    perturbed = dataclasses.replace(
        obs,
        object_poses_init=jnp.where(~valid[..., None], 10.0 * rnd, obs.object_poses_init),
        object_labels_init=jnp.where(~valid[..., None], 1.0, obs.object_labels_init),
        grasp_flags_init=jnp.where(~valid, 1.0, obs.grasp_flags_init),
    )
    q1 = q_fn(params, perturbed, None, False)
    np.testing.assert_allclose(q1, q0, atol=1e-5)
    # ...while the same perturbation of a valid row does change Q
    moved = dataclasses.replace(obs, object_poses_init=obs.object_poses_init.at[:, 0].add(0.5))
    assert float(jnp.abs(q_fn(params, moved, None, False) - q0).max()) > 1e-3
    # and the heightmap matters (conv branch is wired in)
    flat = dataclasses.replace(obs, heightmap=jnp.zeros_like(obs.heightmap))
    assert float(jnp.abs(q_fn(params, flat, None, False) - q0).max()) > 1e-4
    # batch elements are independent
    q_swapped = q_fn(params, jax.tree_util.tree_map(lambda x: x[::-1], obs), None, False)
    np.testing.assert_allclose(q_swapped, q0[::-1], atol=1e-5)


def test_dropout_only_in_training(fusion):
    net, params, q_fn = fusion
    a = q_fn(params, OBS, jax.random.PRNGKey(1), False)
    b = q_fn(params, OBS, jax.random.PRNGKey(2), False)
    np.testing.assert_array_equal(a, b)
    t1 = q_fn(params, OBS, jax.random.PRNGKey(1), True)
    t2 = q_fn(params, OBS, jax.random.PRNGKey(2), True)
    assert float(jnp.abs(t1 - t2).max()) > 1e-4 and float(jnp.abs(t1 - a).max()) > 1e-4
    np.testing.assert_array_equal(t1, q_fn(params, OBS, jax.random.PRNGKey(1), True))


def test_jit_matches_eager():
    net = Q.make_qnet("conv_net")  # few ops: op-by-op execution stays quick on a small CPU
    params = Q.init_params(net, KEY, OBS)
    q_fn = Q.make_q_fn(net)
    np.testing.assert_allclose(q_fn(params, OBS), jax.jit(q_fn)(params, OBS), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("model", Q.MODELS)
def test_motion_argument_scores_the_given_motion_like_the_full_forward(model):
    """Q(obs, motion=m) (B, 2) -- the learner's online forward -- is the full forward's Q[arange(B), m] (jit), and
    its gradient the full forward's gradient through those entries."""
    net = Q.make_qnet(model)
    params = Q.init_params(net, KEY, OBS)
    q_fn = jax.jit(Q.make_q_fn(net), static_argnums=3)
    motion = jnp.array([485, 7], jnp.int32)
    full = np.asarray(q_fn(params, OBS, None, False))
    one = np.asarray(q_fn(params, OBS, None, False, motion))
    assert one.shape == (2, 2)
    np.testing.assert_allclose(one, full[[0, 1], [485, 7]], atol=1e-5, rtol=1e-5)
    assert np.abs(full[[0, 1], [485, 7]] - full[[0, 1], [7, 485]]).max() > 1e-6  # the motion matters
    loss_one = lambda p: jnp.sum(Q.make_q_fn(net)(p, OBS, None, False, motion)[:, 1])  # noqa: E731
    loss_all = lambda p: jnp.sum(Q.make_q_fn(net)(p, OBS, None, False)[jnp.arange(2), motion, 1])  # noqa: E731
    g1, g2 = jax.jit(jax.grad(loss_one))(params), jax.jit(jax.grad(loss_all))(params)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match=r"motion must be \(B,\) = \(2,\) integer indices"):
        Q.make_q_fn(net)(params, OBS, None, False, jnp.zeros(3, jnp.int32))


def _layer_norm(x, g, b, eps=1e-5):
    mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * g + b


def test_one_layer_matches_numpy_post_ln_reference():
    cfg = Q.QNetConfig(n_layers=1)
    enc = Q.TransformerEncoder(cfg)
    x = np.asarray(jax.random.normal(jax.random.PRNGKey(3), (3, 8, 32)))
    valid = np.ones((3, 8), bool)
    valid[0, 5:] = False
    valid[2, 0] = False
    shapes = jax.eval_shape(lambda: enc.init(jax.random.PRNGKey(4), x, valid, False))
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(0, 0.3, s.shape), jnp.float32), shapes)
    out = np.asarray(jax.jit(lambda p: enc.apply(p, x, valid, False))(params))
    p = jax.tree_util.tree_map(np.asarray, params["params"]["layer0"])
    at = p["attn"]
    q = np.einsum("bkd,dhe->bhke", x, at["query"]["kernel"]) + at["query"]["bias"][:, None]
    k = np.einsum("bkd,dhe->bhke", x, at["key"]["kernel"]) + at["key"]["bias"][:, None]
    v = np.einsum("bkd,dhe->bhke", x, at["value"]["kernel"]) + at["value"]["bias"][:, None]
    logits = np.einsum("bhqe,bhke->bhqk", q, k) / np.sqrt(8)
    logits = np.where(valid[:, None, None, :], logits, -np.inf)  # PyTorch key_padding_mask
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    o = np.einsum("bhqk,bhke->bhqe", w, v)
    a = np.einsum("bhqe,hed->bqd", o, at["out"]["kernel"]) + at["out"]["bias"]
    h = _layer_norm(x + a, p["norm1"]["scale"], p["norm1"]["bias"])
    f = np.maximum(h @ p["linear1"]["kernel"] + p["linear1"]["bias"], 0) @ p["linear2"]["kernel"] + p["linear2"]["bias"]
    h = _layer_norm(h + f, p["norm2"]["scale"], p["norm2"]["bias"])
    want = (h * valid[..., None]).sum(1) / valid.sum(1, keepdims=True)
    np.testing.assert_allclose(out, want, atol=2e-5, rtol=1e-4)
