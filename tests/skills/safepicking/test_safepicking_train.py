"""SafePicking training and evaluation: the CLIs end to end on tiny real piles, exact resume, learning on a synthetic
one-step task through the same loop and learner, user errors, the bootstrap interval."""

import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from experiments import eval_safepicking, train_safepicking
from skills.safepicking import actions as act
from skills.safepicking import dqn
from skills.safepicking import evaluate as ev
from skills.safepicking import observation as ob
from skills.safepicking import train as tr

ROOT = pathlib.Path(__file__).resolve().parents[3]
TINY = ["actors=1", "n_transitions=1", "dqn.max_episode_steps=1", "dqn.warmup_transitions=1", "dqn.batch_size=2",
        "variant=conv_net", "noise=true", "piles.generate=3", "progress=false"]


def _cli(script, *args):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", f"experiments.{script}", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


# ------------------------------------------------------------------------------------------------ synthetic task


class BanditActors:
    """One-step episodes on fixed random observations; reward 1 for an upward motion (dz > 0) with the terminate
    flag, else 0 (the learner sees real Observations, the same replay, DQN and loop as the env actors)."""

    def __init__(self, n=2, seed=0, kill_at=None):
        self.n, self.kill_at = n, kill_at
        self.obs = [jax.tree_util.tree_map(np.asarray, ob.random_observation(jax.random.PRNGKey(seed + i)))
                    for i in range(2)]
        self.valid = np.ones(act.N_MOTIONS, bool)
        self.writes = []

    @staticmethod
    def reward(m, f):
        return float(act.MOTIONS[m][2] > 0 and f == 1)

    def run_episodes(self, policy, episode_ids, eps):
        eps_, infos = [], []
        for e in episode_ids:
            if e == self.kill_at:
                raise KeyboardInterrupt  # a kill in the middle of a round
            o = self.obs[e % 2]
            m, f = policy(jax.random.fold_in(jax.random.PRNGKey(7), e), o, self.valid, False, eps)
            r = self.reward(m, f)
            self.writes.append(e)
            eps_.append([dqn.Transition(obs=o, motion=np.int32(m), terminate=np.int32(f), reward=np.float32(r),
                                        done=np.bool_(True), next_obs=o, next_valid=self.valid)])
            infos.append({"return": r})
        return eps_, infos, 0


def _restore(run, variant, dcfg):
    carry, _ = tr.init_carry(variant, dcfg, 0)
    from mf import learning as L

    ck = L.Checkpointer(pathlib.Path(run) / "checkpoints", {"variant": variant, "noise": False})
    out = ck.restore(carry)[0]
    ck.close()
    return out


BANDIT = dqn.DQNConfig(batch_size=8, replay_capacity=256, warmup_transitions=8, replay_ratio=32.0, learning_rate=3e-3,
                       epsilon_decay_iterations=40, max_episode_steps=1)


def test_trained_policy_beats_random_on_bandit(tmp_path):
    actors = BanditActors(n=4)
    summary = tr.train(tr.TrainConfig(variant="conv_net", n_transitions=32, keep=1, ckpt_every=100), BANDIT,
                       actors, tmp_path / "run", progress=False)
    assert summary["updates"] == dqn.updates_due(BANDIT, summary["transitions"], 0)
    params = tr.load_policy_params(tmp_path / "run", "conv_net")
    policy = tr.compiled("conv_net", BANDIT)[2](params)
    greedy = np.mean([actors.reward(*policy(jax.random.PRNGKey(0), o, actors.valid, False, 0.0)) for o in actors.obs])
    rand = np.mean([actors.reward(*policy(jax.random.PRNGKey(i), actors.obs[i % 2], actors.valid, False, 1.0))
                    for i in range(200)])
    assert rand == pytest.approx(0.1, abs=0.07)  # P(dz > 0) 0.5 x P(flag) 0.2
    assert greedy == 1.0 and greedy > rand + 0.5


