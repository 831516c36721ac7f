"""Jobs over several devices and processes (sim.distributed, ShardedOutput parts, mf.learning meshes).

Fake devices (``--xla_force_host_platform_device_count``) must be set before JAX starts, so every multi-device case
runs in its own Python subprocess; the two-process cases start two real ``jax.distributed`` processes on localhost.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from experiments import gen_piles
from sim import distributed
from sim import io as sio

ROOT = pathlib.Path(__file__).resolve().parents[2]
# tiny native-MuJoCo piles: 2 objects, short drop / settle, no renders
PILE_ARGS = ["objects_per_pile=2", "backend=mujoco", "render=false", "contact_sheet=0", "workers=1", "nthread=1",
             "drop_steps=150", "settle_steps=150", "seed=3"]


def _env(devices: int = 1) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    for k in (distributed.ENV_COORDINATOR, distributed.ENV_NUM_PROCESSES, distributed.ENV_PROCESS_ID):
        env.pop(k, None)
    return env


def _fast_env(devices: int) -> dict:
    env = _env(devices)  # CPU compile time / 2 (the same options for both layouts)
    env["XLA_FLAGS"] += " --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    return env


def _python(code: str, devices: int, timeout: float = 300) -> str:
    env = _fast_env(devices)
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=ROOT, capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout


def _gen_piles(out, *args) -> list[str]:
    return [sys.executable, "-m", "experiments.gen_piles", f"out={out}", *PILE_ARGS, *args]


def _piles(out: pathlib.Path) -> dict[str, np.ndarray]:
    m = json.loads((out / "manifest.json").read_text())
    keys = sorted(m["items"])
    parts = [dict(np.load(out / k)) for k in keys]
    return {f: np.concatenate([p[f] for p in parts]) for f in parts[0]}


def _assert_same_piles(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for f in a:  # the same backend, the same (seed, pile index): the same numbers
        np.testing.assert_array_equal(a[f], b[f], err_msg=f)


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """The reference: 8 piles, 2 per shard, one process."""
    out = tmp_path_factory.mktemp("one") / "piles"
    gen_piles.main(_gen_piles(out, "n=8", "batch=2")[3:])
    return _piles(out)


# ------------------------------------------------------------------------------------------------ shard assignment


def test_process_shards_partition_and_settings(monkeypatch):
    topos = [distributed.Topology(p, 3, False) for p in range(3)]
    got = [distributed.process_shards(10, t) for t in topos]
    assert got == [[0, 3, 6, 9], [1, 4, 7], [2, 5, 8]]
    assert sorted(sum(got, [])) == list(range(10))
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "4")
    monkeypatch.setenv(distributed.ENV_PROCESS_ID, "2")
    monkeypatch.setenv(distributed.ENV_COORDINATOR, "10.0.0.1:1234")
    assert distributed.resolve(distributed.DistSettings()) == ("10.0.0.1:1234", 4, 2)
    assert distributed.resolve(distributed.DistSettings(num_processes=2, process_id=0)) == ("10.0.0.1:1234", 2, 0)
    monkeypatch.setenv(distributed.ENV_PROCESS_ID, "4")
    with pytest.raises(ValueError, match=r"process_id 4 must be in \[0, num_processes=4\)"):
        distributed.resolve(distributed.DistSettings())
    t = distributed.initialize(distributed.DistSettings(num_processes=2, process_id=1))  # no runtime started
    assert (t.process_id, t.num_processes, t.runtime, t.part) == (1, 2, False, 1)


def test_sharded_output_parts_merge(tmp_path):
    a = sio.ShardedOutput(tmp_path, {"job": 1}, part=0)
    b = sio.ShardedOutput(tmp_path, {"job": 1}, part=1)
    a.add("s0", {"n": 1})
    b.add_many({"s1": {"n": 2}, "s3": {"n": 4}})
    a.add("s2", {"n": 3})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.p0.json", "manifest.p1.json"]
    assert sio.ShardedOutput(tmp_path, {"job": 1}, part=5).done == {"s0", "s1", "s2", "s3"}  # another writer sees all
    with pytest.raises(ValueError, match="another job"):
        sio.ShardedOutput(tmp_path, {"job": 2}, part=0)
    assert sio.read_meta(tmp_path) == {"job": 1}
    a.merge()
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.json"]
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["items"] == {"s0": {"n": 1}, "s1": {"n": 2}, "s2": {"n": 3}, "s3": {"n": 4}}
    sio.ShardedOutput(tmp_path, {"job": 1}, part=2).add("s4")  # a later multi-process run, stopped before merging
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json", "manifest.p2.json"]
    single = sio.ShardedOutput(tmp_path, {"job": 1})  # the only writer: merges leftovers at once
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.json"] and len(single.done) == 5


# ------------------------------------------------------------------------------------------------ generation


def test_split_generation_equals_one_process(tmp_path, one_process):
    """8 processes (without the runtime, each its own shards k % 8 == p) fill one folder; merged = one process."""
    out = tmp_path / "piles"
    for p in range(8):  # in this process, one after the other (native MuJoCo: no JAX device); 4 shards: 4..7 have none
        gen_piles.main(_gen_piles(out, "n=8", "batch=2", "distributed.num_processes=8", f"distributed.process_id={p}")[3:])
    assert sorted(q.name for q in out.glob("manifest*")) == [f"manifest.p{p}.json" for p in range(8)]
    for p in range(4):
        assert list(json.loads((out / f"manifest.p{p}.json").read_text())["items"]) == [f"piles_{p:05d}.npz"]
    summary = gen_piles.main(_gen_piles(out, "n=8", "batch=2")[3:])  # a later single run merges, has nothing to do
    assert summary["new_shards"] == 0 and summary["piles"] == 8
    assert [q.name for q in out.glob("manifest*")] == ["manifest.json"]
    _assert_same_piles(_piles(out), one_process)


def test_two_process_job_merges_manifest(tmp_path, one_process):
    """Two jax.distributed processes (each with 4 fake CPU devices: 8 in the job) write one merged manifest."""
    out = tmp_path / "piles"
    procs = distributed.launch(2, _gen_piles(out, "n=8", "batch=2"), env=_env(4))
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    assert [q.name for q in out.glob("manifest*")] == ["manifest.json"]
    m = json.loads((out / "manifest.json").read_text())
    assert sorted(m["items"]) == [f"piles_{k:05d}.npz" for k in range(4)]  # every shard exactly once
    assert [m["items"][f"piles_{k:05d}.npz"]["start"] for k in range(4)] == [0, 2, 4, 6]
    _assert_same_piles(_piles(out), one_process)


def test_resume_after_a_process_was_killed(tmp_path, one_process):
    """Process 1 of 2 is killed after its first shard; the rerun (2 processes) keeps that shard, does the rest."""
    out = tmp_path / "piles"
    cmd = _gen_piles(out, "n=12", "batch=2", "distributed.num_processes=2", "distributed.process_id=1")
    p = subprocess.Popen(cmd, env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    part = out / "manifest.p1.json"
    t0 = time.time()
    while time.time() - t0 < 90 and p.poll() is None:
        if part.exists() and json.loads(part.read_text())["items"]:
            break
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    first = json.loads(part.read_text())["items"]
    assert 1 <= len(first) < 3, first  # shards 1, 3, 5 are process 1's: killed before the last
    stat = {k: (out / k).stat().st_mtime_ns for k in first}
    procs = distributed.launch(2, _gen_piles(out, "n=12", "batch=2"), env=_env())
    assert [q.wait(timeout=120) for q in procs] == [0, 0]
    m = json.loads((out / "manifest.json").read_text())
    assert sorted(m["items"]) == [f"piles_{k:05d}.npz" for k in range(6)]
    for k, info in first.items():  # finished shards were not redone: same record, same file
        assert m["items"][k] == info and (out / k).stat().st_mtime_ns == stat[k]
    got = _piles(out)
    ref = {f: v[:8] for f, v in got.items()}
    _assert_same_piles(ref, one_process)  # piles 0..7 as in the 8-pile job (pile i depends on (seed, i) only)


# The local-device cases below (4 fake CPU devices each) are compile bound and single threaded: one module fixture
# starts them as concurrent subprocesses (CI's 2 cores both busy) and each test asserts its own case's outcome.
_LOCAL_DEVICES = 4

_LOCAL_CASES = {}

_LOCAL_CASES["mjx_batch"] = """
import numpy as np, jax
from sim import backends, objects, piles, scene
from sim.backends import mjx_jax
assert jax.local_device_count() == 4
prims = objects.load_object_set("primitives")
one = objects.ObjectSet("one", (prims.classes[1],))  # a box: few collision functions (compile time)
p = piles.PileParams(objects_per_pile=1, collision="convex", bin=scene.BinSpec(half_size=(0.15, 0.15), height=0.2),
                     drop_steps=300, settle_steps=300, rest_seconds=0.4)
