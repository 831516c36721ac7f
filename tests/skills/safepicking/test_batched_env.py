"""Batched SafePicking environment (MuJoCo Warp on the CPU) against the native reference: the same piles, grasps and
actions give the same IK outcomes and matching rewards / metrics; jit and no-jit agree; invalid IK; no NaNs;
determinism; the batched actors play the native actors' episodes. Tiny: 2 piles of 3 primitives, batch 2."""


import jax
import numpy as np
import pytest

from sim import backends
from skills.safepicking import actions as act
from skills.safepicking import batched_actors as ba
from skills.safepicking import batched_env as be
from skills.safepicking import env as E
from skills.safepicking import train as tr

pytestmark = pytest.mark.skipif(not backends.warp_available(), reason="needs warp-lang (MuJoCo Warp)")

N_OBJ = 3
CFG = E.EnvConfig(max_steps=2)
# Agreement tolerance (MuJoCo Warp float32 vs MuJoCo C float64: different convex collision and contact selection,
# and contact dynamics amplify any difference). |batched - native| <= ATOL + RTOL |native| for the rewards and the
# translation (m), SPEED_ATOL + SPEED_RTOL |native| for the summed peak speed (m/s; one physics step's |dp| / dt,
# the most sensitive number: an object that tips over lands a little earlier or later). Measured here: rewards
# within 0.3 mm, translation within 2 mm, peak speed within 8 % (0.05 m/s).
ATOL, RTOL = 0.005, 0.05
SPEED_ATOL, SPEED_RTOL = 0.1, 0.15
UP = int(act.motion_index(np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])))


@pytest.fixture(scope="module")
def piles(tiny_piles):
    return tiny_piles(8, N_OBJ)  # two of them reset


@pytest.fixture(scope="module")
def native(oset):
    e = E.PickingEnv(oset, cfg=CFG)
    yield e
    e.close()


@pytest.fixture(scope="module")
def starts(native, piles):
    """[(pile id, key, native start state)] of the first two piles that reset."""
    out = []
    for i, p in piles.items():
        try:
            out.append((i, jax.random.PRNGKey(i), native.reset(p, jax.random.PRNGKey(i))[0]))
        except E.ResetError:
            continue
        if len(out) == 2:
            return out
    pytest.fail("fewer than two piles of the tiny set reset")


@pytest.fixture(scope="module")
def benv(oset, native, piles, starts):
    return be.BatchedPickingEnv(oset, batch=2, copies=be.slot_copies(oset, [piles[i] for i, _, _ in starts]), cfg=CFG,
                                native=native)


@pytest.fixture(scope="module")
def start(benv, starts):
    return benv.load([s for _, _, s in starts])


def scripted(key, obs, valid, last, eps):
    """A 5 cm pull out of the pile, then another with terminate (lift and home)."""
    return UP, int(last)


@pytest.fixture(scope="module")
def episodes(benv, native, piles, starts):
    """Episodes 0 and 1 of the native and the batched actors (same piles, targets, grasps, actions)."""
    ids = sorted({i for i, _, _ in starts})
    nat = tr.NativeActors([native], piles, ids, noise=False, seed=2, max_steps=CFG.max_steps)  # seed 2: both piles
    out_n = [nat.run_episodes(scripted, [e], 0.0) for e in (0, 1)]
    bat = ba.BatchedActors(benv, piles, ids, noise=False, seed=2, max_steps=CFG.max_steps)
    out_b = bat.run_episodes(scripted, [0, 1], 0.0)
    return ([x for o in out_n for x in o[0]], [x for o in out_n for x in o[1]], sum(o[2] for o in out_n)), out_b


def _close(b, n):
    return abs(b - n) <= ATOL + RTOL * abs(n)


def test_agreement_with_native(episodes):
    (ep_n, info_n, skip_n), (ep_b, info_b, skip_b) = episodes
    assert skip_b == skip_n and len(ep_b) == len(ep_n) == 2
    for eb, en, ib, inn in zip(ep_b, ep_n, info_b, info_n):
        assert ib["pile"] == inn["pile"] and ib["episode"] == inn["episode"]
        # same start: the observation at reset is the native one, bit for bit
        for x, y in zip(jax.tree_util.tree_leaves(eb[0].obs), jax.tree_util.tree_leaves(en[0].obs)):
            np.testing.assert_array_equal(x, y)
        # IK outcomes identical (an IK failure is reward -1 and done), hence equal lengths and done flags
        assert [(t.reward == -1.0, bool(t.done)) for t in eb] == [(t.reward == -1.0, bool(t.done)) for t in en]
        for tb, tn in zip(eb, en):
            assert _close(float(tb.reward), float(tn.reward)), (tb.reward, tn.reward)
            if not tn.done:  # float32 IK at the edge of its tolerance may flip a few of the 486
                assert np.mean(tb.next_valid == tn.next_valid) >= 0.98
        assert _close(ib["translation"], inn["translation"]), (ib["translation"], inn["translation"])
        assert abs(ib["max_speed"] - inn["max_speed"]) <= SPEED_ATOL + SPEED_RTOL * inn["max_speed"]
        assert ib["return"] == pytest.approx(sum(float(t.reward) for t in eb), abs=1e-5)


