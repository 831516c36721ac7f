"""SafePicking native-MuJoCo environment, pile set and baselines (tiny piles of 4 primitives, real physics and
rendering)."""

import dataclasses

import jax
import numpy as np
import pytest

from mf import geometry as geo
from skills.safepicking import actions as act
from skills.safepicking import baselines as bl
from skills.safepicking import env as E
from skills.safepicking import heightmap as hmap
from skills.safepicking import piles as sp

N_OBJ = 4
N_PILES = 6


@pytest.fixture(scope="module")
def pile_set(tiny_piles):
    return tiny_piles(N_PILES, N_OBJ)


@pytest.fixture(scope="module")
def env(oset):
    e = E.PickingEnv(oset)
    yield e
    e.close()


@pytest.fixture(scope="module")
def episode(env, pile_set):
    """(pile, key, state, obs) of the first pile that resets."""
    for i, pile in pile_set.items():
        try:
            key = jax.random.PRNGKey(i)
            state, obs = env.reset(pile, key)
            return pile, key, state, obs
        except E.ResetError:
            continue
    pytest.fail("no pile of the tiny set could be reset")


def _path(traj):  # independent recomputation: loop over physics steps
    total = np.zeros(traj.shape[1])
    for t in range(1, len(traj)):
        total += np.sqrt(((traj[t] - traj[t - 1]) ** 2).sum(-1))
    return total


def test_piles_with_replacement(oset):
    params = dataclasses.replace(sp.DEFAULT_PARAMS, objects_per_pile=8)
    ids = [sp.draw_classes(oset, 8, 0, i) for i in range(50)]
    assert all(set(c.tolist()) <= set(oset.ids) for c in ids)
    assert all(len(set(c.tolist())) < 8 for c in ids)  # 8 draws from 7 classes: repeats (impossible without)
    np.testing.assert_array_equal(ids[3], sp.draw_classes(oset, 8, 0, 3))  # pile i from (seed, i) only
    spec = sp.sample_specs(oset, sp.copies_set(oset, 8), [3], 0, params)
    assert sorted((spec.class_ids[0] % sp.COPY_STRIDE).tolist()) == sorted(ids[3].tolist())
    assert len(set(spec.class_ids[0].tolist())) == 8  # distinct copy slots
    assert sorted(sp.thesis_ids(oset.ids).tolist()) == sorted(sp.THESIS_IDS)


def test_pile_folder_roundtrip_and_errors(oset, tmp_path):
    params = dataclasses.replace(sp.DEFAULT_PARAMS, objects_per_pile=2)
    out = sp.generate_to_folder(tmp_path / "p", 3, batch=2, params=params)
    loaded = sp.load_piles(out)
    assert sorted(loaded) == [0, 1, 2]
    direct = sp.from_result(sp.generate(oset, [2], 0, params, nthread=1))[2]
    np.testing.assert_allclose(loaded[2].pos, direct.pos, atol=1e-6)
    np.testing.assert_array_equal(loaded[2].class_ids, direct.class_ids)
    with pytest.raises(FileNotFoundError, match="generate_to_folder"):
        sp.load_piles(tmp_path / "nope")
    with pytest.raises(KeyError, match=r"\[7\]"):
        sp.load_piles(out, ids=[1, 7])
    # first=: only piles first..n-1, shard k still ids k*batch.. (clipped); the same piles as a run from 0
    part = sp.generate_to_folder(tmp_path / "q", 3, batch=2, params=params, first=1)
    got = sp.load_piles(part)
    assert sorted(got) == [1, 2] and sorted(sp.manifest(part)["items"]) == ["piles_00000.npz", "piles_00001.npz"]
    for i in (1, 2):
        np.testing.assert_allclose(got[i].pos, loaded[i].pos, atol=1e-6)
    with pytest.raises(ValueError, match="first"):
        sp.generate_to_folder(tmp_path / "r", 3, params=params, first=3)
    # the physics (noslip passes) is part of the job: a folder made with other physics is not resumed into
    assert sp.manifest(out)["meta"]["noslip_iterations"] == sp.NOSLIP_ITERATIONS > 0
    soft = dataclasses.replace(params, options=dataclasses.replace(params.options, noslip_iterations=0))
    with pytest.raises(ValueError, match="noslip_iterations"):
        sp.generate_to_folder(out, 4, batch=2, params=soft)