spec = piles.sample_pile_specs(one, 3, seed=11, params=p)
fast = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
res = {}
for dev in (1, 0):  # one device | all 4
    gen = piles.PileGenerator(one, p, backends.Options(mjx=backends.MjxOptions(devices=dev, pad="max")))
    sim = gen.make_sim("jax", 3, compiler_options=fast)
    assert (len(sim.devices), sim.rows) == ((1, 3) if dev == 1 else (4, 4))
    assert len(sim.d.qpos.sharding.device_set) == len(sim.devices)
    res[dev] = gen.run(spec, backend="jax", render=False, sim=sim)
    assert gen.stats["devices"] == len(sim.devices) and sim.get()[0].shape[0] == 3
# streamed through 2 worlds (padded to 4: the compiled program of the batch above), refilled world by world
s = gen.run(spec, backend="jax", render=False, slots=2, compiler_options=fast)
assert gen.stats["devices"] == 4 and gen.stats["compile_s"] == 0.0
a, b = res[1], res[0]
np.testing.assert_array_equal(s.steps, b.steps)
np.testing.assert_allclose(s.pos, b.pos, atol=2e-3)
assert a.stable.all() and np.all(a.steps > p.chunk_steps), (a.stable, a.steps)
np.testing.assert_array_equal(a.steps, b.steps)
np.testing.assert_array_equal(a.stable, b.stable)
np.testing.assert_array_equal(a.class_ids, b.class_ids)
np.testing.assert_allclose(a.pos, b.pos, atol=2e-3)
dots = np.abs(np.sum(a.quat * b.quat, axis=-1))
assert np.all(2 * np.arccos(np.clip(dots, 0, 1)) < np.deg2rad(2.0)), dots
try:
    mjx_jax.local_devices(5)
