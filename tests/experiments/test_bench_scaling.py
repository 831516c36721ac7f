"""experiments.bench_scaling end to end on 2 fake CPU devices, tiny: piles (a gen_piles process per device), piles
with the MJX-JAX batch split over one process's devices, and data-parallel pose-network steps; every reported
number is recomputed from the others, the table and the JSON agree. (train_dqn: tests/sim/test_distributed.py.)

The compile-bound tasks run as two concurrent bench_scaling processes (generation | training), CI's 2 cores both
busy."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_bench_scaling_piles_sharded_and_posenet_end_to_end(tmp_path):
    flags = "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0 " \
            "--xla_llvm_disable_expensive_passes=true"  # CPU compile time / 2
    common = ["devices=[1,2,4]", f"xla_flags={flags}", "piles.per_device=1", "piles.batch=1",
              "piles.extra=[drop_steps=50,settle_steps=50,rest_seconds=0,max_retries=0,workers=1,nthread=1]",
              "train.steps=1", "posenet.variant=densefusion"]
    runs = {"gen": "[piles,piles_sharded]", "train": "[train_posenet]"}
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    env.update(PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    procs = {}
    for name, tasks in runs.items():
        args = [f"out={tmp_path / name}", f"tasks={tasks}", *common]
        code = f"from experiments import bench_scaling\nbench_scaling.main({args!r})\n"
        procs[name] = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True)
    for name, p in procs.items():
        out, _ = p.communicate(timeout=400)
        assert p.returncode == 0, f"{name}:\n{out[-6000:]}"
    summaries = {name: json.loads((tmp_path / name / "summary.json").read_text()) for name in runs}
    assert [s["n_devices"] for s in summaries.values()] == [2, 2]  # 4 left out: more than JAX sees
    rows = summaries["gen"]["rows"] + summaries["train"]["rows"]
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
    for name, task, k, work in (("gen", "piles_sharded", 2, 2), ("train", "train_posenet", 2, 4)):
        table = (tmp_path / name / "table.md").read_text()
        assert table.startswith("device: cpu x2") or "x2" in table.splitlines()[0]
        assert f"| {task} | {k} | {work} |" in table
        assert not (tmp_path / name / "work").exists()  # the generated piles are removed