def test_no_valid_target_is_counted(env, pile_set):
    lo, hi = env.cfg.visibility_range
    expected = sum(not np.any((p.visibility > lo) & (p.visibility < hi)) for p in pile_set.values())
    counted = 0
    for p in pile_set.values():
        if not np.any((p.visibility > lo) & (p.visibility < hi)):
            with pytest.raises(E.NoValidTarget):
                env.reset(p, jax.random.PRNGKey(0))
            counted += 1
    lone = dataclasses.replace(next(iter(pile_set.values())), visibility=np.ones(N_OBJ, np.float32))
    with pytest.raises(E.NoValidTarget, match="visibility"):
        env.reset(lone, jax.random.PRNGKey(0))
    assert counted == expected


def test_reset_grasps_target(env, episode):
    pile, _, state, obs = episode
    lo, hi = env.cfg.visibility_range
    assert lo < pile.visibility[state.target] < hi
    env.restore(state)
    assert env.suction.attached == int(env.info.body_ids[state.target])
    assert obs.heightmap.shape == (128, 128) and float(obs.maskmap.sum()) > 0
    tip = env.robot.T_world_tip(env.data)[:3, 3]
    np.testing.assert_allclose(np.asarray(obs.origin_xy), tip[:2], atol=1e-5)
    # the heightmap's target cells lie around the grasp point (it is centred on the tip xy)
    r, c = np.nonzero(np.asarray(obs.maskmap))
    assert np.min(np.hypot(r - 63.5, c - 63.5)) * 0.004 < 0.03
    assert np.asarray(obs.grasp_flags)[state.target] == 1 and np.asarray(obs.object_valid).sum() == N_OBJ


def test_action_moves_tip_by_commanded_motion(env, episode):
    _, _, state, _ = episode
    motion = np.array([0.0, 0.05, 0.05, 0.0, 0.0, act.ANGLES[2]])
    a = int(act.motion_index(motion))
    s1, _, _, done, info = env.step(state, a, False)
    assert info["ik_success"] and info["reached"] and not done
    T0, T1 = info["tip_before"], info["tip_after_motion"]
    # commanded world-frame motion: translation within 15 mm, rotation within 3 deg (servo tracking, held load)
    np.testing.assert_allclose(T1[:3, 3] - T0[:3, 3], motion[:3], atol=0.015)
    R_cmd = np.asarray(act.delta_rotation(motion.astype(np.float32))) @ T0[:3, :3]
    ang = float(geo.rotation_angle(R_cmd.T @ T1[:3, :3]))
    assert np.rad2deg(ang) < 3.0
    env.restore(s1)
    np.testing.assert_allclose(env.robot.T_world_tip(env.data), T1, atol=1e-9)


def test_reward_equals_recomputed_path_lengths(env, episode):
    _, _, state, _ = episode
    keep = np.arange(N_OBJ) != state.target
    trajs = []
    s = state
    for k, (a, term) in enumerate([(int(act.motion_index(np.array([0.05, 0, 0.05, 0, 0, 0]))), False),
                                   (act.ZERO_MOTION, True)]):
        s, _, reward, done, info = env.step(s, a, term)
        traj = info["trajectory"]
        assert traj.shape[1:] == (N_OBJ, 3) and len(traj) > 2
        trajs.append(traj)
        np.testing.assert_allclose(reward, -_path(traj)[keep].sum() + (1.0 if term else 0.0), rtol=1e-9, atol=1e-12)
        assert done == term
        assert isinstance(info["penetrations"], dict)
    assert info["terminated"] and info["extracted"] and info["home_reached"]
    all_path = sum(_path(t) for t in trajs)
    peak = np.max([np.linalg.norm(np.diff(t, axis=0), axis=-1).max(0) / info["dt"] for t in trajs], 0)
    np.testing.assert_allclose(info["metrics"]["translation"], all_path[keep].sum(), rtol=1e-9)
    np.testing.assert_allclose(info["metrics"]["max_speed"], peak[keep].sum(), rtol=1e-9)
    with pytest.raises(ValueError, match="done"):
        env.step(s, 0, False)