except ValueError as e:
    assert "mjx_devices=5: this process has 4 JAX device(s)" in str(e), e
else:
    raise AssertionError("5 of 4 devices must fail")
"""

_LOCAL_CASES["mjx_drops"] = """
import numpy as np, jax
from scipy.spatial.transform import Rotation
from sim import drops, objects
assert jax.local_device_count() == 4
oset = objects.load_object_set("primitives")
scene = drops.make_drop_scene([oset.by_id(i) for i in (2, 1)], drops.DropConfig(max_time=1.0, chunk_steps=20))
cid = np.array([2, 2, 1, 1, 2])
q = Rotation.random(5, random_state=3).as_quat(scalar_first=True)
low = drops.min_vertex_height(scene, scene.class_index(cid), q, np.zeros((5, 3)))
pos = np.c_[np.arange(5) * 0.3, np.zeros(5), 0.03 - low]
a = drops.drop(scene, cid, q, pos, backend="mjx")
b = drops.drop(scene, cid, q, pos, backend="mjx", devices=2)
assert len(b) == 5 and a.settled.all(), a.settled
np.testing.assert_array_equal(a.settled, b.settled)
np.testing.assert_array_equal(a.settle_time, b.settle_time)
np.testing.assert_allclose(a.pos, b.pos, atol=1e-3)
dots = np.abs(np.sum(a.quat * b.quat, axis=1))
assert np.all(2 * np.arccos(np.clip(dots, 0, 1)) < np.deg2rad(1.0)), dots
try:
    drops.drop(scene, cid, q, pos, backend="mjx", devices=2, slots=2)
except ValueError as e:
    assert "streaming loop (slots=) runs on one device" in str(e)
else:
    raise AssertionError("devices with slots must fail")
