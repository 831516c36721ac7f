import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mf import geometry as geo
from mf import icc, voxel

A = 0.05  # box half size (m)
D = 16
PITCH = float(np.sqrt(3) * 2 * A / D)  # bbox diagonal / D
PARAMS = icc.ICCParams(dim=D)


N_PTS = 800  # every refine call in this file uses 2 objects x N_PTS points, so it compiles once


def box_points(n=N_PTS, seed=0):
    r = np.linspace(-A + 0.0025, A - 0.0025, 20)
    solid = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    surf = rng.uniform(-A, A, (6000, 3))
    surf[np.arange(6000), rng.integers(0, 3, 6000)] = np.sign(rng.normal(size=6000)) * A
    return icc.object_points_sdf(solid, surf, n, seed=seed), surf


def T_at(pos, rpy=(0.0, 0.0, 0.0)):
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = np.asarray(geo.euler_to_mat(jnp.asarray(rpy, jnp.float32)))
    T[:3, 3] = pos
    return T


def grid_origin(center):
    return (np.asarray(center) - PITCH * (D - 1) / 2).astype(np.float32)


def observed_box(center, surf):
    """Fused-like grids of a box seen from above-front: occupied visible faces, free in front, table below."""
    origin = grid_origin(center)
    vis = surf[(surf[:, 2] > A - 1e-9) | (surf[:, 0] > A - 1e-9)] + center
    _, cnt = voxel.average_voxelize(jnp.asarray(vis, jnp.float32), jnp.ones((len(vis), 1)), origin, PITCH, D)
    target = (np.asarray(cnt) > 0).astype(np.float32)
    c = np.asarray(voxel.voxel_centers(origin, PITCH, D)) - center
    outside = np.abs(c).max(-1) > A + PITCH
    free = outside & ((c[..., 2] > 0) | (c[..., 0] > 0))
    table = c[..., 2] < -A - PITCH
    return target, ((free | table) * (1 - target)).astype(np.float32), origin


def test_object_points_sdf():
    (pts, sdf, mask), _ = box_points(400)
    assert pts.shape == (400, 3) and mask.all()
    n_surf = int(round(0.25 * 400))
    assert np.all(sdf[-n_surf:] == 0) and np.all(sdf[:-n_surf] < 0)
    exact = -(A - np.abs(pts[:-n_surf])).min(1)
    assert np.abs(sdf[:-n_surf] - exact).max() < 0.004  # approximated by the surface samples
    # make_problem splits the points once: inside = deeper than 2 voxels, surface = within half a voxel
    g = np.zeros((1, D, D, D))
    prob = icc.make_problem(pts[None], sdf[None], mask[None], g, g, grid_origin([0, 0, 0])[None], [PITCH])
    pin = np.asarray(prob.inside_points[0])[np.asarray(prob.inside_mask[0])]
    psf = np.asarray(prob.surface_points[0])[np.asarray(prob.surface_mask[0])]
    depth_in = A - np.abs(pin).max(1)
    depth_sf = A - np.abs(psf).max(1)
    assert len(pin) > 30 and depth_in.min() > 2 * PITCH - 0.004  # (sdf approximated to 4 mm)
    assert len(psf) >= n_surf and depth_sf.max() < 0.5 * PITCH + 0.004
    capped = icc.make_problem(pts[None], sdf[None], mask[None], g, g, grid_origin([0, 0, 0])[None], [PITCH],
                              max_inside=20)
    assert capped.inside_points.shape == (1, 20, 3) and bool(capped.inside_mask.all())
    pts2, _, mask2 = icc.object_points_sdf(pts[:10], pts[:10], 64)  # fewer points than requested -> padded
    assert mask2.sum() == 20 and not mask2[20:].any() and np.all(pts2[20:] == 0)


def test_separates_interpenetrating_boxes():
    (pts, sdf, m), _ = box_points()
    centers = [np.zeros(3), np.array([0.07, 0.0, 0.0])]  # 3 cm overlap
    prob = icc.make_problem(np.stack([pts, pts]), np.stack([sdf, sdf]), np.stack([m, m]),
                            np.zeros((2, D, D, D)), np.zeros((2, D, D, D)),
                            np.stack([grid_origin(c) for c in centers]), np.full(2, PITCH))
    T0 = np.stack([T_at(c) for c in centers])
    res = icc.refine(PARAMS, prob, T0)
    T = np.asarray(res.T_world_cad)
    gap = T[1, 0, 3] - T[0, 0, 3]
    assert float(res.loss_init) > 0.003
    assert float(res.loss_final) < 0.02 * float(res.loss_init)
    assert gap > 0.1 - PITCH, gap  # boxes of 10 cm: interpenetration resolved to the voxel resolution
    assert T[0, 0, 3] < -0.005 and T[1, 0, 3] > 0.075  # both moved apart
    assert int(res.n_iters) <= PARAMS.n_iters