def test_fifth_step_forces_terminate(env, episode):
    _, _, state, _ = episode
    s = state
    for k in range(5):
        s, _, reward, done, info = env.step(s, act.ZERO_MOTION, False)
        if k < 4:
            assert not done and reward <= 0
    assert done and info["terminated"] and reward > 0


def test_invalid_ik_gives_minus_one(env, episode):
    _, _, state, _ = episode
    s, _, reward, done, info = env.step_motion(state, np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0]), False)
    assert not info["ik_success"] and reward == -1.0 and done and "metrics" in info


def test_same_seed_same_episode(env, episode):
    pile, key, state, obs = episode
    s2, obs2 = env.reset(pile, key)
    assert s2.target == state.target
    np.testing.assert_allclose(s2.physics, state.physics, atol=1e-9)
    np.testing.assert_allclose(np.asarray(obs2.heightmap), np.asarray(obs.heightmap))
    acts = [int(act.motion_index(np.array([-0.05, 0, 0.05, act.ANGLES[0], 0, 0]))), act.ZERO_MOTION]
    rewards = []
    for s in (state, s2):
        r = []
        for a in acts:
            s, _, rew, _, _ = env.step(s, a, False)
            r.append(rew)
        rewards.append(r)
    np.testing.assert_allclose(rewards[0], rewards[1], rtol=1e-9, atol=1e-12)


IDLE_BOUND = 0.005  # m, summed path of the 3 non-target objects over IDLE_SECONDS with the robot still


def test_idle_background_below_bound_and_recomputed(env, episode):
    """The background (no robot motion) over an episode's duration, recomputed step by step from the trajectory;
    the robot holds its joints and the target stays in the suction."""
    _, _, state, _ = episode
    out = bl.idle(env, state)
    traj, keep = out["trajectory"], np.arange(N_OBJ) != state.target
    n = int(np.ceil(bl.IDLE_SECONDS / env.dt - 1e-9))
    assert traj.shape == (n + 1, N_OBJ, 3) and out["duration"] == pytest.approx(bl.IDLE_SECONDS, abs=env.dt)
    np.testing.assert_allclose(out["metrics"]["translation"], _path(traj)[keep].sum(), rtol=1e-9)
    assert 0 <= out["metrics"]["translation"] < IDLE_BOUND
    assert out["reached"] and not out["extracted"] and env.suction.attached == int(env.info.body_ids[state.target])
    assert np.max(np.abs(env.robot.arm_q(env.data) - env.robot.arm_q(_restored(env, state)))) < 0.01
    # the same state stepped again gives the same background (restore + deterministic physics)
    assert bl.idle(env, state)["metrics"]["translation"] == pytest.approx(out["metrics"]["translation"], rel=1e-9)
    # robot motion disturbs the pile more than holding still (the control's meaning)
    assert bl.naive(env, state)["metrics"]["translation"] > out["metrics"]["translation"]


def test_idle_episode_record(env, pile_set):
    from skills.safepicking import evaluate as ev

    idle = ev.parse_methods(["idle"])[0]
    assert idle.kind == "idle" and ev.runs_in(idle, "clean") and not ev.runs_in(idle, ev.settings()[1][0])
    assert ev.thesis_claims(ev.parse_methods(["idle", "naive", "heuristic"])) == [("clean", "naive", "heuristic")]
    recs = [ev.run_episode(env, p, idle, 0.0, 0.0, None, 5) for p in pile_set.values()]
    done = [r for r in recs if not r["skipped"]]
    assert done and all(r["duration"] == pytest.approx(bl.IDLE_SECONDS, abs=env.dt) for r in done)
    assert all(0 <= r["translation"] < IDLE_BOUND and np.isfinite(r["max_speed"]) and not r["extracted"] for r in done)


def _restored(env, state):
    env.restore(state)
    return env.data


