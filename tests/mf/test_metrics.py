"""Tests for mf/metrics.py with hand-computed values."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mf import geometry as geo
from mf import metrics as M


def T_of(R=None, t=(0.0, 0.0, 0.0)):
    R = jnp.eye(3) if R is None else R
    return geo.se3_from_rot_trans(R, jnp.asarray(t, jnp.float32))


SEG = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
SQUARE = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def vocap_auc(errors, max_threshold=0.1):
    """Independent reference: PoseCNN/YCB-Video VOCap (sorted accuracy curve, envelope, step integral)."""
    D = np.array(errors, dtype=np.float64)
    D[~np.isfinite(D) | (D > max_threshold)] = np.inf
    d = np.sort(D)
    n = len(d)
    acc = np.cumsum(np.ones(n)) / n
    keep = np.isfinite(d)
    rec, prec = d[keep], acc[keep]
    if rec.size == 0:
        return 0.0
    mrec = np.concatenate([[0.0], rec, [max_threshold]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.where(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold)


def test_add_hand_values():
    np.testing.assert_allclose(M.add(T_of(t=(0.01, 0, 0)), T_of(), SEG), 0.01, rtol=1e-6)
    # 90 deg about z: (1,0,0) -> (0,1,0) moves sqrt(2); origin stays
    np.testing.assert_allclose(M.add(T_of(geo.rot_z(math.pi / 2)), T_of(), SEG), math.sqrt(2) / 2, rtol=1e-6)
    np.testing.assert_allclose(M.add(T_of(), T_of(), SEG), 0.0, atol=0)
    # same relative error under a common rigid motion of both poses
    G = T_of(geo.rot_x(0.7), (0.3, -1.0, 2.0))
    np.testing.assert_allclose(
        M.add(G @ T_of(geo.rot_z(math.pi / 2)), G, SEG), math.sqrt(2) / 2, rtol=1e-5
    )


def test_add_s_hand_values():
    # translation 0.6 along the segment: gt 0 -> nearest pred (0.6) = 0.6; gt 1 -> pred 0.6 at 0.4 => 0.5
    T = T_of(t=(0.6, 0, 0))
    np.testing.assert_allclose(M.add(T, T_of(), SEG), 0.6, rtol=1e-6)
    np.testing.assert_allclose(M.add_s(T, T_of(), SEG), 0.5, rtol=1e-6)
    # a square is symmetric under 90 deg: ADD-S = 0, ADD = sqrt(2)
    Rz = T_of(geo.rot_z(math.pi / 2))
    np.testing.assert_allclose(M.add_s(Rz, T_of(), SQUARE), 0.0, atol=1e-6)
    np.testing.assert_allclose(M.add(Rz, T_of(), SQUARE), math.sqrt(2), rtol=1e-6)
    # ADD-S <= ADD always
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.normal(size=(300, 3)) * 0.05, jnp.float32)
    q = geo.random_quat(jax.random.PRNGKey(0), (8,))
    Tp = geo.se3_from_quat_pos(q, jnp.asarray(rng.normal(size=(8, 3)) * 0.02, jnp.float32))
    e_add, e_adds = M.add(Tp, T_of(), pts), M.add_s(Tp, T_of(), pts)
    assert e_add.shape == e_adds.shape == (8,)
    assert np.all(e_adds <= e_add + 1e-7)
    # brute-force reference for ADD-S
    P = np.asarray(pts, np.float64)
    for b in range(8):
        Tb = np.asarray(Tp[b], np.float64)
        pred = P @ Tb[:3, :3].T + Tb[:3, 3]
        ref = np.linalg.norm(P[:, None] - pred[None], axis=-1).min(1).mean()
        np.testing.assert_allclose(e_adds[b], ref, rtol=1e-5, atol=1e-7)


def test_add_or_adds_and_mask_and_jit():
    Rz = T_of(geo.rot_z(math.pi / 2))
    Ts = jnp.stack([Rz, Rz])
    e = M.add_or_adds(Ts, T_of(), SQUARE, symmetric=jnp.array([False, True]))
    np.testing.assert_allclose(e, [math.sqrt(2), 0.0], atol=1e-6)
    np.testing.assert_allclose(M.add_or_adds(Rz, T_of(), SQUARE, symmetric=False), math.sqrt(2), rtol=1e-6)
    # padded points are ignored by the mask
    padded = jnp.concatenate([SEG, jnp.full((3, 3), 5.0)], 0)
    mask = jnp.array([True, True, False, False, False])
    T = T_of(t=(0.6, 0, 0))
    np.testing.assert_allclose(M.add(T, T_of(), padded, mask), 0.6, rtol=1e-6)
    np.testing.assert_allclose(M.add_s(T, T_of(), padded, mask), 0.5, rtol=1e-6)
    # jit agrees and a chunk size that does not divide N gives the same answer
    rng = np.random.default_rng(1)
    pts = jnp.asarray(rng.normal(size=(37, 3)), jnp.float32)
    Tp = T_of(geo.rot_y(0.3), (0.01, 0.02, 0.0))
    ref = M.add_s(Tp, T_of(), pts)
    np.testing.assert_allclose(jax.jit(M.add_s, static_argnames="chunk")(Tp, T_of(), pts, chunk=5), ref, rtol=1e-6)
    np.testing.assert_allclose(jax.jit(M.add)(Tp, T_of(), pts), M.add(Tp, T_of(), pts), rtol=1e-6)
    # missing prediction -> NaN error -> counted as a failure by auc
    nan_T = jnp.full((4, 4), jnp.nan)
    assert np.isnan(M.add(nan_T, T_of(), SEG))


def test_pose_errors():
    rot, trans = M.pose_errors(T_of(geo.rot_x(0.25), (0.03, 0.04, 0.0)), T_of())
    np.testing.assert_allclose(rot, 0.25, rtol=1e-5)
    np.testing.assert_allclose(trans, 0.05, rtol=1e-6)


def test_auc_hand_values_and_reference():
    # exact integral: e=0 -> 1, e=0.05 -> 0.5, e>=0.1 -> 0  => 1.5 / 4
    assert M.auc([0.0, 0.05, 0.1, 0.2], method="exact") == pytest.approx(0.375)
    # VOCap: accuracy steps 1/4 @0, 2/4 @0.05, 3/4 @0.1 taken at the right end of each interval:
    # [0, 0.05] -> 2/4, [0.05, 0.1] -> 3/4  => (0.05 * 0.5 + 0.05 * 0.75) / 0.1 = 0.625
    assert M.auc([0.0, 0.05, 0.1, 0.2]) == pytest.approx(0.625)
    assert M.auc([0.0]) == 1.0 and M.auc([0.0], method="exact") == 1.0
    # ties: [0, 0.05] takes the accuracy of the first tied entry (1/2), [0.05, 0.1] -> 1  => 0.75
    assert M.auc([0.05, 0.05]) == pytest.approx(0.75) and M.auc([0.05, 0.05], method="exact") == pytest.approx(0.5)
    assert M.auc([1.0, np.nan, np.inf]) == 0.0
    assert M.auc([0.01], max_threshold=0.02, method="exact") == pytest.approx(0.5)
    rng = np.random.default_rng(0)
    for k in range(6):
        e = rng.exponential(0.04, size=200)
        e[rng.random(200) < 0.05] = np.nan
        if k % 2:
            e = np.round(e, 2)  # ties
        assert M.auc(e) == pytest.approx(vocap_auc(e), abs=1e-12)
        assert 0 <= M.auc(e) - M.auc(e, method="exact") <= 1 / e.size + 1e-12
    assert M.accuracy_at([0.01, 0.02, 0.03, np.nan], 0.02) == 0.5


def test_class_averaged_auc_and_table():
    errors = [0.0, 0.05, 0.2, 0.2]
    classes = [1, 2, 2, 2]
    mean, per = M.class_averaged_auc(errors, classes, method="exact")
    assert per == {1: pytest.approx(1.0), 2: pytest.approx(0.5 / 3)}
    assert mean == pytest.approx((1.0 + 0.5 / 3) / 2)
    assert M.auc(errors, method="exact") == pytest.approx(0.375)  # instance average != class average
    _, per_v = M.class_averaged_auc(errors, classes)
    assert per_v[2] == pytest.approx(0.5 / 3 + 0.05 / (3 * 0.1))  # VOCap closed form
    rows = M.auc_table(
        {"add": errors, "add_s": [0.0, 0.0, 0.05, 0.2]}, classes, {1: "a", 2: "b"}, method="exact"
    )
    assert [r["name"] for r in rows] == ["a", "b", "mean"]
    assert rows[1]["n"] == 3 and rows[1]["add_s"] == pytest.approx((1 + 0.5 + 0) / 3)
    assert rows[2]["add"] == pytest.approx(mean)
    text = M.format_table(rows)
    assert "| name | n | add | add_s |" in text and "58.3" in text


def test_bad_inputs():
    with pytest.raises(ValueError, match="T_pred must have shape"):
        M.add(jnp.eye(3), jnp.eye(4), SEG)
    with pytest.raises(ValueError, match="points must have shape"):
        M.add(jnp.eye(4), jnp.eye(4), jnp.zeros((5, 2)))
    with pytest.raises(ValueError, match="empty"):
        M.add_s(jnp.eye(4), jnp.eye(4), jnp.zeros((0, 3)))
    with pytest.raises(ValueError, match="T_gt contains NaN"):
        M.add(jnp.eye(4), jnp.full((4, 4), jnp.nan), SEG)
    with pytest.raises(ValueError, match="empty mask"):
        M.add(jnp.eye(4), jnp.eye(4), SEG, jnp.array([False, False]))
    with pytest.raises(ValueError, match="mask must have shape"):
        M.add(jnp.eye(4), jnp.eye(4), SEG, jnp.array([True]))
    with pytest.raises(ValueError, match="do not broadcast"):
        M.add(jnp.zeros((3, 4, 4)), jnp.zeros((2, 4, 4)), SEG)
    with pytest.raises(ValueError, match="errors is empty"):
        M.auc([])
    with pytest.raises(ValueError, match="negative"):
        M.auc([-0.1])
    with pytest.raises(ValueError, match="same number"):
        M.class_averaged_auc([0.1, 0.2], [1])
