"""experiments.train_reorientbot end to end at tiny size on label shards written like gen_reorient_labels' (real
tasks of generated piles, synthetic labels that depend on the inputs): both scorers train, validation metrics are
recomputed from the exported parameters, a resumed run equals an uninterrupted one, and user mistakes (other tool's
checkpoint or labels, empty label folder, unknown tool) are one paragraph."""

import json

import jax
import numpy as np
import pytest

from experiments import gen_reorient_labels as gen
from experiments import train_reorientbot as cli
from sim import io as sio
from skills.reorientbot import scorers as sc
from skills.reorientbot import tasks as tk
from skills.reorientbot import train as T
from skills.safepicking import piles as sp
from tests.experiments.test_harness import run_script

N_PER = 12  # samples per task


def write_labels(folder, tool, tasks):
    """Shards pose_00000 / waypoint_00000 in the gen_reorient_labels format (sim.io.ShardedOutput manifest)."""
    rng = np.random.default_rng(0)
    ok = [t for t in tasks if t.status == 0]
    n = N_PER * len(ok)
    pose = np.concatenate([rng.uniform([0.25, -0.55, 0.05], [0.75, -0.25, 0.15], (n, 3)),
                           rng.normal(size=(n, 4))], 1)
    pose[:, 3:] /= np.linalg.norm(pose[:, 3:], axis=1, keepdims=True)
    common = {
        "seed": np.repeat([t.seed for t in ok], N_PER).astype(np.int64),
        "thesis_id": np.repeat([t.thesis_id for t in ok], N_PER).astype(np.int32),
        "init_pose": np.repeat([t.init_pose for t in ok], N_PER, 0).astype(np.float32),
        "reorient_pose": pose.astype(np.float32), "grasp": rng.normal(size=(n, 6)).astype(np.float32),
    }
    g = pose[:, 0] > 0.4
    p = g & (pose[:, 1] > -0.45)
    r = p & (pose[:, 3] > 0)
    shards = sio.ShardedOutput(folder, {"tool": tool, "objects": "primitives", "objects_dir": None})
    status = [t.status for t in tasks]
    sio.atomic_save_npz(folder / "pose_00000.npz", **common, label=(pose[:, 0] > 0.5).astype(np.uint8),
                        **gen._task_arrays(tasks, status))
    sio.atomic_save_npz(folder / "waypoint_00000.npz", **common, graspable=g.astype(np.uint8),
                        placable=p.astype(np.uint8), reorientable=r.astype(np.uint8),
                        length=np.where(r, 1.0 + pose[:, 0], np.nan).astype(np.float32),
                        path_offset=np.zeros(n + 1, np.int64), transport=np.zeros((0, 7), np.float32),
                        **gen._task_arrays(tasks, status))
    shards.add_many({"pose_00000.npz": {}, "waypoint_00000.npz": {}})
    return len(ok)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("train_reorient")
    sp.generate_to_folder(d / "piles", 2, batch=2)
    piles = sp.load_piles(d / "piles")
    oset = sp.object_set("primitives")
    tasks = [tk.make_task(s, piles, oset, tk.TaskParams()) for s in range(8)]
    assert write_labels(d / "labels_i", "i", tasks) >= 4
    write_labels(d / "labels_l", "l", tasks)
    return d


def args(work, out, *extra):
    return [f"out={out}", f"labels={work / 'labels_i'}", "train_seeds=[0,6]", "val_seeds=[6,8]", "batch=8",
            "val_every=3", "ckpt_every=3", "log_every=1", "progress=false", *extra]


