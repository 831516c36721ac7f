"""Pile generation: quality of settled piles, determinism, backend agreement, CLI, errors.

Sizes are tiny for the 2-core CPU: the native backend runs 6 piles of 4 primitives; MJX (hundreds of
times slower on CPU and ~1 min to compile) runs ONE compiled program (4 piles of a 2-class set) that
serves two checks: (a) a non-chaotic case (objects placed flat just above the floor, apart) where both
backends must give the same final poses within 2 mm, and (b) random drops, where quality criteria must
hold on MJX too and the mean object height must agree with the native backend's within 1.5 cm
(objects here are 3.5-7 cm thick, so a wrong contact model - objects sinking, floating, standing on
edges - moves it by more than that; the issue's 1 cm over 32 piles is run by bench_piles on the GPU).
"""

import dataclasses
import json
import os
import pathlib
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from sim import backends, objects, piles, scene
from sim.backends.grouped_collision import GroupedCollision, patched_collision


@pytest.fixture(scope="module")
def prims():
    return objects.load_object_set("primitives")


@pytest.fixture(scope="module")
def small_params():
    return piles.PileParams(objects_per_pile=4, bin=scene.BinSpec(half_size=(0.15, 0.15), height=0.25), render_size=64)


@pytest.fixture(scope="module")
def mujoco_result(prims, small_params):
    gen = piles.PileGenerator(prims, small_params)
    spec = piles.sample_pile_specs(prims, 6, seed=7, params=small_params)
    return gen, spec, gen.run(spec, backend="mujoco", nthread=2)


def _check_quality(r: piles.PileResult, params: piles.PileParams, min_stable: float = 1.0):
    """Quality of settled piles; ``min_stable``: fraction that must be stable (at rest: tests/sim/test_pile_rest.py)."""
    assert r.stable.mean() >= min_stable, (r.stable, r.rest_checks, r.rest_translation)
    assert np.all(r.max_speed[r.stable] < params.speed_threshold), r.max_speed
    assert np.all(r.max_penetration < 5e-3), r.max_penetration
    assert np.all(r.inside)
    assert np.all(np.isfinite(r.pos)) and np.allclose(np.linalg.norm(r.quat, axis=-1), 1, atol=1e-5)
    # objects rest on the floor or on each other: centres above the floor, below a few object sizes
    assert np.all(r.height > 0.0) and np.all(r.height < 0.3)
    assert np.all(r.steps >= params.chunk_steps)


def test_spec_sampling(prims, small_params):
    a = piles.sample_pile_specs(prims, 5, seed=3, params=small_params)
    b = piles.sample_pile_specs(prims, 3, seed=3, params=small_params, start=2)
    c = piles.sample_pile_specs(prims, 5, seed=4, params=small_params)
    for f in ("class_ids", "quat", "pos", "layer_z"):
        np.testing.assert_array_equal(getattr(a, f)[2:], getattr(b, f))  # pile i independent of batching
    assert not np.array_equal(a.quat, c.quat)
    assert a.class_ids.shape == (5, 4) and a.quat.shape == (5, 4, 4) and a.pos.shape == (5, 4, 3)
    for row in a.class_ids:
        assert len(set(row.tolist())) == 4 and set(row.tolist()) <= set(prims.ids)
    np.testing.assert_allclose(np.linalg.norm(a.quat, axis=-1), 1.0, atol=1e-12)
    # drop layers do not overlap: consecutive centres are >= r_i + r_j apart in z
    gen = piles.PileGenerator(prims, small_params)
    rad = gen.geom.radius[gen._slots(a.class_ids)]
    assert np.all(np.diff(a.layer_z, axis=1) >= rad[:, 1:] + rad[:, :-1] - 1e-12)
    ctr = gen.centers(a.quat, a.pos, a.class_ids)
    np.testing.assert_allclose(ctr[..., 2], a.layer_z, atol=1e-12)
    assert np.all(np.abs(ctr[..., :2]) <= np.asarray(small_params.bin.half_size))


def test_uniform_rotations(prims, small_params):
    """Drop rotations are uniform on SO(3): E[R] = 0 and E[R_ij^2] = 1/3."""
    p = piles.PileParams(objects_per_pile=1, bin=small_params.bin)
    spec = piles.sample_pile_specs(prims, 1000, seed=0, params=p)
    R = piles._quat_to_mat(spec.quat[:, 0])
    assert np.abs(R.mean(0)).max() < 0.08  # std of each mean ~ 0.018
    assert np.abs((R**2).mean(0) - 1 / 3).max() < 0.04  # std ~ 0.0095


def test_mujoco_pile_quality(mujoco_result, small_params):
    gen, spec, r = mujoco_result
    # 2 of these 6 piles of 4 objects still creep (> 2 mm/s) when settle_steps run out: not stable
    _check_quality(r, small_params, min_stable=4 / 6)
    np.testing.assert_array_equal(r.class_ids, spec.class_ids)
    assert r.visibility.shape == (6, 4)
    assert np.all((r.visibility >= 0) & (r.visibility <= 1))
    assert np.any(r.visibility > 0.99)  # something lies on top in every pile
    # poses are consistent with heights and stay put when simulated further
    ctr = gen.centers(r.quat.astype(np.float64), r.pos.astype(np.float64), r.class_ids)
    np.testing.assert_allclose(ctr[..., 2], r.height, atol=1e-5)


def test_mujoco_same_seed_same_pile(mujoco_result, prims, small_params):
    gen, spec, r = mujoco_result
    sub = spec.take([1, 4])
    r2 = gen.run(sub, backend="mujoco", nthread=1, render=False)  # other batch, other thread count
    np.testing.assert_array_equal(r2.pos, r.pos[[1, 4]])
    np.testing.assert_array_equal(r2.quat, r.quat[[1, 4]])
    np.testing.assert_array_equal(r2.steps, r.steps[[1, 4]])


