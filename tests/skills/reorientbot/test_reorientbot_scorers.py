"""ReorientBot pose / waypoint models: shapes, parameter counts, losses, batched scoring, a training step, jit."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mf import geometry as geo
from skills.reorientbot import scorers as sc

B = 4
POSE = jax.jit(sc.PoseModel().apply)
WAYPOINT = jax.jit(sc.WaypointModel().apply)
ENCODE = jax.jit(lambda p, h: sc.PoseModel().apply(p, h, method=sc.PoseModel.encode))
SELECT = jax.jit(sc.select_poses, static_argnames=("min_count", "max_count"))


def _batch(seed=0, b=B):
    rng = np.random.default_rng(seed)
    hm = np.where(rng.random((b, 128, 128)) < 0.3, 0.025 + 0.2 * rng.random((b, 128, 128)), 0.0).astype(np.float32)
    cls = sc.class_one_hot(rng.choice(sc.CLASS_IDS, b))
    q = np.asarray(geo.random_quat(jax.random.key(seed), (2, b)))
    init = np.concatenate([rng.uniform(0.3, 0.7, (b, 3)), q[0]], 1).astype(np.float32)
    pose = np.concatenate([rng.uniform(0.3, 0.7, (b, 3)), q[1]], 1).astype(np.float32)
    grasp = rng.normal(0, 0.05, (b, 6)).astype(np.float32)
    return tuple(map(jnp.asarray, (hm, cls, init, grasp, pose)))


@pytest.fixture(scope="module")
def pose_params():
    return sc.init_params(sc.PoseModel(), jax.random.key(0))


@pytest.fixture(scope="module")
def wp_params():
    return sc.init_params(sc.WaypointModel(), jax.random.key(1))


def test_init_distribution(pose_params):
    k = np.asarray(pose_params["params"]["fc1"]["kernel"])
    assert k.shape == (128, 128) and abs(k.std() - np.sqrt(1 / 128)) < 0.1 * np.sqrt(1 / 128)
    assert np.abs(k).max() <= 2 * np.sqrt(1 / 128) / 0.87962566103423978 + 1e-6
    assert not np.any(np.asarray(pose_params["params"]["out"]["bias"]))
    again = sc.init_params(sc.PoseModel(), jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(again["params"]["fc1"]["kernel"]), k)


def test_param_counts(pose_params, wp_params):
    conv = sum(9 * ci * co + co for ci, co in zip((1, 4, 8, 16, 24, 32), sc.ENCODER_CHANNELS))
    mlp = 91 * 128 + 128 + 2 * (128 * 128 + 128)
    assert sc.IN_DIM == 91
    assert sc.count_params(pose_params) == conv + mlp + 129 == 75353
    assert sc.count_params(wp_params) == conv + mlp + 3 * 128 + 3 + 129 == 75740


def test_output_shapes(pose_params, wp_params):
    x = _batch()
    logit = POSE(pose_params, *x)
    assert logit.shape == (B,)
    logits, length = WAYPOINT(wp_params, *x)
    assert logits.shape == (B, 3) and length.shape == (B,)
    feat = ENCODE(pose_params, x[0])
    assert feat.shape == (B, 64) and bool(jnp.all(feat >= 0))
    with pytest.raises(ValueError, match="heightmap must be"):
        POSE(pose_params, x[0][:, :64, :64], *x[1:])
    with pytest.raises(ValueError, match="grasp must have last dimension 6"):
        POSE(pose_params, x[0], x[1], x[2], x[3][:, :5], x[4])


def test_encoder_pools_as_designed():
    """Spatial sizes through the pooling chain: 128 px -> 2x max-pools after the first five convs -> 4 px -> 64-d."""
    enc = sc.HeightmapEncoder()
    x = jax.ShapeDtypeStruct((1, 128, 128), jnp.float32)
    p = jax.eval_shape(enc.init, jax.random.key(0), x)
    _, st = jax.eval_shape(lambda p, x: enc.apply(p, x, capture_intermediates=True, mutable=["intermediates"]), p, x)
    shapes = [st["intermediates"][f"conv{i}"]["__call__"][0].shape[1:] for i in range(6)]
    assert shapes == [(128, 128, 4), (64, 64, 8), (32, 32, 16), (16, 16, 24), (8, 8, 32), (4, 4, 64)]


def test_class_one_hot_and_grasp_input():
    oh = sc.class_one_hot([2, 16, 11])
    np.testing.assert_array_equal(oh.argmax(-1), [0, 6, 3])
    assert oh.sum() == 3
    with pytest.raises(ValueError, match="valid ids"):
        sc.class_one_hot([4])
    T = np.eye(4)
    T[:3, :3] = np.asarray(geo.rot_x(jnp.float32(np.pi / 2)))  # tool z -> object -y
    T[:3, 3] = [0.01, 0.02, 0.03]
    np.testing.assert_allclose(np.asarray(sc.grasp_input(jnp.asarray(T))), [0.01, 0.02, 0.03, 0.01, -0.98, 0.03],
                               atol=1e-6)


def test_losses_analytic():
    logits = jnp.array([0.0, 2.0])
    labels = jnp.array([1.0, 0.0])
    expect = (np.log(2.0) + np.log1p(np.exp(2.0))) / 2
    assert float(sc.pose_model_loss(logits, labels)) == pytest.approx(expect, rel=1e-5)
    lg = jnp.zeros((3, 3))
    lab = jnp.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], jnp.float32)
    length = jnp.array([1.0, 5.0, 4.0])
    true = jnp.array([1.5, 0.0, 1.0])  # sample 1 is not a positive: its length error is ignored
    loss, aux = sc.waypoint_model_loss(lg, length, lab, true)
    huber = (0.5 * 0.5**2 + (3.0 - 0.5)) / 2  # |d| = 0.5 -> 0.125; |d| = 3 -> 2.5
    assert float(aux["n_pos"]) == 2
    assert float(aux["length"]) == pytest.approx(huber, rel=1e-6)
    assert float(loss) == pytest.approx(np.log(2.0) + huber, rel=1e-6)
    loss0, aux0 = sc.waypoint_model_loss(lg, length, jnp.zeros((3, 3)), true)
    assert float(aux0["length"]) == 0.0 and float(loss0) == pytest.approx(np.log(2.0), rel=1e-6)


def test_training_step_lowers_loss(pose_params, wp_params):
    x = _batch(3, b=4)
    y_pose = jnp.array([1, 0, 1, 0], jnp.float32)
    y_wp = jnp.array([[1, 1, 1], [0, 1, 0], [1, 1, 1], [1, 0, 0]], jnp.float32)
    len_true = jnp.linspace(0.5, 4.0, 4)
    opt = optax.adam(1e-3)

    def pose_loss(p):
        return sc.pose_model_loss(sc.PoseModel().apply(p, *x), y_pose)

    def wp_loss(p):
        lg, ln = sc.WaypointModel().apply(p, *x)
        return sc.waypoint_model_loss(lg, ln, y_wp, len_true)[0]

    for loss_fn, params in ((pose_loss, pose_params), (wp_loss, wp_params)):
        @jax.jit
        def step(p, s):
            l, g = jax.value_and_grad(loss_fn)(p)
            u, s = opt.update(g, s, p)
            return optax.apply_updates(p, u), s, l

        s = opt.init(params)
        p1, s, l0 = step(params, s)
        _, s, l1 = step(p1, s)  # l1: the loss at p1, after one step
        assert float(l1) < float(l0)


def _mlp_on_concatenation(params, feat, cls, init, grasp, pose):
    """The trunk + pose head recomputed in numpy on the explicit (B, 91) concatenation (float64)."""
    p = {k: {n: np.asarray(v, np.float64) for n, v in d.items()} for k, d in params["params"].items() if k != "encoder"}
    h = np.concatenate([np.asarray(x, np.float64) for x in (feat, cls, init, grasp, pose)], -1)
    for i in range(len(sc.MLP_WIDTHS)):
        h = np.maximum(h @ p[f"fc{i}"]["kernel"] + p[f"fc{i}"]["bias"], 0.0)
    return (h @ p["out"]["kernel"] + p["out"]["bias"])[..., 0]


def test_split_first_layer_equals_dense_on_concatenation(pose_params):
    """SplitDense (the first layer applied to the parts before broadcasting) = a Dense over the concatenation, with
    the same parameter tree as nn.Dense; and the broadcast N x G head = the per-pair concatenated MLP."""
    rng = np.random.default_rng(3)
    parts = [jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((5, 1, 4), (1, 3, 2), (3,))]
    params = sc.SplitDense(6).init(jax.random.key(0), parts)
    dense = nn.Dense(6).init(jax.random.key(0), jnp.zeros((1, 9)))
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(dense)
    assert params["params"]["kernel"].shape == (9, 6) and params["params"]["bias"].shape == (6,)
    y = sc.SplitDense(6).apply(params, parts)
    cat = np.concatenate([np.broadcast_to(np.asarray(x), (5, 3, x.shape[-1])) for x in parts], -1)
    ref = nn.Dense(6).apply(params, jnp.asarray(cat))
    assert y.shape == (5, 3, 6)
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref), rtol=1e-5, atol=1e-6)

    hm, cls, init, _, _ = _batch(9, b=1)
    feat = ENCODE(pose_params, hm)[0]
    N, G = 11, 4
    grasps = jnp.asarray(rng.normal(0, 0.05, (G, 6)), jnp.float32)
    poses = jnp.asarray(rng.normal(0.5, 0.2, (N, 7)), jnp.float32)
    logit = sc.PoseModel().apply(pose_params, feat, cls[0], init[0], grasps[None], poses[:, None],
                                 method=sc.PoseModel.head)
    assert logit.shape == (N, G)
    b = lambda x, d: np.broadcast_to(np.asarray(x), (N, G, d))
    ref = _mlp_on_concatenation(pose_params, b(feat, 64), b(cls[0], 7), b(init[0], 7), b(grasps[None], 6),
                                b(poses[:, None], 7))
    np.testing.assert_allclose(np.asarray(logit), ref, rtol=1e-4, atol=1e-5)


def test_jit_matches_eager(wp_params):
    x = _batch(5)
    f = lambda p, *a: sc.WaypointModel().apply(p, *a)
    with jax.disable_jit():
        e = f(wp_params, *x)
    j = jax.jit(f)(wp_params, *x)
    for a, b in zip(e, j):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_batched_scoring_matches_per_sample(pose_params, wp_params):
    """score_* over N poses x G grasps (here N = 37 in chunks of 16, G = 3) equals per-pair model calls."""
    hm, cls, init, _, _ = _batch(7, b=1)
    rng = np.random.default_rng(1)
    N, G = 37, 3
    q = np.asarray(geo.random_quat(jax.random.key(2), (N,)))
    poses = jnp.asarray(np.concatenate([rng.uniform(0.25, 0.75, (N, 3)), q], 1), jnp.float32)
    grasps = jnp.asarray(rng.normal(0, 0.05, (G, 6)), jnp.float32)
    s = sc.score_reorient_poses(pose_params, hm[0], cls[0], init[0], grasps, poses, chunk=16)
    assert s.shape == (N,)
    pairs = [(i, g) for i in range(N) for g in range(G)]
    args = (jnp.repeat(hm, len(pairs), 0), jnp.repeat(cls, len(pairs), 0), jnp.repeat(init, len(pairs), 0),
            grasps[jnp.array([g for _, g in pairs])], poses[jnp.array([i for i, _ in pairs])])
    ref = jax.nn.sigmoid(POSE(pose_params, *args)).reshape(N, G).mean(1)
    np.testing.assert_allclose(np.asarray(s), np.asarray(ref), rtol=1e-4, atol=1e-6)

    score, probs, length = sc.score_waypoints(wp_params, hm[0], cls[0], init[0], grasps, poses, chunk=16)
    assert score.shape == (G, N) and probs.shape == (G, N, 3) and length.shape == (G, N)
    lg, ln = WAYPOINT(wp_params, *args)
    np.testing.assert_allclose(np.asarray(probs), np.asarray(jax.nn.sigmoid(lg)).reshape(N, G, 3).transpose(1, 0, 2),
                               rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(score), np.asarray(probs).prod(-1), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(length), np.asarray(ln).reshape(N, G).T, rtol=1e-4, atol=1e-5)


def test_scoring_full_size_shapes(pose_params):
    """40,960 poses x 32 grasps: shapes only (jax.eval_shape, nothing is computed on CPU)."""
    hm = jax.ShapeDtypeStruct((128, 128), jnp.float32)
    out = jax.eval_shape(
        lambda p, h, c, i, g, x: sc.score_reorient_poses(p, h, c, i, g, x),
        pose_params, hm, jax.ShapeDtypeStruct((7,), jnp.float32), jax.ShapeDtypeStruct((7,), jnp.float32),
        jax.ShapeDtypeStruct((32, 6), jnp.float32), jax.ShapeDtypeStruct((40960, 7), jnp.float32),
    )
    assert out.shape == (40960,)


def test_select_poses():
    scores = jnp.concatenate([jnp.full((50,), 0.95), jnp.full((80,), 0.85), jnp.full((500,), 0.3)])
    idx, mask = SELECT(scores, jax.random.key(0), min_count=100, max_count=200)
    # 0.9 leaves 50 (not > 100); 0.81 leaves 130 -> those 130, padded to 200
    assert int(mask.sum()) == 130 and set(np.asarray(idx)[np.asarray(mask)]) == set(range(130))
    valid = jnp.ones((630,), bool).at[:10].set(False)
    idx, mask = SELECT(scores, jax.random.key(1), min_count=100, max_count=60, valid=valid)
    sel = np.asarray(idx)[np.asarray(mask)]
    assert len(sel) == 60 and sel.min() >= 10 and sel.max() < 130 and len(set(sel)) == 60


def test_stored_scorers_load_into_the_split_first_layer():
    """The scorers a results table used (saved before the first layer was split) load into the current models and
    give the logits of the concatenated MLP."""
    import pathlib

    from skills.reorientbot import train as T

    folder = pathlib.Path(__file__).parents[3] / "experiments/results/2026-12-18_cpu/reorientbot_learned_i/scorers"
    params = T.load_scorer_params(folder / "pose_params.npz", "pose", "i")
    x = _batch(4)
    feat = ENCODE(params, x[0])
    np.testing.assert_allclose(np.asarray(POSE(params, *x)), _mlp_on_concatenation(params, feat, *x[1:]),
                               rtol=1e-4, atol=1e-4)
