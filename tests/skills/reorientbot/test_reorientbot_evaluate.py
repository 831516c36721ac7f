"""ReorientBot's paired differences (skills.reorientbot.evaluate.paired, paired_from_records, paired_table) from
synthetic per-task records, no physics: analytic success differences and their bootstrap interval, identical
methods, the median per-task difference against NumPy (estimate and every bootstrap replicate), the both-solved
count, fewer than two tasks both solved, the thesis' direction either way round, and an independent recomputation
from the records."""

import numpy as np
import pytest

from skills.reorientbot import evaluate as E

METHODS = ["learned", "heuristic"]


def _rec(seed, method, reo, ok, plan=1.0, exe=2.0, traj=3.0, tool="i"):
    return {"tool": tool, "method": method, "seed": seed, "success_reorient": bool(reo), "success_place": bool(ok),
            "success": bool(ok), "planning_time": plan, "execution_time": exe if ok else None,
            "trajectory_length": traj if ok else None}


def _recs(*methods):  # {method: records} from (method, [(seed, reo, ok, plan, exe, traj)]) pairs
    return {m: [_rec(*r[:1], m, *r[1:]) for r in rows] for m, rows in methods}


def test_success_difference_analytic_interval_and_held():
    """learned succeeds on all 20 tasks, heuristic on the even seeds: the per-task differences are ten 1s and ten
    0s, so the estimate is 0.5 exactly and a resampled mean is Binomial(20, 1/2) / 20, whose 2.5 % / 97.5 % quantiles
    are 6 / 20 and 14 / 20 (P(X <= 5) = 0.021, P(X <= 6) = 0.058): the interval is [0.3, 0.7] up to one step of
    1 / 20 (2,000 resamples put the empirical 2.5 % point at 5 / 20 when more than 50 of them, 41 expected, fall at or
    below it; seed 0 has 54)."""
    recs = _recs(("learned", [(s, 1, 1) for s in range(20)]), ("heuristic", [(s, 1, s % 2 == 0) for s in range(20)]))
    p = E.paired(recs, METHODS)
    assert list(p) == ["learned - heuristic"]
    c = p["learned - heuristic"]
    assert (c["a"], c["b"], c["tasks"], c["both_solved"], c["n_resamples"], c["seed"]) == (
        "learned", "heuristic", 20, 10, 2000, 0)
    s = c["metrics"]["success"]
    assert s["difference"] == 0.5 and s["n"] == 20 and (s["statistic"], s["over"]) == ("mean", "tasks")
    assert 0.0 <= s["lo"] <= 0.5 <= s["hi"] <= 1.0
    assert (s["lo"], s["hi"]) == pytest.approx((0.3, 0.7), abs=0.05 + 1e-12)
    assert (s["lo"], s["hi"]) == pytest.approx((0.25, 0.75), abs=1e-12)  # seed 0
    assert s["verdict"] == "held" and s["thesis"] == "learned higher"
    r = c["metrics"]["success_reorient"]  # both reoriented every task
    assert (r["difference"], r["lo"], r["hi"], r["verdict"]) == (0.0, 0.0, 0.0, "not resolved")
    # the same records, methods the other way round: heuristic - learned, negated, the thesis still learned's
    q = E.paired(recs, METHODS[::-1])["heuristic - learned"]["metrics"]["success"]
    assert q["difference"] == -0.5 and q["thesis"] == "learned higher" and q["verdict"] == "held"
    # heuristic the better one: reversed
    swapped = {"learned": recs["heuristic"], "heuristic": recs["learned"]}
    assert E.paired(swapped, METHODS)["learned - heuristic"]["metrics"]["success"]["verdict"] == "reversed"


def test_identical_methods_give_zero_and_not_resolved():
    rng = np.random.default_rng(0)
    rows = [(s, rng.random() < 0.6, rng.random() < 0.5, *rng.uniform(1, 5, 3)) for s in range(30)]
    c = E.paired(_recs(("learned", rows), ("heuristic", rows)), METHODS)["learned - heuristic"]
    assert c["both_solved"] == sum(r[2] for r in rows)
    for k, v in c["metrics"].items():
        assert (v["difference"], v["lo"], v["hi"], v["verdict"]) == (0.0, 0.0, 0.0, "not resolved"), k


def test_median_per_task_difference_against_numpy():
    """Over the tasks both solved: the median of the per-task differences (not the difference of the medians),
    each method's median, and the interval recomputed here replicate by replicate (the same generator draws)."""
    a = np.array([3.0, 1.0, 4.0, 1.5, 5.0, 9.0, 2.0, 6.0])
    b = np.array([2.0, 7.0, 1.0, 8.0, 2.5, 8.0, 1.0, 0.5])
    rows = lambda t: [(s, 1, 1, t[s], 10 + t[s], 20 + t[s]) for s in range(8)]  # noqa: E731
    # two more tasks only learned solved: not in the timings
    recs = _recs(("learned", rows(a) + [(8, 1, 1, 99.0, 99.0, 99.0), (9, 1, 1, 99.0, 99.0, 99.0)]),
                 ("heuristic", rows(b) + [(8, 0, 0), (9, 1, 0)]))
    c = E.paired(recs, METHODS, n_resamples=500, seed=3)["learned - heuristic"]
    assert c["tasks"] == 10 and c["both_solved"] == 8
    d = a - b
    assert np.median(d) == 1.0 and np.median(a) - np.median(b) == pytest.approx(1.25)  # they differ here
    rng = np.random.default_rng(3)
    boot = [np.median(d[rng.integers(0, 8, 8)]) for _ in range(500)]
    lo, hi = np.quantile(boot, [0.025, 0.975])
    for k, off in (("planning_time", 0.0), ("execution_time", 10.0), ("trajectory_length", 20.0)):
        v = c["metrics"][k]
        assert (v["statistic"], v["over"], v["n"], v["thesis"]) == ("median", "both solved", 8, "learned lower")
        assert v["difference"] == pytest.approx(np.median(d))
        assert (v["median_a"], v["median_b"]) == pytest.approx((np.median(a + off), np.median(b + off)))
        assert (v["lo"], v["hi"]) == pytest.approx((lo, hi), abs=1e-12)
        assert v["verdict"] == ("not resolved" if lo <= 0 <= hi else "held" if hi < 0 else "reversed")
    # learned always 1 s faster: held (the thesis says lower)
    fast = _recs(("learned", rows(a)), ("heuristic", rows(a + 1.0)))
    v = E.paired(fast, METHODS)["learned - heuristic"]["metrics"]["planning_time"]
    assert (v["difference"], v["lo"], v["hi"], v["verdict"]) == pytest.approx((-1.0, -1.0, -1.0, "held"))


