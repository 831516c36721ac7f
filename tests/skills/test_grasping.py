"""Suction grasp candidates (skills/grasping.py) and their config group in configs/demo_pick_place.yaml."""

import dataclasses
import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from experiments.config import ConfigError, load_config
from skills import grasping as gr

SHAPES = {
    "box": lambda: trimesh.creation.box(extents=(0.12, 0.08, 0.05)),
    "sphere": lambda: trimesh.creation.icosphere(subdivisions=3, radius=0.04),
    "cylinder": lambda: trimesh.creation.cylinder(radius=0.035, height=0.1, sections=48),
}


def _pose(rv, t):
    """T (4, 4) from a rotation vector rv (3,) rad and translation t (3,) m (Rodrigues, written out)."""
    rv = np.asarray(rv, float)
    th = np.linalg.norm(rv)
    K = np.zeros((3, 3)) if th < 1e-12 else np.array([[0, -rv[2], rv[1]], [rv[2], 0, -rv[0]], [-rv[1], rv[0], 0]]) / th
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    T[:3, 3] = t
    return T


def _analytic_outward(shape, p, n):
    """Per point (object frame), whether it lies on the primitive's surface and n is its outward normal."""
    if shape == "box":
        h = np.array([0.06, 0.04, 0.025])
        face = np.argmax(np.abs(p) / h, axis=1)  # the face the point lies on
        on = np.abs(np.abs(p[np.arange(len(p)), face]) - h[face]) < 1e-9
        want = np.zeros_like(p)
        want[np.arange(len(p)), face] = np.sign(p[np.arange(len(p)), face])
        return on & (np.sum(n * want, 1) > 1 - 1e-9)
    if shape == "sphere":  # faceted: within the facet sagitta of the radius, normal close to radial
        r = np.linalg.norm(p, axis=1)
        return (r <= 0.04 + 1e-9) & (r > 0.04 * 0.99) & (np.sum(n * p / r[:, None], 1) > 0.99)
    # cylinder: caps have normal +-z at |z| = h/2; the side has a radial normal at radius ~ r
    cap = np.abs(np.abs(p[:, 2]) - 0.05) < 1e-9
    rho = np.linalg.norm(p[:, :2], axis=1)
    radial = np.concatenate([p[:, :2] / np.maximum(rho, 1e-12)[:, None], np.zeros((len(p), 1))], 1)
    side = (rho <= 0.035 + 1e-9) & (rho > 0.035 * 0.995) & (np.sum(n * radial, 1) > 0.995)
    return np.where(cap, np.abs(n[:, 2] - np.sign(p[:, 2])) < 1e-9, side)


@pytest.mark.parametrize("shape", list(SHAPES))
@settings(max_examples=6, deadline=None)
@given(rv=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       t=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), seed=st.integers(0, 2**31 - 1))
def test_candidates_lie_on_the_surface_with_outward_normals(shape, rv, t, seed):
    mesh = SHAPES[shape]()
    p, n = gr.sample_surface(mesh, 400, seed=seed)
    assert p.shape == n.shape == (400, 3)
    T = _pose(rv, t)
    pw, nw = gr.transform(T, p, n)
    cfg = gr.GraspConfig(min_normal_z=0.3)
    g = gr.rank_grasps(pw, nw, com=T[:3, 3], base_xy=(0.0, 0.0), n_max=32, cfg=cfg)
    assert 0 < len(g) <= 32 and g.points.shape == g.normals.shape == (len(g), 3) and g.scores.shape == (len(g),)
    np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0, atol=1e-9)
    assert np.all(g.normals[:, 2] >= cfg.min_normal_z)
    # back in the object frame: on the primitive's surface, normal outward (analytic), and the mesh agrees
    R = T[:3, :3]
    po, no = (g.points - T[:3, 3]) @ R, g.normals @ R  # R^T (x - t), written out
    assert np.all(_analytic_outward(shape, po, no))
    assert not mesh.contains(po + 2e-3 * no).any() and mesh.contains(po - 2e-3 * no).all()


def _independent_score(p, n, com, base, cfg):
    """The score of one candidate written term by term with scalar math (module doc of skills.grasping)."""
    ux, uy = p[0] - base[0], p[1] - base[1]
    norm = math.hypot(ux, uy) + 1e-9
    tilt = (n[0] * ux + n[1] * uy) / norm
    return (cfg.w_up * n[2] - cfg.w_center * math.hypot(p[0] - com[0], p[1] - com[1])
            + cfg.w_height * p[2] - cfg.w_tilt_away * max(tilt, 0.0))  # up to a constant: - w_height * max z