"""

_LOCAL_CASES["safepicking_loop"] = """
import pathlib, tempfile
import jax, numpy as np
from skills.safepicking import train as tr
from tests.skills.safepicking.test_safepicking_train import BANDIT, BanditActors
assert jax.local_device_count() == 4
d = pathlib.Path(tempfile.mkdtemp())
runs = {}
for n in (1, 4):
    s = tr.train(tr.TrainConfig(variant="conv_net", n_transitions=10_000, max_rounds=3, keep=1, devices=n), BANDIT,
                 BanditActors(n=4), d / str(n), progress=False)
    runs[n] = s, tr.load_policy_params(d / str(n), "conv_net")
(a, pa), (b, pb) = runs[1], runs[4]
assert (a["devices"], b["devices"]) == (1, 4) and a["updates"] == b["updates"] == 16
assert a["transitions"] == b["transitions"] == 12
for k in a["metrics"]:
    np.testing.assert_allclose(b["metrics"][k], a["metrics"][k], rtol=1e-4, atol=1e-7, err_msg=k)
moved = 0.0
p0 = tr.qnet.init_params(tr.qnet.make_qnet("conv_net"), jax.random.PRNGKey(0))
for x, y, z in zip(jax.tree_util.tree_leaves(pa), jax.tree_util.tree_leaves(pb), jax.tree_util.tree_leaves(p0)):
    np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-6)
    moved = max(moved, float(np.abs(np.asarray(x) - np.asarray(z)).max()))
assert moved > 1e-4, moved  # the updates changed the network
assert tr.learner_devices(0, 12) == 4 and tr.learner_devices(0, 6) == 3  # automatic: most devices dividing it
for bad in ((3, 8), (16, 16)):
    try:
        tr.learner_devices(*bad)
    except ValueError as e:
        assert "devices=" in str(e) and "dqn.batch_size" in str(e), e
    else:
        raise AssertionError(bad)
"""


def _python_many(codes: dict[str, str], devices: int, timeout: float = 600) -> dict[str, str]:
    """Run the ``codes`` as concurrent subprocesses (the options of :func:`_python`); {name: "ok" | its output}."""
    env = _fast_env(devices)
    procs = {k: subprocess.Popen([sys.executable, "-c", textwrap.dedent(c)], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True) for k, c in codes.items()}
    res = {}
    for k, p in procs.items():
        out, _ = p.communicate(timeout=timeout)
        res[k] = "ok" if p.returncode == 0 else f"exit code {p.returncode}\n{out}"
    return res


@pytest.fixture(scope="module")
def local_device_cases():
    """{case: "ok" | its output} of the _LOCAL_CASES, each in its own subprocess with 4 fake CPU devices."""
    return _python_many(_LOCAL_CASES, devices=_LOCAL_DEVICES)


def test_mjx_batch_sharded_over_local_devices_equals_one_device(local_device_cases):
    """MJX-JAX piles with the world axis split over 4 fake CPU devices (3 piles padded to 4 worlds, in batch mode
    and streamed through 2 refilled worlds) = one device.

    The same per-world computation in another layout differs by float rounding (~1e-6 after a chunk), which a
    bouncing drop grows to ~0.3 mm; the discrete outcome (settle step, stable, class slots) must be the same and the
    poses within the 2 mm / 2 degrees of tests/sim/test_piles.py's backend agreement."""
    assert local_device_cases["mjx_batch"] == "ok", local_device_cases["mjx_batch"]


def test_mjx_drops_sharded_over_local_devices_equal_one_device(local_device_cases):
    """Batched MJX-JAX drops (sim.drops.drop(devices=2): 5 drops padded to 6, on the first 2 of 4 fake CPU devices)
    = one device: the same settled flags and settle times (chunk ends), poses within float rounding grown over a
    tumble."""
    assert local_device_cases["mjx_drops"] == "ok", local_device_cases["mjx_drops"]


def test_safepicking_training_loop_on_local_devices_equals_one_device(local_device_cases):
    """skills.safepicking.train with the learner step over 4 fake CPU devices (TrainConfig.devices): the same
    transitions, updates and trained parameters as on one device (3 rounds of 4 bandit episodes, 16 updates)."""
    assert local_device_cases["safepicking_loop"] == "ok", local_device_cases["safepicking_loop"]


