"""Dataset generation (experiments.gen_dataset): real piles (sim.piles), real rendering, schema + geometry checks,
resume and failure atomicity."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json
import pathlib

import cv2
import numpy as np
import pytest
import trimesh

from experiments import gen_dataset as gd
from experiments.config import load_config
from mf import data
from sim import cameras, objects, render


def make_cfg(out, **kw):
    over = [f"out={out}", "scenes=2", "frames=3", "objects_per_pile=3,5", "seed=3", "progress=false"]
    over += [f"{k}={v}" for k, v in kw.items()]
    return load_config("gen_dataset", over).to_dict()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    cfg = make_cfg(root)
    summary = gd.generate(cfg)
    return root, cfg, summary


@pytest.fixture(scope="module")
def oset():
    return objects.load_object_set("primitives")


def frames_of(root):
    return sorted(pathlib.Path(root).glob("*/*.npz"))


def test_schema_and_manifest(dataset):
    root, cfg, summary = dataset
    assert summary["frames_written"] == 6 and summary["frames_total"] == 6
    m = json.loads((root / "manifest.json").read_text())
    files = frames_of(root)
    assert sorted(m["items"]) == sorted(f"{p.parent.name}/{p.stem}" for p in files)
    splits = json.loads((root / "splits.json").read_text())
    assert splits == {"train": [0], "val": [1]}
    assert {v["split"] for k, v in m["items"].items() if k.startswith("00000000/")} == {"train"}
    for p in files:
        fr = data.read_frame(p, validate=True)  # keys, dtypes, shapes, label/visibility consistency
        H, W = fr["depth"].shape
        assert (H, W) == (cfg["height"], cfg["width"])
        assert fr["rgb"].shape == (H, W, 3)
        N = len(fr["instance_ids"])
        assert 3 <= N <= 5
        np.testing.assert_array_equal(fr["instance_ids"], np.arange(1, N + 1))
        assert np.all((fr["visibility"] >= 0) & (fr["visibility"] <= 1))
        np.testing.assert_allclose(fr["intrinsic_matrix"], cameras.intrinsics_from_fovy(45.0, W, H))
        info = m["items"][f"{p.parent.name}/{p.stem}"]
        assert info["class_ids"] == fr["class_ids"].tolist()
        counts = np.bincount(fr["instance_label"].ravel(), minlength=N + 1)[1:]
        assert info["visible_pixels"] == counts.tolist()
        assert (fr["instance_label"] > 0).sum() > 500  # the camera looks into the pile


def test_poses_chain_to_pile_world_poses(dataset, oset):
    root, cfg, _ = dataset
    piles = np.load(root / "piles.npz")
    for p in frames_of(root):
        s = int(p.parent.name)
        fr = data.read_frame(p)
        N = int(piles["n_objects"][s])
        np.testing.assert_array_equal(fr["class_ids"], piles["class_ids"][s, :N])
        T_world_obj = fr["T_cam2world"][None] @ fr["Ts_cad2cam"]
        np.testing.assert_allclose(T_world_obj, piles["T_world_obj"][s, :N], atol=1e-9)
        # the camera is 1 m from a look-at target inside the pile's bounding box, elevation 45..90 deg
        bmin, bmax = gd.pile_bbox(oset, fr["class_ids"], T_world_obj)
        tgt = fr["T_cam2world"][:3, 3] + fr["T_cam2world"][:3, 2] * cfg["distance"]
        assert np.all(tgt >= bmin - 1e-6) and np.all(tgt <= bmax + 1e-6)
        assert 45 - 1e-6 <= np.degrees(np.arcsin(-fr["T_cam2world"][2, 2])) <= 90 + 1e-6


def test_depth_on_mesh_surface_and_silhouette_iou(dataset, oset):
    """Depth back-projected through K lands on the visual mesh at the GT pose (median < 2 mm); the mesh
    projected with Ts_cad2cam and K covers its mask (IoU > 0.9) for unoccluded objects."""
    root, _, _ = dataset
    n_iou = 0
    for p in frames_of(root)[::2]:
        fr = data.read_frame(p)
        K = fr["intrinsic_matrix"]
        P = render.depth_to_points(fr["depth"], K)
        H, W = fr["depth"].shape
        for j, (iid, cid) in enumerate(zip(fr["instance_ids"], fr["class_ids"])):
            mask = fr["instance_label"] == iid
            if mask.sum() < 100:
                continue
            T = fr["Ts_cad2cam"][j]
            mesh = oset.by_id(int(cid)).visual_mesh
            pts = P[mask]
            p_obj = (pts - T[:3, 3]) @ T[:3, :3]  # R^T (p - t)
            sub = p_obj[:: max(1, len(p_obj) // 400)]
            dist = np.abs(trimesh.proximity.closest_point(mesh, sub)[1])
            assert np.median(dist) < 2e-3, (p, iid, np.median(dist))
            if fr["visibility"][j] >= 0.999:
                v_cam = mesh.vertices @ T[:3, :3].T + T[:3, 3]
                uv = v_cam[:, :2] / v_cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
                sil = np.zeros((H, W), np.uint8)
                for tri in np.round(uv[mesh.faces] * 16).astype(np.int32):  # union of projected triangles
                    cv2.fillConvexPoly(sil, tri, 1, shift=4)
                sil = sil.astype(bool)
                iou = (sil & mask).sum() / (sil | mask).sum()
                assert iou > 0.9, (p, iid, iou)
                n_iou += 1
    assert n_iou >= 3


def test_resume_skips_done_frames(dataset):
    root, cfg, _ = dataset
    before = {p: p.stat().st_mtime_ns for p in frames_of(root)}
    again = gd.generate(cfg)
    assert again["frames_written"] == 0 and again["frames_skipped"] == 6 and again["frames_total"] == 6
    assert {p: p.stat().st_mtime_ns for p in frames_of(root)} == before
    other = dict(cfg, seed=4)
    with pytest.raises(ValueError, match="another job"):
        gd.generate(other)


def test_failing_write_never_lists_partial_frames(tmp_path):
    """Disk full during writing: the manifest lists only complete frames, resume finishes without duplicates."""
    cfg = make_cfg(tmp_path, frames=2, width=160, height=120, visibility="false")
    calls = []

    def full_disk_after_two(path, payload):
        calls.append(path)
        if len(calls) == 3:
            # a real atomic writer fails before the rename: simulate a partial temp file that is cleaned up
            raise OSError(28, "No space left on device")
        gd.sio.atomic_write_bytes(path, payload)

    with pytest.raises(OSError, match="No space"):
        gd.generate(cfg, write_bytes=full_disk_after_two)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert len(m["items"]) == 2
    files = frames_of(tmp_path)
    assert sorted(f"{p.parent.name}/{p.stem}" for p in files) == sorted(m["items"])
    for p in files:
        data.read_frame(p)  # complete, loadable
    assert not list(tmp_path.glob("**/*.tmp"))
    summary = gd.generate(cfg)
    assert summary["frames_written"] == 2 and summary["frames_skipped"] == 2
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert len(m["items"]) == 4 == len(frames_of(tmp_path))
    fr = data.read_frame(files[0], validate=True)
    assert np.all(np.isnan(fr["visibility"]))  # visibility=false


def test_workers_match_single_process(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    kw = dict(frames=2, width=160, height=120)
    gd.generate(make_cfg(a, workers=1, **kw))
    gd.generate(make_cfg(b, workers=2, **kw))
    fa, fb = frames_of(a), frames_of(b)
    assert [p.relative_to(a) for p in fa] == [p.relative_to(b) for p in fb] and len(fa) == 4
    for pa, pb in zip(fa, fb):  # deterministic, independent of the worker split
        x, y = data.read_frame(pa), data.read_frame(pb)
        for k in data.FRAME_SCHEMA:
            if k == "depth":  # the GL depth buffer may differ by 1 ulp between GL contexts
                np.testing.assert_allclose(x[k], y[k], rtol=0, atol=2e-6)
                np.testing.assert_array_equal(np.isnan(x[k]), np.isnan(y[k]))
            else:
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_fully_hidden_object_has_zero_visibility(oset):
    """A can under a box lying over it is invisible from the top: visibility exactly 0."""
    can, box = oset.by_name("007_tuna_fish_can"), oset.by_name("003_cracker_box")
    T_can = np.eye(4)
    T_can[:3, 3] = [0, 0, -can.visual_mesh.bounds[0, 2]]
    # cracker box lying flat (its thinnest axis vertical), above the can
    ext = box.extents
    thin = int(np.argmin(ext))
    R = np.eye(3)
    if thin != 2:
        R = trimesh.geometry.align_vectors(np.eye(3)[thin], [0, 0, 1])[:3, :3]
    T_box = np.eye(4)
    T_box[:3, :3] = R
    lo = (box.visual_mesh.vertices @ R.T).min(0)
    T_box[:3, 3] = -(box.visual_mesh.vertices @ R.T).mean(0) * [1, 1, 0] + [0, 0, can.extents[2] + 0.002 - lo[2]]
    with render.ObjectSceneRenderer(oset, 160, 120) as r:
        r.set_objects([can.class_id, box.class_id], np.stack([T_can, T_box]))
        K = cameras.intrinsics_from_fovy(45.0, 160, 120)
        fr = r.render_frame(K, cameras.top_down_camera([0, 0, 0], 1.0))
        data.validate_frame(fr)
        assert fr["visibility"][0] == 0.0 and not np.any(fr["instance_label"] == 1)
        assert fr["visibility"][1] == pytest.approx(1.0)
        # from the side the can shows
        T2 = cameras.spherical_look_at([0, 0, 0.03], 0.6, np.deg2rad(20), 0.3)
        fr2 = r.render_frame(K, T2)
        assert fr2["visibility"][0] > 0
        # visibility = visible pixels / full-image alone silhouette (the fast path reads back boxes only)
        sets = [r._visual_geoms_of_slot[r.slot_of_class[int(c)]] for c in fr2["class_ids"]]
        alone = r.renderer.render_alone(r.data, K, T2, sets)
        for j, a in enumerate(alone):
            assert fr2["visibility"][j] == pytest.approx((fr2["instance_label"] == j + 1).sum() / a.sum())
        # a camera that sees nothing (looking up, no sky geometry) is an error
        with pytest.raises(ValueError, match="sees nothing"):
            r.render_frame(K, cameras.look_at([0, 0, 1], [0, 0, 2], up=[0, 1, 0]))
        with pytest.raises(ValueError, match="distinct"):
            r.set_objects([can.class_id, can.class_id], np.stack([T_can, T_box]))
        with pytest.raises(ValueError, match="not in object set"):
            r.set_objects([999], T_can[None])


def test_bad_config(tmp_path):
    with pytest.raises(ValueError, match="unknown object set"):
        gd.generate(make_cfg(tmp_path / "x", objects="nope"))
    with pytest.raises(ValueError, match="zero frames"):
        gd.generate(make_cfg(tmp_path / "y", frames=0))
    with pytest.raises(ValueError, match="objects_per_pile"):
        gd.generate(make_cfg(tmp_path / "z", objects_per_pile="5,3"))
    with pytest.raises(ValueError, match="unknown config key"):
        load_config("gen_dataset", ["nope=1"])


def test_split_scenes_ratio():
    s = gd.split_scenes(1200, 200 / 1200)
    assert len(s["train"]) == 1000 and len(s["val"]) == 200 and s["val"][0] == 1000
    assert gd.split_scenes(2, 1 / 6) == {"train": [0], "val": [1]}
    assert gd.split_scenes(1, 1 / 6) == {"train": [0], "val": []}
    assert gd.split_scenes(12, 0.0)["val"] == []


def test_show_dataset_outputs(dataset, oset):
    from experiments import show_dataset

    root, _, _ = dataset
    out = root / "show"
    res = show_dataset.main([f"dataset={root}", f"out={out}", "frames=0,3", "scene=1", "sheet_width=160",
                             "cloud_points=500", "bench_batches=2", "bench_batch_size=2", "bench_threads=[2]",
                             "bench_step_s=0.0", "crop_size=32", "n_points=16"])
    import imageio.v2 as imageio

    sheet = imageio.imread(out / "contact_sheet.png")
    assert sheet.shape == (2 * 120, 3 * 160, 3)
    assert sheet[..., :].std() > 10  # not blank
    sc = trimesh.load(out / "scene_00000001.glb")
    piles = np.load(root / "piles.npz")
    N = int(piles["n_objects"][1])
    kinds = [type(g).__name__ for g in sc.geometry.values()]
    assert kinds.count("Trimesh") == N + 1 and "Path3D" in kinds and "PointCloud" in kinds
    # the meshes in the GLB sit at the pile's world poses
    for j in range(N):
        cls = oset.by_id(int(piles["class_ids"][1, j]))
        name = f"obj_{j}_{cls.name}"
        T, geom = sc.graph[name]
        np.testing.assert_allclose(T, piles["T_world_obj"][1, j], atol=1e-6)
    # one frustum (apex + 4 corners + 4 edges + 2 marker lines) per frame of the scene
    path = [g for g in sc.geometry.values() if type(g).__name__ == "Path3D"][0]
    assert len(path.vertices) == 3 * 10 * 2  # GLB stores LINES: two vertices per segment
    assert [r["order"] for r in res["loader_bench"]] == ["uniform", "grouped"]
    assert res["loader_bench"][0]["batches"] == 2
    assert json.loads((out / "loader_bench.json").read_text())[0]["threads"] == 2
    with pytest.raises(ValueError, match="out of range"):
        show_dataset.main([f"dataset={root}", f"out={out}", "frames=99"])


def test_top_down_frame(tmp_path):
    cfg = make_cfg(tmp_path, frames=1, top_down="true", width=160, height=120, visibility="false")
    summary = gd.generate(cfg)
    assert summary["frames_written"] == 4  # 1 trajectory + 1 top-down frame per scene
    for s in (0, 1):
        fr = data.read_frame(tmp_path / f"{s:08d}" / "00000001.npz", validate=True)
        T = fr["T_cam2world"]
        np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-9)  # looks straight down
        assert T[2, 3] == pytest.approx(cfg["distance"])
        assert (fr["instance_label"] > 0).any()


def test_scene_range_renders_the_same_frames_as_the_full_job(tmp_path, dataset):
    """A shard (scene_range) writes exactly its scenes' frames, byte-identical in content to the full job's."""
    root, cfg, _ = dataset
    part = tmp_path / "part"
    summary = gd.generate(make_cfg(part, scene_range="[1,2]"))
    assert summary["frames_written"] == 3 and summary["frames_skipped"] == 0
    assert [p.parent.name for p in frames_of(part)] == ["00000001"] * 3
    for p in frames_of(part):
        x, y = data.read_frame(p), data.read_frame(root / p.relative_to(part))
        for k in data.FRAME_SCHEMA:
            if k == "depth":
                np.testing.assert_allclose(x[k], y[k], rtol=0, atol=2e-6)
            else:
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    # the manifest meta does not depend on the range: a later full run resumes this folder
    assert gd.generate(make_cfg(part))["frames_skipped"] == 3
    with pytest.raises(ValueError, match="scene_range"):
        gd.generate(make_cfg(tmp_path / "bad", scene_range="[1,5]"))
