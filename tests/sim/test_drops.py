"""Batched reorientation drops (sim/drops/): analytic resting heights, MJX vs native, mixed-class batches."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim import drops, objects

# one mixed scene for the whole module: cracker box (1 hull), master chef can (1 hull, 32 verts),
# banana (6 hulls, one 41-vertex union hull by default).
IDS = (2, 1, 10)
CFG = drops.DropConfig(max_time=1.5, chunk_steps=20)


@pytest.fixture(scope="module")
def oset():
    return objects.load_object_set("primitives")


@pytest.fixture(scope="module")
def scene(oset):
    return drops.make_drop_scene([oset.by_id(i) for i in IDS], CFG)


def _rx(deg):
    return Rotation.from_euler("x", deg, degrees=True).as_quat(scalar_first=True)


def _batch(scene):
    """6 drops: 3 analytic (box flat, box on its side, can upright) and 3 random orientations."""
    cid = np.array([2, 2, 1, 10, 2, 1])
    q = np.stack([_rx(0), _rx(90), _rx(0)] + list(Rotation.random(3, random_state=7).as_quat(scalar_first=True)))
    low = drops.min_vertex_height(scene, scene.class_index(cid), q, np.zeros((6, 3)))
    pos = np.c_[np.array([[0.0, 0.0], [0.3, 0.1], [-0.2, 0.4], [0, 0], [1, 1], [-1, 0]]), 0.02 - low]
    return cid, q, pos


@pytest.fixture(scope="module")
def batch(scene):
    return _batch(scene)


@pytest.fixture(scope="module")
def res_mjx(scene, batch):
    return drops.drop(scene, *batch, backend="mjx")


@pytest.fixture(scope="module")
def res_native(scene, batch):
    return drops.drop(scene, *batch, backend="mujoco", nthread=2)


def _expected_flat_z(oset):
    # primitives are centred on their bbox centre: resting height = half the vertical extent
    box, can = oset.by_id(2).extents, oset.by_id(1).extents
    return np.array([box[2] / 2, box[1] / 2, can[2] / 2])


@pytest.mark.parametrize("backend", ["mjx", "mujoco"])
def test_analytic_resting_poses(backend, res_mjx, res_native, batch, oset, scene):
    r = res_mjx if backend == "mjx" else res_native
    cid, q0, pos0 = batch
    assert r.finite.all() and r.settled.all(), (r.settled, r.lin_speed, r.ang_speed)
    assert np.all(r.lin_speed < CFG.lin_tol) and np.all(r.ang_speed < CFG.ang_tol)
    # flat releases: stays flat at the analytic height, does not slide
    np.testing.assert_allclose(r.pos[:3, 2], _expected_flat_z(oset), atol=1.5e-3)
    np.testing.assert_allclose(r.pos[:3, :2], pos0[:3, :2], atol=2e-3)
    ang = (Rotation.from_quat(r.quat[:3], scalar_first=True).inv() * Rotation.from_quat(q0[:3], scalar_first=True)).magnitude()
    assert np.all(np.degrees(ang) < 1.0), np.degrees(ang)
    # every drop ends touching the table: lowest vertex within [-2 mm, +1 mm] of z=0
    low = drops.min_vertex_height(scene, scene.class_index(r.class_id), r.quat, r.pos)
    assert np.all(low > -2e-3) and np.all(low < 1e-3), low
    assert np.all(r.penetration < 2e-3) and np.all(r.penetration >= 0)
    # released 2 cm above: free fall takes 64 ms, so nothing settles in the first chunk (0.1 s)
    assert np.all(r.settle_time > CFG.chunk_steps * CFG.timestep)
    assert float(r.sim_time) <= CFG.max_time + 1e-6
    np.testing.assert_array_equal(r.class_id, cid)


def test_mjx_matches_native_on_analytic_drops(res_mjx, res_native):
    np.testing.assert_allclose(res_mjx.pos[:3], res_native.pos[:3], atol=1.5e-3)
    ang = (Rotation.from_quat(res_mjx.quat[:3], scalar_first=True).inv()
           * Rotation.from_quat(res_native.quat[:3], scalar_first=True)).magnitude()
    assert np.all(np.degrees(ang) < 1.0)
    # settle times agree to within two chunks
    assert np.all(np.abs(res_mjx.settle_time[:3] - res_native.settle_time[:3]) <= 2 * CFG.chunk_steps * CFG.timestep + 1e-6)


def test_mixed_batch_rows_are_independent_and_no_recompile(scene, batch, res_mjx):
    """Permuting the batch permutes the results (the per-env class gather is right), same compiled fn."""
    cid, q, pos = batch
    perm = np.array([5, 3, 1, 0, 4, 2])
    r2 = drops.drop(scene, cid[perm], q[perm], pos[perm], backend="mjx")
    np.testing.assert_allclose(r2.pos, res_mjx.pos[perm], atol=2e-4)
    np.testing.assert_allclose(np.abs(np.sum(r2.quat * res_mjx.quat[perm], axis=1)), 1.0, atol=1e-4)
    np.testing.assert_array_equal(r2.class_id, cid[perm])
    # a smaller batch padded to the compiled size: same rows, still one compiled program
    r3 = drops.drop(scene, cid[:4], q[:4], pos[:4], backend="mjx", pad_to=6)
    assert len(r3) == 4
    np.testing.assert_allclose(r3.pos, res_mjx.pos[:4], atol=2e-4)
    assert scene._mjx_fn._cache_size() == 1
    with pytest.raises(ValueError, match="pad_to"):
        drops.drop(scene, cid, q, pos, backend="mjx", pad_to=3)


def test_union_hull_is_exact_on_a_plane(oset):
    """The default collision geometry (one hull of all part vertices) has the same lowest point as the
    parts for any orientation, so plane contacts are unchanged; one geom per class."""
    cfg = drops.DropConfig()
    for cid in (10, 14, 5):  # banana (6 parts), mug (5), mustard bottle (3)
        cls = oset.by_id(cid)
        (u,) = drops.collision_hulls(cls, cfg)
        allv = np.concatenate(cls.hulls)
        R = Rotation.random(200, random_state=cid).as_matrix()
        np.testing.assert_allclose((R[:, 2] @ u.T).min(1), (R[:, 2] @ allv.T).min(1), atol=1e-12)
        assert len(u) < len(allv)
    capped = drops.collision_hulls(oset.by_id(10), drops.DropConfig(union_max_vertices=16))[0]
    assert len(capped) <= 16


def test_min_vertex_height_matches_brute_force(scene, oset):
    rng = np.random.default_rng(3)
    cid = rng.choice(IDS, 50)
    rot = Rotation.random(50, random_state=4)
    pos = rng.uniform(-1, 1, (50, 3))
    got = drops.min_vertex_height(scene, scene.class_index(cid), rot.as_quat(scalar_first=True), pos)
    want = [(rot[i].apply(np.concatenate(oset.by_id(int(c)).hulls))[:, 2] + pos[i, 2]).min() for i, c in enumerate(cid)]
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_padding_hulls_are_inert(oset):
    """collision="hulls": box and can get 5 padding slots with margin -1e3 m; real slots keep margin 0."""
    sc = drops.make_drop_scene([oset.by_id(i) for i in IDS], drops.DropConfig(collision="hulls"))
    assert sc.n_hulls == (1, 1, 6)
    j = sc.mjx_batched_paths.index(".geom_margin")
    margin = np.asarray(sc.mjx_tables[j])  # (C, ngeom): geom 0 is the table
    np.testing.assert_array_equal(margin[2], 0.0)
    np.testing.assert_array_equal(margin[0, :2], 0.0)
    assert np.all(margin[0, 2:] < -100) and np.all(margin[1, 2:] < -100)
    assert sc.mjx_template.ngeom == 7
    jm = sc.mjx_batched_paths.index(".body_mass")
    np.testing.assert_allclose(np.asarray(sc.mjx_tables[jm])[:, 1], [oset.by_id(i).mass for i in IDS], rtol=1e-6)


def test_default_scene_has_one_geom_per_class(scene, oset):
    assert scene.n_hulls == (1, 1, 1) and scene.mjx_template.ngeom == 2
    jm = scene.mjx_batched_paths.index(".body_mass")
    np.testing.assert_allclose(np.asarray(scene.mjx_tables[jm])[:, 1], [oset.by_id(i).mass for i in IDS], rtol=1e-6)


def test_native_semantics(oset):
    """Short max_time -> not settled (NaN settle time); thread count does not change results."""
    cfg = drops.DropConfig(max_time=0.1, chunk_steps=10)
    sc = drops.make_drop_scene([oset.by_id(2)], cfg, mjx_backend=False)
    cid = np.array([2, 2, 2])
    q = np.stack([_rx(0), _rx(30), _rx(60)])
    low = drops.min_vertex_height(sc, sc.class_index(cid), q, np.zeros((3, 3)))
    pos = np.c_[np.zeros((3, 2)), 0.5 - low]  # 0.5 m fall takes 0.32 s > max_time
    r = drops.drop(sc, cid, q, pos, backend="mujoco", nthread=1)
    assert not r.settled.any() and np.isnan(r.settle_time).all()
    # free fall for 0.1 s: z drops by g t^2 / 2 (semi-implicit Euler: g dt^2 n(n+1)/2)
    n, dt = 20, cfg.timestep
    np.testing.assert_allclose(pos[:, 2] - r.pos[:, 2], 9.81 * dt * dt * n * (n + 1) / 2, rtol=1e-6)
    r2 = drops.drop(sc, cid, q, pos, backend="mujoco", nthread=2)
    np.testing.assert_array_equal(r.pos, r2.pos)


@pytest.mark.parametrize("settle_test", ["displacement", "speed"])
def test_stop_fraction(oset, settle_test):
    """stop_fraction=0.75: the batch ends once 3 of 4 drops settled; the one released 1 m up comes back
    unsettled (NaN settle time), the others keep their settled (frozen) poses."""
    cfg = drops.DropConfig(max_time=2.0, chunk_steps=10, stop_fraction=0.75, settle_test=settle_test)
    sc = drops.make_drop_scene([oset.by_id(2)], cfg, mjx_backend=False)
    cid = np.array([2, 2, 2, 2])
    q = np.stack([_rx(0)] * 4)
    low = drops.min_vertex_height(sc, sc.class_index(cid), q, np.zeros((4, 3)))
    pos = np.c_[np.zeros((4, 2)), np.array([0.01, 0.01, 0.01, 1.0]) - low]
    r = drops.drop(sc, cid, q, pos, backend="mujoco", nthread=1)
    np.testing.assert_array_equal(r.settled, [True, True, True, False])
    assert np.isnan(r.settle_time[3]) and np.all(r.settle_time[:3] < 0.5)
    assert float(r.sim_time) < 0.5  # a 1 m fall alone takes 0.45 s, plus settling
    np.testing.assert_allclose(r.pos[:3, 2], oset.by_id(2).extents[2] / 2, atol=1.5e-3)
    full = drops.drop(drops.make_drop_scene([oset.by_id(2)], dataclasses.replace(cfg, stop_fraction=1.0), mjx_backend=False),
                      cid, q, pos, backend="mujoco", nthread=1)
    assert full.settled.all()
    np.testing.assert_array_equal(full.pos[:3], r.pos[:3])  # frozen at settle: independent of when the batch ends


def test_stream_matches_batched(scene, batch, res_mjx):
    """Streaming 6 drops through 2 refilled environments gives each drop the same result as the batched call
    (per-drop settle test and freezing), and never simulates more than the batched call would."""
    r = drops.drop(scene, *batch, backend="mjx", slots=2)
    full = drops.drop_mjx_stream(scene, *batch, slots=2, carry="full")  # whole Data carried: same results
    # float32 MJX in another batch layout: the same drop up to rounding (0.1 mm; rates over a 0.1 s chunk: 2 mm/s)
    tol = {"pos": 1e-4, "quat": 1e-4, "penetration": 1e-4, "settle_time": 1e-6, "lin_speed": 2e-3, "ang_speed": 2e-2}
    for f, atol in tol.items():
        np.testing.assert_allclose(getattr(r, f), getattr(res_mjx, f), atol=atol, err_msg=f)
        np.testing.assert_allclose(getattr(full, f), getattr(res_mjx, f), atol=atol, err_msg=f)
    np.testing.assert_array_equal(r.settled, res_mjx.settled)
    assert float(r.sim_time) <= 3 * float(res_mjx.sim_time) + 1e-6  # 3 waves of 2 slots at most
    with pytest.raises(ValueError, match="slots"):
        drops.drop_mjx_stream(scene, *batch, slots=0)


def test_sample_release_poses(scene):
    import jax

    cid = np.array([2, 1, 10] * 20)
    q, pos = drops.sample_release_poses(jax.random.key(0), scene, cid, clearance=(0.01, 0.03), xy_half_range=0.2)
    assert q.shape == (60, 4) and pos.shape == (60, 3)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    gap = drops.min_vertex_height(scene, scene.class_index(cid), q, pos)
    assert np.all(gap >= 0.01 - 1e-7) and np.all(gap <= 0.03 + 1e-7)
    assert np.all(np.abs(pos[:, :2]) <= 0.2)
    assert np.std(gap) > 1e-3  # not a constant


def test_bad_inputs_raise(scene, batch):
    cid, q, pos = batch
    with pytest.raises(ValueError, match="unknown class ids"):
        drops.drop(scene, np.array([2, 2, 2, 2, 2, 99]), q, pos)
    with pytest.raises(ValueError, match=r"quat must have shape \(B, 4\)"):
        drops.drop(scene, cid, q[:, :3], pos)
    with pytest.raises(ValueError, match=r"pos must have shape"):
        drops.drop(scene, cid, q, pos[:5])
    bad = pos.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        drops.drop(scene, cid, q, bad)
    with pytest.raises(ValueError, match="unit"):
        drops.drop(scene, cid, q * 2, pos)
    low = pos.copy()
    low[0, 2] = 0.0
    with pytest.raises(ValueError, match="penetrates the table"):
        drops.drop(scene, cid, q, low)
    with pytest.raises(ValueError, match="empty batch"):
        drops.drop(scene, np.zeros(0, int), np.zeros((0, 4)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="backend"):
        drops.drop(scene, cid, q, pos, backend="bullet")
    with pytest.raises(ValueError, match="iterations"):
        drops.DropConfig(iterations=0)
    with pytest.raises(ValueError, match="unknown flags"):
        drops.DropConfig(disable=("gravity_typo",))
    with pytest.raises(ValueError, match="unknown DropConfig keys"):
        drops.DropConfig.from_mapping({"timestep": 0.01, "nope": 1})


def test_bench_quality_check(res_native, batch):
    """experiments/bench_drops.quality: a result equal to the reference passes; one sunk 5 mm fails."""
    from experiments.bench_drops import quality

    q = quality(res_native, res_native, batch[2][:, :2])
    assert q["pass"] and q["height_w1_mm"] == 0.0 and q["same_face"] == 1.0
    sunk = dataclasses.replace(res_native, pos=res_native.pos - [0, 0, 0.005], penetration=res_native.penetration + 0.005)
    q2 = quality(sunk, res_native, batch[2][:, :2])
    assert not q2["pass"] and q2["pen_p99_mm"] > 4.9 and abs(q2["height_w1_mm"] - 5.0) < 1e-6
    nan = dataclasses.replace(res_native, finite=np.array([False] + [True] * 5))
    assert not quality(nan, res_native, batch[2][:, :2])["pass"]


def test_chunk_motion_analytic():
    """Net motion rates: translation d over T -> d/T; rotation by theta (either quaternion sign) -> theta/T."""
    theta = np.array([0.0, 1e-3, 0.3, 2.5])
    q0 = np.tile([1.0, 0, 0, 0], (4, 1))
    q1 = Rotation.from_rotvec(theta[:, None] * np.array([[0.0, 0.6, 0.8]])).as_quat(scalar_first=True)
    q1[2] *= -1  # same rotation, other sign
    p0 = np.zeros((4, 3))
    p1 = np.array([[0.0, 0, 0], [3e-3, 4e-3, 0], [0, 0, -1e-2], [1, 0, 0]])
    lin, ang = drops.chunk_motion(np.c_[p0, q0], np.c_[p1, q1], 0.1)
    np.testing.assert_allclose(lin, [0.0, 0.05, 0.1, 10.0], rtol=1e-12)
    np.testing.assert_allclose(ang, theta / 0.1, rtol=1e-9, atol=1e-12)
    import jax.numpy as jnp

    lin32, ang32 = drops.chunk_motion(jnp.asarray(np.c_[p0, q0], jnp.float32), jnp.asarray(np.c_[p1, q1], jnp.float32), 0.1, jnp)
    np.testing.assert_allclose(np.asarray(ang32), theta / 0.1, rtol=1e-3, atol=1e-4)  # float32: small angles stay accurate


def test_warp_matches_native(oset):
    """impl="warp" (MuJoCo Warp, one batch per class): interleaved classes come back in request order and agree
    with native drops (box flat, on its side, upside down, tilted 10 deg, released 1 cm up); class groups of 3
    and 5 are padded to buckets 4 and 8 (padding stripped); a repeated call reuses the cached programs."""
    pytest.importorskip("warp")
    cfg = drops.DropConfig(max_time=0.5, chunk_steps=20, impl="warp")
    sc = drops.make_drop_scene([oset.by_id(2), oset.by_id(7)], cfg)  # cracker box, pudding box
    assert sc.mjx_template is None and len(sc.warp_models) == 2
    cid = np.array([2, 7, 7, 2, 2, 7, 7, 7])
    q = np.stack([_rx(a) for a in (0, 0, 90, 90, 180, 180, 10, -10)])
    low = drops.min_vertex_height(sc, sc.class_index(cid), q, np.zeros((8, 3)))
    pos = np.c_[np.arange(8) * 0.3, np.zeros(8), 0.01 - low]
    r = drops.drop(sc, cid, q, pos, backend="mjx")
    rn = drops.drop_native(sc, cid, q, pos, nthread=2)
    np.testing.assert_array_equal(r.class_id, cid)
    assert r.finite.all() and r.settled.all()
    np.testing.assert_array_equal(r.settled, rn.settled)
    np.testing.assert_allclose(r.pos, rn.pos, atol=3e-3)
    ang = (Rotation.from_quat(r.quat, scalar_first=True).inv() * Rotation.from_quat(rn.quat, scalar_first=True)).magnitude()
    assert np.all(np.degrees(ang) < 2.0), np.degrees(ang)
    assert np.all(r.penetration < 2e-3)
    assert sorted(sc._warp_fns) == [(0, 4), (1, 8)]
    r2 = drops.drop(sc, cid, q, pos, backend="mjx")
    np.testing.assert_array_equal(r2.pos, r.pos)
    assert len(sc._warp_fns) == 2 and all(fn._cache_size() == 1 for fn, _ in sc._warp_fns.values())
    with pytest.raises(NotImplementedError, match="warp"):
        drops.drop(sc, cid, q, pos, backend="mjx", slots=4)
    with pytest.raises(ValueError, match="warp_contacts"):
        drops.DropConfig(impl="warp", warp_contacts=0)
    # a box resting flat touches the table at 4 points: a 1-contact buffer overflows, and that raises
    tiny = drops.make_drop_scene([oset.by_id(2)], dataclasses.replace(cfg, warp_contacts=1, max_time=0.1))
    with pytest.raises(RuntimeError, match=r"overflowed its contacts \(naconmax\).* in 1 of 1 drops.*warp_contacts \(now 1"):
        drops.drop(tiny, cid[:1], q[:1], pos[:1], backend="mjx")
    from sim.drops.warp_loops import _warp_bucket

    assert [_warp_bucket(n) for n in (1, 3, 5, 16, 17, 100, 4369)] == [1, 4, 8, 16, 18, 104, 4608]


def test_auto_backend(scene, batch, res_native):
    """backend="auto" (the default) runs the measured faster backend: native MuJoCo on a CPU-only JAX."""
    import jax

    if jax.default_backend() != "cpu":
        pytest.skip("checks the CPU choice")
    from sim import backends

    assert drops.backend_for(scene).impl is backends.Impl.NATIVE
    assert drops.backend_for(scene, "mjx").impl is backends.Impl.JAX
    r = drops.drop(scene, *batch, nthread=2, slots=4)  # auto -> native; slots is MJX's and ignored there
    np.testing.assert_array_equal(r.pos, res_native.pos)
    np.testing.assert_array_equal(r.settled, res_native.settled)
    with pytest.raises(ValueError, match="backend='gpu' is not a simulation backend"):
        drops.backend_for(scene, "gpu")