def test_both_solved_count_and_fewer_than_two_give_nulls():
    # learned solves seeds 0-9, heuristic the even seeds of 0-15 (of 20): both solved 0, 2, 4, 6, 8
    recs = _recs(("learned", [(s, 1, s < 10) for s in range(20)]),
                 ("heuristic", [(s, 1, s % 2 == 0 and s < 16) for s in range(20)]))
    assert E.paired(recs, METHODS)["learned - heuristic"]["both_solved"] == 5
    one = _recs(("learned", [(0, 1, 1, 2.0, 3.0, 4.0), (1, 1, 0)]),
                ("heuristic", [(0, 1, 1, 1.5, 3.5, 5.0), (1, 0, 0)]))
    c = E.paired(one, METHODS)["learned - heuristic"]
    assert c["both_solved"] == 1
    v = c["metrics"]["planning_time"]
    assert (v["n"], v["difference"], v["lo"], v["hi"], v["verdict"]) == (1, 0.5, None, None, "not resolved")
    assert (v["median_a"], v["median_b"]) == (2.0, 1.5)
    r = c["metrics"]["success_reorient"]  # two tasks: an interval
    assert r["n"] == 2 and r["difference"] == 0.5 and r["lo"] is not None
    none = _recs(("learned", [(0, 1, 0)]), ("heuristic", [(0, 1, 1, 1.0, 1.0, 1.0)]))
    c = E.paired(none, METHODS)["learned - heuristic"]
    assert c["both_solved"] == 0 and c["metrics"]["success"]["lo"] is None  # one task: no interval either
    for k, _ in E.PAIRED_SOLVED:
        v = c["metrics"][k]
        assert (v["n"], v["difference"], v["lo"], v["hi"], v["median_a"], v["median_b"]) == (0, None, None, None,
                                                                                             None, None)
    table = E.paired_table({"i": E.paired(none, METHODS)})
    assert table.count("| i | learned - heuristic |") == 5
    assert "| 0 | - / - | - | learned lower | not resolved |" in table
    assert E.paired({"heuristic": recs["heuristic"]}, ["learned", "heuristic"]) == {}  # the first method missing
    assert E.paired(recs, ["learned"]) == {} and E.paired_table({"i": {}}) == ""


def test_from_records_matches_a_direct_recomputation():
    """Flat records of two tools, shuffled, with a method outside ``methods``: per tool the success differences
    equal the mean of the per-task differences computed here from the records, the timings' the median of the
    per-task differences over the tasks both solved; the markdown has a row per tool and metric."""
    rng = np.random.default_rng(7)
    flat = []
    for tool, p in (("i", (0.7, 0.3)), ("l", (0.6, 0.45))):
        for s in range(60):
            for m, q in zip(METHODS, p):
                ok = rng.random() < q
                flat.append(_rec(s, m, ok or rng.random() < 0.2, ok, *rng.uniform(1, 8, 3), tool=tool))
            flat.append(_rec(s, "oracle", 1, 1, tool=tool))
    order = rng.permutation(len(flat))
    got = E.paired_from_records([flat[i] for i in order], METHODS, n_resamples=300)
    assert list(got) == [flat[order[0]]["tool"], "l" if flat[order[0]]["tool"] == "i" else "i"]
    for tool in ("i", "l"):
        c = got[tool]["learned - heuristic"]
        by = {(r["method"], r["seed"]): r for r in flat if r["tool"] == tool}
        for k in ("success", "success_reorient"):
            want = np.mean([float(by["learned", s][k]) - float(by["heuristic", s][k]) for s in range(60)])
            assert c["metrics"][k]["difference"] == pytest.approx(want, abs=1e-12)
            assert c["metrics"][k]["lo"] <= want <= c["metrics"][k]["hi"]
        both = [s for s in range(60) if by["learned", s]["success"] and by["heuristic", s]["success"]]
        assert c["both_solved"] == len(both) >= 2
        for k, _ in E.PAIRED_SOLVED:
            want = np.median([by["learned", s][k] - by["heuristic", s][k] for s in both])
            assert c["metrics"][k]["difference"] == pytest.approx(want, abs=1e-12)
        # the per-tool function on that tool's records gives the same
        recs = {m: [r for r in flat if r["tool"] == tool and r["method"] == m] for m in METHODS}
        assert E.paired(recs, METHODS, n_resamples=300) == got[tool]
    table = E.paired_table(got)
    assert "300 resamples, seed 0" in table.splitlines()[0]
    assert all(table.count(f"| {t} | learned - heuristic |") == 5 for t in ("i", "l"))
    with pytest.raises(ValueError, match="two records of learned for task seed 0"):
        E.paired_from_records(flat + [flat[0]], METHODS)