def test_visibility_occlusion(prims, small_params):
    """A box lying on top of another bigger one: top fully visible, bottom partly hidden."""
    big = prims.by_name("003_cracker_box") if "003_cracker_box" in prims.names else prims.classes[1]
    small = prims.by_name("061_foam_brick") if "061_foam_brick" in prims.names else prims.classes[-1]
    two = objects.ObjectSet("two", (big, small))
    p = piles.PileParams(objects_per_pile=2, bin=small_params.bin, render_size=96)
    gen = piles.PileGenerator(two, p)
    hb, hs = np.concatenate(big.hulls), np.concatenate(small.hulls)
    # big box lying flat (its smallest extent vertical), small one on top of its centre
    eb = hb.max(0) - hb.min(0)
    ax = int(np.argmin(eb))
    q_big = {0: [np.sqrt(0.5), 0, np.sqrt(0.5), 0], 1: [np.sqrt(0.5), np.sqrt(0.5), 0, 0], 2: [1, 0, 0, 0]}[ax]
    qb = np.array([q_big, [1.0, 0, 0, 0]])
    cb = 0.5 * (hb.max(0) + hb.min(0))
    cs = 0.5 * (hs.max(0) + hs.min(0))
    zb = eb[ax] / 2
    zs = eb[ax] + (hs[:, 2].max() - hs[:, 2].min()) / 2
    ctr = np.array([[0.0, 0.0, zb], [0.0, 0.0, zs]])
    pos = ctr - np.einsum("nij,nj->ni", piles._quat_to_mat(qb), np.stack([cb, cs]))
    # second pile: the same two side by side on the floor, nothing hidden
    ctr2 = np.array([[-0.06, 0.0, zb], [0.09, 0.0, (hs[:, 2].max() - hs[:, 2].min()) / 2]])
    pos2 = ctr2 - np.einsum("nij,nj->ni", piles._quat_to_mat(qb), np.stack([cb, cs]))
    ids = np.array([[big.class_id, small.class_id]] * 2)
    qpos = gen.full_qpos(ids, np.stack([qb, qb]), np.stack([pos, pos2]))
    vis = gen.visibility(qpos, ids)
    assert vis[0, 1] == pytest.approx(1.0)
    assert 0.2 < vis[0, 0] < 0.97
    np.testing.assert_allclose(vis[1], 1.0, atol=0.02)  # visible = alone, up to silhouette-edge pixels


def test_errors(prims, small_params, tmp_path):
    with pytest.raises(ValueError, match="more than the 14 classes|more than the"):
        piles.PileGenerator(prims, piles.PileParams(objects_per_pile=len(prims) + 1))
    with pytest.raises(ValueError, match="does not fit"):
        piles.PileGenerator(prims, piles.PileParams(objects_per_pile=10, bin=scene.BinSpec(half_size=(0.12, 0.12), height=0.1)))
    with pytest.raises(ValueError, match="backend='bullet' is not a simulation backend"):
        piles.generate_piles(prims, 1, 0, small_params, backend="bullet")
    with pytest.raises(ValueError, match="backend='mjx' is not an implementation"):
        piles.PileGenerator(prims, small_params).make_sim("mjx", 1)
    with pytest.raises(ValueError, match="objects_per_pile"):
        piles.PileParams(objects_per_pile=0)
    gen = piles.PileGenerator(prims, small_params)
    spec = piles.sample_pile_specs(prims, 1, 0, small_params)
    bad = piles.PileSpec(0, spec.index, spec.class_ids, spec.quat, spec.pos * np.nan, spec.layer_z)
    with pytest.raises(ValueError, match="NaN"):
        gen.simulate(bad)
    with pytest.raises(ValueError, match="class id"):
        gen.full_qpos(np.array([[999, 1000, 1001, 1002]]), spec.quat, spec.pos)


# ------------------------------------------------------------------------------------------------ MJX
FAST_XLA = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}  # CPU compile time / 2


def _flat_pose(cls, xy):
    """(quat, pos, centre z) of ``cls`` lying on its largest face, centre at ``xy``, 1 mm above the floor."""
    h = np.concatenate(cls.hulls)
    e = h.max(0) - h.min(0)
    ax = int(np.argmin(e))
    q = np.array({0: [np.sqrt(0.5), 0, np.sqrt(0.5), 0], 1: [np.sqrt(0.5), np.sqrt(0.5), 0, 0], 2: [1.0, 0, 0, 0]}[ax])
    c = 0.5 * (h.max(0) + h.min(0))
    ctr = np.array([xy[0], xy[1], e[ax] / 2 + 0.001])
    return q, ctr - piles._quat_to_mat(q) @ c, ctr[2]


@pytest.fixture(scope="module")
def mjx_case(prims):
    two = objects.ObjectSet("two", (prims.classes[1], prims.classes[2]))
    p = piles.PileParams(objects_per_pile=2, bin=scene.BinSpec(half_size=(0.15, 0.15), height=0.2), chunk_steps=50)
    rnd = piles.sample_pile_specs(two, 4, seed=11, params=p)
    # pile 0: both objects flat on the floor, apart (non-chaotic: both backends must agree closely)
    q0, p0, z0 = _flat_pose(two.classes[0], (-0.06, 0.04))
    q1, p1, z1 = _flat_pose(two.classes[1], (0.07, -0.05))
    quat, pos, lz, cid = rnd.quat.copy(), rnd.pos.copy(), rnd.layer_z.copy(), rnd.class_ids.copy()
    cid[0] = [two.classes[0].class_id, two.classes[1].class_id]
    quat[0], pos[0], lz[0] = [q0, q1], [p0, p1], [z0, z1]
    spec = piles.PileSpec(rnd.seed, rnd.index, cid, quat, pos, lz)
    gen = piles.PileGenerator(two, p)
    t = time.perf_counter()
    r_mjx = gen.run(spec, backend="jax", render=False, compiler_options=FAST_XLA)
    print(f"mjx: {time.perf_counter() - t:.1f} s wall, stats {gen.stats}, steps {r_mjx.steps}")
    r_mj = gen.run(spec, backend="mujoco", render=False, nthread=2)
    return two, p, gen, spec, r_mjx, r_mj


