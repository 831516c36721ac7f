"""Piles truly at rest: a pile flagged stable stays put when simulated further.

``PileParams.rest_*``: a pile is settled only once its at-rest check passed (simulated ``rest_seconds`` further from
a recorded state, every object moved < ``rest_translation`` and turned < ``rest_rotation_deg``). Checked here
independently of the pile driver: each stable pile is loaded from its result poses into a fresh ``MjData`` of the
physics model (bin removed, zero velocity, as a user of the piles would load them) and stepped 1 s with plain
``mj_step``; every object must move < 2 mm and < 2 deg (angles by MuJoCo's ``mju_subQuat``, not our function). On
the native backend and on MuJoCo Warp through MJX (CPU), with the primitives and with YCB objects. Tiny sizes.
"""

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from sim import backends, objects, piles, scene

TOL_M, TOL_DEG = 0.002, 2.0


def _continue(gen: piles.PileGenerator, r: piles.PileResult, seconds: float = 1.0):
    """Plain MuJoCo: each pile of ``r`` from rest at its result poses, ``seconds`` further. -> (B, N) m, (B, N) deg."""
    m, info = gen.physics, gen.info
    d = mujoco.MjData(m)
    n = int(round(seconds / m.opt.timestep))
    trans, rot = np.zeros(r.class_ids.shape), np.zeros(r.class_ids.shape)
    for b in range(len(r.index)):
        mujoco.mj_resetData(m, d)
        adr = [int(info.qpos_adr[gen.slot_of_class[int(c)]]) for c in r.class_ids[b]]
        for s, a in enumerate(info.qpos_adr):  # every slot parked, then the pile's objects at their poses
            d.qpos[a : a + 7] = gen.park_qpos[s]
        for j, a in enumerate(adr):
            d.qpos[a : a + 3], d.qpos[a + 3 : a + 7] = r.pos[b, j], r.quat[b, j] / np.linalg.norm(r.quat[b, j])
        d.mocap_pos[info.bin_mocap_id] = scene.BIN_AWAY
        q0 = d.qpos.copy()
        for _ in range(n):
            mujoco.mj_step(m, d)
        for j, a in enumerate(adr):
            trans[b, j] = np.linalg.norm(d.qpos[a : a + 3] - q0[a : a + 3])
            dq = np.zeros(3)
            mujoco.mju_subQuat(dq, d.qpos[a + 3 : a + 7], q0[a + 3 : a + 7])
            rot[b, j] = np.degrees(np.linalg.norm(dq))
    return trans, rot


def _assert_at_rest(gen, r, min_stable: int):
    st = np.flatnonzero(r.stable)
    assert st.size >= min_stable, (r.stable, r.rest_checks, r.steps)
    trans, rot = _continue(gen, r.__class__(**{f: v[st] for f, v in r.arrays().items()}))
    print(f"stable {st.size}/{len(r.stable)}, moved max {trans.max() * 1e3:.3f} mm {rot.max():.3f} deg, "
          f"checks {r.rest_checks}, steps {r.steps}")
    assert trans.max() < TOL_M and rot.max() < TOL_DEG, (trans.max(1), rot.max(1))
    # the driver's own record of the passing check agrees with the tolerance it was given
    assert np.all(r.rest_checks[st] >= 1) and np.all(r.rest_translation[st] < TOL_M) and np.all(r.rest_rotation[st] < TOL_DEG)
    assert np.all(r.steps[st] >= gen.params.rest_steps + gen.params.chunk_steps)  # drop chunk + one whole check
    return trans, rot