def test_no_nans_over_the_episode(episodes):
    (_, _, _), (ep_b, info_b, _) = episodes
    for ep in ep_b:
        for t in ep:
            for leaf in jax.tree_util.tree_leaves((t.obs, t.next_obs, t.reward)):
                assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
        assert bool(ep[-1].done)
    assert all(np.isfinite(i["translation"]) and np.isfinite(i["max_speed"]) for i in info_b)


def test_jit_and_no_jit_step_agree(benv, start):
    a = benv.step(start, [UP, UP], [0, 0], jit=True)
    b = benv.step(start, [UP, UP], [0, 0], jit=False)
    # the robot and the IK are not chaotic: tight; objects in contact amplify XLA's float32 reorderings: 1 mm
    np.testing.assert_array_equal(a[3]["ik_success"], b[3]["ik_success"])
    np.testing.assert_array_equal(a[2], b[2])
    assert np.all(np.abs(np.asarray(a[3]["physics_steps"]) - np.asarray(b[3]["physics_steps"])) <= 1)
    arm = np.asarray(benv.robot.qpos_adr)
    np.testing.assert_allclose(np.asarray(a[0].data.qpos)[:, arm], np.asarray(b[0].data.qpos)[:, arm], atol=1e-4)
    np.testing.assert_allclose(np.asarray(a[0].obs.ee_poses), np.asarray(b[0].obs.ee_poses), atol=1e-4)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), atol=1e-3)
    np.testing.assert_allclose(np.asarray(a[0].obs.object_poses), np.asarray(b[0].obs.object_poses), atol=3e-3)
    # reward = -(path of the non-target objects in the step), the metric = the accumulated path (recomputed)
    for s1, r, info in (a[0], a[1], a[3]), (b[0], b[1], b[3]):
        keep = np.asarray(start.present) & (np.arange(8)[None] != np.asarray(start.target)[:, None])
        dpath = np.asarray(s1.path) - np.asarray(start.path)
        np.testing.assert_allclose(np.asarray(info["path_length"]), dpath, atol=1e-6)
        np.testing.assert_allclose(np.asarray(r), -(dpath * keep).sum(-1), atol=1e-6)
        np.testing.assert_allclose(np.asarray(info["translation"]), (np.asarray(s1.path) * keep).sum(-1), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(s1.step), np.asarray(start.step) + 1)


def test_invalid_ik_gives_minus_one_and_done(benv, start):
    out_of_reach = np.array([[0.0, 0.0, 2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.05, 0.0, 0.0, 0.0]], np.float32)
    s, r, done, info = benv.step_motion(start, out_of_reach, [0, 0])
    assert not bool(info["ik_success"][0]) and float(r[0]) == -1.0 and bool(done[0])
    assert int(info["physics_steps"][0]) == 0
    np.testing.assert_array_equal(np.asarray(s.data.qpos)[0], np.asarray(start.data.qpos)[0])
    assert bool(info["ik_success"][1]) and not bool(done[1]) and float(r[1]) > -0.5
    # a done row is frozen: stepping again changes nothing there and gives reward 0 (row 1: IK fails, no physics)
    s2, r2, done2, _ = benv.step_motion(s, out_of_reach[[0, 0]], [0, 0])
    assert float(r2[0]) == 0.0 and bool(done2[0]) and int(s2.step[0]) == 1
    np.testing.assert_array_equal(np.asarray(s2.data.qpos)[0], np.asarray(start.data.qpos)[0])
    assert float(r2[1]) == -1.0 and bool(done2[1]) and int(s2.step[1]) == 2
    with pytest.raises(ValueError, match="motion_index"):
        benv.step(start, [act.N_MOTIONS, 0], [0, 0])


def test_same_seed_same_episode(benv, native, piles, starts, start):
    i, key, s = starts[0]
    again = native.reset(piles[i], key)[0]
    np.testing.assert_array_equal(again.physics, s.physics)
    reloaded = benv.load([again, starts[1][2]])
    a = benv.step(reloaded, [UP, UP], [0, 0])
    b = benv.step(start, [UP, UP], [0, 0])
    for x, y in zip(jax.tree_util.tree_leaves((a[0].data.qpos, a[0].obs, a[1])),
                    jax.tree_util.tree_leaves((b[0].data.qpos, b[0].obs, b[1]))):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), atol=1e-6)


def test_valid_motions_match_native(benv, native, starts, start):
    vb = benv.valid_motions(start)
    for b, (_, _, s) in enumerate(starts):
        vn = native.valid_motions(s)
        assert np.mean(vb[b] == vn) >= 0.99  # float32 IK at the tolerance edge may flip a few of 486


def test_batched_actors_check_max_steps(benv, piles, starts):
    with pytest.raises(ValueError, match="max_steps"):
        ba.BatchedActors(benv, piles, [starts[0][0]], noise=False, seed=0, max_steps=CFG.max_steps + 1)


def test_bad_arguments(oset, piles):
    with pytest.raises(ValueError, match="impl"):
        be.BatchedPickingEnv(oset, impl="cuda")
    copies = be.slot_copies(oset, [piles[0]])
    assert sum(copies.values()) == N_OBJ
    with pytest.raises(ValueError, match="slot per class"):
        be.slot_copies(oset, 0)
