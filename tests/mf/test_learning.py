"""Shared learning plumbing (mf.learning) on a model-agnostic learner: a two-layer MLP with a target copy of its
parameters as extra state (what a DQN carries). Checkpoint round trip, refusal of another model's checkpoint,
parameter files (npz and bf16 parts), the metrics log, and data-parallel placement."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mf import learning

META = {"name": "q_mlp", "hidden": 16, "actions": 4}


def _params(key):
    k1, k2 = jax.random.split(key)
    return {"l1": {"w": jax.random.normal(k1, (3, 16)), "b": jnp.zeros(16)},
            "l2": {"w": jax.random.normal(k2, (16, 4)), "b": jnp.zeros(4)}}


def _loss(params, x, y):
    h = jnp.tanh(x @ params["l1"]["w"] + params["l1"]["b"])
    return jnp.mean((h @ params["l2"]["w"] + params["l2"]["b"] - y) ** 2)


OPT = learning.OptimConfig(lr=1e-2, grad_clip=1.0, warmup_steps=2)


@jax.jit
def _step(state, x, y):
    g = jax.grad(_loss)(state.params, x, y)
    upd, opt_state = learning.make_optimizer(OPT).update(g, state.opt_state, state.params)
    params = optax.apply_updates(state.params, upd)
    # the extra state: a slowly tracking target copy (Polyak averaging, as a DQN target network)
    target = jax.tree_util.tree_map(lambda t, p: 0.9 * t + 0.1 * p, state.extra, params)
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state, extra=target)


def _data():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(32, 3)).astype(np.float32)
    return x, np.stack([x.sum(1), x[:, 0], -x[:, 1], x[:, 2] ** 2], 1).astype(np.float32)


def _state(seed):
    p = _params(jax.random.key(seed))
    return learning.make_train_state(p, learning.make_optimizer(OPT), extra=jax.tree_util.tree_map(jnp.copy, p))


def test_optimizer_learns_and_warms_up():
    x, y = _data()
    s = _state(0)
    l0 = float(_loss(s.params, x, y))
    s1 = _step(s, x, y)
    # warm-up starts at learning rate 0: the first update leaves the parameters unchanged
    for a, b in zip(jax.tree_util.tree_leaves(s.params), jax.tree_util.tree_leaves(s1.params)):
        np.testing.assert_array_equal(a, b)
    for _ in range(60):
        s1 = _step(s1, x, y)
    assert int(s1.step) == 61 and float(_loss(s1.params, x, y)) < 0.7 * l0


def test_checkpoint_round_trip_with_extra_state_and_refusal(tmp_path):
    x, y = _data()
    ref = _state(0)
    for _ in range(4):
        ref = _step(ref, x, y)
    s = _state(0)
    for _ in range(2):
        s = _step(s, x, y)
    ck = learning.Checkpointer(tmp_path / "ck", META)
    assert ck.latest_step() is None
    ck.save(s, extra={"episode": 7})
    ck.close()
    ck = learning.Checkpointer(tmp_path / "ck", META)
    restored, extra = ck.restore(_state(1))
    ck.close()
    assert int(restored.step) == 2 and extra == {"episode": 7}
    for a, b in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(restored)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for _ in range(2):  # resumed training continues exactly (params, optimizer moments and target copy)
        restored = _step(restored, x, y)
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(restored)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    # another model's checkpoint is refused with the differing keys named
    with pytest.raises(ValueError, match="another config: hidden: found 16, requested 32"):
        learning.Checkpointer(tmp_path / "ck", {**META, "hidden": 32}).restore(_state(1))
    with pytest.raises(ValueError, match="holds a 'q_mlp' network but a 'scorer' network was requested"):
        learning.Checkpointer(tmp_path / "ck", {**META, "name": "scorer"}, identity_key="name").restore(_state(1))
    with pytest.raises(TypeError, match="meta must be a dict"):
        learning.Checkpointer(tmp_path / "ck2", "q_mlp")
    assert learning.Checkpointer(tmp_path / "empty", META).restore(_state(1)) is None


def test_param_files_npz_and_bf16_parts(tmp_path):
    p = _params(jax.random.key(3))
    template = jax.eval_shape(_params, jax.random.key(0))
    learning.save_params_npz(tmp_path / "q.npz", p, META)
    q = learning.load_params_npz(tmp_path / "q.npz", template, META)
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="actions: found 4, requested 5"):
        learning.load_params_npz(tmp_path / "q.npz", template, {**META, "actions": 5})
    with pytest.raises(ValueError, match="has shape \\(16, 4\\), expected \\(16, 5\\)"):
        wide = {**template, "l2": {"w": jax.ShapeDtypeStruct((16, 5), jnp.float32), "b": template["l2"]["b"]}}
        learning.load_params_npz(tmp_path / "q.npz", wide)
    with pytest.raises(ValueError, match="no parameter file"):
        learning.load_params_npz(tmp_path / "none.npz", template)
    paths = learning.export_params_bf16(p, tmp_path, META, prefix="q", max_part_mib=0.0001)  # 264 bytes in parts of 104
    assert sum(x.suffix == ".bin" for x in paths) >= 2
    r = learning.load_params_bf16(tmp_path, template, META, prefix="q")
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(r)):
        assert b.dtype == jnp.float32
        np.testing.assert_allclose(b, a, rtol=1e-2, atol=1e-6)
    paths[0].unlink()
    with pytest.raises(ValueError, match="part files missing"):
        learning.load_params_bf16(tmp_path, template, META, prefix="q")


def test_jsonl_logger_lines(tmp_path):
    path = tmp_path / "logs" / "metrics.jsonl"
    with learning.JsonlLogger(path, flush_every=2) as log:
        log.log(step=1, loss=jnp.float32(0.5), grads_finite=jnp.bool_(True), note="a")
        log.log(step=np.int64(2), loss=np.float64(0.25), time=123.0)
        log.log(step=3, loss=np.asarray(0.125), hist=[1, 2])
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2.0, 3]
    assert [r["loss"] for r in lines] == [0.5, 0.25, 0.125]
    assert lines[0]["grads_finite"] == 1.0 and lines[0]["note"] == "a" and lines[2]["hist"] == [1, 2]
    assert lines[1]["time"] == 123.0 and all(isinstance(r["time"], float) for r in lines)
    with learning.JsonlLogger(path) as log:  # appends
        log.log(step=4)
    assert len(path.read_text().splitlines()) == 4


def test_read_jsonl_trims_the_steps_a_resumed_run_repeats(tmp_path):
    path = tmp_path / "metrics.jsonl"
    assert learning.read_jsonl(path, 3) == []  # missing file
    with learning.JsonlLogger(path) as log:
        for s in range(1, 6):
            log.log(step=s, loss=1.0 / s)
        log.log(note="no step")
    assert [r.get("step") for r in learning.read_jsonl(path)] == [1, 2, 3, 4, 5, None]  # read only
    assert len(path.read_text().splitlines()) == 6
    kept = learning.read_jsonl(path, 3)
    assert [r.get("step") for r in kept] == [1, 2, 3, None]
    assert [json.loads(line).get("step") for line in path.read_text().splitlines()] == [1, 2, 3, None]
    with learning.JsonlLogger(path) as log:  # the resumed run appends from step 4 again: no duplicate
        log.log(step=4, loss=0.25)
    assert [r.get("step") for r in learning.read_jsonl(path)] == [1, 2, 3, None, 4]
    assert [r["round"] for r in learning.read_jsonl(_rounds(tmp_path), 1, key="round")] == [0, 1]


def _rounds(tmp_path):
    path = tmp_path / "rounds.jsonl"
    path.write_text("".join(json.dumps({"round": r}) + "\n" for r in range(4)))
    return path


def test_mesh_shard_replicate_and_compile_cache_off():
    mesh = learning.make_mesh()
    n = mesh.devices.size
    batch = {"x": np.arange(4 * n * 3, dtype=np.float32).reshape(4 * n, 3)}
    sb = learning.shard_batch(batch, mesh)
    np.testing.assert_array_equal(np.asarray(sb["x"]), batch["x"])
    assert sb["x"].sharding.spec == jax.sharding.PartitionSpec("data")
    rp = learning.replicate(_params(jax.random.key(0)), mesh)
    assert rp["l1"]["w"].sharding.is_fully_replicated
    if n > 1:
        with pytest.raises(ValueError, match="not divisible"):
            learning.shard_batch({"x": np.zeros((n + 1, 3))}, mesh)
    before = jax.config.jax_compilation_cache_dir
    learning.enable_compile_cache(None)
    learning.enable_compile_cache("")
    assert jax.config.jax_compilation_cache_dir == before