def one_box_problem(c, surf, pts, sdf, m):
    """The observed box plus an inactive padding slot (2 objects, like every problem in this file)."""
    target, no_entry, origin = observed_box(c, surf)
    z = np.zeros_like(target)
    return icc.make_problem(np.stack([pts, pts]), np.stack([sdf, sdf]), np.stack([m, m]), np.stack([target, z]),
                            np.stack([no_entry, z]), np.stack([origin, origin]), np.full(2, PITCH),
                            active=[True, False])


def test_loss_gradient_finite_difference():
    (pts, sdf, m), surf = box_points(150)
    c = np.array([0.0, 0.0, 0.05])
    target, no_entry, origin = observed_box(c, surf)
    c2 = c + np.array([0.085, 0.01, 0.0])
    t2, ne2, o2 = observed_box(c2, surf)
    with jax.enable_x64(True):
        f64 = lambda x: jnp.asarray(x, jnp.float64)
        prob32 = icc.make_problem(np.stack([pts, pts]), np.stack([sdf, sdf]), np.stack([m, m]),
                                  np.stack([target, t2]), np.stack([no_entry, ne2]), np.stack([origin, o2]),
                                  [PITCH, PITCH])
        prob = jax.tree_util.tree_map(lambda x: f64(x) if x.dtype == jnp.float32 else x, prob32)
        q = f64(np.array([[0.99, 0.05, -0.08, 0.1], [0.98, -0.1, 0.1, 0.05]]))
        t = f64(np.stack([c + [0.004, -0.003, 0.006], c2 + [-0.01, 0.002, -0.004]]))
        vg = jax.jit(jax.value_and_grad(lambda q, t: icc.icc_loss(PARAMS, prob, q, t), argnums=(0, 1)))
        loss = lambda q, t: vg(q, t)[0]
        gq, gt = vg(q, t)[1]
        assert np.abs(np.asarray(gt)).max() > 1.0
        for arr, g, eps in ((t, gt, 1e-6), (q, gq, 1e-6)):
            fd = np.zeros(arr.shape)
            for idx in itertools.product(*map(range, arr.shape)):
                d = jnp.zeros(arr.shape, jnp.float64).at[idx].set(eps)
                lp = loss(q + d, t) if arr is q else loss(q, t + d)
                lm = loss(q - d, t) if arr is q else loss(q, t - d)
                fd[idx] = (lp - lm) / (2 * eps)
            np.testing.assert_allclose(np.asarray(g), fd, rtol=2e-3, atol=2e-3 * np.abs(fd).max())


def reference_loss(prob, q, t):
    """The ICC loss written plainly with mf.voxel.occupancy_voxelize, one grid at a time (thesis eqs. 3.10-3.14)."""
    R = geo.quat_to_mat(q)
    pose = lambda p: jnp.einsum("nij,npj->npi", R, p) + t[:, None, :]
    p_in, p_sf = pose(prob.inside_points), pose(prob.surface_points)
    act = prob.active
    m_in, m_sf = prob.inside_mask & act[:, None], prob.surface_mask & act[:, None]
    n = len(act)
    pen_num = pen_den = rew_num = rew_den = 0.0
    for i in range(n):
        occ = lambda pts, m: voxel.occupancy_voxelize(pts, prob.origins[i], prob.pitches[i], D, 2.0, m)
        others = np.array([j for j in range(n) if j != i])
        other = occ(p_in[others].reshape(-1, 3), m_in[others].reshape(-1))
        inside, surface = occ(p_in[i], m_in[i]), occ(p_sf[i], m_sf[i])
        a = act[i]
        pen_num += jnp.where(a, jnp.sum(inside * jnp.maximum(prob.grid_no_entry[i], other)), 0.0)
        pen_den += jnp.where(a, jnp.sum(inside), 0.0)
        rew_num += jnp.where(a, jnp.sum(surface * prob.grid_target[i]), 0.0)
        rew_den += jnp.where(a, jnp.sum(prob.grid_target[i]), 0.0)
    return pen_num / (pen_den + 1e-9) - rew_num / (rew_den + 1e-9)