def test_mjx_quality_and_agreement(mjx_case):
    two, p, gen, spec, r_mjx, r_mj = mjx_case
    _check_quality(r_mjx, p)
    _check_quality(r_mj, p)
    # flat pile: same final poses within 2 mm / 2 degrees
    np.testing.assert_allclose(r_mjx.pos[0], r_mj.pos[0], atol=2e-3)
    dots = np.abs(np.sum(r_mjx.quat[0] * r_mj.quat[0], axis=-1))
    assert np.all(2 * np.arccos(np.clip(dots, 0, 1)) < np.deg2rad(2.0))
    # random piles: every object rests on a face (centre height >= its half thickness, not sunk) on both
    for r in (r_mjx, r_mj):
        for b in range(len(r.index)):
            for j, c in enumerate(r.class_ids[b]):
                hull = np.concatenate(two.by_id(int(c)).hulls)
                half_min = 0.5 * (hull.max(0) - hull.min(0)).min()
                assert r.height[b, j] > half_min - 3e-3
    # mean object height of the random piles agrees within 1.5 cm (see module docstring)
    assert abs(r_mjx.height[1:].mean() - r_mj.height[1:].mean()) < 0.015


def test_warp_backend_reproduces_native(mjx_case):
    """MJX's MuJoCo Warp implementation (backend "warp") runs MuJoCo's own collision and solver: on the
    flat pile and one random pile it settles in the same number of steps as native MuJoCo, at the same poses."""
    pytest.importorskip("warp", reason="warp-lang is part of the test extras")
    two, p, _, spec, _, r_mj = mjx_case
    sub = piles.PileSpec(spec.seed, spec.index[:2], spec.class_ids[:2], spec.quat[:2], spec.pos[:2], spec.layer_z[:2])
    ow = backends.WarpOptions(contacts=64)
    r = piles.PileGenerator(two, p, backends.Options(warp=ow)).run(sub, backend="warp", render=False)
    _check_quality(r, p)
    np.testing.assert_array_equal(r.steps, r_mj.steps[:2])
    np.testing.assert_allclose(r.pos, r_mj.pos[:2], atol=1e-3)
    dots = np.abs(np.sum(r.quat * r_mj.quat[:2], axis=-1))
    assert np.all(2 * np.arccos(np.clip(dots, 0, 1)) < np.deg2rad(1.0))
    # streamed through one world (MJX batch of 1, piles one after the other): the same piles
    rs = piles.PileGenerator(two, p, backends.Options(warp=ow)).run(sub, backend="warp", render=False, slots=1)
    np.testing.assert_array_equal(rs.steps, r.steps)
    np.testing.assert_allclose(rs.pos, r.pos, atol=1e-5)
    # graph capture mode is how Warp is launched, not what it computes: no graph (kernels one by one) == default
    # (on the flat pile: it settles, at-rest check included, in the fewest chunks)
    flat = sub.take(np.arange(1))
    rn = piles.PileGenerator(two, p, backends.Options(warp=dataclasses.replace(ow, graph_mode="none"))).run(
        flat, backend="warp", render=False)
    np.testing.assert_array_equal(rn.steps, r.steps[:1])
    np.testing.assert_allclose(rn.pos, r.pos[:1], atol=1e-6)
    # donating the batch state to each chunk (the default) reuses its buffers, with the same piles as not donating
    assert ow.donate
    rd = piles.PileGenerator(two, p, backends.Options(warp=dataclasses.replace(ow, donate=False))).run(
        flat, backend="warp", render=False)
    np.testing.assert_array_equal(rd.steps, r.steps[:1])
    np.testing.assert_allclose(rd.pos, r.pos[:1], atol=1e-6)
    with pytest.raises(ValueError, match="warp_graph_mode must be one of"):
        backends.WarpOptions(graph_mode="cuda")
    with pytest.raises(ValueError, match="warp_contacts must be >= 1"):
        backends.WarpOptions(contacts=-1)
    w0 = backends.WarpOptions()
    assert w0.contacts_per_world(2) == w0.contacts_per_object * 2 and ow.contacts_per_world(2) == 64
    assert w0.contacts_per_world(10) == w0.contacts_per_object * 10  # parked slots count
    # per-pile composition: a slot for every class of the set, the unused ones parked on the floor with contacts of
    # their own, so the default buffer counts every slot (12 per object of the pile overflowed on a 10-class set)
    one = piles.PileGenerator(two, dataclasses.replace(p, objects_per_pile=1))
    sim = one.make_sim("warp", 1)
    assert sim.contacts == 2 * w0.contacts_per_object  # the pile's object + the parked one
    sim.close()
    # a buffer too small for the flat pile (two objects resting on faces: >= 3 floor contacts each) raises, naming
    # the key, instead of settling piles without their contacts
    tiny = backends.Options(warp=backends.WarpOptions(contacts=2))
    with pytest.raises(RuntimeError, match=r"overflowed its contacts \(naconmax\).* in 1 of 1 worlds.*now 2 contacts per world"):
        piles.PileGenerator(two, p, tiny).run(sub.take(np.arange(1)), backend="warp", render=False)


