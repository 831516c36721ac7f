"""Tests for mf/icp.py: recovery of known rigid transforms, batching, jit agreement, bad inputs."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
import trimesh

from mf import geometry as geo
from mf import icp as I
from mf import metrics as M


def make_T(rotvec_dir, angle_deg, t):
    d = np.asarray(rotvec_dir, np.float64)
    rv = d / np.linalg.norm(d) * np.deg2rad(angle_deg)
    R = np.asarray(geo.axis_angle_to_mat(jnp.asarray(rv, jnp.float32)), np.float64)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def asymmetric_cloud(n, seed):
    """Surface samples of an asymmetric object: a box with a smaller box attached off-centre (object frame)."""
    a = trimesh.creation.box(extents=(0.10, 0.06, 0.04))
    b = trimesh.creation.box(extents=(0.04, 0.03, 0.05))
    b.apply_translation((0.03, 0.015, 0.045))
    mesh = trimesh.util.concatenate([a, b])
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return pts


# camera-frame placement: object ~0.7 m in front of the camera
T_BASE = np.eye(4)
T_BASE[:3, 3] = (0.05, -0.03, 0.7)
DELTA = make_T((0.3, -0.5, 0.8), 5.0, (0.012, -0.010, 0.012))  # |t| = 2 cm, 5 deg


def test_recovers_known_transform_exact_correspondences():
    model = asymmetric_cloud(1500, seed=0)
    T_true = T_BASE @ DELTA
    # scene: the visible half of the same model points (partial view), in float32
    scene = apply(T_true, model)
    scene = scene[scene[:, 2] < np.median(scene[:, 2])]
    m, mm = I.pad_points(model.astype(np.float32), 1536)
    s, sm = I.pad_points(scene.astype(np.float32), 1024)
    T, info = I.icp(jnp.asarray(T_BASE, jnp.float32), m, mm, s, sm)
    T = np.asarray(T, np.float64)
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 1e-3  # < 1 mm
    rot_err = float(geo.rotation_distance(jnp.asarray(T[:3, :3]), jnp.asarray(T_true[:3, :3])))
    assert np.rad2deg(rot_err) < 0.05
    add = float(M.add(jnp.asarray(T, jnp.float32), jnp.asarray(T_true, jnp.float32), jnp.asarray(model, jnp.float32)))
    assert add < 1e-3
    assert bool(info.converged) and 1 < int(info.iterations) < 100
    assert float(info.rmse) < 1e-4 and float(info.fitness) == 1.0
    assert int(info.num_inliers) == scene.shape[0]
    # without refinement the error is 2 cm: ICP really moved the pose
    assert np.linalg.norm(T_BASE[:3, 3] - T_true[:3, 3]) > 0.019


def test_batched_matches_single_and_jit():
    model = asymmetric_cloud(600, seed=1)
    deltas = [DELTA, make_T((1, 0, 0), -4.0, (-0.01, 0.015, 0.0)), make_T((0, 1, 1), 3.0, (0.0, 0.0, -0.018))]
    m, mm = I.pad_points(model.astype(np.float32), 640)
    scenes, smasks, Tt = [], [], []
    for k, D in enumerate(deltas):
        T_true = T_BASE @ D
        sc = apply(T_true, model)[k::2]  # different subsets per object, different counts padded
        s, sm = I.pad_points(sc.astype(np.float32), 400)
        scenes.append(s), smasks.append(sm), Tt.append(T_true)
    B = len(deltas)
    T0 = jnp.asarray(np.stack([T_BASE] * B), jnp.float32)
    args = (T0, jnp.asarray(np.stack([m] * B)), jnp.asarray(np.stack([mm] * B)), jnp.asarray(np.stack(scenes)), jnp.asarray(np.stack(smasks)))
    Tb, info_b = I.icp_batched(*args)
    assert Tb.shape == (B, 4, 4) and info_b.iterations.shape == (B,)
    for k in range(B):
        Ts, info_s = I.icp(T0[k], args[1][k], args[2][k], args[3][k], args[4][k])
        np.testing.assert_allclose(Tb[k], Ts, atol=2e-5)
        assert int(info_b.iterations[k]) == int(info_s.iterations)
        assert np.linalg.norm(np.asarray(Tb[k])[:3, 3] - Tt[k][:3, 3]) < 1e-3
    # icp traced inside a user jit gives the same answer (value checks are skipped under tracing)
    Tj, _ = jax.jit(lambda *a: I.icp(*a))(T0[0], args[1][0], args[2][0], args[3][0], args[4][0])
    np.testing.assert_allclose(Tj, Tb[0], atol=2e-5)


def test_max_iters_and_source_direction():
    model = asymmetric_cloud(500, seed=2)
    T_true = T_BASE @ DELTA
    m, mm = I.pad_points(model.astype(np.float32), 512)
    s, sm = I.pad_points(apply(T_true, model).astype(np.float32), 512)
    T1, info1 = I.icp(jnp.asarray(T_BASE, jnp.float32), m, mm, s, sm, max_iters=1)
    assert int(info1.iterations) == 1 and not bool(info1.converged)
    assert np.linalg.norm(np.asarray(T1)[:3, 3] - T_true[:3, 3]) > 1e-3  # one step is not enough
    T2, info2 = I.icp(jnp.asarray(T_BASE, jnp.float32), m, mm, s, sm, nn_from="source")
    assert bool(info2.converged)
    assert np.linalg.norm(np.asarray(T2)[:3, 3] - T_true[:3, 3]) < 1e-3
    # no correspondences within max_corr_dist -> pose unchanged, not converged, NaN rmse
    far = s + np.float32(1.0)
    T3, info3 = I.icp(jnp.asarray(T_BASE, jnp.float32), m, mm, far, sm)
    np.testing.assert_allclose(T3, T_BASE, atol=1e-6)
    assert not bool(info3.converged) and int(info3.num_inliers) == 0 and np.isnan(float(info3.rmse))


def test_kabsch_exact():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 3))
    T = make_T((0.2, 0.9, -0.4), 120.0, (0.3, -0.2, 0.1))
    b = apply(T, a)
    w = np.ones(50)
    w[:10] = 0
    b[:10] += 5.0  # zero-weight outliers are ignored
    with jax.enable_x64(True):
        R, t = I.kabsch(jnp.asarray(a), jnp.asarray(b), jnp.asarray(w))
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)  # T's R came from float32 axis-angle
        np.testing.assert_allclose(np.asarray(R) @ a[10:].T + np.asarray(t)[:, None], b[10:].T, atol=1e-6)
        assert np.linalg.det(np.asarray(R)) > 0
        R0, t0 = I.kabsch(jnp.asarray(a), jnp.asarray(b), jnp.zeros(50))
        np.testing.assert_array_equal(R0, np.eye(3))


def test_voxel_downsample_host_and_device():
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 0.05, size=(2000, 3))
    pts[:5] = np.nan
    v = I.voxel_downsample(pts, 0.01)
    assert v.shape == (125, 3)  # 5 x 5 x 5 voxels of 1 cm, NaN rows dropped
    keys = np.floor(v / 0.01).astype(int)
    assert len(np.unique(keys, axis=0)) == 125
    # centroid of the voxel (0,0,0)
    inside = pts[np.all(np.floor(pts / 0.01) == 0, axis=1)]
    np.testing.assert_allclose(v[np.all(keys == 0, axis=1)][0], inside.mean(0), atol=1e-12)
    mask = np.ones(2000, bool)
    mask[5:] = rng.random(1995) < 0.5
    out, keep = I.voxel_downsample_masked(jnp.asarray(pts, jnp.float32), jnp.asarray(mask), 0.01)
    out, keep = np.asarray(out), np.asarray(keep)
    ref = I.voxel_downsample(pts, 0.01, mask)
    got = out[keep]
    assert got.shape == ref.shape
    order = np.lexsort(np.floor(got / 0.01).astype(int).T[::-1])
    np.testing.assert_allclose(got[order], ref, atol=1e-6)
    p, m = I.pad_points(v, 200)
    assert p.shape == (200, 3) and m.sum() == 125 and np.all(p[~m] == 0)
    p2, m2 = I.pad_points(v, 100, seed=1)
    assert m2.all() and len(np.unique(p2, axis=0)) == 100


def test_bad_inputs():
    model = asymmetric_cloud(100, seed=5).astype(np.float32)
    m, mm = I.pad_points(model, 128)
    T = jnp.asarray(T_BASE, jnp.float32)
    with pytest.raises(ValueError, match="T_init contains NaN"):
        I.icp(jnp.full((4, 4), jnp.nan), m, mm, m, mm)
    with pytest.raises(ValueError, match="not a rotation"):
        I.icp(T.at[0, 0].set(2.0), m, mm, m, mm)
    with pytest.raises(ValueError, match="T_init must have shape"):
        I.icp(jnp.eye(3), m, mm, m, mm)
    with pytest.raises(ValueError, match="zero points"):
        I.icp(T, np.zeros((0, 3), np.float32), np.zeros(0, bool), m, mm)
    with pytest.raises(ValueError, match="empty mask"):
        I.icp(T, m, np.zeros(128, bool), m, mm)
    with pytest.raises(ValueError, match="scene_mask must have shape"):
        I.icp(T, m, mm, m, mm[:100])
    with pytest.raises(ValueError, match="model_points must have shape"):
        I.icp(T, m[:, :2], mm, m, mm)
    bad = m.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match="NaN/inf at valid"):
        I.icp(T, m, mm, bad, mm)
    with pytest.raises(ValueError, match="max_corr_dist"):
        I.icp(T, m, mm, m, mm, max_corr_dist=0.0)
    with pytest.raises(ValueError, match="batch sizes differ"):
        I.icp_batched(jnp.stack([T, T]), jnp.stack([m] * 3), jnp.stack([mm] * 3), jnp.stack([m] * 3), jnp.stack([mm] * 3))
    with pytest.raises(ValueError, match="nn_from"):
        I.icp(T, m, mm, m, mm, nn_from="both")


@pytest.mark.ycb
def test_ycb_power_drill_independent_samples(ycb_dir):
    """Realistic case: dense model samples vs independently sampled, 1 cm voxelised partial view."""
    mesh = trimesh.load(ycb_dir / "035_power_drill" / "textured_simple.obj", force="mesh")
    model, _ = trimesh.sample.sample_surface(mesh, 2000, seed=1)
    dense, faces = trimesh.sample.sample_surface(mesh, 20000, seed=2)
    T_true = T_BASE @ DELTA
    scene = apply(T_true, dense)
    normals = mesh.face_normals[faces] @ T_true[:3, :3].T
    visible = np.sum(normals * scene, axis=1) < 0  # faces toward the camera at the origin
    s, sm = I.prepare_points(scene[visible].astype(np.float32), 640, voxel_size=0.01)
    m, mm = I.pad_points(model.astype(np.float32), 2048)
    assert 300 < sm.sum() < 640
    T, info = I.icp(jnp.asarray(T_BASE, jnp.float32), m, mm, s, sm)
    pts = jnp.asarray(mesh.vertices, jnp.float32)
    add0 = float(M.add(jnp.asarray(T_BASE, jnp.float32), jnp.asarray(T_true, jnp.float32), pts))
    add1 = float(M.add(T, jnp.asarray(T_true, jnp.float32), pts))
    assert add0 > 0.015
    assert add1 < 2e-3, add1  # sampling-limited; exact-correspondence case above is < 1 mm
    assert bool(info.converged) and float(info.fitness) > 0.95