def test_loss_and_gradient_match_plain_voxel_grids():
    """The fused implementation (all targets and channels in one scatter) computes exactly the thesis loss of
    per-grid occupancy voxelizations: three interpenetrating observed boxes (different grid pitches) and an
    inactive object lying among them."""
    (pts, sdf, m), surf = box_points(300)
    centers = [np.array([0.0, 0.0, 0.05]), np.array([0.06, 0.02, 0.05]), np.array([0.02, 0.07, 0.06]),
               np.array([0.03, 0.03, 0.05])]
    obs = [observed_box(c, surf) for c in centers]
    pitch = np.array([PITCH, 1.1 * PITCH, 0.9 * PITCH, PITCH], np.float32)
    prob = icc.make_problem(np.stack([pts] * 4), np.stack([sdf] * 4), np.stack([m] * 4), np.stack([o[0] for o in obs]),
                            np.stack([o[1] for o in obs]), np.stack([o[2] for o in obs]), pitch,
                            active=[True, True, True, False])
    vg_got = jax.jit(jax.value_and_grad(lambda q, t: icc.icc_loss(PARAMS, prob, q, t), argnums=(0, 1)))
    vg_want = jax.jit(jax.value_and_grad(lambda q, t: reference_loss(prob, q, t), argnums=(0, 1)))
    rng = np.random.default_rng(3)
    for _ in range(2):
        q = jnp.asarray(np.array([1.0, 0, 0, 0]) + 0.1 * rng.normal(size=(4, 4)), jnp.float32)
        t = jnp.asarray(np.stack(centers) + 0.01 * rng.normal(size=(4, 3)), jnp.float32)
        (got, g_got), (want, g_want) = vg_got(q, t), vg_want(q, t)
        assert float(want) > -0.9 and abs(float(want)) > 1e-3  # penalty and reward both present
        np.testing.assert_allclose(float(got), float(want), rtol=1e-5, atol=1e-6)
        for a, b in zip(g_got, g_want):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4 * np.abs(b).max())
        assert np.all(np.asarray(g_got[0])[3] == 0) and np.all(np.asarray(g_got[1])[3] == 0)  # inactive


def test_unrolled_loop_matches_single_steps_with_early_stop():
    """Several iterations per loop trip (ICCParams.unroll) give exactly the iteration-by-iteration result, also
    when the early stop falls inside a trip."""
    (pts, sdf, m), surf = box_points()
    c = np.array([0.3, -0.1, 0.05])
    prob = one_box_problem(c, surf, pts, sdf, m)
    T0 = np.stack([T_at(c + np.array([0.004, -0.003, 0.002])), T_at(c)])
    p1 = icc.ICCParams(dim=D, n_iters=12, tol=2e-3, patience=2, unroll=1)
    p5 = dataclasses.replace(p1, unroll=5)
    r1, r5 = icc.refine(p1, prob, T0), icc.refine(p5, prob, T0)
    n = int(r1.n_iters)
    assert 2 < n < 12 and n % 5 != 0  # stopped early, inside a trip of 5
    assert int(r5.n_iters) == n
    np.testing.assert_array_equal(np.isnan(np.asarray(r1.losses)), np.arange(12) >= n)
    np.testing.assert_allclose(np.asarray(r5.losses), np.asarray(r1.losses), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(r5.T_world_cad), np.asarray(r1.T_world_cad), atol=1e-6)
    assert float(r1.loss_init) == float(r1.losses[0])


def test_does_not_move_correct_object_pulls_back_displaced_one_batch_matches_single():
    """Two scenes in one vmapped call: the observed box starting at its true pose (contact-free: must stay) and
    starting displaced by ~1.7 cm (must be pulled back); each scene has an inactive padding object overlapping
    the box, which must be ignored; the batch must agree with a single-scene call."""
    (pts, sdf, m), surf = box_points()
    c = np.array([0.3, -0.1, 0.05])
    prob = one_box_problem(c, surf, pts, sdf, m)
    T_pad = T_at(c)
    T1 = T_at(c + np.array([0.012, -0.01, 0.008]))
    Ts = np.stack([np.stack([T_at(c), T_pad]), np.stack([T1, T_pad])])
    probs = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), prob)
    batch = icc.refine_batch(PARAMS, probs, Ts)
    T = np.asarray(batch.T_world_cad)
    add = np.linalg.norm(pts @ T[0, 0, :3, :3].T + T[0, 0, :3, 3] - (pts + c), axis=1).mean()
    assert add < 0.5 * PITCH, add  # stays within half a voxel (ADD over the model points)
    assert float(geo.rotation_angle(jnp.asarray(T[0, 0, :3, :3]))) < np.radians(4.0)
    err0 = np.linalg.norm(T1[:3, 3] - c)
    err1 = np.linalg.norm(T[1, 0, :3, 3] - c)
    assert err1 < 0.5 * err0, (err0, err1)
    assert float(batch.loss_final[1]) < float(batch.loss_init[1])
    np.testing.assert_array_equal(T[:, 1], np.stack([T_pad, T_pad]))  # inactive objects are returned unchanged
    # single-scene call, padding object elsewhere: same result
    single = icc.refine(PARAMS, prob, np.stack([T1, T_at([1.0, 1.0, 1.0])]))
    np.testing.assert_allclose(np.asarray(single.T_world_cad[0]), T[1, 0], atol=2e-5)
    assert int(single.n_iters) == int(batch.n_iters[1])


