import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mf import voxel


def np_average_voxelize(points, features, origin, pitch, dim, mask=None):
    grid = np.zeros((dim, dim, dim, features.shape[1]))
    count = np.zeros((dim, dim, dim))
    idx = np.floor((points - origin) / pitch + 0.5).astype(int)
    for n in range(len(points)):
        i, j, k = idx[n]
        if mask is not None and not mask[n]:
            continue
        if 0 <= i < dim and 0 <= j < dim and 0 <= k < dim:
            grid[i, j, k] += features[n]
            count[i, j, k] += 1
    grid /= np.maximum(count, 1)[..., None]
    return grid, count


def np_occupancy(points, origin, pitch, dim, threshold, mask=None):
    if mask is not None:
        points = points[mask]
    centers = origin + pitch * np.stack(np.meshgrid(*[np.arange(dim)] * 3, indexing="ij"), -1)
    if len(points) == 0:
        return np.zeros((dim,) * 3)
    d = np.linalg.norm(centers[..., None, :] - points, axis=-1).min(-1)
    delta = threshold * pitch
    return 1 - np.minimum(delta, d) / delta


def test_average_voxelize_matches_numpy_reference():
    rng = np.random.default_rng(0)
    dim, pitch, origin = 8, 0.05, np.array([-0.2, -0.1, 0.3])
    points = origin + rng.uniform(-0.1, dim * pitch + 0.1, (500, 3))  # some outside
    feats = rng.normal(size=(500, 4))
    mask = rng.uniform(size=500) > 0.2
    grid, count = voxel.average_voxelize(
        jnp.asarray(points, jnp.float32), jnp.asarray(feats, jnp.float32), jnp.asarray(origin, jnp.float32), pitch, dim,
        mask=jnp.asarray(mask),
    )
    g_ref, c_ref = np_average_voxelize(points, feats, origin, pitch, dim, mask)
    # compare only voxels away from rounding ties (float32 vs float64 index)
    np.testing.assert_array_equal(np.asarray(count), c_ref)
    np.testing.assert_allclose(np.asarray(grid), g_ref, atol=1e-5)
    assert (c_ref == 0).any() and (c_ref > 1).any()  # test exercises empty and shared voxels
    assert np.all(np.asarray(grid)[c_ref == 0] == 0)


