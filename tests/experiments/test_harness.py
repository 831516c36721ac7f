"""The script harness (experiments/harness.py) as a user meets it: real scripts run in subprocesses, tiny sizes.

--help on every script, user mistakes as one paragraph with exit code 2, Ctrl-C as one line with exit code 130
(workers quiet), no EGL teardown noise after an error, progress reported on a non-terminal, table rounding.
"""

import io
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

import configs
from experiments import config as cf
from experiments import harness
from sim import io as sio

ROOT = pathlib.Path(__file__).resolve().parents[2]


def run_script(name, *args, cwd, timeout=240):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", f"experiments.{name}", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("name", configs.names())
def test_help_lists_every_key_with_default_and_meaning(name, tmp_path):
    r = run_script(name, "--help", cwd=tmp_path)  # from another folder: configs are found as package data
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and r.stdout.startswith(f"usage: python -m experiments.{name}")
    lines = r.stdout.splitlines()
    raw, text = cf.load_yaml(name)
    _, entries = harness._yaml_comments(text)
    meaning = dict(e for e in entries if e[0] is not None)
    for key in cf.valid_keys(cf.schema(name)):
        line = next((ln for ln in lines if ln.strip().startswith((f"{key} = ", f"{key}.*"))), None)
        assert line is not None, f"--help of {name} does not list {key}"
        if meaning.get(key):
            assert meaning[key] in line, (key, line)
    assert len(lines) > len(cf.valid_keys(cf.schema(name)))


