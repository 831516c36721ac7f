"""gen_safepicking_piles at tiny size: shards record their backend, a rerun with a larger n resumes (finished shards
untouched), a bad backend is one paragraph."""

import json

from tests.experiments.test_harness import run_script


def test_gen_safepicking_piles_resumes_and_records_backend(tmp_path):
    out = tmp_path / "piles"
    args = [f"out={out}", "batch=1", "objects_per_pile=2", "nthread=1", "backend=mujoco"]
    r = run_script("gen_safepicking_piles", *args, "n=2", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    first = {p.name: p.stat().st_mtime_ns for p in out.glob("piles_*.npz")}
    assert sorted(first) == ["piles_00000.npz", "piles_00001.npz"]
    r = run_script("gen_safepicking_piles", *args, "n=3", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "3 piles" in r.stdout
    items = json.loads((out / "manifest.json").read_text())["items"]
    assert sorted(items) == ["piles_00000.npz", "piles_00001.npz", "piles_00002.npz"]
    assert {v["backend"] for v in items.values()} == {"native"} and [items[k]["start"] for k in sorted(items)] == [0, 1, 2]
    assert all((out / k).stat().st_mtime_ns == t for k, t in first.items())  # resumed: not rewritten
    r = run_script("gen_safepicking_piles", f"out={tmp_path / 'x'}", "n=1", "backend=gpu", cwd=tmp_path)
    assert r.returncode == 2 and "backend" in r.stderr and "Traceback" not in r.stderr