def test_resume_after_kill_is_exact(tmp_path):
    tcfg = tr.TrainConfig(variant="conv_net", n_transitions=10_000, max_rounds=4, keep=2)
    ref = BanditActors()
    tr.train(tcfg, BANDIT, ref, tmp_path / "a", progress=False)
    killed = BanditActors(kill_at=5)  # round 2 (episodes 4, 5): killed after episode 4 was played
    with pytest.raises(KeyboardInterrupt):
        tr.train(tcfg, BANDIT, killed, tmp_path / "b", progress=False)
    again = BanditActors()
    s = tr.train(tcfg, BANDIT, again, tmp_path / "b", progress=False)
    assert again.writes == [4, 5, 6, 7]  # the unfinished round replayed, nothing before it
    assert s["resumed_from"] == 4
    a, b = _restore(tmp_path / "a", "conv_net", BANDIT), _restore(tmp_path / "b", "conv_net", BANDIT)
    np.testing.assert_array_equal(np.asarray(a.counters), np.asarray(b.counters))
    assert int(a.buffer.size) == int(b.buffer.size) == 8 and int(a.step) == int(b.step) == 4
    for x, y in zip(jax.tree_util.tree_leaves(a.buffer), jax.tree_util.tree_leaves(b.buffer)):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=1e-5, atol=1e-6)
    for x, y in zip(jax.tree_util.tree_leaves(a.learner.params), jax.tree_util.tree_leaves(b.learner.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    rounds = [json.loads(l)["round"] for l in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert rounds == [0, 1, 2, 3]


def test_max_minutes_stops_after_a_round_and_the_rerun_goes_on(tmp_path):
    tcfg = tr.TrainConfig(variant="conv_net", n_transitions=6, max_minutes=1e-9, keep=2)
    first = BanditActors()
    s1 = tr.train(tcfg, BANDIT, first, tmp_path / "run", progress=False)
    assert first.writes == [0, 1] and s1["rounds"] == 1 and s1["stopped_by_time"]  # one round, then out of time
    again = BanditActors()
    s2 = tr.train(tcfg, BANDIT, again, tmp_path / "run", progress=False)
    assert again.writes == [2, 3] and s2["rounds"] == 2 and s2["resumed_from"] == 2 and s2["stopped_by_time"]
    s3 = tr.train(dataclasses.replace(tcfg, max_minutes=0.0), BANDIT, BanditActors(), tmp_path / "run", progress=False)
    assert s3["transitions"] == 6 and s3["rounds"] == 3 and not s3["stopped_by_time"]
    with pytest.raises(ValueError, match="max_minutes and devices >= 0"):
        tr.TrainConfig(max_minutes=-1.0)


def test_random_policy_is_uniform_over_valid_motions():
    policy = ev.random_policy()
    valid = np.zeros(act.N_MOTIONS, bool)
    valid[[3, 100, 485]] = True
    draws = [policy(jax.random.PRNGKey(i), None, valid, False, 0.0) for i in range(600)]
    motions, flags = np.array([d[0] for d in draws]), np.array([d[1] for d in draws])
    assert set(motions.tolist()) == {3, 100, 485}
    np.testing.assert_allclose(np.bincount(motions, minlength=486)[[3, 100, 485]] / 600, 1 / 3, atol=0.07)
    assert flags.mean() == pytest.approx(0.2, abs=0.05)
    assert all(policy(jax.random.PRNGKey(i), None, valid, True, 0.0)[1] == 1 for i in range(20))  # last step
    assert policy(jax.random.PRNGKey(5), None, valid, False, 0.0) == policy(jax.random.PRNGKey(5), None, valid, False, 0.0)
    assert [m.kind for m in ev.parse_methods(["random", "naive"])] == ["random", "naive"]
    assert not ev.runs_in(ev.Method("random", "random"), "noise 0.3, miss 0.2")


def test_running_mean_against_a_loop():
    y = np.random.default_rng(3).normal(size=37)
    for w in (1, 4, 37, 50):
        want = [y[max(0, i + 1 - w):i + 1].mean() for i in range(len(y))]
        np.testing.assert_allclose(tr.running_mean(y, w), want, rtol=1e-12, atol=1e-12)


def test_bootstrap_interval_known_answers():
    # two values: resampled means are 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4 -> 2.5/97.5 % percentiles 0 and 1
    m, lo, hi = ev.bootstrap_ci([0.0, 1.0], n_resamples=4000)
    assert (m, lo, hi) == (0.5, 0.0, 1.0)
    x = np.random.default_rng(0).normal(2.0, 3.0, 400)
    m, lo, hi = ev.bootstrap_ci(x)
    half = 1.959964 * x.std(ddof=1) / np.sqrt(len(x))  # normal approximation of the mean's interval
    assert m == pytest.approx(x.mean()) and (hi - lo) / 2 == pytest.approx(half, rel=0.1)
    assert lo < m < hi
    assert ev.bootstrap_ci([0.3, 0.3, 0.3]) == (0.3, 0.3, 0.3)


def _rec(pile, method, translation, speed, noise=0.0, miss=0.0):
    return {"pile": pile, "method": method, "translation": translation, "max_speed": speed, "noise_scale": noise,
            "miss_threshold": miss, "skipped": None}


def test_orderings_verdicts_and_recomputation():
    rng = np.random.default_rng(1)
    n = 40
    base = rng.uniform(0.2, 0.6, n)
    methods = [ev.Method("naive", "naive"), ev.Method("heuristic", "heuristic"),
               ev.Method("rrt_connect", "rrt_connect"), ev.Method("fusion_net", "learned", "fusion_net"),
               ev.Method("conv_net", "learned", "conv_net")]
    shift = {"naive": 0.3, "heuristic": 0.1, "rrt_connect": 0.1, "fusion_net": 0.0, "conv_net": 0.2}
    recs = []
    for i in range(n):
        noise = rng.normal(0, 0.01, 8)
        for j, (m, d) in enumerate(shift.items()):
            recs.append(_rec(i, m, base[i] + d + noise[j], 1.0 - d))  # max_speed: every ordering reversed
            if m in ("rrt_connect", "fusion_net", "conv_net"):  # with errors: conv_net degrades by 0.1, others 0
                for miss in ev.MISS_THRESHOLDS:
                    recs.append(_rec(i, m, base[i] + d + (0.1 if m == "conv_net" else 0.0), 1.0 - d, 0.3, miss))
    recs.append({"pile": 99, "method": "naive", "skipped": "no target"})
    rows = {(r["claim"], r["kind"], r["metric"]): r for r in ev.orderings(recs, methods, n_resamples=500)}
    assert {c for c, _, _ in rows} == {"naive > heuristic", "heuristic > rrt_connect", "rrt_connect > fusion_net",
                                       "rrt_connect > conv_net", "conv_net > fusion_net"}
    assert rows[("naive > heuristic", "clean", "translation")]["verdict"] == "held"
    assert rows[("naive > heuristic", "clean", "max_speed")]["verdict"] == "reversed"
    assert rows[("heuristic > rrt_connect", "clean", "translation")]["verdict"] == "not resolved"  # equal means
    assert rows[("rrt_connect > conv_net", "clean", "translation")]["verdict"] == "reversed"
    r = rows[("conv_net > fusion_net", "degradation", "translation")]
    assert r["verdict"] == "held" and r["difference"] == pytest.approx(0.1, abs=0.01) and r["n"] == n
    # independent recomputation of a difference: mean over piles of (worse - better)
    t = {(x["pile"], x["method"]): x["translation"] for x in recs if x.get("noise_scale") == 0}
    r = rows[("naive > heuristic", "clean", "translation")]
    assert r["difference"] == pytest.approx(np.mean([t[i, "naive"] - t[i, "heuristic"] for i in range(n)]))
    assert r["lo"] < r["difference"] < r["hi"]


def test_table_piles_keeps_the_first_paired_piles_by_id():
    rng = np.random.default_rng(2)
    methods = [ev.Method("naive", "naive"), ev.Method("heuristic", "heuristic")]
    recs = [_rec(i, m, rng.uniform(0.1, 0.9), rng.uniform(0.5, 2.0)) for i in range(30) for m in ("naive", "heuristic")
            if not (m == "heuristic" and i in (1, 4))]  # piles 1 and 4 unpaired
    recs += [{"pile": 40, "method": "naive", "skipped": "NoValidTarget"}]
    names = [m.name for m in methods]
    assert ev.paired_piles(recs, names) == [i for i in range(30) if i not in (1, 4)]
    first = [0, 2, 3, 5, 6, 7, 8, 9, 10, 11]
    assert ev.paired_piles(recs, names, 10) == first
    assert ev.paired_piles(recs, names, 100) == ev.paired_piles(recs, names)  # fewer than asked: all of them
    # the same tables as over only those piles' records (an independent selection)
    sub = [r for r in recs if r["pile"] in first]
    a, b = ev.summarize(recs, names, 300, table_piles=10), ev.summarize(sub, names, 300)
    assert a["piles"] == first and a["rows"] == b["rows"] and a["skipped"] == {40: "NoValidTarget"}
    oa, ob = ev.orderings(recs, methods, 300, table_piles=10), ev.orderings(sub, methods, 300)
    assert oa == ob and all(o["n"] == 10 for o in oa)
    t = {(r["pile"], r["method"]): r["translation"] for r in sub}
    assert oa[0]["difference"] == pytest.approx(np.mean([t[i, "naive"] - t[i, "heuristic"] for i in first]))
    with pytest.raises(ValueError, match="table_piles"):
        ev.summarize(recs, names, table_piles=-1)


# ------------------------------------------------------------------------------------------------ real env CLIs


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sptrain") / "run"
    summary = train_safepicking.main([f"out={out}", *TINY])
    return out, summary


def test_train_cli_tiny_end_to_end(trained_run):
    out, s = trained_run
    assert s["transitions"] >= 1 and s["episodes"] >= 1
    cfg = dqn.DQNConfig(warmup_transitions=1, batch_size=2, max_episode_steps=1)
    assert s["updates"] == dqn.updates_due(cfg, s["transitions"], 0)
    for f in ("params.npz", "curve.png", "summary.json", "metrics.jsonl"):
        assert (out / f).stat().st_size > 0
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["transitions"] == s["transitions"] and rows[-1]["skipped"] == s["skipped"]
    assert ocp.CheckpointManager(out / "checkpoints").latest_step() == s["rounds"]
    # rerun: already done, resumes without collecting anything
    again = train_safepicking.main([f"out={out}", *TINY])
    assert again["transitions"] == s["transitions"] and again["resumed_from"] == s["transitions"]
    with pytest.raises(FileNotFoundError, match="gen_safepicking_piles"):
        train_safepicking.main([f"out={out.parent / 'x'}", "piles.folder=/nonexistent/piles", *TINY])
    # user errors through the command line: one paragraph, exit 2
    r = _cli("train_safepicking", f"out={out}", *TINY[:-2], "variant=openloop_pose_net", "piles.generate=3")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "'conv_net' network but a 'openloop_pose_net' network" in r.stderr
    r = _cli("train_safepicking", "variant=fusionnet")
    assert r.returncode == 2 and "fusion_net" in r.stderr and "conv_net" in r.stderr


def test_eval_cli_tiny_end_to_end(trained_run, tmp_path):
    run, _ = trained_run
    out = tmp_path / "eval"
    argv = [f"out={out}", f"methods=[naive,random,conv_net:{run}]", "max_steps=1", f"piles.folder={run / 'piles'}",
            "n_resamples=200", "gif_frames=3"]
    res = eval_safepicking.main(argv)
    recs = [json.loads(p.read_text()) for p in sorted((out / "episodes").glob("0*.json"))]
    piles = sorted({r["pile"] for r in recs})
    assert len(recs) == len(piles) * 7  # naive and random clean + learned in 5 settings, every pile
    done = [r for r in recs if not r["skipped"]]
    assert len(res["skipped"]) + len(res["piles"]) == len(piles) and res["piles"]
    for row in res["rows"]:  # independent recomputation of every reported mean
        rs = [r for r in done
              if r["method"] == row["method"] and (r["noise_scale"] == 0) == (row["setting"] == "clean")]
        per = {}
        for r in rs:
            per.setdefault(r["pile"], []).append(r["translation"])
        assert row["translation"] == pytest.approx(np.mean([np.mean(v) for v in per.values()]))
        assert row["n"] == len(per)
    # paired: every method saw the same target on each pile
    for p in res["piles"]:
        assert len({r["target"] for r in done if r["pile"] == p}) == 1
    assert (out / "tables.md").read_text().count("| conv_net |") == 4  # both settings in both tables
    claims = sorted({o["claim"] for o in res["orderings"]})  # none with fewer than 2 paired piles
    assert claims == (["naive > conv_net", "random > conv_net"] if len(res["piles"]) >= 2 else [])
    for o in res["orderings"]:  # naive > conv_net and the control random > conv_net (clean), recomputed
        assert o["kind"] == "clean" and o["n"] == len(res["piles"])
        worse = o["claim"].split(" > ")[0]
        m = {(r["pile"], r["method"]): r[o["metric"]] for r in done if r["noise_scale"] == 0}
        assert o["difference"] == pytest.approx(np.mean([m[p, worse] - m[p, "conv_net"] for p in res["piles"]]))
    assert all(r["steps"] == 1 for r in done if r["method"] == "random")  # max_steps=1: the flag forced at once
    assert len(res["gifs"]) == 1
    import imageio.v2 as imageio

    frames = imageio.mimread(res["gifs"][0])
    assert frames[0].shape[:2] == (120, 480)  # three 160 x 120 tiles (naive, random, conv_net)
    n_files = len(list((out / "episodes").glob("*.json")))
    eval_safepicking.main(argv)  # resume: nothing new written
    assert len(list((out / "episodes").glob("*.json"))) == n_files
    r = _cli("eval_safepicking", f"out={out}", "methods=[naive,greedy]")
    assert r.returncode == 2 and "unknown method 'greedy'" in r.stderr and "Traceback" not in r.stderr
