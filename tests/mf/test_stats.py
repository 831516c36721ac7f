"""Paired bootstrap intervals (mf.stats): known answers (constant difference, normal mean), pairing, clusters; the
thesis verdicts and paired_difference (mean, median per-instance difference, fewer than two instances)."""

import numpy as np
import pytest

from mf import metrics
from mf import stats


def test_constant_difference_gives_zero_width_interval():
    rng = np.random.default_rng(0)
    b = rng.uniform(0, 0.1, 300)
    r = stats.paired_bootstrap(b + 0.01, b, n_boot=200, seed=1)
    assert r["estimate"] == pytest.approx(0.01, abs=1e-12)
    assert r["lo"] == pytest.approx(0.01, abs=1e-12) and r["hi"] == pytest.approx(0.01, abs=1e-12)
    assert r["p_le_0"] == 0.0 and r["n"] == 300


def test_normal_mean_matches_the_analytic_interval():
    rng = np.random.default_rng(2)
    n = 2000
    d = rng.normal(0.3, 1.0, n)
    r = stats.paired_bootstrap(d, np.zeros(n), n_boot=2000, seed=3)
    half = 1.959964 * d.std(ddof=1) / np.sqrt(n)
    assert r["estimate"] == pytest.approx(d.mean(), abs=1e-12)
    assert r["lo"] == pytest.approx(d.mean() - half, abs=0.15 * half)
    assert r["hi"] == pytest.approx(d.mean() + half, abs=0.15 * half)
    # the same seed gives the same interval, another seed a close one
    assert stats.paired_bootstrap(d, np.zeros(n), n_boot=2000, seed=3) == r
    r2 = stats.paired_bootstrap(d, np.zeros(n), n_boot=2000, seed=4)
    assert abs(r2["hi"] - r2["lo"] - 2 * half) < 0.15 * half


def test_pairing_narrows_the_interval_and_clusters_widen_it():
    rng = np.random.default_rng(5)
    base = rng.uniform(0, 0.1, 400)  # a shared per-instance difficulty
    a, b = base + rng.normal(0, 0.002, 400), base + 0.003 + rng.normal(0, 0.002, 400)
    r = stats.paired_bootstrap(a, b, n_boot=500, seed=0)
    # paired: the spread is that of the 0.002-noise difference, far below the 0.1-wide difficulty spread
    assert r["hi"] - r["lo"] < 4 * 1.96 * 0.0029 / np.sqrt(400) and r["hi"] < 0
    # 40 clusters of 10 identical instances: the cluster bootstrap is as wide as 40 independent instances
    a_c, b_c = np.repeat(a[:40], 10), np.repeat(b[:40], 10)
    inst_w = stats.paired_bootstrap(a_c, b_c, n_boot=500, seed=0)
    clus_w = stats.paired_bootstrap(a_c, b_c, n_boot=500, seed=0, clusters=np.repeat(np.arange(40), 10))
    assert (clus_w["hi"] - clus_w["lo"]) > 2 * (inst_w["hi"] - inst_w["lo"])


def test_auc_statistics_and_bad_input():
    rng = np.random.default_rng(6)
    e = rng.uniform(0, 0.12, 200)
    cid = rng.integers(0, 3, 200)
    idx = np.arange(200)
    assert stats.auc_stat()(e, idx) == metrics.auc(e)
    assert stats.class_averaged_auc_stat(cid)(e, idx) == metrics.class_averaged_auc(e, cid)[0]
    r = stats.paired_bootstrap(e * 0.5, e, stats.auc_stat(), n_boot=100, seed=0)
    assert r["lo"] > 0 and r["lo"] <= r["estimate"] <= r["hi"]
    with pytest.raises(ValueError, match="one length"):
        stats.paired_bootstrap(e, e[:5])
    with pytest.raises(ValueError, match="level must be in"):
        stats.paired_bootstrap(e, e, level=1.5)


def test_verdict_and_paired_difference():
    assert [stats.verdict(lo, hi) for lo, hi in ((0.1, 0.3), (-0.3, -0.1), (-0.1, 0.1), (0.0, 0.2))] == [
        "held", "reversed", "not resolved", "not resolved"]  # excludes 0: strictly
    assert [stats.verdict(lo, hi, -1) for lo, hi in ((0.1, 0.3), (-0.3, -0.1), (-0.1, 0.1))] == [
        "reversed", "held", "not resolved"]
    assert stats.verdict(None, None) == stats.verdict(float("nan"), 1.0) == "not resolved"
    with pytest.raises(ValueError, match="direction must be 1 or -1"):
        stats.verdict(0.1, 0.2, 0)
    a = np.array([5.0, 1.0, 2.0, 8.0, 3.0])
    b = np.array([1.0, 2.0, 0.0, 4.0, 9.0])  # differences 4, -1, 2, 4, -6: median 2 (the medians' difference: 1)
    d = a - b
    assert np.median(a) - np.median(b) == 1.0
    r = stats.paired_difference(a, b, "median", n_boot=300, seed=2)
    rng = np.random.default_rng(2)  # the same draws as paired_bootstrap's
    boot = [np.median(d[rng.integers(0, 5, 5)]) for _ in range(300)]
    assert r["difference"] == np.median(d) == 2.0 and r["n"] == 5
    assert (r["lo"], r["hi"]) == pytest.approx(tuple(np.quantile(boot, [0.025, 0.975])), abs=1e-12)
    m = stats.paired_difference(a, b, n_boot=300, seed=2)
    assert m["difference"] == pytest.approx(a.mean() - b.mean())
    assert m == {**stats.paired_difference(a, b, "mean", 1, 300, 2), "verdict": stats.verdict(m["lo"], m["hi"])}
    assert stats.paired_difference(a + 1, a, "median")["verdict"] == "held"
    assert stats.paired_difference(a + 1, a, "median", -1)["verdict"] == "reversed"
    assert stats.paired_difference([2.0], [0.5], "median") == {"n": 1, "difference": 1.5, "lo": None, "hi": None,
                                                               "verdict": "not resolved"}
    assert stats.paired_difference([], [])["difference"] is None
    with pytest.raises(ValueError, match="statistic must be 'mean' or 'median'"):
        stats.paired_difference(a, b, "mode")