def test_reset_at_rest_check(oset, env, episode):
    """A pile placed in mid-air is rejected; a resting one passes and the episode starts from its saved poses (the
    check's physics is undone: the same reset with the check off gives the same observation)."""
    pile, key, state, obs = episode
    assert env.model.opt.noslip_iterations == sp.NOSLIP_ITERATIONS == sp.DEFAULT_PARAMS.options.noslip_iterations
    up = dataclasses.replace(pile, pos=pile.pos + [0.0, 0.0, 0.03])
    with pytest.raises(E.PileNotAtRest, match="not at rest"):
        env.reset(up, key)
    off = E.PickingEnv(oset, cfg=dataclasses.replace(env.cfg, rest_seconds=0.0))
    try:
        _, obs_off = off.reset(pile, key)
    finally:
        off.close()
    for a, b in zip(jax.tree_util.tree_leaves(obs), jax.tree_util.tree_leaves(obs_off)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=1e-6)
    with pytest.raises(ValueError, match="rest_seconds"):
        E.EnvConfig(rest_seconds=-1.0)


@pytest.mark.parametrize("method", ["naive", "heuristic", "rrt_connect"])
def test_baselines_finite_metrics(env, episode, method):
    _, _, state, _ = episode
    out = bl.METHODS[method](env, state)
    m = out["metrics"]
    assert np.isfinite(m["translation"]) and np.isfinite(m["max_speed"]) and m["translation"] >= 0
    keep = np.arange(N_OBJ) != state.target
    traj = out["trajectory"]
    np.testing.assert_allclose(m["translation"], _path(traj)[keep].sum(), rtol=1e-9)
    sp_ = np.array([[np.linalg.norm(traj[t, j] - traj[t - 1, j]) for j in range(N_OBJ)] for t in range(1, len(traj))])
    np.testing.assert_allclose(m["max_speed"], (sp_.max(0) / out["dt"])[keep].sum(), rtol=1e-9)
    assert out["reached"] and out["extracted"]


def test_heightmap_from_points_and_normals_analytic():
    # two points in the centre cell (the higher one, the target, wins), one in the +x neighbour, one out of range
    pts = np.array([[0.001, 0.001, 0.10], [0.002, 0.003, 0.20], [0.005, 0.001, 0.05], [0.0, 0.0, 0.9]])
    hm, mask = map(np.asarray, hmap.heightmap_from_points(pts, np.array([0, 3, -1, 0]), 3, (0.0, 0.0)))
    assert hm[64, 64] == pytest.approx(0.25) and mask[64, 64]
    assert hm[64, 65] == pytest.approx(0.10) and not mask[64, 65]
    assert np.count_nonzero(hm) == 2 and mask.sum() == 1
    # a tilted plane z = 0.3 x seen from above: normals point into the surface (away from the camera)
    v, u = np.mgrid[0:20, 0:20] * 0.01
    P = np.stack([u, v, 0.3 * u], -1)
    n = E.surface_normals(P, np.array([0.1, 0.1, 1.0]))
    expect = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])
    np.testing.assert_allclose(n[5, 5], expect, atol=1e-6)
    assert np.isnan(n[0, 0]).all()


def _planner_world(env, state):
    """(positions, quats, collidable) of the pile's objects in the RRT planner's world, and its attachment."""
    env.restore(state)
    chk, att = bl.planning_checker(env, state, 0.0)
    bodies = [int(b) for b in env.info.body_ids[: len(state.class_ids)]]
    on = [bool(chk.model.geom_contype[chk.body_geoms(b)].any() or chk.model.geom_conaffinity[chk.body_geoms(b)].any())
          for b in bodies]
    return chk.data.xpos[bodies].copy(), chk.data.xquat[bodies].copy(), np.array(on), att, chk


def _same_rotation(q1, q2, atol):
    np.testing.assert_allclose(np.abs((q1 * q2).sum(-1)), 1.0, atol=atol)


