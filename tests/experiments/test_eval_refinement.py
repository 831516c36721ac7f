"""The refinement experiment end to end at tiny size: a real generated dataset (experiments.gen_dataset: real
piles, real rendering), real fusion, ICP, ICC and metrics."""

import json

import cv2
import numpy as np
import pytest

from experiments import eval_refinement as er
from experiments import gen_dataset as gd
from experiments.config import ConfigError, load_config


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    cfg = load_config("gen_dataset", [f"out={root}", "scenes=1", "frames=3", "width=160", "height=120",
                                      "objects_per_pile=3,3", "seed=1", "progress=false"]).to_dict()
    gd.generate(cfg)
    return root


def test_eval_refinement_tiny(tiny_dataset, tmp_path):
    out = tmp_path / "eval"
    args = [f"dataset={tiny_dataset}", f"out={out}", "frames=3", "scenes=1", "icc_points=300", "eval_points=300",
            "icp_model_points=300", "icp_scene_points=600", "bg_dim=32", "n_png=1", "progress=false",
            "noise_rot_deg=10", "noise_trans=0.015"]
    res = er.main(args)
    recs = res["records"]
    assert 1 <= len(recs) <= 3
    for r in recs:
        assert 0.0 <= r["visibility"] <= 1.0
        for m in er.METHODS:
            assert np.isfinite(r[f"add_or_adds/{m}"]) and r[f"add_or_adds/{m}"] >= 0
    mean = {m: np.mean([r[f"add_or_adds/{m}"] for r in recs]) for m in er.METHODS}
    assert mean["none"] > 0.005  # the perturbation is real
    assert mean["icc+icp"] < mean["none"]  # refinement helps
    assert mean["icc"] < mean["none"]
    man = json.loads((out / "manifest.json").read_text())
    info = man["items"]["00000000"]["icc"]
    assert info["loss_final"] < info["loss_init"] and 1 <= info["iters"] <= 30
    rows = {r["group"]: r for r in res["summary"]["rows"]}
    assert rows["all"]["n"] == len(recs)
    assert sum(r["n"] for g, r in rows.items() if g != "all") == len(recs)  # bins partition the objects
    assert 0 <= rows["all"]["add_s/icc+icp"] <= 1
    assert res["frames_fused"] == {"00000000": 3}
    table = (out / "table.md").read_text()
    assert "ADD-S AUC icc+icp" in table
    png = cv2.imread(str(out / "png" / "scene_00000000.png"))
    assert png.shape == (120, 5 * 160, 3)
    # resume: the finished scene is not recomputed, same records
    res2 = er.main(args)
    assert res2["records"] == recs


def test_bad_config(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match="methods"):
        er.main([f"dataset={tiny_dataset}", f"out={tmp_path}", "methods=[foo]"])
    with pytest.raises(ConfigError, match="unknown config key"):
        er.main([f"dataset={tiny_dataset}", "nonsense=1"])
    # more views asked than the scenes have: a clear error, not a silent fusion of fewer views
    with pytest.raises(ValueError, match=r"frames=15 views per scene were asked, but 1 scene\(s\) .* have fewer "
                                         r"\(0: 3\); pass frames=3"):
        er.main([f"dataset={tiny_dataset}", f"out={tmp_path / 'f15'}", "frames=15"])
    with pytest.raises(ValueError, match="frames must be >= 1"):
        er.main([f"dataset={tiny_dataset}", f"out={tmp_path / 'f0'}", "frames=0"])
    with pytest.raises(ValueError, match="not a dataset folder"):
        er.main([f"dataset={tmp_path}", f"out={tmp_path / 'o'}"])
