"""experiments.gen_reorient_labels end to end at tiny size: both label kinds, resume (a second run adds nothing, a
killed run loses nothing), and user mistakes as one paragraph (unknown tool / face, empty pile folder, no label)."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from experiments import gen_reorient_labels as gen
from skills.safepicking import piles as sp
from tests.experiments.test_harness import ROOT, run_script

TINY = ["seeds=[0,3]", "samples_per_seed=3", "seeds_per_shard=1", "workers=1", "backend=mujoco", "simplify_time=0.1"]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("reorient_labels")
    sp.generate_to_folder(d / "piles", 2, batch=2)
    return d


def _items(out):
    return json.loads((pathlib.Path(out) / "manifest.json").read_text())["items"]


def test_end_to_end_and_second_run_adds_nothing(work):
    out = work / "a"
    args = [f"out={out}", f"piles={work / 'piles'}", f"compile_cache={work / 'cc'}", *TINY]
    r = run_script("gen_reorient_labels", *args, cwd=work, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    items = _items(out)
    assert sorted(items) == [f"{k}_{i:05d}.npz" for k in ("pose", "waypoint") for i in range(3)]
    for kind in ("pose", "waypoint"):
        lab = gen.read_labels(out, kind)
        n = len(lab["seed"])
        assert n == sum(v["samples"] for k, v in items.items() if k.startswith(kind))
        assert set(lab["task_seed"].tolist()) == {0, 1, 2} and lab["task_pile_poses"].shape[1:] == (8, 7)
        ok = lab["task_status"] == 0
        assert n == 3 * ok.sum() and set(lab["seed"].tolist()) == set(lab["task_seed"][ok].tolist())
        assert lab["grasp"].shape == (n, 6) and lab["reorient_pose"].shape == (n, 7)
        assert f"{kind}: {n} samples" in r.stdout
    pose, wp = gen.read_labels(out, "pose"), gen.read_labels(out, "waypoint")
    np.testing.assert_array_equal(pose["label"], pose["settled"] & pose["ik_ok"] & pose["collision_free"])
    assert np.all(wp["reorientable"] <= wp["placable"]) and np.all(wp["placable"] <= wp["graspable"])
    assert wp["path_offset"][-1] == len(wp["transport"]) and len(wp["path_offset"]) == len(wp["seed"]) + 1
    # the same job again (in-process: nothing to compute): nothing to do, no shard rewritten
    mtimes = {k: (out / k).stat().st_mtime_ns for k in items}
    again = gen.main([a for a in args if not a.startswith("compile_cache=")] + [f"compile_cache={work / 'cc'}"])
    assert again["new_shards"] == 0 and again["pose"]["samples"] == len(pose["seed"])
    assert _items(out) == items and {k: (out / k).stat().st_mtime_ns for k in items} == mtimes


def test_killed_run_loses_nothing(work):
    """Killed (SIGKILL) after its first shard: the rerun finishes the job; its shards equal an uninterrupted run's."""
    ref = work / "a"
    if not (ref / "manifest.json").exists():
        pytest.skip("needs the end-to-end run's output")
    out = work / "b"
    args = [f"out={out}", f"piles={work / 'piles'}", f"compile_cache={work / 'cc'}", "kinds=[pose]", *TINY]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    p = subprocess.Popen([sys.executable, "-m", "experiments.gen_reorient_labels", *args], cwd=work, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0, n_at_kill = time.time(), None
    try:
        while time.time() - t0 < 300 and p.poll() is None:
            if (out / "manifest.json").exists() and _items(out):
                n_at_kill = len(_items(out))
                p.send_signal(signal.SIGKILL)
                break
            time.sleep(0.05)
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
    assert n_at_kill is not None and n_at_kill < 3, n_at_kill
    done = gen.main(args)  # the rerun, in-process (same code path as the command line, no second start-up)
    assert done["new_shards"] == 3 - n_at_kill
    assert sorted(_items(out)) == [f"pose_{i:05d}.npz" for i in range(3)]
    assert not list(out.glob(".*.tmp"))
    for i in range(3):
        a, b = np.load(ref / f"pose_{i:05d}.npz"), np.load(out / f"pose_{i:05d}.npz")
        assert sorted(a.files) == sorted(b.files)
        for f in a.files:
            if a[f].dtype.kind == "f":
                np.testing.assert_allclose(a[f], b[f], atol=1e-4, err_msg=f)
            else:
                np.testing.assert_array_equal(a[f], b[f], err_msg=f)


def test_waypoint_workers_ctrl_c_then_resume(work):
    """workers=2 (spawned processes): Ctrl-C to the process group after the first waypoint shard gives one line and
    exit 130 with no worker traceback; the rerun finishes the job with the tasks of the one-process run (the plans
    themselves follow OMPL's unseeded paths)."""
    ref = work / "a"
    if not (ref / "manifest.json").exists():
        pytest.skip("needs the end-to-end run's output")
    from experiments import harness

    out = work / "w2"
    args = [f"out={out}", f"piles={work / 'piles'}", f"compile_cache={work / 'cc'}", "kinds=[waypoint]",
            *[a for a in TINY if not a.startswith("workers=")], "workers=2"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    p = subprocess.Popen([sys.executable, "-m", "experiments.gen_reorient_labels", *args], cwd=work, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as from a shell
    t0 = time.time()
    while time.time() - t0 < 400 and p.poll() is None and not ((out / "manifest.json").exists() and _items(out)):
        time.sleep(0.1)
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=120)
    n_done = len(_items(out))
    if n_done < 3:  # interrupted before the end (on a fast machine the last shards may come first)
        assert p.returncode == 130, err[-2000:]
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
        assert err.strip().splitlines()[-1] == harness.INTERRUPTED_RESUMABLE
    done = gen.main(args)
    assert done["new_shards"] == 3 - n_done and sorted(_items(out)) == [f"waypoint_{i:05d}.npz" for i in range(3)]
    for i in range(3):
        a, b = np.load(ref / f"waypoint_{i:05d}.npz"), np.load(out / f"waypoint_{i:05d}.npz")
        for f in ("task_seed", "task_status", "task_pile_id", "task_target", "task_face"):
            np.testing.assert_array_equal(a[f], b[f], err_msg=f)


def _one_paragraph(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    err = r.stderr[r.stderr.index("gen_reorient_labels: error:"):]
    assert len(err.strip().splitlines()) <= 8, err
    for n in needles:
        assert n in err, (n, err)


def test_user_errors_are_one_paragraph(work, tmp_path):
    piles = f"piles={work / 'piles'}"
    r = run_script("gen_reorient_labels", f"out={tmp_path / 'o'}", piles, "tool=x", cwd=tmp_path)
    _one_paragraph(r, "unknown suction tool 'x'")
    assert not (tmp_path / "o").exists()  # nothing written for a rejected job
    # the same checks in-process (a list argv raises the error the command line prints as one paragraph)
    with pytest.raises(ValueError, match="unknown shelf goal face 'top'; valid faces: front, right, left"):
        gen.main([f"out={tmp_path / 'o'}", piles, "faces=[front,top]"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no pile shards .* missing or empty"):
        gen.main([f"out={tmp_path / 'o'}", f"piles={tmp_path / 'empty'}"])
    assert not (tmp_path / "o").exists()
    # piles without any visible target: every task is counted as no_target and the job says there is no label
    z = dict(np.load(work / "piles" / "piles_00000.npz"))
    z["visibility"] = np.full_like(z["visibility"], 0.5)
    (tmp_path / "hidden").mkdir()
    np.savez(tmp_path / "hidden" / "piles_00000.npz", **z)
    with pytest.raises(ValueError, match="no pose labels.*'no_target': 3.*visibility > 0.95"):
        gen.main([f"out={tmp_path / 'h'}", f"piles={tmp_path / 'hidden'}", *TINY])
    assert _items(tmp_path / "h")  # the (empty) shards are recorded: the count of rejected tasks is kept
    with pytest.raises(FileNotFoundError, match="no waypoint label shards"):
        gen.read_labels(tmp_path / "empty", "waypoint")