def test_rrt_connect_plans_against_estimated_poses(env, episode):
    pile, key, state, obs = episode
    bodies = env.info.body_ids[: len(state.class_ids)]
    # no noise: the planner sees the true poses and the true grasp
    pos, quat, on, att, chk = _planner_world(env, state)
    np.testing.assert_allclose(pos, env.data.xpos[bodies], atol=1e-6)
    _same_rotation(quat, env.data.xquat[bodies], 1e-6)
    assert on.all() and att is not None
    np.testing.assert_allclose(att.T_cup_obj, env.suction.attachment(env.data).T_cup_obj, atol=1e-5)
    vis = np.asarray(pile.visibility)
    others = [i for i in range(len(vis)) if i != state.target]
    cfg0 = env.cfg
    try:
        # pose errors (scale 0.3) and a miss threshold in the range that misses an object where one is
        # less visible than 0.5 (else 0.2); the same key gives the same target and grasp
        miss = 0.5 if (vis[others] < 0.5).any() and vis[state.target] >= 0.5 else 0.2
        env.cfg = dataclasses.replace(cfg0, noise_scale=0.3, miss_threshold=miss)
        s2, o2 = env.reset(pile, key)
        assert s2.target == state.target
        pos, quat, on, att, chk = _planner_world(env, s2)
        seen = vis >= miss
        np.testing.assert_array_equal(on, seen)
        rows = np.asarray(o2.object_poses_init)[: len(vis)]  # recomputed from the observation's rows
        est_pos = rows[:, :3] + np.r_[np.asarray(o2.origin_xy), 0.0]
        est_q = rows[:, 3:] / np.linalg.norm(rows[:, 3:], axis=-1, keepdims=True)
        np.testing.assert_allclose(pos[seen], est_pos[seen], atol=1e-6)
        _same_rotation(quat[seen], est_q[seen], 1e-6)
        assert np.abs(pos[seen] - env.data.xpos[bodies][seen]).max() > 1e-4  # not the true poses
        T_est = np.eye(4)
        T_est[:3, :3] = np.asarray(geo.quat_to_mat(est_q[state.target]))
        T_est[:3, 3] = est_pos[state.target]
        np.testing.assert_allclose(att.T_cup_obj, np.linalg.inv(env.robot.T_world_tip(env.data)) @ T_est, atol=1e-5)
        out = bl.rrt_connect(env, s2)
        assert out["attached"] and out["missed"] == int((~seen).sum())
        assert np.isfinite(out["metrics"]["translation"]) and out["reached"]
        # a misdetected non-target object (its row zeroed and invalid, as observation.detect does): left out
        j = others[0]
        o4 = dataclasses.replace(o2, object_valid_init=o2.object_valid_init.at[j].set(False),
                                 object_poses_init=o2.object_poses_init.at[j].set(0.0))
        pos4, _, on4, att4, _ = _planner_world(env, dataclasses.replace(s2, obs=o4))
        assert not on4[j] and on4[state.target] and att4 is not None
        np.testing.assert_allclose(np.delete(pos4, j, 0), np.delete(pos, j, 0), atol=1e-9)
        # a misdetected target: nothing attached, and the planner does not see it at all
        env.cfg = dataclasses.replace(cfg0, noise_scale=0.3, miss_threshold=float(vis[state.target]) + 1e-3)
        s3, _ = env.reset(pile, key)
        _, _, on, att, _ = _planner_world(env, s3)
        assert att is None and not on[state.target]
    finally:
        env.cfg = cfg0


def test_pile_models_cached_least_recently_used(oset, env, pile_set):
    """At most ``model_cache`` pile models are kept, least recently used evicted first, with the evicted one's GL
    context freed; an evicted model is rebuilt on use (piles of 8 from 7 classes hardly ever repeat a class tuple:
    an unbounded cache grew by ~95 MB per pile)."""
    tuples = {}
    for p in pile_set.values():
        tuples.setdefault(tuple(int(c) for c in p.class_ids), p)
    assert len(tuples) >= 2
    (t0, p0), (t1, p1) = list(tuples.items())[:2]
    e = E.PickingEnv(oset, cfg=dataclasses.replace(env.cfg, model_cache=1))
    try:
        e._load(t0)
        r0 = e.renderer
        assert r0._ctx is not None
        e._load(t1)
        assert list(e._models) == [t1] and r0._ctx is None  # evicted: its GL context freed
        e._load(t0)
        assert list(e._models) == [t0] and e.renderer is not r0
        e2 = E.PickingEnv(oset, cfg=dataclasses.replace(env.cfg, model_cache=2))
        try:
            for t in (t0, t1, t0):
                e2._load(t)
            assert list(e2._models) == [t1, t0]  # most recently used last
        finally:
            e2.close()
    finally:
        e.close()
    with pytest.raises(ValueError, match="model_cache"):
        E.EnvConfig(model_cache=0)