def test_average_voxelize_hand_case_and_exact_gradient():
    origin = jnp.zeros(3)
    pts = jnp.array([[0.0, 0.0, 0.0], [0.04, -0.04, 0.0], [0.1, 0.1, 0.1], [0.3, 0.0, 0.0], [-0.06, 0, 0]])
    feats = jnp.array([[1.0], [3.0], [5.0], [7.0], [9.0]])
    grid, count = voxel.average_voxelize(pts, feats, origin, 0.1, 3)
    assert grid[0, 0, 0, 0] == pytest.approx(2.0)  # mean of 1 and 3 (0.04/0.1 rounds to 0)
    assert grid[1, 1, 1, 0] == pytest.approx(5.0)
    assert count[0, 0, 0] == 2 and count[1, 1, 1] == 1
    assert float(count.sum()) == 3  # (0.3, 0, 0) -> index 3 and (-0.06, ..) -> -1 are dropped
    assert float(jnp.abs(grid).sum()) == pytest.approx(7.0)
    w = jax.random.normal(jax.random.key(0), grid.shape)
    g = jax.grad(lambda f: jnp.sum(voxel.average_voxelize(pts, f, origin, 0.1, 3)[0] * w))(feats)
    expect = np.array([w[0, 0, 0, 0] / 2, w[0, 0, 0, 0] / 2, w[1, 1, 1, 0], 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(g[:, 0]), expect, rtol=1e-6)


def test_trilinear_exact_on_linear_field_and_gradient():
    dim, pitch, origin = 6, 0.02, jnp.array([0.1, -0.2, 0.05])
    centers = voxel.voxel_centers(origin, pitch, dim)
    a, b = jnp.array([1.5, -2.0, 0.7]), 0.3
    grid = centers @ a + b
    rng = np.random.default_rng(1)
    pts = jnp.asarray(np.asarray(origin) + rng.uniform(0, (dim - 1) * pitch, (64, 3)), jnp.float32)
    val = voxel.trilinear_interpolate(grid, pts, origin, pitch)
    np.testing.assert_allclose(np.asarray(val), np.asarray(pts @ a + b), atol=1e-5)
    # at voxel centres the grid value is returned; multichannel works
    g2 = jnp.stack([grid, 2 * grid], -1)
    v2 = voxel.trilinear_interpolate(g2, centers.reshape(-1, 3), origin, pitch)
    np.testing.assert_allclose(np.asarray(v2), np.asarray(g2.reshape(-1, 2)), atol=1e-5)
    grad = jax.grad(lambda p: voxel.trilinear_interpolate(grid, p, origin, pitch).sum())(pts)
    np.testing.assert_allclose(np.asarray(grad), np.broadcast_to(np.asarray(a), (64, 3)), rtol=1e-3)
    # outside -> fill value
    far = jnp.array([[10.0, 10.0, 10.0]])
    assert float(voxel.trilinear_interpolate(grid, far, origin, pitch, fill_value=-1.0)[0]) == -1.0


def test_occupancy_hand_case():
    pts = jnp.array([[0.2, 0.2, 0.2]])
    g = voxel.occupancy_voxelize(pts, jnp.zeros(3), 0.1, 5, threshold=2.0)
    assert float(g[2, 2, 2]) == pytest.approx(1.0, abs=1e-5)
    assert float(g[3, 2, 2]) == pytest.approx(0.5, abs=1e-5)
    assert float(g[4, 2, 2]) == pytest.approx(0.0, abs=1e-6)
    assert float(g[3, 3, 2]) == pytest.approx(1 - np.sqrt(2) / 2, abs=1e-5)
    assert float(g[0, 0, 0]) == 0.0
    empty = voxel.occupancy_voxelize(pts, jnp.zeros(3), 0.1, 5, mask=jnp.array([False]))
    assert float(empty.sum()) == 0.0


@pytest.mark.parametrize("threshold", [1.0, 1.5, 2.0, 3.0])
def test_occupancy_matches_bruteforce(threshold):
    rng = np.random.default_rng(2)
    dim, pitch, origin = 10, 0.01, np.array([0.0, 0.05, -0.02])
    pts = origin + rng.uniform(-0.02, dim * pitch + 0.02, (40, 3))
    mask = rng.uniform(size=40) > 0.3
    g = voxel.occupancy_voxelize(jnp.asarray(pts, jnp.float32), jnp.asarray(origin, jnp.float32), pitch, dim,
                                 threshold=threshold, mask=jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(g), np_occupancy(pts, origin, pitch, dim, threshold, mask), atol=2e-5)


def test_occupancy_gradient_finite_difference():
    rng = np.random.default_rng(3)
    dim, pitch = 8, 0.1
    with jax.enable_x64(True):
        pts = jnp.asarray(rng.uniform(0.1, 0.6, (6, 3)))
        w = jnp.asarray(rng.normal(size=(dim,) * 3))
        origin = jnp.zeros(3, jnp.float64)

        @jax.jit
        def f(p):
            return jnp.sum(voxel.occupancy_voxelize(p, origin, jnp.float64(pitch), dim) * w)

        g = np.asarray(jax.grad(f)(pts))
        eps = 1e-6
        fd = np.zeros_like(g)
        for n, k in itertools.product(range(6), range(3)):
            d = np.zeros((6, 3))
            d[n, k] = eps
            fd[n, k] = (f(pts + d) - f(pts - d)) / (2 * eps)
        assert np.abs(g).max() > 1.0  # non-trivial gradient
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6)
        # gradients w.r.t. the grid frame: origin and pitch
        h = jax.jit(lambda o, s: jnp.sum(voxel.occupancy_voxelize(pts, o, s, dim) * w))
        go, gs = jax.grad(h, argnums=(0, 1))(origin, jnp.float64(pitch))
        np.testing.assert_allclose(np.asarray(go), -g.sum(0), rtol=1e-6, atol=1e-9)
        fd_s = (h(origin, pitch + eps) - h(origin, pitch - eps)) / (2 * eps)
        np.testing.assert_allclose(float(gs), float(fd_s), rtol=1e-4)
    # a point exactly on a voxel centre has a finite (zero) gradient
    gc = jax.grad(lambda p: voxel.occupancy_voxelize(p, jnp.zeros(3), 0.1, 4).sum())(jnp.array([[0.1, 0.1, 0.1]]))
    assert np.all(np.isfinite(np.asarray(gc)))