def test_mjx_set_state_rows(mjx_case):
    """MjxSim.set_state restarts exactly the given worlds (any order, any count: one compiled update) and leaves
    the others as they were."""
    _, _, gen, _, _, _ = mjx_case
    sim = gen.make_sim("jax", 3)
    m = gen.physics
    q0, v0 = sim.get()
    rng = np.random.default_rng(0)
    qpos, qvel, mocap = rng.normal(size=(2, m.nq)), rng.normal(size=(2, m.nv)), rng.normal(size=(2, m.nmocap, 3))
    sim.d = sim.d.replace(time=sim.d.time + 1.0, qacc_warmstart=sim.d.qacc_warmstart + 1.0)
    sim.set_state(np.array([2, 0]), qpos, qvel, mocap)
    q, v = sim.get()
    np.testing.assert_allclose(q[[2, 0]], qpos, rtol=1e-6)
    np.testing.assert_allclose(v[[2, 0]], qvel, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(sim.d.mocap_pos)[[2, 0]], mocap, rtol=1e-6)
    np.testing.assert_array_equal(q[1], q0[1])
    np.testing.assert_array_equal(v[1], v0[1])
    np.testing.assert_array_equal(np.asarray(sim.d.time), [0.0, 1.0, 0.0])
    warm = np.asarray(sim.d.qacc_warmstart)
    assert np.all(warm[[0, 2]] == 0.0) and np.all(warm[1] == 1.0)
    sim.set_state(np.array([1]), qpos[:1], qvel[:1], mocap[:1])  # another row count: the same program
    np.testing.assert_allclose(sim.get()[0][1], qpos[0], rtol=1e-6)
    assert sim._set._cache_size() == 1


def test_mjx_same_seed_same_pile(mjx_case):
    two, p, gen, spec, r_mjx, _ = mjx_case
    again = gen.run(spec, backend="jax", render=False, compiler_options=FAST_XLA)  # cached program: no compile
    np.testing.assert_array_equal(again.pos, r_mjx.pos)
    np.testing.assert_array_equal(again.steps, r_mjx.steps)
    assert gen.stats["compile_s"] == 0.0


def test_grouped_collision_plan(prims):
    """The grouped MJX collision keeps every candidate pair of MJX's driver (minus static-static pairs: floor
    vs bin walls) in far fewer groups; padding modes trade groups for padding; caps size the contacts."""
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver as cd

    sub = piles.batch_composition(prims, 8, 0, 0)
    for coll in ("convex", "hulls"):
        m, _ = scene.build_scene(sub.classes, bin=scene.BinSpec(half_size=(0.15, 0.15)), visual=False, collision=coll)
        mx = mjx.put_model(m)
        n_mjx = len(cd._geom_groups(m))
        pairs = {tuple(sorted(g[:2])) for g in cd.geom_pairs(m)}
        groups = {}
        for pad in piles.PAD_MODES:
            plan = GroupedCollision(m, mx, pad)
            got = {tuple(sorted(p)) for g in plan.groups for p in g["geom"].tolist()}
            assert plan.dropped_static == 4 and len(got) == len(pairs) - 4 and got < pairs  # 4 walls x floor
            assert plan.dims.size == 4 * len(got)
            groups[pad] = plan.n_groups
        assert groups["max"] == 3 and groups["max"] <= groups["bucket"] <= groups["exact"] < n_mjx / 4
    opts = scene.SceneOptions(max_contact_points=64, max_geom_pairs=8)
    m, _ = scene.build_scene(sub.classes, bin=scene.BinSpec(half_size=(0.15, 0.15)), options=opts, visual=False, collision="convex")
    plan = GroupedCollision(m, mjx.put_model(m), "max")
    assert plan.dims.size == 64 and all(g["k"] == min(8, len(g["geom"])) for g in plan.groups)
    with pytest.raises(ValueError, match="mjx_pad"):
        backends.MjxOptions(pad="huge")
    with pytest.raises(ValueError, match="stop_fraction"):
        piles.PileParams(stop_fraction=0.0)


