"""experiments.bench_scaling end to end on 2 fake CPU devices, tiny: piles (a gen_piles process per device), piles
with the MJX-JAX batch split over one process's devices, and data-parallel pose-network steps; every reported
number is recomputed from the others, the table and the JSON agree. (train_dqn: tests/sim/test_distributed.py.)"""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_bench_scaling_piles_sharded_and_posenet_end_to_end(tmp_path):
    out = tmp_path / "bench"
    flags = "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0 " \
            "--xla_llvm_disable_expensive_passes=true"  # CPU compile time / 2
    args = [f"out={out}", "devices=[1,2,4]", "tasks=[piles,piles_sharded,train_posenet]", f"xla_flags={flags}",
            "piles.per_device=1", "piles.batch=1", "piles.extra=[drop_steps=50,settle_steps=50,rest_seconds=0,"
            "max_retries=0,workers=1,nthread=1]", "train.steps=1", "posenet.variant=densefusion"]
    code = f"from experiments import bench_scaling\nbench_scaling.main({args!r})\n"
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    env.update(PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=ROOT, capture_output=True,
                       text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["n_devices"] == 2  # 4 left out: more than JAX sees
    rows = s["rows"]
    assert [(r["task"], r["devices"], r["work"]) for r in rows] == [
        ("piles", 1, 1), ("piles", 2, 2), ("piles_sharded", 1, 1), ("piles_sharded", 2, 2), ("train_posenet", 1, 2),
        ("train_posenet", 2, 4)]
    assert {r["backend"] for r in rows if r["task"] == "piles"} == {"mujoco"}
    assert {r["backend"] for r in rows if r["task"] == "piles_sharded"} == {"mjx/grouped"}
    for task in ("piles", "piles_sharded", "train_posenet"):
        one, two = (r for r in rows if r["task"] == task)
        assert two["efficiency"] == pytest.approx(two["rate"] / (2 * one["rate"])) and one["efficiency"] == 1.0
    for r in rows:  # rates recomputed from work and seconds
        if r["unit"] == "piles/s":
            assert r["rate"] == pytest.approx(r["work"] / r["seconds"]) and r["sim_seconds_summed"] > 0
        else:
            assert r["rate"] == pytest.approx(1 / r["seconds"]) and r["samples_per_s"] == pytest.approx(
                r["work"] / r["seconds"])
    table = (out / "table.md").read_text()
    assert table.startswith("device: cpu x2") or "x2" in table.splitlines()[0]
    for task, k, work in (("piles_sharded", 2, 2), ("train_posenet", 2, 4)):
        assert f"| {task} | {k} | {work} |" in table
    assert not (out / "work").exists()  # the generated piles are removed