def test_score_ordering_matches_an_independent_recomputation():
    mesh = SHAPES["box"]()
    p, n = gr.sample_surface(mesh, 600, seed=3)
    T = _pose([0.3, -0.2, 0.7], [0.5, 0.1, 0.05])
    pw, nw = gr.transform(T, p, n)
    com, base = T[:3, 3], np.array([0.0, 0.0])
    for cfg in (gr.GraspConfig(), gr.GraspConfig(w_up=0.5, w_center=1.0, w_height=6.0, w_tilt_away=2.0)):
        keep = nw[:, 2] >= cfg.min_normal_z
        ref = np.array([_independent_score(a, b, com, base, cfg) for a, b in zip(pw[keep], nw[keep])])
        s = gr.grasp_scores(pw[keep], nw[keep], com, base, cfg)
        np.testing.assert_allclose(s - s.max(), ref - ref.max(), atol=1e-12)
        # without diversity pruning the ranking is exactly the top of the independent order
        flat = dataclasses.replace(cfg, diverse_dist=0.0, diverse_angle=0.0)
        g = gr.rank_grasps(pw, nw, com, base, n_max=20, cfg=flat)
        np.testing.assert_allclose(g.points, pw[keep][np.argsort(-ref)[:20]], atol=0)
        # with it: descending scores, the best one first, and no two chosen within 2 cm and 15 deg
        g = gr.rank_grasps(pw, nw, com, base, n_max=20, cfg=cfg)
        assert np.all(np.diff(g.scores) <= 0) and np.isclose(g.scores[0], s.max(), atol=1e-12)
        for i in range(len(g)):
            for j in range(i):
                assert (np.linalg.norm(g.points[i] - g.points[j]) > cfg.diverse_dist
                        or np.dot(g.normals[i], g.normals[j]) < np.cos(cfg.diverse_angle))


def test_weights_change_the_ordering_as_expected():
    com, base = np.array([0.5, 0.0, 0.05]), np.array([0.0, 0.0])
    tilt = np.deg2rad(40.0)
    # A: at the centre, normal tilted 40 deg (sideways, no tilt away from the base); B: 5 cm off centre, upright
    P = np.array([[0.5, 0.0, 0.1], [0.5, 0.05, 0.1]])
    N = np.array([[0.0, np.sin(tilt), np.cos(tilt)], [0.0, 0.0, 1.0]])
    first = lambda cfg: int(np.argmax(gr.grasp_scores(P, N, com, base, cfg)))
    assert first(gr.GraspConfig()) == 1  # 1 - 4 * 0.05 = 0.8 > cos 40 deg = 0.766
    assert first(gr.GraspConfig(w_center=10.0)) == 0  # 1 - 0.5 < 0.766
    # height: C 3 cm higher but 2 cm off centre wins only when height weighs enough
    P2 = np.array([[0.5, 0.0, 0.1], [0.5, 0.02, 0.13]])
    N2 = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    s = lambda cfg: gr.grasp_scores(P2, N2, com, base, cfg)
    assert np.argmax(s(gr.GraspConfig())) == 0 and np.argmax(s(gr.GraspConfig(w_height=4.0))) == 1
    # tilt away: mirror-image normals, one leaning away from the base (+x), one towards it
    P3 = np.array([[0.5, 0.0, 0.1], [0.5, 0.0, 0.1]])
    N3 = np.array([[np.sin(tilt), 0.0, np.cos(tilt)], [-np.sin(tilt), 0.0, np.cos(tilt)]])
    s3 = gr.grasp_scores(P3, N3, com, base, gr.GraspConfig(w_tilt_away=0.0))
    assert np.isclose(s3[0], s3[1], atol=1e-12)
    s3 = gr.grasp_scores(P3, N3, com, base, gr.GraspConfig())
    np.testing.assert_allclose(s3[1] - s3[0], 0.5 * np.sin(tilt), atol=1e-9)
    # the filter: with min_normal_z above cos 40 deg, A is no candidate at all
    g = gr.rank_grasps(P, N, com, base, 8, gr.GraspConfig(min_normal_z=0.8, w_center=10.0))
    assert len(g) == 1 and np.allclose(g.points[0], P[1])
    assert len(gr.rank_grasps(P, -N, com, base, 8)) == 0  # all facing down: none


def test_tip_targets_point_the_cup_into_the_surface():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3))
    n[0] = (1.0, 0.0, 0.0)  # along world x: the other reference axis
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = rng.uniform(-1, 1, (50, 3))
    T = gr.tip_targets(p, n)
    R = T[:, :3, :3]
    np.testing.assert_allclose(np.einsum("kij,kil->kjl", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R[:, :, 2], -n, atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 3], p, atol=0)
    np.testing.assert_allclose(T[:, 3], np.broadcast_to([0, 0, 0, 1.0], (50, 4)), atol=0)
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        gr.tip_targets(p, n[:3])


def test_config_group_is_the_dataclass_and_overrides_reach_it():
    fields = {f.name: f.default for f in dataclasses.fields(gr.GraspConfig)}
    cfg = load_config("demo_pick_place")
    assert isinstance(cfg.grasp, gr.GraspConfig)  # the dataclass is the schema
    assert dataclasses.asdict(cfg.grasp) == fields  # the YAML states the library defaults
    over = load_config("demo_pick_place", ["grasp.w_center=1.5", "grasp.n_samples=200"])
    g = over.grasp
    assert g == dataclasses.replace(gr.GraspConfig(), w_center=1.5, n_samples=200)
    with pytest.raises(ConfigError, match="grasp.w_height"):
        load_config("demo_pick_place", ["grasp.w_foo=1"])
    with pytest.raises(ValueError, match="min_normal_z"):
        gr.GraspConfig(min_normal_z=2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        gr.GraspConfig().w_up = 2.0