def test_trains_both_models_and_metrics_recompute(work):
    out = work / "a"
    s = cli.main(args(work, out, "steps=6"))
    for kind in T.KINDS:
        m = s["models"][kind]
        assert m["steps"] == 6 and m["resumed_from"] == 0 and m["n_train"] > 0 and m["n_val"] > 0
        recs = [json.loads(x) for x in (out / f"{kind}_metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in recs if "loss" in r] == [1, 2, 3, 4, 5, 6]
        val = [r for r in recs if "val_loss" in r]
        assert [r["step"] for r in val] == [3, 6]
        assert (out / f"{kind}_curve.png").stat().st_size > 1000
        # exported parameters (best validation F1) -> the logged validation metrics, recomputed directly
        params = T.load_scorer_params(out / f"{kind}_params.npz", kind, "i")
        best = max(val, key=lambda r: (r["val_f1"], -r["val_loss"]))  # highest F1, then lowest loss, as kept
        labels = gen.read_labels(work / "labels_i", kind)
        va = T.load_split(labels, kind, (6, 8), sp.object_set("primitives"))
        model = T.model_of(kind)
        out_ = model.apply(params, va.hmaps[va.task], va.onehot, va.init_pose, va.grasp, va.pose)
        if kind == "pose":
            prob = jax.nn.sigmoid(out_)
            truth = va.labels > 0.5
            loss = float(sc.pose_model_loss(out_, va.labels))
        else:
            prob = np.prod(jax.nn.sigmoid(out_[0]), -1)
            truth = np.all(va.labels > 0.5, 1)
            loss = float(sc.waypoint_model_loss(out_[0], out_[1], va.labels, va.length)[0])
        pred = np.asarray(prob) > 0.5
        np.testing.assert_allclose(best["val_loss"], loss, rtol=1e-4, atol=1e-5)
        assert abs(best["val_accuracy"] - np.mean(pred == truth)) < 1e-9
        tp = np.sum(pred & truth)
        assert abs(best["val_recall"] - tp / max(truth.sum(), 1)) < 1e-9
    # heightmaps: the table top under empty cells, objects above it
    hm = T.scene_heightmaps(labels["task_pile_class_ids"][:1], labels["task_pile_poses"][:1], sp.object_set("primitives"))
    assert hm.shape == (1, 128, 128) and np.isclose(hm.min(), 0.025) and hm.max() > 0.04


def test_resume_equals_uninterrupted(work):
    a, b = work / "r1", work / "r2"
    cli.main(args(work, a, "steps=3", "models=[pose]"))
    s = cli.main(args(work, a, "steps=6", "models=[pose]"))
    assert s["models"]["pose"]["resumed_from"] == 3 and s["models"]["pose"]["steps"] == 6
    cli.main(args(work, b, "steps=6", "models=[pose]"))
    ra = [json.loads(x) for x in (a / "pose_metrics.jsonl").read_text().splitlines()]
    rb = [json.loads(x) for x in (b / "pose_metrics.jsonl").read_text().splitlines()]
    la = [r["loss"] for r in ra if "loss" in r]
    lb = [r["loss"] for r in rb if "loss" in r]
    np.testing.assert_allclose(la, lb, rtol=1e-4, atol=1e-6)
    va = [r["val_loss"] for r in ra if "val_loss" in r]
    vb = [r["val_loss"] for r in rb if "val_loss" in r]
    np.testing.assert_allclose(va, vb, rtol=1e-4, atol=1e-6)


def test_user_mistakes_are_one_paragraph(work, tmp_path):
    # a run folder of tool i, continued with tool l labels and tool=l: the checkpoint is refused
    if not (work / "a" / "checkpoints" / "pose").exists():
        cli.main(args(work, work / "a", "steps=3", "models=[pose]"))
    r = run_script("train_reorientbot", *args(work, work / "a", "steps=6", "tool=l", "models=[pose]",
                                              f"labels={work / 'labels_l'}"), cwd=tmp_path, timeout=200)
    e = " ".join(r.stderr.split())
    assert r.returncode == 2 and "Traceback" not in e
    assert "holds the 'pose' scorer of tool 'i'" in e and "of tool 'l' was requested" in e and "checkpoint" in e
    # labels of the other tool
    r = run_script("train_reorientbot", *args(work, tmp_path / "x", "tool=l"), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "labels of tool 'i'" in " ".join(r.stderr.split())
    # empty label folder
    (tmp_path / "empty").mkdir()
    r = run_script("train_reorientbot", *args(work, tmp_path / "x", f"labels={tmp_path / 'empty'}"), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "no pose label shards" in " ".join(r.stderr.split())
    # unknown tool
    r = run_script("train_reorientbot", *args(work, tmp_path / "x", "tool=q"), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "unknown suction tool 'q'" in " ".join(r.stderr.split())


def test_scene_heightmaps_analytic_and_compiled_once():
    """One object at the heightmap centre: the centre cell reads its top (highest hull vertex, world z), a far cell
    the table; an absent slot (-1) adds nothing; other chunk sizes give the same maps, and a second call with the
    same shapes does not compile again."""
    oset = sp.object_set("primitives")
    c = oset.classes[0]
    top = max(float(np.asarray(h)[:, 2].max()) for h in c.hulls)  # hull vertices (object frame)
    cls = np.array([[c.class_id, -1], [c.class_id, c.class_id]])
    poses = np.zeros((2, 2, 7))
    poses[..., 3] = 1.0
    poses[:, 0, :3] = (0.5, 0.0, 0.2)
    poses[1, 1, :3] = (0.5 + 0.1, 0.1, 0.1)  # a second object 10 cm off in x and y
    hm1 = T.scene_heightmaps(cls, poses, oset, chunk=1)
    n = T._heightmaps._cache_size()
    hm2 = T.scene_heightmaps(cls, poses, oset, chunk=1)
    assert T._heightmaps._cache_size() == n
    hm3 = T.scene_heightmaps(cls, poses, oset, chunk=4)
    np.testing.assert_allclose(hm1, hm2)
    np.testing.assert_allclose(hm1, hm3, atol=1e-6)
    assert hm1.shape == (2, 128, 128)
    assert hm1[0, 63:65, 63:65].max() == pytest.approx(0.2 + top, abs=2e-3)
    assert hm1[0, 0, 0] == pytest.approx(0.025) and hm1[0].min() == pytest.approx(0.025)
    # the second map adds the second object: its cells centred 0.1 * sqrt(2) m (35.4 cells) from the centre
    diff = np.argwhere(np.abs(hm1[1] - hm1[0]) > 1e-6)
    assert len(diff) and np.linalg.norm(diff.mean(0) - 63.5) == pytest.approx(0.1 * np.sqrt(2) / 0.004, abs=2.0)
    assert hm1[1].max() == pytest.approx(0.2 + top, abs=2e-3) and hm1[1][tuple(diff.T)].max() == pytest.approx(
        0.1 + top, abs=2e-3)


def test_best_validation_by_f1_then_loss():
    first = {"best_f1": -1.0, "best_step": -1}  # nothing kept yet
    assert T.better({"val_f1": 0.0, "val_loss": 1.2}, first)
    zero = {"best_f1": 0.0, "best_val_loss": 1.2}
    assert T.better({"val_f1": 0.0, "val_loss": 1.1}, zero)  # all called negative: the lower loss
    assert not T.better({"val_f1": 0.0, "val_loss": 1.3}, zero)
    assert T.better({"val_f1": 0.1, "val_loss": 5.0}, zero)  # a higher F1 wins whatever the loss
    assert not T.better({"val_f1": 0.5, "val_loss": 0.1}, {"best_f1": 0.6, "best_val_loss": 0.9})
    assert T.better({"val_f1": 0.0, "val_loss": 1.0}, {"best_f1": 0.0, "best_step": 250})  # a checkpoint before
