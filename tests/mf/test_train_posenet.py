"""Pose-network training: augmentation properties, overfitting a fixed batch, resumable orbax checkpoints,
bf16 parameter export, and the bad-input errors (checkpoint of another variant, NaN in the batch)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mf import instances as inst
from mf import learning, metrics
from mf import posenet as pn
from mf import train as tr
from sim.objects import load_object_set

# the network of the end-to-end run below (all primitives classes, tiny sizes): the overfit test and the end-to-end
# training share one compiled train step
OSET = load_object_set("primitives")
TINY = dict(image_size=32, grid_size=8, width_mult=0.125, trunk_blocks=(1, 1, 1, 1))
CFG = inst.network_config_for(OSET, "morefusion", **TINY)
MODEL_POINTS, DIAGONALS = inst.class_tables(CFG, OSET, 48)
OPT = learning.OptimConfig(lr=2e-3)
NO_AUG = tr.AugmentConfig(enabled=False)
LOSS = tr.LossSettings()


def _batch(seed=0):
    return pn.synthetic_batch(CFG, seed, 4, 32, MODEL_POINTS)


def _step(state, batch, i, adds=True):
    return tr.train_step(state, batch, jax.random.key(i), jnp.asarray(MODEL_POINTS), jnp.asarray(adds),
                         model_cfg=CFG, opt_cfg=OPT, aug_cfg=NO_AUG, loss_cfg=LOSS)


@pytest.fixture(scope="module")
def trained():
    """25 steps on one fixed batch (ADD warm-up for 5 steps, then ADD-S for the symmetric class)."""
    batch = _batch()
    state = tr.init_train_state(CFG, OPT, jax.random.key(0), batch)
    history = []
    for i in range(25):
        state, m = _step(state, batch, i, adds=i >= 5)
        history.append(jax.device_get(m))
    return batch, state, history


def test_overfits_a_fixed_batch_with_finite_gradients(trained):
    batch, state, history = trained
    assert int(state.step) == 25
    assert all(bool(h["grads_finite"]) for h in history)
    losses = np.asarray([float(h["loss"]) for h in history])
    assert np.all(np.isfinite(losses))
    # the loss (ADD-S phase, steps 5..24) decreases clearly on the fixed batch
    assert losses[-1] < 0.8 * losses[5], losses
    assert np.mean(losses[-5:]) < np.mean(losses[5:10])
    dist = [float(h["dist_mean"]) for h in history]
    assert dist[-1] < dist[5]


def test_resume_from_checkpoint_continues_identically(trained, tmp_path):
    batch, _, _ = trained
    s0 = tr.init_train_state(CFG, OPT, jax.random.key(1), batch)
    ref = jax.tree_util.tree_map(jnp.copy, s0)
    for i in range(4):
        ref, _ = _step(ref, batch, i)
    s = s0
    for i in range(2):
        s, _ = _step(s, batch, i)
    ck = learning.Checkpointer(tmp_path / "ckpt", CFG.to_dict())
    ck.save(s, extra={"epoch": 0})
    ck.close()
    template = tr.init_train_state(CFG, OPT, jax.random.key(2), batch)
    ck = learning.Checkpointer(tmp_path / "ckpt", CFG.to_dict())
    restored, extra = ck.restore(template)
    assert int(restored.step) == 2 and extra == {"epoch": 0}
    for i in range(2, 4):
        restored, _ = _step(restored, batch, i)
    for a, b in zip(jax.tree_util.tree_leaves(ref.params), jax.tree_util.tree_leaves(restored.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    # a checkpoint of another variant is refused with a clear error
    other = dataclasses.replace(CFG, variant="densefusion")
    with pytest.raises(ValueError, match="holds a 'morefusion' network but a 'densefusion' network"):
        learning.Checkpointer(tmp_path / "ckpt", other.to_dict()).restore(template)
    with pytest.raises(ValueError, match="width_mult"):
        learning.Checkpointer(tmp_path / "ckpt", dataclasses.replace(CFG, width_mult=0.25).to_dict()).restore(template)
    assert learning.Checkpointer(tmp_path / "empty", CFG.to_dict()).restore(template) is None


def test_bf16_export_round_trip_in_parts(trained, tmp_path):
    _, state, _ = trained
    paths = tr.export_params(state.params, CFG, tmp_path, prefix="mf", max_part_mib=0.1)
    parts = [p for p in paths if p.suffix == ".bin"]
    assert len(parts) >= 2 and all(p.stat().st_size <= 0.1 * 2**20 for p in parts)
    loaded = tr.load_params(CFG, tmp_path, prefix="mf")
    for a, b in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(loaded)):
        assert a.shape == b.shape and b.dtype == jnp.float32
        np.testing.assert_allclose(b, a, rtol=1e-2, atol=1e-6)  # bf16 has 8 bits of mantissa
    with pytest.raises(ValueError, match="holds a 'morefusion' network but a 'morefusion-occ'"):
        tr.load_params(dataclasses.replace(CFG, variant="morefusion-occ"), tmp_path, prefix="mf")
    with pytest.raises(ValueError, match="no exported parameters"):
        tr.load_params(CFG, tmp_path, prefix="nothing")


def test_predict_and_nan_batch_error(trained):
    batch, state, _ = trained
    T, conf = tr.predict(CFG, state.params, batch)
    assert T.shape == (4, 4, 4) and conf.shape == (4,)
    np.testing.assert_allclose(np.asarray(T[:, 3]), np.tile([0, 0, 0, 1], (4, 1)))
    bad = dataclasses.replace(batch, points=batch.points.at[2, 0, 1].set(jnp.nan))
    with pytest.raises(ValueError, match="points contains NaN/inf \\(first at batch element 2\\)"):
        pn.check_batch_values(CFG, bad)


def test_augmentation_properties():
    batch = _batch(3)
    aug = tr.AugmentConfig(point_noise=0.0, point_dropout=0.3, truncate_prob=1.0, truncate_max=0.5, blur_prob=1.0)
    f = jax.jit(lambda b, k: tr.augment(aug, b, k))
    out = f(batch, jax.random.key(5))
    P = batch.n_points
    assert out.points.shape == batch.points.shape and out.pix.shape == batch.pix.shape
    assert out.rgb.dtype == jnp.float32 and float(out.rgb.min()) >= 0 and float(out.rgb.max()) <= 1
    mask_in = np.asarray(batch.rgb).sum(-1) > 0
    mask_out = np.asarray(out.rgb).sum(-1) > 0
    assert not np.any(mask_out & ~mask_in)  # nothing appears outside the instance mask
    pts_in, pts_out = np.asarray(batch.points), np.asarray(out.points)
    for b in range(batch.batch_size):
        # without noise every output point is one of the input points, with its own pixel
        d = np.linalg.norm(pts_out[b][:, None] - pts_in[b][None], axis=-1)
        j = d.argmin(1)
        assert d.min(1).max() < 1e-7
        np.testing.assert_array_equal(np.asarray(out.pix)[b], np.asarray(batch.pix)[b][j])
        assert len(np.unique(j)) < P  # dropout replaced some points by copies
    # point noise has the configured standard deviation (3 mm)
    out_n = jax.jit(lambda b, k: tr.augment(tr.AugmentConfig(point_dropout=0.0, truncate_prob=0.0), b, k))(
        batch, jax.random.key(1))
    np.testing.assert_allclose(np.std(np.asarray(out_n.points - batch.points)), 0.003, rtol=0.15)
    # different keys give different augmentations; disabled augmentation is the identity
    out2 = f(batch, jax.random.key(6))
    assert float(jnp.max(jnp.abs(out2.rgb - out.rgb))) > 0
    assert tr.augment(NO_AUG, batch, jax.random.key(0)) is batch
    with pytest.raises(ValueError, match="point_dropout"):
        tr.AugmentConfig(point_dropout=1.0)


def test_end_to_end_dataset_train_eval(tmp_path):
    """2-scene dataset -> a few training steps -> evaluation table (the CI run of the whole pipeline)."""
    from experiments import train_posenet

    out, data = tmp_path / "run", tmp_path / "data"
    summary = train_posenet.main([
        f"out={out}", f"dataset={data}", "variants=[morefusion]", "progress=false",
        "gen.scenes=2", "gen.frames=2", "gen.width=320", "gen.height=240", "gen.objects_per_pile=[3,4]",
        "model.image_size=32", "model.grid_size=8", "model.width_mult=0.125", "model.trunk_blocks=[1,1,1,1]",
        "data.n_points=32", "data.n_model_points=48", "train.batch_size=4", "train.lr=0.002", "train.max_steps=3",
        "augment.enabled=false", "eval.enabled=true", "train.val_every=2", "train.schedule=warmup_cosine",
        "train.warmup_steps=1", "train.decay_steps=4",
        'eval.args=["levels=[none,single_bg,fused_bg]", "batch_size=4", "icp.max_iters=10", "icc.n_iters=5", '
        '"icc.n_points=200", "overlays=2", "n_boot=50"]',
    ])
    row = summary["variants"][0]
    assert row["end_step"] == 3 and row["n_train"] >= 4 and row["stop_reason"] == "max_steps 3 reached"
    recs = [json.loads(l) for l in (out / "morefusion" / "metrics.jsonl").read_text().splitlines()]
    lines = [r for r in recs if "loss" in r]
    vals = [r for r in recs if "val_auc" in r]
    assert [l["step"] for l in lines] == [1, 2, 3]
    assert all(l["grads_finite"] == 1.0 and np.isfinite(l["loss"]) for l in lines)
    # warm-up then cosine decay (optax.warmup_cosine_decay_schedule(0, 0.002, 1, 4)): lr at steps 0, 1, 2
    np.testing.assert_allclose([l["lr"] for l in lines], [0.0, 0.002, 0.002 * (0.01 + 0.99 * 0.75)], rtol=1e-5)
    assert all(l["stall_ms"] >= 0 for l in lines) and lines[1]["images_per_s"] == pytest.approx(
        4 * lines[1]["steps_per_s"])
    # validation at steps 2 and 3 (the last); the summary's numbers are those of the records
    assert [v["step"] for v in vals] == [2, 3] and all(0 <= v["val_auc"] <= 1 and v["val_n"] >= 4 for v in vals)
    assert row["val_auc_last"] == vals[-1]["val_auc"] and row["val_auc_best"] == max(v["val_auc"] for v in vals)
    assert row["val_auc_rel_change_last20"] == pytest.approx(
        (vals[1]["val_auc"] - vals[0]["val_auc"]) / abs(vals[1]["val_auc"]))
    assert (out / "morefusion" / "curves.png").stat().st_size > 0
    # parameters exported and loadable; the checkpoint is at the last step
    params = tr.load_params(CFG, out / "params", prefix="morefusion")
    assert pn.count_params(params) == row["n_params"]
    ck = learning.Checkpointer(out / "morefusion" / "ckpt", CFG.to_dict())
    assert ck.latest_step() == 3
    ck.close()
    # evaluation wrote its table with every section and finite AUCs in [0, 1]
    res = json.loads((out / "eval" / "results.json").read_text())
    table = (out / "eval" / "table.md").read_text()
    assert "Table 3.2" in table and "Table 3.3" in table and "Refinement" in table
    assert set(res["levels"]) == {"none", "single_bg", "fused_bg"}
    assert set(res["refinement"]) == {"none", "icp", "icc", "icc+icp"}
    for r in [res["variants"]["morefusion"], *res["levels"].values(), *res["refinement"].values()]:
        assert 0.0 <= r["add_s_auc_all"] <= 1.0 and 0.0 <= r["add_or_adds_auc_all"] <= 1.0
    assert res["n_instances"] >= 1
    for f in ("accuracy_vs_threshold.png", "overlays.png", "predictions.npz"):
        assert (out / "eval" / f).stat().st_size > 0
    # statistics: pooled AUC and per-class AUCs beside the class-averaged one (its mean), paired bootstrap rows of
    # morefusion at each occupancy level against none, recomputed here from the saved predictions
    r = res["variants"]["morefusion"]
    assert np.mean(list(r["add_or_adds_auc_per_class_all"].values())) == pytest.approx(r["add_or_adds_auc_all"])
    assert 0.0 <= r["add_or_adds_auc_pooled_all"] <= 1.0
    pairs = {(c["a"], c["b"]) for c in res["comparisons"]}
    assert pairs == {("morefusion/single_bg", "morefusion/none"), ("morefusion/fused_bg", "morefusion/none")}
    assert "Paired differences" in table
    c = next(c for c in res["comparisons"] if c["a"] == "morefusion/fused_bg" and c["subset"] == "all"
             and c["auc"] == "pooled")
    pz = np.load(out / "eval" / "predictions.npz")
    ea, eb = (metrics.instance_errors(pz[k], {"class_index": CFG.class_index(pz["class_id"]), "T_cam_obj": pz["T_gt"]},
                                       inst.class_tables(CFG, OSET, 500)[0], CFG.symmetric)["add_or_adds"]
              for k in ("morefusion__fused_bg", "morefusion__none"))
    assert c["estimate"] == pytest.approx(metrics.auc(ea) - metrics.auc(eb), abs=1e-6)
    assert c["lo"] <= c["estimate"] + 1e-9 and c["estimate"] <= c["hi"] + 1e-9
    # resume: 2 steps, then a rerun to 3 continues with the batches and losses of the uninterrupted run above
    common = [f"dataset={data}", "variants=[morefusion]", "progress=false", "gen.enabled=false",
              "model.image_size=32", "model.grid_size=8", "model.width_mult=0.125", "model.trunk_blocks=[1,1,1,1]",
              "data.n_points=32", "data.n_model_points=48", "train.batch_size=4", "train.lr=0.002",
              "augment.enabled=false", "train.schedule=warmup_cosine", "train.warmup_steps=1", "train.decay_steps=4",
              "eval.enabled=false", "export.enabled=false", f"out={tmp_path / 'run_resume'}"]
    train_posenet.main([*common, "train.max_steps=2"])
    train_posenet.main([*common, "train.max_steps=3"])
    res_lines = [json.loads(l) for l in (tmp_path / "run_resume" / "morefusion" / "metrics.jsonl").read_text()
                 .splitlines()]
    assert [l["step"] for l in res_lines] == [1, 2, 3]
    np.testing.assert_allclose([l["loss"] for l in res_lines], [l["loss"] for l in lines], rtol=1e-4, atol=1e-7)
    # the packed carry-off parts restore the parameters
    import io
    import tarfile

    parts = sorted((out / "carry").glob("params.tar.part*"))
    assert parts
    with tarfile.open(fileobj=io.BytesIO(b"".join(p.read_bytes() for p in parts))) as tf:
        tf.extractall(tmp_path / "unpacked", filter="data")
    p2 = tr.load_params(CFG, tmp_path / "unpacked" / "params", prefix="morefusion")
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(p2)):
        np.testing.assert_array_equal(a, b)
    # a new run started from the exported parameters (train.init_params, e.g. carried back from a GPU machine)
    # begins exactly at them: after one step at learning rate 0, its export is bit-identical, and its first loss is
    # the trained network's, below the first loss of the random initialisation
    out2 = tmp_path / "run_init"
    train_posenet.main([
        f"out={out2}", f"dataset={data}", "variants=[morefusion]", "progress=false", "gen.enabled=false",
        "model.image_size=32", "model.grid_size=8", "model.width_mult=0.125", "model.trunk_blocks=[1,1,1,1]",
        "data.n_points=32", "data.n_model_points=48", "train.batch_size=4", "train.max_steps=1", "train.lr=0.0",
        "augment.enabled=false", f"train.init_params={out / 'params'}", "eval.enabled=false", "export.pack=false",
    ])
    first = json.loads((out2 / "morefusion" / "metrics.jsonl").read_text().splitlines()[0])
    assert first["loss"] < lines[0]["loss"], (first["loss"], lines[0]["loss"])
    p3 = tr.load_params(CFG, out2 / "params", prefix="morefusion")
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(p3)):
        np.testing.assert_array_equal(a, b)
    # bad input on the data side: too few points, a class outside the network's set
    from mf import data as mdata

    frames = mdata.FrameDataset(data, "train")
    fr = frames[0]
    scfg = mdata.SampleConfig(crop_size=32, n_points=32, min_visible_pixels=1)
    samples = [mdata.instance_sample(fr, i, scfg, np.random.default_rng(0)) for i in mdata.eligible_instances(fr, scfg)]
    batch, info = inst.instance_batch(samples, CFG, DIAGONALS, min_points=1, pad_to=len(samples) + 1)
    assert batch.points.shape == (len(samples) + 1, 32, 3) and info["n"] == len(samples)
    pn.check_batch_values(CFG, jax.tree_util.tree_map(jnp.asarray, batch))
    few = min(int(s["n_pixels"]) for s in samples)
    with pytest.raises(ValueError, match=f"has {few} visible points with depth, fewer than the required"):
        inst.instance_batch(samples, CFG, DIAGONALS, min_points=few + 1)
    with pytest.raises(ValueError, match=r"class id\(s\) \[99\] not in the network's class set"):
        inst.instance_batch([{**samples[0], "class_id": np.int32(99)}], CFG, DIAGONALS, min_points=1)
    # a checkpoint of another variant in the run folder is refused
    with pytest.raises(ValueError, match="holds a 'morefusion' network but a 'densefusion'"):
        tr.load_params(dataclasses.replace(CFG, variant="densefusion"), out / "params", prefix="morefusion")
    # the instance cache depends neither on the number of build threads (2 scenes in parallel vs one by one), nor on
    # the number of fusion slots beyond the instance ids (16 vs 24: inactive slots and padded rows are ignored), nor
    # on how the single-view grids are built (one jitted call per frame vs separate map / fuse / grid steps: the
    # same grids up to float rounding at the 0.5 threshold)
    scfg = mdata.SampleConfig(crop_size=32, n_points=32)
    st = {}
    a1, a2 = (inst.build_instance_arrays(frames, CFG, scfg, DIAGONALS, ("single_bg", "single_target", "fused_bg"),
                                         progress=False, workers=w, max_objects=k, with_target=True, stats=st,
                                         single_view=sv) for w, k, sv in ((1, 16, "steps"), (2, 24, "jit")))
    assert st["frames"] == len(frames) and st["workers"] == 2 and st["occupancy_s"] > 0
    assert set(a1) == set(a2) and len(a1["rgb"]) >= 1
    for k in a1:
        if k.startswith(("grid_single", "target_single")):
            assert 0.05 < a1[k].mean() < 0.95 and np.mean(a1[k] != a2[k]) < 1e-3, k
        else:
            np.testing.assert_array_equal(a1[k], a2[k], err_msg=k)
    with pytest.raises(ValueError, match="single_view must be 'jit' or 'steps'"):
        inst.build_instance_arrays(frames, CFG, scfg, DIAGONALS, single_view="fast")
    with pytest.raises(ValueError, match="workers must be >= 1"):
        inst.build_instance_arrays(frames, CFG, scfg, DIAGONALS, workers=0)


def test_train_config_bad_values_raise(tmp_path):
    from experiments import train_posenet

    with pytest.raises(ValueError, match=r"train.max_minutes must be >= 0"):
        train_posenet.main([f"out={tmp_path}", "train.max_minutes=-0.15"])
    with pytest.raises(ValueError, match=r"data.cache_threads must be >= 1"):
        train_posenet.main([f"out={tmp_path}", "data.cache_threads=0"])
    from experiments import eval_posenet

    with pytest.raises(ValueError, match=r"compute_dtype must be null, float32 or bfloat16, got 'float16'"):
        eval_posenet.main([f"out={tmp_path}", "compute_dtype=float16"])
    with pytest.raises(ValueError, match=r"threads must be >= 1"):
        eval_posenet.main([f"out={tmp_path}", "threads=0"])