def test_dataset_split_equals_one_process(tmp_path):
    """gen_dataset as 2 processes (scenes s % 2 == p; without the runtime, one after the other) = one process."""
    from experiments import gen_dataset as gd
    from experiments.config import load_config
    from mf import data

    def cfg(out, *more):
        over = [f"out={out}", "scenes=3", "frames=1", "objects_per_pile=2,3", "seed=3", "progress=false", "width=96",
                "height=72", "manifest_flush_s=0", *more]
        return load_config("gen_dataset", over).to_dict()

    one, split = tmp_path / "one", tmp_path / "split"
    gd.generate(cfg(one))
    for p in range(2):
        s = gd.generate(cfg(split, "distributed.num_processes=2", f"distributed.process_id={p}"))
        assert s["frames_written"] == (2 if p == 0 else 1) and s["process_id"] == p
    assert sorted(q.name for q in split.glob("manifest*")) == ["manifest.p0.json", "manifest.p1.json"]
    assert gd.generate(cfg(split))["frames_written"] == 0  # merges, nothing left to do
    m_one, m_split = (json.loads((d / "manifest.json").read_text()) for d in (one, split))
    assert m_one == m_split and len(m_one["items"]) == 3
    for key in m_one["items"]:
        x, y = data.read_frame(one / f"{key}.npz"), data.read_frame(split / f"{key}.npz")
        for k in data.FRAME_SCHEMA:
            if k == "depth":  # the GL depth buffer may differ by 1 ulp between GL contexts
                np.testing.assert_allclose(x[k], y[k], rtol=0, atol=2e-6)
            else:
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)


# ------------------------------------------------------------------------------------------------ training

_DP_PRELUDE = """
import jax, jax.numpy as jnp, numpy as np
from mf import learning
assert jax.device_count() == 8, jax.devices()
mesh = learning.make_mesh()
def close(a, b, rtol, atol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=rtol, atol=atol)
"""


def test_posenet_data_parallel_step_equals_one_device():
    _python(_DP_PRELUDE + """
from mf import posenet as pn, train as tr
cfg = pn.PoseNetConfig(class_ids=(3, 7), symmetric=(False, True), image_size=32, grid_size=8, width_mult=0.125,
                       trunk_blocks=(1, 1, 1, 1))
opt = learning.OptimConfig(lr=1e-3)
B, P = 8, 16
rng = np.random.default_rng(0)
T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1)); T[:, :3, :3] = np.linalg.qr(rng.normal(size=(B, 3, 3)))[0]
T[:, :3, 3] = rng.normal(0, 0.05, (B, 3)) + [0, 0, 0.6]
batch = pn.PoseBatch(rgb=jnp.asarray(rng.integers(0, 255, (B, 32, 32, 3)), jnp.uint8),
    pix=jnp.asarray(rng.integers(0, 32, (B, P, 2)), jnp.int32), points=jnp.asarray(rng.normal(0, 0.03, (B, P, 3)) + [0, 0, 0.6], jnp.float32),
    class_index=jnp.asarray(np.arange(B) % 2, jnp.int32), origin=jnp.full((B, 3), -0.04, jnp.float32) + jnp.asarray([0, 0, 0.6]),
    pitch=jnp.full((B,), 0.01, jnp.float32), grid=jnp.asarray(rng.integers(0, 2, (B, 8, 8, 8)), jnp.uint8), T_cam_obj=jnp.asarray(T))
mp = jnp.asarray(pn.box_model_points([[0.1, 0.06, 0.04], [0.05, 0.05, 0.12]], 48))
kw = dict(model_cfg=cfg, opt_cfg=opt, aug_cfg=tr.AugmentConfig(enabled=False), loss_cfg=tr.LossSettings())  # compile time
s0 = jax.device_get(tr.init_train_state(cfg, opt, jax.random.key(0), batch))  # host copy (train_step donates)
key = jax.random.key(1)
for adds in (True,):  # ADD(-S) loss on (the larger graph)
    one, m1 = tr.train_step(jax.device_put(s0, jax.devices()[0]), jax.device_put(batch, jax.devices()[0]), key,
                            mp, jnp.asarray(adds), **kw)
    sb = learning.shard_batch(batch, mesh)
    assert len(sb.rgb.sharding.device_set) == 8
    dp, m8 = tr.train_step(learning.replicate(s0, mesh), sb, key, learning.replicate(mp, mesh), jnp.asarray(adds), **kw)
    assert dp.params is not None and jax.tree_util.tree_leaves(dp.params)[0].sharding.is_fully_replicated
    close(m1, m8, 1e-4, 1e-5)
    close(one.params, dp.params, 1e-4, 1e-6)
    moved = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree_util.tree_leaves(one.params), jax.tree_util.tree_leaves(s0.params)))
    assert moved > 1e-4, moved  # the step changed the parameters
print("ok")
""", devices=8)