def test_jit_vmap_agree():
    rng = np.random.default_rng(4)
    pts = jnp.asarray(rng.uniform(0, 0.3, (3, 50, 3)), jnp.float32)
    f = lambda p: voxel.occupancy_voxelize(p, jnp.zeros(3), 0.05, 8)
    eager = jnp.stack([f(p) for p in pts])
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(f))(pts)), np.asarray(eager), atol=1e-6)
    w = jax.random.normal(jax.random.key(1), (8, 8, 8))
    loss = lambda p, o: jnp.sum(voxel.occupancy_voxelize(p, o, 0.05, 8) * w)
    g_eager = jax.grad(loss, argnums=(0, 1))(pts[0], jnp.zeros(3))
    g_jit = jax.jit(jax.grad(loss, argnums=(0, 1)))(pts[0], jnp.zeros(3))
    for a, b in zip(g_eager, g_jit):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    h = lambda p: voxel.average_voxelize(p, p, jnp.zeros(3), 0.05, 8)[0]
    np.testing.assert_allclose(np.asarray(jax.jit(h)(pts[0])), np.asarray(h(pts[0])), atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(
    shift=st.tuples(*[st.integers(-3, 3)] * 3),
    seed=st.integers(0, 1000),
)
def test_occupancy_translation_equivariance(shift, seed):
    """Shifting points by whole voxels shifts the grid by the same number of voxels."""
    rng = np.random.default_rng(seed)
    dim, pitch = 16, 0.25
    pts = rng.uniform(1.5, 2.5, (20, 3))
    g0 = np.asarray(voxel.occupancy_voxelize(jnp.asarray(pts), jnp.zeros(3), pitch, dim))
    g1 = np.asarray(voxel.occupancy_voxelize(jnp.asarray(pts + np.array(shift) * pitch), jnp.zeros(3), pitch, dim))
    np.testing.assert_allclose(np.roll(g0, shift, axis=(0, 1, 2)), g1, atol=1e-4)


def test_inside_surface_masks():
    sdf = jnp.array([-0.05, -0.02, -0.005, -0.001])
    inside, surface = voxel.inside_surface_masks(sdf, 0.01, 0.006)
    assert inside.tolist() == [True, True, False, False]
    assert surface.tolist() == [False, False, True, True]
    thin = jnp.array([-0.004, -0.002, -0.001])  # no point deeper than 1 cm -> deeper half
    inside, _ = voxel.inside_surface_masks(thin, 0.01, 0.006)
    assert inside.tolist() == [True, True, False]


def test_bad_input_raises():
    pts = jnp.zeros((4, 3))
    with pytest.raises(ValueError, match="points"):
        voxel.occupancy_voxelize(jnp.zeros((4, 2)), jnp.zeros(3), 0.1, 4)
    with pytest.raises(ValueError, match="NaN"):
        voxel.occupancy_voxelize(pts.at[0, 0].set(jnp.nan), jnp.zeros(3), 0.1, 4)
    with pytest.raises(ValueError, match="pitch"):
        voxel.average_voxelize(pts, pts, jnp.zeros(3), -0.1, 4)
    with pytest.raises(ValueError, match="features"):
        voxel.average_voxelize(pts, jnp.zeros((3, 2)), jnp.zeros(3), 0.1, 4)
    with pytest.raises(ValueError, match="origin"):
        voxel.average_voxelize(pts, pts, jnp.zeros(2), 0.1, 4)
    with pytest.raises(ValueError, match="mask"):
        voxel.occupancy_voxelize(pts, jnp.zeros(3), 0.1, 4, mask=jnp.ones(3, bool))
    with pytest.raises(ValueError, match="grid"):
        voxel.trilinear_interpolate(jnp.zeros((4, 4, 5)), pts, jnp.zeros(3), 0.1)
    with pytest.raises(ValueError, match="dim"):
        voxel.occupancy_voxelize(pts, jnp.zeros(3), 0.1, 0)
