import jax.numpy as jnp
import numpy as np
import pytest

from mf import cad_alignment as cad
from mf import fusion
from mf import geometry as geo

RNG = np.random.default_rng(0)
# a cylinder (radius 5 cm, height 10 cm) of surface + solid points: symmetric about z
_th = RNG.uniform(0, 2 * np.pi, 2000)
_r = np.sqrt(RNG.uniform(0, 1, 2000)) * 0.05
CYL = np.stack([_r * np.cos(_th), _r * np.sin(_th), RNG.uniform(-0.05, 0.05, 2000)], -1).astype(np.float32)
# its surface samples (mantle + caps), used as the metric's model points
_ph = RNG.uniform(0, 2 * np.pi, 400)
_z = RNG.uniform(-0.05, 0.05, 400)
_cap = RNG.uniform(size=400) < 0.33
_rr = np.where(_cap, np.sqrt(RNG.uniform(0, 1, 400)) * 0.05, 0.05)
_z = np.where(_cap, np.sign(_z) * 0.05, _z)
SURF = np.stack([_rr * np.cos(_ph), _rr * np.sin(_ph), _z], -1).astype(np.float32)
P = cad.CADParams()


def pose(rpy=(0, 0, 0), t=(0.4, 0.1, 0.05)):
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = np.asarray(geo.euler_to_mat(jnp.asarray(rpy, jnp.float32)))
    T[:3, 3] = t
    return T


def feed(state, poses, slot=1, symmetric=False):
    flags = []
    for T in poses:
        state, acc = cad.add_hypothesis(P, state, slot, T, SURF, symmetric)
        flags.append(bool(acc))
    return state, flags


def test_accepts_on_third_agreeing_hypothesis():
    st = cad.init_state(P, 4)
    noisy = [pose(t=(0.4 + dx, 0.1, 0.05)) for dx in (0.0, 0.005, -0.004, 0.003)]
    st, flags = feed(st, noisy)
    assert flags == [False, False, True, False]  # accepted once (third); later hypotheses ignored
    assert bool(st.accepted[1]) and not bool(st.accepted[0])
    np.testing.assert_allclose(np.asarray(st.T_accepted[1]), noisy[2])
    assert int(st.count[1]) == 3 and int(st.n_agree[1]) == 2


def test_disagreeing_hypotheses_are_not_accepted_and_history_is_six():
    A = pose()
    far = [pose(t=(0.4 + 0.1 * k, 0.1, 0.05)) for k in range(1, 6)]  # 10 cm apart from each other
    st, flags = feed(cad.init_state(P, 2), [A, A] + far[:4] + [A])  # first A is 6 back: forgotten
    assert not any(flags) and int(st.n_agree[1]) == 1
    st, flags = feed(cad.init_state(P, 2), [A, A] + far[:3] + [A])  # both A within the last 5 earlier
    assert flags[-1] and not any(flags[:-1])
    # 1.5 cm + 1.5 cm translation noise is 3 cm between hypotheses -> never within 2 cm
    zigzag = [pose(t=(0.4 + 0.015 * (-1) ** k, 0.1, 0.05)) for k in range(8)]
    st, flags = feed(cad.init_state(P, 2), zigzag[::1])
    assert flags.count(True) == 1  # every other one agrees (same side): accepted at the 5th
    assert flags.index(True) == 4


def test_symmetric_classes_use_adds():
    # rotations about the symmetry axis: ADD ~ 2.6 cm (> 2 cm) but ADD-S ~ 0 for the cylinder
    hyps = [pose(rpy=(0, 0, a)) for a in np.radians([0, 40, 80])]
    _, flags = feed(cad.init_state(P, 2), hyps, symmetric=False)
    assert not any(flags)
    _, flags = feed(cad.init_state(P, 2), hyps, symmetric=True)
    assert flags == [False, False, True]
    # but for symmetric classes the threshold is 1 cm (ADD-S): 3 cm translations disagree
    shifted = [pose(t=(0.4 + d, 0.1, 0.05)) for d in (0.0, 0.03, 0.06)]
    _, flags = feed(cad.init_state(P, 2), shifted, symmetric=True)
    assert not any(flags)


def test_switch_to_cad_replaces_grid():
    fp = fusion.FusionParams(dim=16, max_objects=2, bg_dim=8)
    fs = fusion.init_state(fp, [0, 0, 0], 0.1)
    T = pose()
    fs = fusion.add_object(fp, fs, 0, 1, T[:3, 3], 0.15 / 16)
    lat = np.arange(-0.0475, 0.048, 0.005)
    lat = np.stack(np.meshgrid(lat, lat, lat, indexing="ij"), -1).reshape(-1, 3)
    solid = lat[np.linalg.norm(lat[:, :2], axis=1) < 0.05].astype(np.float32)  # like sim.objects solid grids
    fs = cad.switch_to_cad(fp, fs, 0, T, solid)
    g = fusion.target_grids(fp, fs, 0)
    occ = np.asarray(g.target)
    assert bool(fs.cad_aligned[0])
    # voxels inside the cylinder (centre within the solid, away from the boundary) are occupied, far ones not
    r = np.arange(16)
    c = np.asarray(fs.origins[0]) + np.asarray(fs.pitches[0]) * np.stack(np.meshgrid(r, r, r, indexing="ij"), -1)
    local = c - T[:3, 3]
    rad = np.linalg.norm(local[..., :2], axis=-1)
    core = (rad < 0.035) & (np.abs(local[..., 2]) < 0.035)
    outside = (rad > 0.06) | (np.abs(local[..., 2]) > 0.06)
    assert occ[core].all() and not occ[outside].any()
    assert np.asarray(g.free)[outside].all()  # the rest of the CAD grid is free


def test_bad_input_raises():
    st = cad.init_state(P, 2)
    bad = pose()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        cad.add_hypothesis(P, st, 0, bad, SURF, False)
    with pytest.raises(ValueError, match="zero"):
        cad.add_hypothesis(P, st, 0, pose(), np.zeros((0, 3)), False)
    with pytest.raises(ValueError, match="slot"):
        cad.add_hypothesis(P, st, 5, pose(), SURF, False)
    with pytest.raises(ValueError, match="point_mask"):
        cad.add_hypothesis(P, st, 0, pose(), SURF, False, point_mask=np.zeros(len(SURF), bool))
    with pytest.raises(ValueError, match="min_agree"):
        cad.CADParams(history=2, min_agree=2)
    fp = fusion.FusionParams(dim=16, max_objects=2, bg_dim=8)
    fs = fusion.add_object(fp, fusion.init_state(fp, [0, 0, 0], 0.1), 0, 1, [0, 0, 0], 0.01)
    with pytest.raises(ValueError, match="outside the grid"):
        cad.switch_to_cad(fp, fs, 0, pose(t=(5, 5, 5)), CYL)