def test_grouped_collision_matches_mjx_driver(prims):
    """Same contacts (pairs, depths, points, frames) as MJX's own collision driver, box walls and plane included,
    with every mesh padded to one shape (pad="max": the most padding)."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver as cd, smooth

    three = objects.ObjectSet("three", tuple(prims.by_id(i) for i in (4, 8, 10)))  # soup can, gelatin box, banana (6 hulls)
    p = piles.PileParams(objects_per_pile=3, bin=scene.BinSpec(half_size=(0.1, 0.1)), collision="hulls")
    gen = piles.PileGenerator(three, p)
    spec = piles.sample_pile_specs(three, 1, seed=3, params=p)
    m = gen.physics
    d = mujoco.MjData(m)
    d.qpos[:] = gen.full_qpos(spec.class_ids, spec.quat, spec.pos)[0]
    for _ in range(250):  # into the bin, touching each other and the walls
        mujoco.mj_step(m, d)
    mx = mjx.put_model(m)
    out = {}
    for mode in ("mjx", "max"):
        plan = None if mode == "mjx" else GroupedCollision(m, mx, mode)
        with patched_collision(plan):
            dx = mjx.make_data(mx).replace(qpos=jnp.asarray(d.qpos, jnp.float32))
            fn = jax.jit(lambda dd: cd.collision(mx, smooth.kinematics(mx, dd))._impl.contact)
            c = fn.lower(dx).compile(compiler_options=FAST_XLA)(dx)
        act = np.asarray(c.dist) < 0
        rows = [(tuple(g), round(float(dd), 6)) for g, dd in zip(np.asarray(c.geom)[act].tolist(), np.asarray(c.dist)[act])]
        order = np.lexsort((np.asarray(c.dist)[act], np.asarray(c.geom)[act][:, 1], np.asarray(c.geom)[act][:, 0]))
        out[mode] = (sorted(rows), np.asarray(c.pos)[act][order], np.asarray(c.frame)[act][order])
    slot, floor = gen.info.geom_slot, gen.info.floor_geom_id
    kinds = {"floor" if floor in g else "object" if min(slot[g[0]], slot[g[1]]) >= 0 else "wall" for g, _ in out["mjx"][0]}
    assert kinds == {"floor", "wall", "object"}, kinds  # every collision function kind is exercised
    assert [r[0] for r in out["mjx"][0]] == [r[0] for r in out["max"][0]]
    np.testing.assert_allclose([r[1] for r in out["mjx"][0]], [r[1] for r in out["max"][0]], atol=1e-6)
    np.testing.assert_allclose(out["mjx"][1], out["max"][1], atol=1e-6)
    np.testing.assert_allclose(out["mjx"][2], out["max"][2], atol=1e-5)


def test_stop_fraction_native(prims, small_params):
    """stop_fraction < 1: a phase ends as soon as that fraction of its piles is settled; 1: waits for all. Settled
    is below the speed threshold with rest_seconds=0; with the at-rest check these 4 piles, whose bins are removed
    early, still creep (3-4.5 mm/s) when settle_steps run out: none stable, and the phases cost fewer steps still."""
    spec = piles.sample_pile_specs(prims, 4, seed=7, params=small_params)
    for rest in (0.0, small_params.rest_seconds):
        p = dataclasses.replace(small_params, rest_seconds=rest)
        full = piles.PileGenerator(prims, p).run(spec, backend="mujoco", render=False, nthread=2)
        part = piles.PileGenerator(prims, dataclasses.replace(p, stop_fraction=0.5, max_retries=0)).run(
            spec, backend="mujoco", render=False, nthread=2)
        assert part.steps.sum() < full.steps.sum()
        assert part.stable.sum() >= (2 if rest == 0 else 0)


# ------------------------------------------------------------------------------------------------ CLI
def _cli_args(out, n, **kw):
    args = {
        "out": str(out), "n": n, "batch": 2, "objects": "primitives", "classes": "[2,3,7]", "objects_per_pile": 2,
        "nthread": 2, "render_size": 32, "sheet_tile": 64, "contact_sheet": 3, "bin_half_size": "[0.15,0.15]",
    }
    args.update(kw)
    return [f"{k}={v}" for k, v in args.items()]


def test_gen_piles_cli_resume(tmp_path):
    import cv2

    from experiments import gen_piles

    out = tmp_path / "piles"
    s1 = gen_piles.main(_cli_args(out, 3))
    assert s1["piles"] == 3 and s1["new_shards"] == 2
    man = json.loads((out / "manifest.json").read_text())
    assert sorted(man["items"]) == ["piles_00000.npz", "piles_00001.npz"]
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet.shape == (64, 4 * 64, 3) and sheet.std() > 5
    a0 = dict(np.load(out / "piles_00000.npz"))
    assert a0["class_ids"].shape == (2, 2) and a0["quat"].shape == (2, 2, 4) and a0["visibility"].shape == (2, 2)
    assert np.all(a0["stable"]) and np.all(a0["max_penetration"] < 5e-3)
    assert np.all(a0["rest_checks"] >= 1) and np.all(a0["rest_translation"] < 0.002)
    # the at-rest check changes the piles: its parameters are part of the job (a job without the check is another job)
    assert {k: man["meta"][k] for k in ("rest_seconds", "rest_translation", "rest_rotation_deg")} == {
        "rest_seconds": 1.0, "rest_translation": 0.002, "rest_rotation_deg": 2.0}
    # slots=1 streams each shard through one world, and workers=2 samples piles and renders visibility in two spawned processes
    # while the next shard simulates: the same piles, the same visibility
    gen_piles.main(_cli_args(tmp_path / "streamed", 3, slots=1, contact_sheet=0, workers=2))
    s0 = dict(np.load(tmp_path / "streamed" / "piles_00000.npz"))
    for k in ("class_ids", "quat", "pos", "steps", "visibility"):
        np.testing.assert_array_equal(s0[k], a0[k], err_msg=k)
    assert np.all(np.isfinite(s0["visibility"])) and s0["visibility"].max() > 0.5
    info = json.loads((tmp_path / "streamed" / "manifest.json").read_text())["items"]["piles_00001.npz"]
    assert info["count"] == 1 and info["sim_seconds"] > 0 and info["measure_wait_seconds"] >= 0
    with pytest.raises(ValueError, match="slots must be >= 1, 0 .by backend. or -1"):
        gen_piles.main(_cli_args(tmp_path / "bad", 2, slots=-2))
    # interruption: shard 0 written but not recorded, a crashed temp file left; then extend to n=5:
    # shard 0 is redone (identically), the short shard 1 is redone with 2 piles, shard 2 is new
    old = [dict(np.load(out / f"piles_{k:05d}.npz")) for k in range(2)]
    del man["items"]["piles_00000.npz"]
    (out / "manifest.json").write_text(json.dumps(man))
    (out / ".piles_00002.npz.crash.tmp").write_bytes(b"partial")
    s2 = gen_piles.main(_cli_args(out, 5))
    assert s2["new_shards"] == 3 and s2["piles"] == 5
    new = [dict(np.load(out / f"piles_{k:05d}.npz")) for k in range(2)]
    for k in old[0]:
        np.testing.assert_array_equal(new[0][k], old[0][k])  # same seed -> same pile
        np.testing.assert_array_equal(new[1][k][:1], old[1][k])
    allp = gen_piles.read_shards(out, [f"piles_{k:05d}.npz" for k in range(3)])
    np.testing.assert_array_equal(allp["index"], np.arange(5))  # none lost, none duplicated
    # nothing left to do: no shard rewritten
    bytes0 = (out / "piles_00000.npz").read_bytes()
    assert gen_piles.main(_cli_args(out, 5, contact_sheet=0))["new_shards"] == 0
    assert (out / "piles_00000.npz").read_bytes() == bytes0
    # batch=0 resumes with the job's own batch (2), not the backend's default
    assert gen_piles.main(_cli_args(out, 5, contact_sheet=0, batch=0))["new_shards"] == 0
    # a new job with batch=0: the backend's measured best (native: 32 piles per shard), recorded in the manifest
    s4 = gen_piles.main(_cli_args(tmp_path / "auto", 3, contact_sheet=0, batch=0, backend="mujoco"))
    assert s4["shards"] == 1 and s4["piles"] == 3
    assert json.loads((tmp_path / "auto" / "manifest.json").read_text())["meta"]["batch"] == piles.default_batch("native", "cpu", "per_pile")
    # a smaller n reads the first piles only, rewriting nothing
    s3 = gen_piles.main(_cli_args(out, 3, contact_sheet=0))
    assert s3["new_shards"] == 0 and s3["piles"] == 3
    # another job in the same folder is refused
    with pytest.raises(ValueError, match="another job"):
        gen_piles.main(_cli_args(out, 5, seed=1))
    with pytest.raises(ValueError, match="another job"):  # the same piles without the at-rest check
        gen_piles.main(_cli_args(out, 5, rest_seconds=0.0))


def test_gen_piles_cli_errors(tmp_path, monkeypatch):
    from experiments import gen_piles
    from experiments.config import ConfigError

    out = tmp_path / "o"
    with pytest.raises(ConfigError, match="unknown config key 'bogus'"):
        gen_piles.main(_cli_args(out, 1) + ["bogus=1"])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        gen_piles.main(_cli_args(out, 1, objects="ycb", classes="[]", objects_dir=str(tmp_path / "missing")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="is empty"):
        gen_piles.main(_cli_args(out, 1, objects="ycb", classes="[]", objects_dir=str(tmp_path / "empty")))
    with pytest.raises(ValueError, match="unknown object set"):
        gen_piles.main(_cli_args(out, 1, objects="lego", classes="[]"))
    with pytest.raises(ValueError, match="more than the 3 classes"):
        gen_piles.main(_cli_args(out, 1, objects_per_pile=4))
    with pytest.raises(ValueError, match="backend"):
        gen_piles.main(_cli_args(out, 1, backend="bullet"))
    with pytest.raises(ValueError, match="composition"):
        gen_piles.main(_cli_args(out, 1, composition="mixed"))
    monkeypatch.setitem(sys.modules, "jax", None)  # JAX not importable
    with pytest.raises(RuntimeError, match="the MJX backends need a working JAX"):
        gen_piles.main(_cli_args(out, 1, backend="mjx"))


def test_bench_piles_smoke(tmp_path):
    """The benchmark runs end to end (native backend; MJX timing is measured on the GPU) and writes JSON."""
    from experiments import bench_piles

    out = tmp_path / "bench.json"
    res = bench_piles.main(["backends=[mujoco]", "batches=[2]", "classes=[2,3,7]", "objects_per_pile=2", "nthread=2",
                            "rest_baseline=true", f"out={out}"])
    saved = json.loads(out.read_text())
    row, row0 = saved["rows"]  # with the at-rest check, then the same piles without it (rest_seconds=0)
    assert row["backend"] == "mujoco" and row["batch"] == 2 and (row["rest_seconds"], row0["rest_seconds"]) == (1.0, 0.0)
    assert row["piles_per_s"] > 0 and row["env_steps_per_s"] > 0
    assert row["stable_fraction"] == 1.0 and row["max_penetration"] < 5e-3 and row["max_speed"] < 1e-2
    # the promise recomputed with plain mj_step on both stable piles; the check costs its 250 steps per pile at least
    assert row["verified"] == 2 and row["stable_moved"] == 0 and row["moved_max_mm"] < 2 and row["turned_max_deg"] < 2
    assert row["rest_checks_mean"] >= 1 and row0["rest_checks_mean"] == 0
    (cost,) = saved["rest_cost"]
    assert cost["extra_steps_per_pile"] == pytest.approx(row["steps_mean"] - row0["steps_mean"]) and cost["extra_steps_per_pile"] >= 250
    assert res["rows"][0]["mean_height"] == pytest.approx(row["mean_height"])
    with pytest.raises(ValueError, match="unknown backend"):
        bench_piles.main(["backends=[bullet]", f"out={out}"])
    # native_piles: native settles a prefix of the batch; its rate is per pile, the row keeps the batch size
    res = bench_piles.main(["backends=[mujoco]", "batches=[3]", "native_piles=1", "classes=[2,3,7]", "objects_per_pile=2",
                            "nthread=2", f"out={out}"])
    (row,) = res["rows"]
    assert row["batch"] == 3 and row["piles"] == 1 and row["piles_per_s"] == pytest.approx(1 / row["wall_s"])
    # count_contacts: peak contacts of the 2-object piles (each object ends resting on a face: >= 3 contacts) and
    # rows (pyramidal cone, condim 3: 4 rows per contact, so the peak rows hold at least 4x the peak contacts)
    res = bench_piles.main(["backends=[mujoco]", "batches=[2]", "count_contacts=5", "classes=[2,3,7]", "objects_per_pile=2",
                            "nthread=2", f"out={out}"])
    (row,) = res["rows"]
    assert 6 <= row["peak_contacts_max"] <= 40 and row["peak_rows_max"] >= 4 * row["peak_contacts_max"]
    assert row["timing_valid"] is False


def test_gen_piles_per_batch_composition(tmp_path):
    from experiments import gen_piles

    out = tmp_path / "pb"
    s = gen_piles.main(_cli_args(out, 4, composition="per_batch", contact_sheet=2, render="false"))
    assert s["piles"] == 4
    for k in range(2):
        a = dict(np.load(out / f"piles_{k:05d}.npz"))
        sets = {tuple(sorted(r)) for r in a["class_ids"].tolist()}
        assert len(sets) == 1  # one class combination per shard
        prims = objects.load_object_set("primitives")
        three = objects.ObjectSet("three", tuple(prims.by_id(i) for i in (2, 3, 7)))
        assert sets == {tuple(piles.batch_composition(three, 2, 0, k).ids)}
        assert np.all(a["inside"]) and a["stable"].any()  # pile 2 still creeps when settle_steps run out


def test_resolve_backend(monkeypatch):
    """"auto" picks the measured faster backend for piles: native MuJoCo on a CPU-only JAX; explicit names are kept;
    batch and stream sizes follow the resolved implementation."""
    import jax

    from sim.backends.warp import out_of_memory

    impl, why, _ = backends.resolve("auto", gpu_faster=piles.GPU_FASTER)
    if jax.default_backend() == "cpu":
        assert impl is backends.Impl.NATIVE and "cpu" in why
    assert backends.resolve("mujoco", "jax", gpu_faster=piles.GPU_FASTER)[:2] == (backends.Impl.NATIVE, "requested")
    assert backends.resolve("mjx", "jax").impl is backends.Impl.JAX
    assert backends.resolve("mjx").impl is (backends.Impl.WARP if backends.warp_available() else backends.Impl.JAX)
    with pytest.raises(ValueError, match="backend='bullet' is not a simulation backend. Valid: auto"):
        backends.resolve("bullet")
    # Warp takes larger calls than MJX-JAX on a GPU; a per-pile job streams as a whole, one world-set per shard
    assert piles.default_batch("warp") > piles.default_batch("jax") > piles.default_batch("native")
    assert piles.default_batch("warp", "gpu", "per_pile") == piles.default_slots("warp")
    assert piles.default_batch("native", "cpu", "per_pile") == piles.default_batch("warp", "cpu")
    with pytest.raises(ValueError, match="composition='mixed' unknown"):
        piles.default_batch("warp", "gpu", "mixed")
    assert piles.default_slots("warp", "cpu") is None and piles.default_slots("jax") is None
    assert piles.default_slots("native") is None
    with pytest.raises(ValueError, match="expected a resolved one"):
        piles.default_slots("auto")
    with pytest.raises(ValueError, match="expected a resolved one"):
        piles.default_batch("mjx")
    from experiments import gen_piles

    with pytest.raises(ValueError, match="mjx_collision='gjk' unknown"):
        gen_piles.mjx_impl("gjk")
    # a Warp allocation failure becomes a MemoryError that names the fix; other errors pass through unchanged
    e = RuntimeError("UNKNOWN: FFI callback error: RuntimeError: Failed to allocate 75497472 bytes on device 'cuda:0'")
    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    m = out_of_memory(e, "4096 piles")
    assert isinstance(m, MemoryError) and "4096 piles" in str(m) and "XLA_PYTHON_CLIENT_PREALLOCATE=false" in str(m)
    assert "warp_contacts" in str(m)
    monkeypatch.setenv("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # already off: the message does not ask for it
    m = out_of_memory(e, "8192 piles")
    assert "XLA_PYTHON_CLIENT_PREALLOCATE" not in str(m) and "7168" in str(m)
    other = ValueError("bad shape")
    assert out_of_memory(other, "x") is other


def test_gen_piles_streams_whole_job_and_resumes(tmp_path, monkeypatch):
    """slots > 0 with per-pile composition streams the whole job through the worlds (refills cross shard boundaries):
    every shard equals batch mode's, each is written once its piles are done, and a crash after the first shard is
    written loses nothing: the rerun does the remaining shards only, with the same piles."""
    from experiments import gen_piles
    from sim import io as sio

    ref = tmp_path / "batch"
    gen_piles.main(_cli_args(ref, 5, slots=-1, contact_sheet=0))
    keys = [f"piles_{k:05d}.npz" for k in range(3)]
    want = [dict(np.load(ref / k)) for k in keys]
    real_save, calls = sio.atomic_save_npz, []

    def crash_on_second_shard(path, **arrays):
        calls.append(pathlib.Path(path).name)
        if len(calls) == 2:
            raise OSError("disk full (injected)")
        real_save(path, **arrays)

    out = tmp_path / "streamed"
    monkeypatch.setattr(gen_piles, "STREAM_MAX_PILES", 4)  # groups of 2 shards: the job is two streams
    monkeypatch.setattr(sio, "atomic_save_npz", crash_on_second_shard)
    with pytest.raises(OSError, match="injected"):
        gen_piles.main(_cli_args(out, 5, slots=2, contact_sheet=0))
    monkeypatch.setattr(sio, "atomic_save_npz", real_save)
    assert calls[0] == keys[0] and sorted(json.loads((out / "manifest.json").read_text())["items"]) == keys[:1]
    s = gen_piles.main(_cli_args(out, 5, slots=2, contact_sheet=0))
    assert s["new_shards"] == 2 and s["piles"] == 5
    for k, w in zip(keys, want):
        got = dict(np.load(out / k))
        for f in w:
            np.testing.assert_array_equal(got[f], w[f], err_msg=f"{k} {f}")


def test_pile_workers_equal_in_process(prims):
    """PileWorkers (spawned processes) give exactly PileGenerator.visibility and sample_pile_specs, for the whole set
    and for a subset generator (per-batch compositions), in order; bad input is refused with its reason."""
    p = piles.PileParams(objects_per_pile=3, bin=scene.BinSpec(half_size=(0.15, 0.15), height=0.3), drop_steps=300,
                         settle_steps=300, max_retries=0, render_size=32)
    gen = piles.PileGenerator(prims, p)
    sub = piles.PileGenerator(piles.batch_composition(prims, 3, 0, 1), p)
    out, sims = {}, {}
    for name, g in (("full", gen), ("sub", sub)):
        spec = piles.sample_pile_specs(g.object_set, 5, seed=2, params=p)
        spec_f, qpos, diag = g.simulate(spec, backend="mujoco", nthread=2)
        out[name] = (g, qpos, spec_f.class_ids, g.visibility(qpos, spec_f.class_ids))
        sims[name] = (spec_f, qpos, diag, g.measure(spec_f, qpos, diag))
    with piles.PileWorkers(prims, p, workers=2, chunk=2) as pool:
        jobs = {k: pool.visibility(g, q, c) for k, (g, q, c, _) in out.items()}  # both in flight at once
        for k, (spec_f, qpos, diag, want) in sims.items():  # the whole measurement (penetration, visibility, ...)
            got = pool.measure(out[k][0], spec_f, qpos, diag).get()
            for f, v in want.arrays().items():
                np.testing.assert_array_equal(getattr(got, f), v, err_msg=f"{k} {f}")
        with pytest.raises(ValueError, match="diag must map"):
            pool.measure(gen, *sims["full"][:2], {"steps": sims["full"][2]["steps"]})
        for g in (gen, sub):  # 11 piles from pile 3 on, in 8 chunks over the two workers
            got, want = pool.sample_specs(g, 11, seed=4, start=3), piles.sample_pile_specs(g.object_set, 11, 4, p, start=3)
            for f in ("index", "class_ids", "quat", "pos", "layer_z"):
                np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)
        for k, (_, _, _, want) in out.items():
            got = jobs[k].get()
            assert got.shape == want.shape == (5, 3) and got.dtype == np.float32
            np.testing.assert_array_equal(got, want, err_msg=k)
            assert want.max() > 0.5
        g, q, c, _ = out["full"]
        with pytest.raises(ValueError, match=r"qpos must be \(B, %d\)" % g.physics.nq):
            pool.visibility(g, q[:, :-1], c)
        other = piles.PileGenerator(objects.ObjectSet("other", (dataclasses.replace(prims.classes[0], class_id=99),)),
                                    dataclasses.replace(p, objects_per_pile=1))
        with pytest.raises(ValueError, match=r"generator classes \[99\] are not in"):
            pool.visibility(other, np.zeros((1, other.physics.nq)), np.full((1, 1), 99))
        bigger = piles.PileGenerator(prims, dataclasses.replace(p, render_size=64))
        with pytest.raises(ValueError, match="PileParams differ"):
            pool.visibility(bigger, q, c)
    with pytest.raises(RuntimeError, match="PileWorkers is closed"):
        pool.visibility(g, q, c)
    with pytest.raises(ValueError, match="workers and chunk must be >= 1"):
        piles.PileWorkers(prims, p, workers=0)


def test_steady_piles_per_s_reads_the_full_pipeline_window():
    """Analytic stream of 2 worlds, 10 piles: nothing finishes in the first 2 s (fresh worlds), then one pile per
    second, each refilled by the next; the last pile starts at t = 9 and the worlds empty out after it. The window
    from 2 finished piles (t = 3) to the final start (t = 9) holds 6 piles in 6 s: 1 pile/s. A lockstep stream (all
    piles take 4 chunks: 4 worlds finish and refill together) gives its 4 piles per 4 chunks."""
    t = np.arange(12.0)
    fin = np.array([0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10])
    started = np.minimum(2 + fin, 10)
    tl = np.stack([t, fin, started], 1)
    assert piles.steady_piles_per_s(tl, 2) == pytest.approx(1.0)
    assert piles.steady_piles_per_s(tl[:, [0, 1, 1]] * [1, 1, 0], 2) is None  # never started more: no window
    assert piles.steady_piles_per_s(tl, 20) is None  # the stream never filled: too short
    c = np.arange(1.0, 13.0)  # lockstep: 12 piles through 4 worlds, records after each chunk's refills
    fin_l = 4 * (c // 4)
    lock = np.stack([c, fin_l, np.minimum(4 + fin_l, 12)], 1)
    assert piles.steady_piles_per_s(lock, 4) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        piles.steady_piles_per_s(tl[::-1], 2)
    with pytest.raises(ValueError, match=r"must be \(K >= 2, 3\)"):
        piles.steady_piles_per_s(tl[:, :2], 2)


def test_streamed_piles_equal_batch(prims):
    """Streaming piles through fewer worlds (``slots``) gives every pile exactly the batch-mode result: same
    steps, retries, replaced objects and final poses (native MuJoCo is deterministic per pile), including piles
    that spill out of a small bin and are re-dropped."""
    p = piles.PileParams(objects_per_pile=7, bin=scene.BinSpec(half_size=(0.15, 0.15), height=0.3), max_retries=2,
                         drop_steps=600, settle_steps=600, render_size=32)
    gen = piles.PileGenerator(prims, p)
    spec = piles.sample_pile_specs(prims, 7, seed=5, params=p)
    batch = gen.run(spec, backend="mujoco", render=False, nthread=2)
    assert batch.retries.sum() > 0  # the retry path is exercised
    stream = gen.run(spec, backend="mujoco", render=False, nthread=2, slots=3)
    st = gen.stats
    assert st["slots"] == 3 and st["advance_s"] > 0 and st["host_s"] >= 0
    assert st["advance_s"] + st["host_s"] == pytest.approx(st["sim_s"])
    tl = st["timeline"]  # (chunks, 3): seconds, finished, started; ends with every pile finished and started
    assert tl.shape[1] == 3 and np.all(np.diff(tl, axis=0) >= 0) and tuple(tl[-1, 1:]) == (7, 7) and tl[0, 2] >= 3
    assert tl[-1, 0] == pytest.approx(st["sim_s"])
    for f in ("steps", "retries", "replaced", "class_ids", "quat", "pos", "stable", "inside", "max_speed", "rest_checks",
              "rest_translation", "rest_rotation"):
        np.testing.assert_array_equal(getattr(stream, f), getattr(batch, f), err_msg=f)
    with pytest.raises(ValueError, match="slots must be >= 1"):
        gen.simulate(spec, backend="mujoco", slots=0)
