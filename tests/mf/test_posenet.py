"""MoreFusion pose network: config checks, loss analytics and gradients, forward of the three variants."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from mf import geometry as geo
from mf import posenet as pn

TINY = dict(class_ids=(3, 7), symmetric=(False, True), image_size=32, grid_size=8, width_mult=0.125,
            trunk_blocks=(1, 1, 1, 1))
MODEL_POINTS = pn.box_model_points([[0.1, 0.06, 0.04], [0.05, 0.05, 0.12]], 48)


def tiny_cfg(variant="morefusion"):
    return pn.PoseNetConfig(variant=variant, **TINY)


# ----------------------------------------------------------------------------------------------------------------
# config / input checks (no compilation)


def test_config_validation_errors():
    with pytest.raises(ValueError, match="unknown variant"):
        pn.PoseNetConfig(variant="posecnn")
    with pytest.raises(ValueError, match="symmetric has 1 entries"):
        pn.PoseNetConfig(class_ids=(1, 2), symmetric=(True,))
    with pytest.raises(ValueError, match="unique"):
        pn.PoseNetConfig(class_ids=(1, 1), symmetric=(True, True))
    with pytest.raises(ValueError, match="image_size"):
        pn.PoseNetConfig(**{**TINY, "image_size": 30})
    with pytest.raises(ValueError, match="grid_size"):
        pn.PoseNetConfig(**{**TINY, "grid_size": 6})
    cfg = tiny_cfg()
    assert pn.PoseNetConfig.from_dict(cfg.to_dict()) == cfg
    assert hash(cfg) == hash(pn.PoseNetConfig.from_dict(cfg.to_dict()))


def test_class_index_mapping_and_unknown_class():
    cfg = tiny_cfg()
    np.testing.assert_array_equal(cfg.class_index([7, 3, 7]), [1, 0, 1])
    with pytest.raises(ValueError, match=r"class id\(s\) \[5\] not in the network's class set"):
        cfg.class_index([3, 5])


def test_batch_checks_name_the_problem():
    cfg = tiny_cfg()
    b = pn.synthetic_batch(cfg, 0, 2, 16, MODEL_POINTS)
    pn.check_batch_values(cfg, b)  # a valid batch passes
    with pytest.raises(ValueError, match="points contains NaN"):
        pn.check_batch_values(cfg, dataclasses.replace(b, points=b.points.at[1, 3, 0].set(jnp.nan)))
    with pytest.raises(ValueError, match="T_cam_obj contains NaN"):
        pn.check_batch_values(cfg, dataclasses.replace(b, T_cam_obj=b.T_cam_obj.at[0, 0, 3].set(jnp.nan)))
    with pytest.raises(ValueError, match="class_index out of range"):
        pn.check_batch_values(cfg, dataclasses.replace(b, class_index=jnp.asarray([0, 2], jnp.int32)))
    with pytest.raises(ValueError, match="pix outside"):
        pn.check_batch_values(cfg, dataclasses.replace(b, pix=b.pix.at[0, 0, 0].set(32)))
    with pytest.raises(ValueError, match="not a rigid transform"):
        pn.check_batch_values(cfg, dataclasses.replace(b, T_cam_obj=b.T_cam_obj.at[0, 0, 0].set(2.0)))
    with pytest.raises(ValueError, match=r"rgb must be \(B, 32, 32, 3\)"):
        pn.check_batch_shapes(cfg, dataclasses.replace(b, rgb=b.rgb[:, :16]))
    with pytest.raises(ValueError, match="grid must have shape"):
        pn.check_batch_shapes(cfg, dataclasses.replace(b, grid=b.grid[:, :4]))
    with pytest.raises(ValueError, match="pix must be an integer"):
        pn.check_batch_shapes(cfg, dataclasses.replace(b, pix=b.pix.astype(jnp.float32)))


def test_synthetic_batch_is_consistent():
    cfg = tiny_cfg()
    b = pn.synthetic_batch(cfg, 1, 3, 40, MODEL_POINTS)
    T = np.asarray(b.T_cam_obj)
    # points lie on the posed model surface: back in the object frame they sit on a box face
    m = np.einsum("bji,bpj->bpi", T[:, :3, :3], np.asarray(b.points) - T[:, None, :3, 3])
    for i, c in enumerate(np.asarray(b.class_index)):
        ext = np.abs(MODEL_POINTS[c]).max(0)
        assert np.all(np.abs(m[i]) <= ext + 1e-5)
        assert np.allclose(np.abs(m[i] / ext).max(-1), 1.0, atol=1e-4)
    # grid centre = median point
    c = pn.grid_center(b.origin, b.pitch, cfg.grid_size)
    np.testing.assert_allclose(c, np.median(np.asarray(b.points), 1), atol=1e-6)


def test_grid_frame_centres_on_median():
    pts = jnp.asarray([[0.0, 0, 1], [0.1, 0, 1], [0.3, 0.2, 1.2]])
    origin, pitch = pn.grid_frame(pts, jnp.asarray(0.32), 32)
    assert float(pitch) == pytest.approx(0.01)
    np.testing.assert_allclose(origin + pitch * 15.5, [0.1, 0.0, 1.0], atol=1e-6)
    with pytest.raises(ValueError, match="zero points"):
        pn.grid_frame(jnp.zeros((0, 3)), jnp.asarray(0.3), 32)


# ----------------------------------------------------------------------------------------------------------------
# loss: analytic values, gradients, jit agreement


def test_add_analytic_translation_and_rotation():
    m = jnp.asarray(MODEL_POINTS[0])
    R_gt, t_gt = jnp.eye(3), jnp.asarray([0.0, 0.0, 0.5])
    d = jnp.asarray([0.01, -0.02, 0.02])
    R = jnp.stack([jnp.eye(3), jnp.eye(3)])
    t = jnp.stack([t_gt + d, t_gt])
    add = pn.per_point_add(R, t, R_gt, t_gt, m)
    np.testing.assert_allclose(add, [float(jnp.linalg.norm(d)), 0.0], atol=1e-5)
    # rotation by angle a about z: each point moves by 2 r sin(a / 2), r = distance from the z axis
    a = 0.3
    Rz = jnp.asarray(Rotation.from_rotvec([0, 0, a]).as_matrix(), jnp.float32)
    add = pn.per_point_add(Rz[None], t_gt[None], R_gt, t_gt, m)
    expected = np.mean(2 * np.linalg.norm(np.asarray(m)[:, :2], axis=1) * np.sin(a / 2))
    np.testing.assert_allclose(add, [expected], rtol=1e-5)


def test_add_s_is_zero_for_a_symmetry_and_never_above_add():
    # a ring of points in the xy-plane is symmetric under rotation by 2 pi / 12 about z
    ang = np.arange(12) * 2 * np.pi / 12
    ring = jnp.asarray(np.stack([0.05 * np.cos(ang), 0.05 * np.sin(ang), np.zeros(12)], 1), jnp.float32)
    R_gt, t_gt = jnp.eye(3), jnp.asarray([0.1, 0.0, 0.6])
    Rz = jnp.asarray(Rotation.from_rotvec([0, 0, 2 * np.pi / 12 * 5]).as_matrix(), jnp.float32)
    adds = pn.per_point_add_s(Rz[None], t_gt[None], R_gt, t_gt, ring)
    add = pn.per_point_add(Rz[None], t_gt[None], R_gt, t_gt, ring)
    assert float(adds[0]) < 1e-5
    assert float(add[0]) == pytest.approx(2 * 0.05 * np.sin(np.pi * 5 / 12), rel=1e-4)
    # random hypotheses: ADD-S <= ADD, and ADD-S against a brute-force numpy reference
    m = jnp.asarray(MODEL_POINTS[1][:20])
    R = jnp.asarray(Rotation.random(6, random_state=0).as_matrix(), jnp.float32)
    t = t_gt + jnp.asarray(np.random.default_rng(0).normal(0, 0.02, (6, 3)), jnp.float32)
    adds = np.asarray(pn.per_point_add_s(R, t, R_gt, t_gt, m))
    add = np.asarray(pn.per_point_add(R, t, R_gt, t_gt, m))
    assert np.all(adds <= add + 1e-6)
    pred = np.einsum("pij,nj->pni", np.asarray(R), np.asarray(m)) + np.asarray(t)[:, None]
    gt = np.asarray(m) @ np.asarray(R_gt).T + np.asarray(t_gt)
    ref = np.linalg.norm(gt[None, :, None] - pred[:, None], axis=-1).min(-1).mean(-1)
    np.testing.assert_allclose(adds, ref, rtol=1e-4, atol=1e-6)


def test_add_and_add_s_gradients_match_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        m = jnp.asarray(MODEL_POINTS[0][:16], jnp.float64)
        R_gt = jnp.asarray(Rotation.random(random_state=1).as_matrix())
        t_gt = jnp.asarray([0.0, 0.1, 0.7])
        q = jnp.asarray(rng.normal(size=(3, 4)))
        t = t_gt + jnp.asarray(rng.normal(0, 0.03, (3, 3)))

        def f_add(q, t):
            return jnp.sum(pn.per_point_add(geo.quat_to_mat(geo.normalize(q)), t, R_gt, t_gt, m))

        def f_adds(q, t):
            return jnp.sum(pn.per_point_add_s(geo.quat_to_mat(geo.normalize(q)), t, R_gt, t_gt, m))

        check_grads(f_add, (q, t), order=1, modes=["rev"], eps=1e-6, atol=1e-5, rtol=1e-4)
        # nearest neighbours are piecewise constant: a small step keeps them and the gradient is exact
        check_grads(f_adds, (q, t), order=1, modes=["rev"], eps=1e-7, atol=1e-5, rtol=1e-4)


def _output(quat, trans, logit):
    return pn.PoseOutput(quat=quat, trans=trans, conf=jax.nn.sigmoid(logit), logit=logit)


def test_pose_loss_formula_select_and_adds_switch():
    rng = np.random.default_rng(0)
    B, P = 3, 5
    q = jnp.asarray(Rotation.random(B * P, random_state=2).as_quat()[:, [3, 0, 1, 2]].reshape(B, P, 4), jnp.float32)
    tr = jnp.asarray(rng.normal(0, 0.05, (B, P, 3)) + [0, 0, 0.6], jnp.float32)
    logit = jnp.asarray(rng.normal(0, 1, (B, P)), jnp.float32)
    T_gt = geo.se3_from_quat_pos(q[:, 0], jnp.asarray([[0, 0, 0.6]] * B, jnp.float32))
    mp = jnp.asarray(np.stack([MODEL_POINTS[1][:24]] * B))
    out = _output(q, tr, logit)
    loss, met = pn.pose_loss(out, T_gt, mp, jnp.zeros(B, bool))
    d = np.stack([np.asarray(pn.per_point_add(geo.quat_to_mat(q[b]), tr[b], T_gt[b, :3, :3], T_gt[b, :3, 3], mp[b]))
                  for b in range(B)])
    c = 1 / (1 + np.exp(-np.asarray(logit)))
    np.testing.assert_allclose(float(loss), np.mean(d * c - 0.015 * np.log(c)), rtol=1e-5)
    np.testing.assert_allclose(met["dist"], d[np.arange(B), c.argmax(1)], rtol=1e-5)
    # ADD-S for instance 1 only
    loss_s, met_s = pn.pose_loss(out, T_gt, mp, jnp.asarray([False, True, False]))
    ds = np.asarray(pn.per_point_add_s(geo.quat_to_mat(q[1]), tr[1], T_gt[1, :3, :3], T_gt[1, :3, 3], mp[1]))
    d2 = d.copy()
    d2[1] = ds
    np.testing.assert_allclose(float(loss_s), np.mean(d2 * c - 0.015 * np.log(c)), rtol=1e-5)
    assert float(loss_s) < float(loss)
    # jit agrees with eager
    loss_j, _ = jax.jit(pn.pose_loss)(out, T_gt, mp, jnp.asarray([False, True, False]))
    np.testing.assert_allclose(float(loss_j), float(loss_s), rtol=1e-6)
    # select_pose: pose of the most confident point
    T_sel, conf = pn.select_pose(out)
    i = c.argmax(1)
    np.testing.assert_allclose(T_sel[:, :3, 3], np.asarray(tr)[np.arange(B), i], atol=1e-7)
    np.testing.assert_allclose(conf, c.max(1), rtol=1e-6)
    with pytest.raises(ValueError, match="model_points must be"):
        pn.pose_loss(out, T_gt, mp[:2], jnp.zeros(B, bool))


# ----------------------------------------------------------------------------------------------------------------
# network forward (one compile per variant, tiny sizes)


@pytest.mark.parametrize("variant", pn.VARIANTS)
def test_forward_shapes_ranges_and_occupancy_dependence(variant):
    cfg = tiny_cfg(variant)
    b = pn.synthetic_batch(cfg, 0, 2, 24, MODEL_POINTS)
    params = pn.init_params(cfg, jax.random.key(0), b)
    # all parameters have the shapes the flax init would give
    shapes = jax.eval_shape(lambda k, x: pn.PoseNet(cfg).init(k, x), jax.random.key(0), b)
    assert jax.tree_util.tree_structure(shapes) == jax.tree_util.tree_structure(params)
    apply = jax.jit(pn.PoseNet(cfg).apply)
    out = apply(params, b)
    assert out.quat.shape == (2, 24, 4) and out.trans.shape == (2, 24, 3) and out.conf.shape == (2, 24)
    np.testing.assert_allclose(jnp.linalg.norm(out.quat, axis=-1), 1.0, atol=1e-5)
    assert bool(jnp.all((out.conf > 0) & (out.conf < 1)))
    # translations are the points plus a (small at init) offset times the pitch
    off = jnp.linalg.norm(out.trans - b.points, axis=-1) / b.pitch[:, None]
    assert bool(jnp.all(jnp.isfinite(off)))
    # the no-entry grid matters only for the full morefusion variant
    out2 = apply(params, dataclasses.replace(b, grid=1 - b.grid))
    changed = float(jnp.max(jnp.abs(out2.trans - out.trans)) + jnp.max(jnp.abs(out2.logit - out.logit)))
    if variant == "morefusion":
        assert changed > 1e-7
    else:
        assert changed == 0.0
    # the output slot follows the class
    out3 = apply(params, dataclasses.replace(b, class_index=1 - b.class_index))
    assert float(jnp.max(jnp.abs(out3.logit - out.logit))) > 0
    # the pixel features matter: another crop colour changes the outputs
    out4 = apply(params, dataclasses.replace(b, rgb=255 - b.rgb))
    assert float(jnp.max(jnp.abs(out4.logit - out.logit))) > 0
    with pytest.raises(ValueError, match="points must be"):
        apply(params, dataclasses.replace(b, points=b.points[..., :2]))


def test_decoder_upsampling_matches_jax_image_resize():
    x = jax.random.normal(jax.random.key(0), (2, 5, 7, 3))
    np.testing.assert_allclose(pn._upsample2(x), jax.image.resize(x, (2, 10, 14, 3), "bilinear"), atol=1e-6)
    x = jax.random.normal(jax.random.key(1), (2, 6, 7, 3))
    for n_in, n_out in [(1, 4), (3, 8), (6, 32)]:
        y = jnp.einsum("hi,bijc->bhjc", jnp.asarray(pn._bilinear_matrix(n_in, n_out)), x[:, :n_in])
        np.testing.assert_allclose(y, jax.image.resize(x[:, :n_in], (2, n_out, 7, 3), "bilinear"), atol=1e-5)
    # adaptive average pooling weights: rows sum to one and cover every input
    A = pn._adaptive_pool_matrix(8, 6)
    np.testing.assert_allclose(A.sum(1), 1.0)
    assert np.all(A.sum(0) > 0)
