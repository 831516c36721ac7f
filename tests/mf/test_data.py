"""Readers (mf.data): frame validation, per-instance samples, prefetching loader — on a real generated dataset."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import threading
import time

import cv2
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from experiments import gen_dataset as gd
from experiments.config import load_config
from mf import data
from sim import objects


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds_data")
    cfg = load_config("gen_dataset", [f"out={root}", "scenes=2", "frames=2", "objects_per_pile=4,5", "seed=11",
                                      "width=320", "height=240", "progress=false"]).to_dict()
    gd.generate(cfg)
    return root


@pytest.fixture(scope="module")
def oset():
    return objects.load_object_set("primitives")


def test_frame_dataset_splits(ds):
    tr, va, al = data.FrameDataset(ds, "train"), data.FrameDataset(ds, "val"), data.FrameDataset(ds, "all")
    assert len(tr) == 2 and len(va) == 2 and len(al) == 4
    assert {tr.scene_id(i) for i in range(len(tr))} == {0} and {va.scene_id(i) for i in range(len(va))} == {1}
    fr = al[0]
    data.validate_frame(fr)
    with pytest.raises(IndexError):
        al[4]
    with pytest.raises(ValueError, match="split"):
        data.FrameDataset(ds, "test")
    with pytest.raises(ValueError, match="manifest"):
        data.FrameDataset(ds / "00000000")


def corrupt(fr, **kw):
    out = {k: v.copy() for k, v in fr.items()}
    out.update(kw)
    return out


def test_validate_frame_rejects_bad_frames(ds):
    fr = data.FrameDataset(ds, "all")[0]
    data.validate_frame(fr)
    with pytest.raises(ValueError, match="missing"):
        data.validate_frame({k: v for k, v in fr.items() if k != "depth"})
    with pytest.raises(ValueError, match="dtype"):
        data.validate_frame(corrupt(fr, depth=fr["depth"].astype(np.float64)))
    with pytest.raises(ValueError, match="shape"):
        data.validate_frame(corrupt(fr, depth=fr["depth"][:-1]))
    lab = fr["instance_label"].copy()
    lab[0, 0] = 99
    with pytest.raises(ValueError, match="not in instance_ids"):
        data.validate_frame(corrupt(fr, instance_label=lab))
    d = fr["depth"].copy()
    d[fr["instance_label"] == 1] = np.nan
    with pytest.raises(ValueError, match="NaN depth"):
        data.validate_frame(corrupt(fr, depth=d))
    with pytest.raises(ValueError, match="visibility"):
        data.validate_frame(corrupt(fr, visibility=fr["visibility"] + 1.5))
    cl = fr["class_label"].copy()
    cl[fr["instance_label"] == 1] += 1
    with pytest.raises(ValueError, match="class_label"):
        data.validate_frame(corrupt(fr, class_label=cl))
    T = fr["Ts_cad2cam"].copy()
    T[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="rigid"):
        data.validate_frame(corrupt(fr, Ts_cad2cam=T))


def test_instance_sample_geometry(ds, oset):
    frames = data.FrameDataset(ds, "all")
    cfg = data.SampleConfig(crop_size=64, n_points=300, min_visible_pixels=30)
    rng = np.random.default_rng(0)
    n = 0
    for i in range(len(frames)):
        fr = frames[i]
        for iid in data.eligible_instances(fr, cfg):
            s = data.instance_sample(fr, iid, cfg, rng)
            assert set(s) == set(data.SAMPLE_KEYS)
            assert s["rgb"].shape == (64, 64, 3) and s["rgb"].dtype == np.uint8
            assert s["mask"].shape == (64, 64) and s["points"].shape == (300, 3) and s["points"].dtype == np.float32
            assert s["point_index"].shape == (300,) and s["point_index"].max() < 64 * 64
            np.testing.assert_array_equal(s["pix"][:, 0] * 64 + s["pix"][:, 1], s["point_index"])
            # points lie on the CAD model at the ground-truth pose
            T = s["T_cad2cam"].astype(np.float64)
            p_obj = (s["points"] - T[:3, 3]) @ T[:3, :3]
            d = np.abs(trimesh.proximity.closest_point(oset.by_id(int(s["class_id"])).visual_mesh, p_obj[::5])[1])
            assert np.median(d) < 2e-3
            # each point's crop pixel is in the (resized) instance mask
            assert s["mask"].ravel()[s["point_index"]].mean() > 0.9
            # RGB is zero outside the mask (up to resampling at its border)
            near = cv2.dilate(s["mask"].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            assert np.all(s["rgb"][~near] == 0)
            assert np.mean(s["rgb"][s["mask"]].sum(-1) > 0) > 0.9
            # quaternion / translation are T_cad2cam
            w, x, y, z = s["quaternion"]
            R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                          [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                          [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
            np.testing.assert_allclose(R, T[:3, :3], atol=1e-5)
            np.testing.assert_allclose(s["translation"], T[:3, 3], atol=1e-6)
            assert s["n_pixels"] >= 30 and 0 < s["visibility"] <= 1
            n += 1
    assert n >= 6
    fr = frames[0]
    iid = data.eligible_instances(fr, cfg)[0]
    a = data.instance_sample(fr, iid, cfg, np.random.default_rng(5))
    b = data.instance_sample(fr, iid, cfg, np.random.default_rng(5))
    np.testing.assert_array_equal(a["points"], b["points"])
    with pytest.raises(ValueError, match="not in the frame"):
        data.instance_sample(fr, 99, cfg, rng)
    # non-target points: other surfaces near the instance, never the instance's own pixels
    cfg_nt = data.SampleConfig(crop_size=64, n_points=300, min_visible_pixels=30, nontarget_points=200, nontarget_radius=0.2)
    s = data.instance_sample(fr, iid, cfg_nt, np.random.default_rng(1))
    assert s["nontarget_points"].shape == (200, 3) and s["n_nontarget"] > 200
    c = np.median(s["points"], axis=0)
    assert np.all(np.linalg.norm(s["nontarget_points"] - c, axis=1) <= 0.2 + 1e-5)
    K = fr["intrinsic_matrix"]
    q = s["nontarget_points"]
    u = np.round(K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]).astype(int)
    assert not np.any(fr["instance_label"][v, u] == iid)
    big = data.SampleConfig(min_visible_pixels=10**6)
    with pytest.raises(ValueError, match="min_visible_pixels"):
        data.instance_sample(fr, iid, big, rng)
    assert data.eligible_instances(fr, big) == []
    with pytest.raises(ValueError, match="n_points"):
        data.SampleConfig(n_points=0)


@settings(max_examples=50, deadline=None)
@given(y0=st.integers(0, 50), x0=st.integers(0, 50), h=st.integers(1, 40), w=st.integers(1, 40),
       margin=st.floats(0, 0.5))
def test_crop_box_contains_mask(y0, x0, h, w, margin):
    mask = np.zeros((100, 100), bool)
    mask[y0 : y0 + h, x0 : x0 + w] = True
    by0, bx0, by1, bx1 = data.crop_box(mask, margin)
    assert by1 - by0 == bx1 - bx0 >= max(h, w)
    assert by0 <= y0 and bx0 <= x0 and by1 >= y0 + h and bx1 >= x0 + w


def test_instance_dataset_and_loader(ds):
    frames = data.FrameDataset(ds, "all")
    cfg = data.SampleConfig(crop_size=32, n_points=64, min_visible_pixels=30)
    inst = data.InstanceDataset(frames, cfg)
    n = len(inst)
    assert n >= 8
    expected = sum(len(data.eligible_instances(frames[i], cfg)) for i in range(len(frames)))
    assert n == expected  # the manifest-built index agrees with the frames
    only = data.InstanceDataset(frames, cfg, class_ids=[int(frames.frame_info[0]["class_ids"][0])])
    assert 0 < len(only) < n
    bs = 4
    seen = []
    with data.Loader(n, inst.get, bs, shuffle=True, seed=1, epochs=2, num_threads=2, prefetch=2) as loader:
        batches = list(loader)
    assert len(batches) == 2 * (n // bs)
    for b in batches:
        assert b["rgb"].shape == (bs, 32, 32, 3) and b["points"].shape == (bs, 64, 3) and b["class_id"].shape == (bs,)
        seen.append(list(zip(b["class_id"].tolist(), b["instance_id"].tolist())))
    # same seed, different thread count -> identical batches
    loader1 = data.Loader(n, inst.get, bs, shuffle=True, seed=1, epochs=2, num_threads=1, prefetch=1)
    for b1, b2 in zip(loader1, batches):
        for k in b1:
            np.testing.assert_array_equal(b1[k], b2[k])
    # each epoch is a permutation: every item once (drop_last drops n % bs)
    ep = data.Loader(n, lambda i, rng: {"i": np.int64(i)}, bs, epochs=1, drop_last=False)
    got = np.concatenate([b["i"] for b in ep])
    assert sorted(got.tolist()) == list(range(n))
    with pytest.raises(ValueError, match="empty"):
        data.Loader(0, inst.get, 1)
    with pytest.raises(ValueError, match="batch_size"):
        data.Loader(3, inst.get, 4)


def test_loader_prefetches_ahead_and_stops():
    made = []
    lock = threading.Lock()

    def get(i, rng):
        time.sleep(0.005)
        with lock:
            made.append(i)
        return {"x": np.full(3, i, np.float32), "r": np.float32(rng.uniform())}

    loader = data.Loader(100, get, 2, shuffle=False, epochs=None, num_threads=2, prefetch=3,
                         transform=lambda b: {**b, "sum": b["x"].sum()})
    it = iter(loader)
    first = next(it)
    np.testing.assert_array_equal(first["x"][:, 0], [0, 1])
    assert first["sum"] == 3
    time.sleep(0.3)  # consumer busy: producer fills the queue meanwhile
    with lock:
        ahead = len(made)
    assert ahead >= 2 + 3 * 2  # first batch + prefetch batches already built
    assert ahead <= 2 + (3 + 2 + 1) * 2 + 2  # bounded by prefetch (+ batches in flight)
    for k in range(1, 4):
        np.testing.assert_array_equal(next(it)["x"][:, 0], [2 * k, 2 * k + 1])  # in order
    it.close()
    loader.close()
    assert loader._thread is None  # threads stopped even with epochs=None


def test_grouped_order_and_frame_cache(ds):
    frames = data.FrameDataset(ds, "all")
    cfg = data.SampleConfig(crop_size=32, n_points=64, min_visible_pixels=30)
    plain = data.InstanceDataset(frames, cfg)
    cached = data.InstanceDataset(frames, cfg, cache_frames=2)
    order = cached.grouped_order(np.random.default_rng(0), group_frames=2)
    assert sorted(order.tolist()) == list(range(len(cached)))
    # items of a frame stay inside one block of 2 frames
    fids = [cached.index[i][0] for i in order]
    blocks = []
    for f in fids:
        if not blocks or (f not in blocks[-1] and len(blocks[-1]) == 2):
            blocks.append([])
        if f not in blocks[-1]:
            blocks[-1].append(f)
    assert sum(len(b) for b in blocks) == len(frames)
    for i in order[:6]:
        a = plain.get(int(i), np.random.default_rng(int(i)))
        b = cached.get(int(i), np.random.default_rng(int(i)))
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    assert len(cached._cache) <= 2
    loader = data.Loader(len(cached), cached.get, 3, order=lambda e: cached.grouped_order(np.random.default_rng([7, e])))
    got = np.concatenate([b["instance_id"] for b in loader])
    assert len(got) == 3 * (len(cached) // 3)
    bad = data.Loader(len(cached), cached.get, 3, order=lambda e: np.zeros(len(cached), np.int64))
    with pytest.raises(ValueError, match="permutation"):
        list(bad)