# ------------------------------------------------------------------------------------------------ pure check
def test_rest_motion_analytic():
    """Known rotations give their angle, q and -q give 0 deg, translation is the origin's distance."""
    rng = np.random.default_rng(0)
    q0 = rng.normal(size=(3, 2, 4))
    q0 /= np.linalg.norm(q0, axis=-1, keepdims=True)
    angles = np.array([[0.5, 1.9], [2.1, 90.0], [0.0, 179.0]])  # deg
    axis = rng.normal(size=(3, 2, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    half = np.radians(angles)[..., None] / 2
    dq = np.concatenate([np.cos(half), np.sin(half) * axis], -1)  # rotation by angle about axis
    w0, v0, w1, v1 = q0[..., :1], q0[..., 1:], dq[..., :1], dq[..., 1:]
    q1 = np.concatenate([w0 * w1 - np.sum(v0 * v1, -1, keepdims=True), w0 * v1 + w1 * v0 + np.cross(v0, v1)], -1)
    p0 = rng.normal(size=(3, 2, 3))
    step = np.array([[0.001, 0.0], [0.0, 0.0], [0.0019, 0.0025]])
    d = rng.normal(size=(3, 2, 3))
    p1 = p0 + step[..., None] * d / np.linalg.norm(d, axis=-1, keepdims=True)
    t, r, ok = piles.rest_motion(q0, p0, q1, p1, 0.002, 2.0)
    np.testing.assert_allclose(r, angles, atol=1e-9)
    np.testing.assert_allclose(t, step, atol=1e-12)
    assert t.shape == r.shape == (3, 2) and ok.tolist() == [True, False, False]
    # double cover: -q is the same rotation; scale does not matter (float32 poses need not be unit)
    t, r, ok = piles.rest_motion(q0, p0, -q0, p0, 0.002, 2.0)
    np.testing.assert_allclose(r, 0.0, atol=1e-6)
    assert np.all(ok)
    _, r2, _ = piles.rest_motion(q0, p0, -3.0 * q1, p1, 0.002, 2.0)
    np.testing.assert_allclose(r2, angles, atol=1e-9)
    # small angles stay exact in float32 poses (arccos of the dot product would round them to 0 or ~0.03 deg)
    tiny = np.radians(0.01) / 2
    qa = np.array([[1.0, 0, 0, 0]], np.float32)
    qb = np.array([[np.cos(tiny), 0, 0, np.sin(tiny)]], np.float32)
    _, r, _ = piles.rest_motion(qa, np.zeros((1, 3)), qb, np.zeros((1, 3)), 0.002, 2.0)
    np.testing.assert_allclose(r, [0.01], rtol=1e-3)
    # strict bounds: exactly the tolerance is not at rest
    _, _, ok = piles.rest_motion(qa, np.zeros((1, 3)), qa, np.array([[0.002, 0, 0]]), 0.002, 2.0)
    assert not ok
    with pytest.raises(ValueError, match="rest_motion expects"):
        piles.rest_motion(q0, p0, q1[:2], p1, 0.002, 2.0)


def test_rest_params():
    p = piles.PileParams()
    assert (p.rest_seconds, p.rest_translation, p.rest_rotation_deg) == (1.0, 0.002, 2.0)
    assert p.rest_steps == 250  # 1 s of 4 ms steps: 5 chunks of 50
    assert dataclasses.replace(p, rest_seconds=0.3).rest_steps == 100  # 75 steps, rounded up to whole chunks
    assert dataclasses.replace(p, rest_seconds=0.0).rest_steps == 0
    for bad in ({"rest_seconds": -1.0}, {"rest_translation": 0.0}, {"rest_rotation_deg": -2.0}):
        with pytest.raises(ValueError, match="rest_seconds must be >= 0"):
            dataclasses.replace(p, **bad)


# ------------------------------------------------------------------------------------------------ native
@pytest.fixture(scope="module")
def prims():
    return objects.load_object_set("primitives")


def _params(**kw):
    return piles.PileParams(objects_per_pile=4, bin=scene.BinSpec(half_size=(0.15, 0.15), height=0.25), render_size=32,
                            **kw)


def test_native_primitive_piles_at_rest(prims):
    """Native piles flagged stable stay within 2 mm / 2 deg over 1 s more; without the check (rest_seconds=0,
    the speed bound seen once) the same piles do not: the test can fail."""
    p = _params()
    gen = piles.PileGenerator(prims, p)
    spec = piles.sample_pile_specs(prims, 6, seed=7, params=p)
    r = gen.run(spec, backend="mujoco", render=False, nthread=2)
    _assert_at_rest(gen, r, min_stable=3)
    old = piles.PileGenerator(prims, dataclasses.replace(p, rest_seconds=0.0)).run(spec, backend="mujoco", render=False, nthread=2)
    assert np.all(old.rest_checks == 0) and np.all(np.isnan(old.rest_translation))
    assert np.array_equal(old.stable, old.max_speed < p.speed_threshold)
    t, rr = _continue(gen, old)
    moved = old.stable & ((t.max(1) >= TOL_M) | (rr.max(1) >= TOL_DEG))
    assert moved.any(), (t.max(1), rr.max(1))
    assert r.steps.sum() > old.steps.sum()  # the checks cost steps
    # streamed through fewer worlds: the same piles, the same checks
    s = gen.run(spec, backend="mujoco", render=False, nthread=2, slots=2)
    for f in ("steps", "stable", "pos", "quat", "rest_checks", "rest_translation", "rest_rotation", "max_speed"):
        np.testing.assert_array_equal(getattr(s, f), getattr(r, f), err_msg=f)


@pytest.fixture(scope="module")
def ycb(ycb_dir):
    return objects.load_object_set("ycb", ycb_dir)


def test_native_ycb_piles_at_rest(ycb):
    p = _params()
    gen = piles.PileGenerator(ycb, p)
    r = gen.run(piles.sample_pile_specs(ycb, 4, seed=3, params=p), backend="mujoco", render=False, nthread=2)
    _assert_at_rest(gen, r, min_stable=2)


# ------------------------------------------------------------------------------------------------ MuJoCo Warp (CPU)
def _warp_case(oset, seed: int):
    """Two random piles of two objects of a 2-class subset (a small Warp model) settled by MuJoCo Warp (CPU)."""
    pytest.importorskip("warp", reason="warp-lang is part of the test extras")
    p = piles.PileParams(objects_per_pile=2, bin=scene.BinSpec(half_size=(0.15, 0.15), height=0.2), render_size=32)
    sub = objects.ObjectSet("sub", tuple(oset.classes[1:3]))
    gen = piles.PileGenerator(sub, p, backends.Options(warp=backends.WarpOptions(contacts=64)))
    r = gen.run(piles.sample_pile_specs(sub, 2, seed=seed, params=p), backend="warp", render=False)
    return gen, r


def test_warp_primitive_piles_at_rest(prims):
    gen, r = _warp_case(prims, seed=7)
    _assert_at_rest(gen, r, min_stable=2)


def test_warp_ycb_piles_at_rest(ycb):
    gen, r = _warp_case(ycb, seed=0)
    _assert_at_rest(gen, r, min_stable=2)
