"""bench_safepicking end to end at tiny size: native env on 2 worker processes, the batched row without its module,
one learner variant, the eval timing of one baseline; every reported rate recomputed from its counts and times."""

import json

import pytest

from tests.experiments.test_harness import run_script


def _bench(tmp_path, *args):
    out = tmp_path / "bench"
    r = run_script("bench_safepicking", f"out={out}", *args, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["hardware"]["cpu_cores"] >= 1 and "jax" in s["hardware"]
    return s, {(x["task"], x["impl"]): x for x in s["rows"]}, (out / "table.md").read_text()


def test_bench_safepicking_env_rows(tmp_path):
    s, rows, table = _bench(tmp_path, "tasks=[env]", "env.episodes=3", "env.max_steps=1", "env.workers=2",
                            "batched.module=skills.safepicking.no_such_module")
    nat = rows[("env", "native")]
    assert nat["workers"] == 2 and nat["episodes"] == 3 and nat["episodes"] - nat["skipped"] >= 1
    assert 1 <= nat["transitions"] <= 3 - nat["skipped"]  # one motion per episode at most (IK may fail: ends it)
    assert nat["transitions_per_s"] == pytest.approx(nat["transitions"] / nat["wall_s"])
    assert nat["steps_per_s"] > nat["transitions_per_s"]  # the step calls alone are a part of the wall time
    assert rows[("env", "batched")]["status"].startswith("not available")
    assert "| env | native |" in table and "not available" in table
    bad = run_script("bench_safepicking", f"out={tmp_path}", "tasks=[env,speed]", cwd=tmp_path)
    assert bad.returncode == 2 and "unknown ['speed']" in bad.stderr and "Traceback" not in bad.stderr


def test_bench_safepicking_learner_and_eval_rows(tmp_path):
    s, rows, table = _bench(tmp_path, "tasks=[learner,eval]", "learner.variants=[conv_net]", "learner.batch_size=2",
                            "learner.replay_capacity=8", "learner.steps=1", "learner.online=[taken,all]",
                            "eval.methods=[naive]", "eval.table_piles=10", "env.max_steps=1")
    taken, full_q = (next(x for x in s["rows"] if x["task"] == "learner" and x["online"] == o) for o in ("taken", "all"))
    # the same loss from the same buffer and keys, whether the online forward scores the taken motion or all of them
    assert taken["loss"] == pytest.approx(full_q["loss"], rel=1e-3, abs=1e-5)
    ln = rows[("learner", "conv_net")]
    assert ln["updates_per_s"] == pytest.approx(1 / ln["wall_s"]) and ln["samples_per_s"] == pytest.approx(2 / ln["wall_s"])
    assert ln["replay_bytes"] < ln["replay_bytes_plain"] / 4
    assert ln["replay_gb_design"] == pytest.approx(ln["replay_bytes"] * 50_000 / 1e9)
    ev = rows[("eval", "naive")]
    assert ev["setting"] == "clean" and ev["episodes"] == 1 and ev["s_per_episode"] > 0
    full = rows[("eval", "full table (projected)")]
    assert full["wall_s"] == pytest.approx(10 * ev["s_per_episode"])
    assert full["wall_s_all_cores"] == pytest.approx(full["wall_s"] / full["cores"])
    assert "| learner | conv_net | taken |" in table and "| learner | conv_net | all |" in table
    bad = run_script("bench_safepicking", f"out={tmp_path}", "tasks=[learner]", "learner.online=[some]", cwd=tmp_path)
    assert bad.returncode == 2 and "learner.online: unknown or empty ['some']" in bad.stderr and "Traceback" not in bad.stderr
