"""bench_reorientbot end to end at its tiny default size (scorer calls, planning of both methods on one task, pose
labels on native MuJoCo, waypoint labels in-process): every reported rate recomputed from its counts and times, the
planning stages summed back to the planning time, a bad key's one-paragraph error."""

import json
import math

import pytest

from tests.experiments.test_harness import ROOT, run_script


def _bench(tmp_path, *args):
    out = tmp_path / "bench"
    r = run_script("bench_reorientbot", f"out={out}", *args, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["hardware"]["cpu_cores"] >= 1 and "jax" in s["hardware"] and s["hardware"]["device"].startswith("cpu")
    return s, {(x["task"], x["impl"]): x for x in s["rows"]}, (out / "table.md").read_text()


def _positive(*values):
    return all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in values)


SCORERS_I = ROOT / "experiments" / "results" / "2026-12-18_cpu" / "reorientbot_learned_i" / "scorers"


def test_bench_reorientbot_default_end_to_end(tmp_path):
    """Every task at the tiny default size; the planning rows with the repository's trained tool-I scorers
    (planning.scorers: the summary says so), the scoring rows with untrained ones."""
    s, rows, table = _bench(tmp_path, f"planning.scorers={SCORERS_I}")
    assert s["scorers"]["scoring"].startswith("untrained") and s["scorers"]["planning"] == f"trained: {SCORERS_I}"
    cfg = s["config"]
    assert len(rows) == 6
    for impl, n, g in (("pose model", cfg["scoring"]["poses"], cfg["scoring"]["grasps"]),
                       ("waypoint model", cfg["scoring"]["waypoint_poses"], cfg["scoring"]["waypoint_grasps"])):
        r = rows[("scoring", impl)]
        assert (r["poses"], r["grasps"], r["repeats"]) == (n, g, cfg["scoring"]["repeats"])
        assert _positive(r["ms_median"], r["ms_p90"], r["queries_per_s"]) and r["ms_p90"] >= r["ms_median"]
        assert r["queries_per_s"] == pytest.approx(n * g / (r["ms_median"] / 1e3))
        assert r["compile_s"] >= 0 and f"| scoring | {impl} |" in table
    assert rows[("scoring", "pose model")]["target_ms"] == 10.0
    stages = ["scene", "heightmap", "sampling", "scoring", "ik", "collision", "ompl", "other"]
    for m in ("learned", "heuristic"):
        r = rows[("planning", m)]
        assert r["tasks"] == 1 and 0 <= r["planned"] <= 1 and len(r["task_seeds"]) == 1
        assert 0 <= r["ik_solved"] <= r["candidates"] <= cfg["planning"]["max_plans"]
        assert r["planned"] == 0 or r["ik_solved"] > 0
        assert _positive(r["s_median"], r["s_p90"], r["scene_s"], r["sampling_s"], r["ik_s"])
        assert all(r[f"{k}_s"] >= 0 for k in stages)
        # one task: the stage medians are that task's stages, which add up to its planning time
        assert sum(r[f"{k}_s"] for k in stages) == pytest.approx(r["s_median"], rel=1e-6)
        assert f"| planning | {m} |" in table
    assert rows[("planning", "learned")]["scoring_s"] > 0 and rows[("planning", "heuristic")]["scoring_s"] == 0
    lc = cfg["labels"]
    for impl in ("pose/mujoco", "waypoint/native"):
        r = rows[("labels", impl)]
        assert r["seeds"] == lc["seeds"] and 0 < r["samples"] <= lc["seeds"] * lc["samples_per_seed"]
        assert 0 <= r["positives"] <= r["samples"] and _positive(r["wall_s"], r["labels_per_s"])
        assert r["labels_per_s"] == pytest.approx(r["samples"] / r["wall_s"])
        assert f"| labels | {impl} |" in table
    assert rows[("labels", "waypoint/native")]["workers"] == 1
    bad = run_script("bench_reorientbot", f"out={tmp_path}", "tasks=[scoring,speed]", cwd=tmp_path)
    assert bad.returncode == 2 and "unknown ['speed']" in bad.stderr and "Traceback" not in bad.stderr


def test_bench_planning_with_the_wrong_tool(tmp_path):
    """Weights of tool I for tool L are a one-paragraph error, before any work."""
    bad = run_script("bench_reorientbot", f"out={tmp_path / 'l'}", "tool=l", "tasks=[planning]",
                     "planning.methods=[learned]", f"planning.scorers={SCORERS_I}", cwd=tmp_path, timeout=300)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr[-2000:]
    assert "tool" in bad.stderr.split("bench_reorientbot: error:")[-1], bad.stderr[-2000:]
