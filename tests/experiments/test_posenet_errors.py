"""Pose-network scripts on bad input, as a user meets them (subprocesses, exit code 2, one paragraph): a variant
name typo, a dataset of another object set than the one asked for, a missing split."""

import json

from tests.experiments.test_harness import run_script


def _check(r, name, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    err = r.stderr[r.stderr.index(f"{name}: error:"):]
    assert len(err.strip().splitlines()) <= 8, err
    err = " ".join(err.split())  # the harness wraps the paragraph
    for n in needles:
        assert n in err, (n, err)


def _fake_dataset(root, objects, splits):
    """A manifest only (the checks run before any frame is read)."""
    root.mkdir()
    items = {f"{i:08d}/00000000": {"split": s, "class_ids": [1], "visibility": [1.0], "visible_pixels": [500]}
             for i, s in enumerate(splits)}
    (root / "manifest.json").write_text(json.dumps({"items": items, "meta": {"objects": objects}}))
    return root


def test_variant_typo_lists_the_valid_ones(tmp_path):
    r = run_script("train_posenet", "variants=[morefusoin]", "gen.enabled=false", cwd=tmp_path)
    _check(r, "train_posenet", "unknown variant 'morefusoin'", "morefusion-occ", "densefusion")
    r = run_script("eval_posenet", "variants=[densfusion]", cwd=tmp_path)
    _check(r, "eval_posenet", "unknown variant 'densfusion'", "morefusion-occ")


def test_dataset_of_another_object_set_and_missing_split(tmp_path):
    ds = _fake_dataset(tmp_path / "ds_ycb", "ycb", ["train", "val"])
    r = run_script("train_posenet", f"dataset={ds}", "gen.enabled=false", cwd=tmp_path)
    _check(r, "train_posenet", "generated with objects=ycb, but objects=primitives", "pass objects=ycb")
    ds = _fake_dataset(tmp_path / "ds_train_only", "primitives", ["train"])
    r = run_script("eval_posenet", f"dataset={ds}", cwd=tmp_path)
    _check(r, "eval_posenet", "has no 'val' frames", "generate more scenes")