def _assert_one_paragraph(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr
    err = r.stderr[r.stderr.index("gen_piles: error:"):] if "gen_piles: error:" in r.stderr else r.stderr
    assert len(err.strip().splitlines()) <= 8, err
    for n in needles:
        assert n in err, (n, err)


def test_user_errors_are_one_paragraph_exit_2(tmp_path):
    r = run_script("gen_piles", "bogus=1", cwd=tmp_path)
    _assert_one_paragraph(r, "gen_piles: error: unknown config key 'bogus'; valid keys: ", "objects_per_pile", "--help")
    r = run_script("gen_piles", "n=-3", f"out={tmp_path / 'o'}", cwd=tmp_path)
    _assert_one_paragraph(r, "n must be >= 1")
    (tmp_path / "empty").mkdir()
    r = run_script("gen_piles", "objects=ycb", "objects_dir=empty", f"out={tmp_path / 'o'}", cwd=tmp_path)
    _assert_one_paragraph(r, "objects_dir='empty' is empty")
    assert not (tmp_path / "o").exists()  # nothing written for a rejected job


def test_unexpected_errors_keep_their_traceback(monkeypatch):
    """Only user mistakes are shortened: a bug (RuntimeError here) propagates with its traceback."""
    def boom(cfg):
        raise RuntimeError("a bug")

    monkeypatch.setattr(sys, "argv", ["bench_geo", "repeats=1"])
    with pytest.raises(RuntimeError, match="a bug"):
        harness.main("bench_geo", boom)
    monkeypatch.setattr(sys, "argv", ["bench_geo", "repeats=x"])
    with pytest.raises(SystemExit) as e:
        harness.main("bench_geo", boom)
    assert e.value.code == 2
    with pytest.raises(cf.ConfigError, match="repeats: expected an int"):  # a list (tests, scripts): raises
        harness.main("bench_geo", boom, ["repeats=x"])


def _sigint_state(pid: int) -> dict:
    """Whether process ``pid`` blocks, ignores, catches or has pending SIGINT (its main thread, /proc on Linux)."""
    try:
        lines = pathlib.Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError as e:
        return {"error": str(e)}
    bit = 1 << (signal.SIGINT - 1)
    return {k: bool(int(v, 16) & bit) for k, v in (ln.split(":\t") for ln in lines
            if ln.startswith(("SigPnd", "ShdPnd", "SigBlk", "SigIgn", "SigCgt")))}


def test_ctrl_c_one_line_workers_quiet_and_resumable(tmp_path):
    """SIGINT to the whole process group (as a terminal's Ctrl-C) while two worker processes run: one line, no
    traceback from the parent or the workers, exit 130; the finished shards stay and a rerun resumes."""
    out = tmp_path / "piles"
    # 60 shards (~10 s of work even on a fast CPU), so the interrupt, sent once the manifest lists a shard, lands mid-run
    args = [f"out={out}", "n=120", "batch=2", "classes=[2,3]", "objects_per_pile=2", "render_size=32",
            "contact_sheet=0", "workers=2", "nthread=1"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    # started as from an interactive shell: SIGINT at its default, whatever this process inherited (a test run
    # started in the background by a non-interactive shell, `cmd &`, ignores SIGINT, and that survives exec)
    p = subprocess.Popen([sys.executable, "-m", "experiments.gen_piles", *args], cwd=tmp_path, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    man = out / "manifest.json"
    t0 = time.time()
    while time.time() - t0 < 180 and p.poll() is None:
        if man.exists() and json.loads(man.read_text())["items"]:
            break
        time.sleep(0.2)
    assert p.poll() is None, p.communicate()[1][-2000:]
    before = _sigint_state(p.pid)  # the job must catch SIGINT (not ignore or block it) when the signal is sent
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, (f"SIGINT state of the job when the signal was sent: {before}; this test process: "
                                 f"{_sigint_state(os.getpid())}; 'Exception ignored' in its stderr: "
                                 f"{'Exception ignored' in err}; stderr head: {err[:1500]} ... tail: {err[-1500:]}")
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1] == harness.INTERRUPTED_RESUMABLE
    done = json.loads(man.read_text())["items"]
    assert 1 <= len(done) < 60 and all((out / k).exists() for k in done)


def test_demo_bad_target_exits_cleanly(tmp_path):
    """The renderer of the failed pile is released before exit: no EGL teardown errors after the message."""
    r = run_script("demo_pick_place", "target=foo", f"out={tmp_path / 'demo'}", "n_objects=3", "width=64",
                   "height=48", "video=false", cwd=tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "target 'foo' is not in this pile" in r.stderr
    assert "Traceback" not in r.stderr and "EGL" not in r.stderr and "Exception ignored" not in r.stderr, r.stderr


def test_progress_reported_on_a_non_terminal():
    buf = io.StringIO()  # not a TTY (a log file, a pipe)
    for _ in sio.progress(range(3), desc="hulls", file=buf, mininterval=0):
        pass
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue() and any("3/3" in ln for ln in lines) and any("0/3" in ln for ln in lines)
    off = io.StringIO()
    for _ in sio.progress(range(3), file=off, disable=True):
        pass
    assert off.getvalue() == ""


def test_hull_building_uses_the_reporting_bar():
    src = (ROOT / "sim" / "objects.py").read_text()
    assert "disable=None" not in src and "progress(" in src


def test_table_rounds_floats():
    t = harness.table([{"a": 0.26969097400001374, "b": 123456.7, "c": "x", "d": 1.5e-5, "e": None, "f": 3}])
    assert t.splitlines()[-1] == "| 0.2697 | 123457 | x | 1.500e-05 | - | 3 |"
    t = harness.table([{"k": 1, "z": 2.0}], ["k"], extra=True)
    assert t.splitlines()[-1] == "| 1 | z=2 |"


def test_hardware_record():
    hw = harness.hardware()
    assert hw["cpu_cores"] == os.cpu_count() and hw["device"].startswith("cpu") and hw["jax"] and hw["mujoco"]
    assert set(hw) >= {"cpu", "n_devices", "warp", "xla_flags", "date", "host"}


def test_rendering_default_and_data_ignored():
    assert os.environ["MUJOCO_GL"] in ("egl", "osmesa", "glfw")
    assert "/data/" in (ROOT / ".gitignore").read_text().splitlines()