def test_dqn_data_parallel_learner_step_equals_one_device():
    _python(_DP_PRELUDE + """
import functools
import flax.linen as nn
from skills.safepicking import dqn as D, replay as R
M = 4
class TinyQ(nn.Module):
    @nn.compact
    def __call__(self, x, key=None, train=False):
        h = nn.relu(nn.Dense(32)(x))
        if train:  # dropout: the same random bits whatever the batch layout
            h = jnp.where(jax.random.bernoulli(key, 0.9, h.shape), h / 0.9, 0.0)
        return nn.Dense(M * 2)(h).reshape(x.shape[0], M, 2)
q_fn = D.gather_motion(lambda p, obs, key=None, train=False: TinyQ().apply(p, obs, key, train))
cfg = D.DQNConfig(batch_size=16, replay_capacity=64)
ks = jax.random.split(jax.random.key(5), 4)
n = 40
obs = jax.random.normal(ks[0], (n, 6))
data = D.Transition(obs=obs, motion=jnp.arange(n, dtype=jnp.int32) % M, terminate=jnp.arange(n, dtype=jnp.int32) % 2,
                    reward=jax.random.normal(ks[1], (n,)), done=jnp.arange(n) % 3 == 0, next_obs=obs[::-1],
                    next_valid=jnp.ones((n, M), bool))
buf = R.add_batch(R.init(jax.tree_util.tree_map(lambda x: x[0], data), cfg.replay_capacity), data)
buf = R.update_priorities(buf, jnp.arange(n), jnp.linspace(0.2, 2.0, n))
state = D.init_state(TinyQ().init(jax.random.key(0), obs[:1]), cfg)
step1 = jax.jit(functools.partial(D.learner_step, q_fn=q_fn, cfg=cfg))
step8 = jax.jit(functools.partial(D.learner_step, q_fn=q_fn, cfg=cfg, mesh=mesh))
a_s, a_b, a_m = step1(state, buf, ks[2])
b_s, b_b, b_m = step8(learning.replicate(state, mesh), learning.replicate(buf, mesh), ks[2])
lowered = step8.lower(learning.replicate(state, mesh), learning.replicate(buf, mesh), ks[2]).compile().as_text()
assert "all-reduce" in lowered  # gradients reduced across the 8 devices by XLA
close(a_s, b_s, 1e-4, 1e-6)
close(a_b.priority, b_b.priority, 1e-4, 1e-6)
close(a_m, b_m, 1e-4, 1e-6)
assert float(jnp.abs(a_s.params["params"]["Dense_0"]["kernel"] - state.params["params"]["Dense_0"]["kernel"]).max()) > 1e-5
try:
    D.learner_step(state, buf, ks[2], q_fn, D.DQNConfig(batch_size=12, replay_capacity=64), mesh=mesh)
except ValueError as e:
    assert "not divisible by the 8 devices" in str(e), e
else:
    raise AssertionError("batch 12 on 8 devices must fail")
print("ok")
""", devices=8)


