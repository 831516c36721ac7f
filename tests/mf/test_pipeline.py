"""The MoreFusion pipeline (mf.pipeline) on a tiny rendered scene (experiments.gen_dataset: a real pile, real
rendering): run() equals the step-by-step calls of mf.fusion / mf.icp / mf.icc, refinement lowers the error of
perturbed poses, batched ICC groups equal groups refined alone, the pose-network path, and bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import eval_refinement as er
from experiments import gen_dataset as gd
from experiments.config import load_config
from mf import data as mdata
from mf import fusion, icc, icp, metrics, pipeline
from sim import objects

OSET = objects.load_object_set("primitives")
CFG = pipeline.PipelineConfig(
    fusion=fusion.FusionParams(dim=16, max_objects=8, bg_dim=32), icc=icc.ICCParams(dim=16, n_iters=20),
    icc_points=300, icp_model_points=300, icp_scene_points=4000, icp_iters=30)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    gd.generate(load_config("gen_dataset", [f"out={root}", "scenes=1", "frames=3", "width=160", "height=120",
                                            "objects_per_pile=3,3", "seed=2", "progress=false"]).to_dict())
    ds = mdata.FrameDataset(root, "all")
    return [ds[i] for i in range(len(ds))]


def _gt(frame):
    return {int(g): frame["T_cam2world"] @ T for g, T in zip(frame["instance_ids"], frame["Ts_cad2cam"])}


def _perturbed(frame, seed=0):
    gt = _gt(frame)
    return lambda ids, _c: er.perturb(np.stack([gt[int(g)] for g in ids]), np.random.default_rng(seed), 10.0, 0.01)


def _add(T, T_gt, class_ids):
    out = []
    for a, b, c in zip(T, T_gt, class_ids):
        p = jnp.asarray(OSET.by_id(int(c)).surface_points[::4], jnp.float32)
        out.append(float(metrics.add_s(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), p)))
    return np.asarray(out)


@pytest.fixture(scope="module")
def tables():
    return pipeline.object_tables(OSET, CFG, seed=0)


@pytest.fixture(scope="module")
def result(scene, tables):
    return pipeline.run(scene, tables, CFG, jax.random.key(0), init_poses=_perturbed(scene[-1]))


def test_run_equals_step_by_step_calls(scene, tables, result):
    # fusion by hand: associate + fuse_frame for every view
    fp = CFG.fusion
    look = [f["T_cam2world"][:3, 3] + f["T_cam2world"][:3, 2] * float(np.nanmedian(f["depth"])) for f in scene]
    pitch = CFG.bg_extent / fp.bg_dim
    st = fusion.init_state(fp, np.mean(look, 0) - pitch * (fp.bg_dim - 1) / 2, pitch)
    diag = {c.class_id: float(c.bbox_diagonal) for c in OSET}
    for f in scene:
        st, lab, _ = fusion.associate(fp, st, f["depth"], f["instance_label"], f["class_label"],
                                      f["intrinsic_matrix"], f["T_cam2world"], diag)
        st = fusion.fuse_frame(fp, st, f["depth"], lab, f["intrinsic_matrix"], f["T_cam2world"])
    for a, b in zip(jax.tree_util.tree_leaves(st), jax.tree_util.tree_leaves(result.fused.state)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=1e-5)
    n = len(result.instance_ids)
    assert 1 <= n <= 3 and result.n_frames == 3
    T0 = result.poses["none"]
    np.testing.assert_allclose(T0, _perturbed(scene[-1])(result.instance_ids, None))
    # ICC by hand on the fused grids (objects padded to icc_pad), ICP by hand (all observed points: no subsampling)
    objs = [OSET.by_id(int(c)) for c in result.class_ids]
    pad = -(-n // CFG.icc_pad) * CFG.icc_pad
    sel = list(range(n)) + [0] * (pad - n)
    grids = [fusion.target_grids(fp, st, int(result.slots[i])) for i in sel]
    psd = [icc.object_points_sdf(objs[i].solid_points, objs[i].surface_points, CFG.icc_points, seed=0) for i in sel]
    prob = icc.make_problem(np.stack([p[0] for p in psd]), np.stack([p[1] for p in psd]),
                            np.stack([p[2] for p in psd]), np.stack([np.asarray(g.target) for g in grids]),
                            np.stack([np.asarray(g.no_entry) for g in grids]),
                            np.stack([np.asarray(g.origin) for g in grids]), [float(g.pitch) for g in grids],
                            active=np.arange(pad) < n)
    res = icc.refine(CFG.icc, prob, T0[sel].astype(np.float32))
    np.testing.assert_allclose(result.poses["icc"], np.asarray(res.T_world_cad)[:n], atol=2e-4)
    assert result.icc[0]["loss_final"] == pytest.approx(float(res.loss_final), rel=1e-4, abs=1e-6)

    def icp_by_hand(T_init):
        out = []
        for T, oc, g in zip(T_init, objs, result.instance_ids):
            mp, mm = icp.prepare_points(oc.surface_points, CFG.icp_model_points, voxel_size=None, seed=0)
            pts = result.fused.points[int(g)]
            sp, sm = icp.prepare_points(pts, CFG.icp_scene_points, voxel_size=CFG.icp_voxel)
            assert sm.sum() < CFG.icp_scene_points  # padded, not subsampled: independent of the seed
            T1, _ = icp.icp(jnp.asarray(T, jnp.float32), mp, mm, sp, sm, max_iters=CFG.icp_iters,
                            max_corr_dist=CFG.icp_max_corr_dist)
            out.append(np.asarray(T1))
        return np.stack(out)

    np.testing.assert_allclose(result.poses["icp"], icp_by_hand(T0), atol=2e-4)
    np.testing.assert_allclose(result.poses["icc+icp"], icp_by_hand(result.poses["icc"]), atol=5e-4)


def test_refinement_lowers_error_of_perturbed_poses(scene, result):
    gt = _gt(scene[-1])
    T_gt = np.stack([gt[int(g)] for g in result.instance_ids])
    err = {m: _add(result.poses[m], T_gt, result.class_ids) for m in pipeline.METHODS}
    assert err["none"].mean() > 0.004  # the perturbation is real
    assert err["icc+icp"].mean() < 0.6 * err["none"].mean(), err
    assert err["icc"].mean() < err["none"].mean(), err
    for T in result.poses.values():  # rigid transforms
        R = T[:, :3, :3]
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-4)
    assert 0.0 <= result.visibility.min() and result.visibility.max() <= 1.0
    assert set(result.timings_s) == {"fuse_s", "init_s", "icp_s", "icc_s"}


def test_batched_icc_groups_equal_groups_alone(result, tables):
    """Fixed-size problems refined S groups per vmapped call give the poses of each group refined alone."""
    n = len(result.instance_ids)
    grids = [fusion.target_grids(CFG.fusion, result.fused.state, int(k)) for k in result.slots]
    base = pipeline.RefineInputs(
        class_index=tables.index(result.class_ids), T_init=result.poses["none"],
        points=[result.fused.points[int(g)] for g in result.instance_ids],
        target=np.stack([np.asarray(g.target) for g in grids]),
        no_entry=np.stack([np.asarray(g.no_entry) for g in grids]),
        origin=np.stack([np.asarray(g.origin) for g in grids]), pitch=np.asarray([float(g.pitch) for g in grids]))
    # three copies of the scene as three groups, the second with shifted start poses
    shift = np.eye(4)
    shift[:3, 3] = [0.004, -0.003, 0.002]
    cat = lambda *xs: np.concatenate(xs)  # noqa: E731
    T3 = cat(base.T_init, shift @ base.T_init, base.T_init)
    three = pipeline.RefineInputs(class_index=cat(*[base.class_index] * 3), T_init=T3, points=base.points * 3,
                                  target=cat(*[base.target] * 3), no_entry=cat(*[base.no_entry] * 3),
                                  origin=cat(*[base.origin] * 3), pitch=cat(*[base.pitch] * 3),
                                  group=np.repeat([5, 7, 9], n))
    fixed = dataclasses.replace(CFG, icc_max_inside=128, icc_max_surface=64, icc_groups_per_batch=2)
    T_all, info = pipeline.refine_icc(fixed, tables, three)
    assert [i["group"] for i in info] == [5, 7, 9]
    for k in range(3):
        one = dataclasses.replace(three, class_index=base.class_index, T_init=T3[k * n:(k + 1) * n],
                                  points=base.points, target=base.target, no_entry=base.no_entry, origin=base.origin,
                                  pitch=base.pitch, group=None)
        T_one, _ = pipeline.refine_icc(fixed, tables, one)
        np.testing.assert_allclose(T_all[k * n:(k + 1) * n], T_one, atol=2e-4)
    np.testing.assert_allclose(T_all[:n], T_all[2 * n:], atol=1e-6)
    assert not np.allclose(T_all[:n], T_all[n:2 * n], atol=1e-4)


def test_network_poses_path(scene, tables):
    from mf import instances as inst
    from mf import posenet as pn

    mc = inst.network_config_for(OSET, "morefusion", image_size=32, grid_size=16, width_mult=0.125,
                                 trunk_blocks=(1, 1, 1, 1))
    model_points, _ = inst.class_tables(mc, OSET, 8)
    params = pn.init_params(mc, jax.random.key(0), pn.synthetic_batch(mc, 0, 2, 16, model_points))
    net = pipeline.PoseNet(mc, params, n_points=16, min_visible_pixels=20)
    cfg = dataclasses.replace(CFG, methods=("none", "icp"))
    res = pipeline.run(scene, tables, cfg, jax.random.key(1), net=net)
    n = len(res.instance_ids)
    assert n >= 1 and res.confidence.shape == (n,) and set(res.poses) == {"none", "icp"}
    # the initial poses are the network's camera-frame predictions mapped to the world by the reference camera
    T_cw = np.linalg.inv(scene[-1]["T_cam2world"])
    T_cam = np.einsum("ij,njk->nik", T_cw, res.poses["none"])
    np.testing.assert_allclose(T_cam[:, 3], np.tile([0.0, 0, 0, 1], (n, 1)), atol=1e-6)
    assert np.all(np.isfinite(res.poses["icp"]))


def test_bad_input(scene, tables):
    with pytest.raises(ValueError, match="exactly one of net"):
        pipeline.run(scene, tables, CFG, jax.random.key(0))
    with pytest.raises(ValueError, match="methods must be a non-empty subset"):
        pipeline.PipelineConfig(methods=("foo",))
    with pytest.raises(ValueError, match="icc.dim 32 != fusion.dim 16"):
        pipeline.PipelineConfig(fusion=fusion.FusionParams(dim=16))
    with pytest.raises(ValueError, match=r"class id\(s\) \[99\] not in the object tables"):
        tables.index([1, 99])
    with pytest.raises(ValueError, match="init_poses returned shape"):
        pipeline.run(scene, tables, CFG, jax.random.key(0), init_poses=lambda ids, c: np.zeros((len(ids) + 1, 4, 4)))
    with pytest.raises(ValueError, match="no frames"):
        pipeline.fuse_views(CFG, [], tables.diagonal_of)