def test_fixed_size_problem_pads_point_sets_and_refines_the_same():
    """fixed_size=True pads the point sets to exactly max_inside / max_surface masked rows (one shape for every
    scene); the padding changes neither the loss nor the refined poses."""
    (pts, sdf, m), _ = box_points()
    centers = [np.zeros(3), np.array([0.07, 0.0, 0.0])]
    args = (np.stack([pts, pts]), np.stack([sdf, sdf]), np.stack([m, m]), np.zeros((2, D, D, D)),
            np.zeros((2, D, D, D)), np.stack([grid_origin(c) for c in centers]), np.full(2, PITCH))
    var = icc.make_problem(*args, max_inside=100_000, max_surface=100_000)
    fix = icc.make_problem(*args, max_inside=5000, max_surface=6000, fixed_size=True)
    n_in, n_sf = int(var.inside_mask.sum(1).max()), int(var.surface_mask.sum(1).max())
    assert n_in < 5000 and n_sf < 6000  # the caps are above the real counts: rows are padding
    assert fix.inside_points.shape == (2, 5000, 3) and fix.surface_points.shape == (2, 6000, 3)
    assert var.inside_points.shape == (2, n_in, 3)
    np.testing.assert_array_equal(fix.inside_mask.sum(1), var.inside_mask.sum(1))
    T0 = np.stack([T_at(c) for c in centers])
    q, t = jnp.asarray([[1.0, 0, 0, 0]] * 2), jnp.asarray(T0[:, :3, 3])
    np.testing.assert_allclose(float(icc.icc_loss(PARAMS, fix, q, t)), float(icc.icc_loss(PARAMS, var, q, t)),
                               rtol=1e-5)
    a, b = icc.refine(PARAMS, fix, T0), icc.refine(PARAMS, var, T0)
    np.testing.assert_allclose(np.asarray(a.T_world_cad), np.asarray(b.T_world_cad), atol=1e-5)
    with pytest.raises(ValueError, match="fixed_size"):
        icc.make_problem(*args, max_inside=5000, fixed_size=True)


def test_bad_input_raises():
    (pts, sdf, m), surf = box_points()
    g = np.zeros((1, D, D, D))
    prob = icc.make_problem(pts[None], sdf[None], m[None], g, g, grid_origin([0, 0, 0])[None], [PITCH])
    bad = T_at([0, 0, 0])[None].copy()
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        icc.refine(PARAMS, prob, bad)
    with pytest.raises(ValueError, match="T_world_cad_init"):
        icc.refine(PARAMS, prob, np.stack([T_at([0, 0, 0])] * 2))
    with pytest.raises(ValueError, match="orthonormal"):
        icc.refine(PARAMS, prob, 2 * np.eye(4, dtype=np.float32)[None])
    with pytest.raises(ValueError, match="no valid points"):
        icc.make_problem(pts[None], sdf[None], np.zeros_like(m)[None], g, g, grid_origin([0, 0, 0])[None], [PITCH])
    with pytest.raises(ValueError, match="zero points"):
        icc.make_problem(np.zeros((1, 0, 3)), np.zeros((1, 0)), np.zeros((1, 0), bool), g, g, np.zeros((1, 3)), [PITCH])
    with pytest.raises(ValueError, match="grid_no_entry"):
        icc.make_problem(pts[None], sdf[None], m[None], g, g[:, :8], grid_origin([0, 0, 0])[None], [PITCH])
    with pytest.raises(ValueError, match="ICCParams.dim"):
        icc.refine(icc.ICCParams(dim=32), prob, T_at([0, 0, 0])[None])
    with pytest.raises(ValueError, match="zero solid"):
        icc.object_points_sdf(np.zeros((0, 3)), surf, 10)