def test_two_process_train_posenet_equals_one_process(tmp_path):
    """train_posenet as two jax.distributed processes (one CPU device each, 2 rows of the global batch of 4 each):
    the losses of its first two steps (the second after an all-reduced gradient step) are those of a one-process
    run of the same global batches; only process 0 writes metrics, checkpoints and exports."""
    import jax

    from experiments import gen_dataset as gd
    from experiments.config import load_config
    from mf import instances as inst
    from mf import train as tr
    from sim.objects import load_object_set

    data = tmp_path / "data"
    gd.generate(load_config("gen_dataset", [f"out={data}", "scenes=2", "frames=2", "objects_per_pile=3,4", "seed=0",
                                            "progress=false", "width=160", "height=120"]).to_dict())
    args = [f"dataset={data}", "variants=[densefusion]", "progress=false", "gen.enabled=false", "model.image_size=32",
            "model.grid_size=8", "model.width_mult=0.125", "model.trunk_blocks=[1,1,1,1]", "data.n_points=32",
            "data.n_model_points=48", "data.min_visible_pixels=20", "data.occupancy=none", "data.threads=1",
            "data.cache_threads=1", "train.batch_size=4", "train.lr=0.002", "train.max_steps=2",
            "augment.enabled=false", "eval.enabled=false", "export.pack=false"]
    env = _env(1)  # CPU compile time / 2 (the same options for both runs)
    env["XLA_FLAGS"] += " --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    cmd = [sys.executable, "-m", "experiments.train_posenet"]
    one, two = tmp_path / "one", tmp_path / "two"
    ref = subprocess.Popen(cmd + [f"out={one}", *args], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    procs = distributed.launch(2, cmd + [f"out={two}", *args], env=env)
    assert [p.wait(timeout=400) for p in procs] == [0, 0]
    out, _ = ref.communicate(timeout=400)
    assert ref.returncode == 0, out
    recs = {d: [json.loads(l) for l in (d / "densefusion" / "metrics.jsonl").read_text().splitlines()] for d in (one, two)}
    assert [r["step"] for r in recs[two]] == [1, 2]  # one writer
    for k in ("loss", "grad_norm", "dist_mean", "conf_mean"):
        np.testing.assert_allclose([r[k] for r in recs[two]], [r[k] for r in recs[one]], rtol=1e-4, err_msg=k)
    assert recs[one][1]["loss"] != recs[one][0]["loss"]  # the first step changed the network
    s = json.loads((two / "train_summary.json").read_text())
    assert (s["num_processes"], s["n_devices"], s["variants"][0]["devices"], s["variants"][0]["end_step"]) == (2, 2, 2, 2)
    assert sorted(p.name for p in (two / "densefusion" / "ckpt").iterdir() if p.name.isdigit()) == ["2"]
    mcfg = inst.network_config_for(load_object_set("primitives"), "densefusion", image_size=32, grid_size=8,
                                   width_mult=0.125, trunk_blocks=(1, 1, 1, 1))
    pa, pb = (tr.load_params(mcfg, d / "params", prefix="densefusion") for d in (one, two))
    for x, y in zip(jax.tree_util.tree_leaves(pa), jax.tree_util.tree_leaves(pb)):  # bf16: equal up to a bf16 step
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-2, atol=1e-6)


# ------------------------------------------------------------------------------------------------ benchmark


def test_bench_scaling_rows_and_efficiency(tmp_path):
    from experiments import bench_scaling as bs

    assert bs.device_counts([8, 1, 2, 2, 4], 4) == [1, 2, 4]
    with pytest.raises(ValueError, match="none fits the 1 device"):
        bs.device_counts([2, 4], 1)
    rows = bs.efficiency([{"task": "a", "devices": 1, "rate": 10.0}, {"task": "a", "devices": 4, "rate": 30.0}])
    assert [r["efficiency"] for r in rows] == [1.0, 0.75]
    out = tmp_path / "bench"
    _python(f"""
from experiments import bench_scaling
bench_scaling.main(["out={out}", "devices=[1,2,16]", "tasks=[train_dqn]", "xla_flags=", "train.steps=1"])
""", devices=2)
    s = json.loads((out / "summary.json").read_text())
    rows = s["rows"]
    assert s["n_devices"] == 2 and [(r["task"], r["devices"], r["work"]) for r in rows] == [("train_dqn", 1, 2),
                                                                                           ("train_dqn", 2, 4)]
    for r in rows:  # every reported number recomputed from the others
        assert r["rate"] == pytest.approx(1 / r["seconds"]) and r["samples_per_s"] == pytest.approx(r["work"] / r["seconds"])
    assert rows[1]["efficiency"] == pytest.approx(rows[1]["rate"] / (2 * rows[0]["rate"]))
    assert "| train_dqn | 2 | 4 |" in (out / "table.md").read_text()
