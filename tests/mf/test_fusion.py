import jax
import numpy as np
import pytest

from mf import fusion

H, W = 48, 64
KMAT = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]], np.float32)
PITCH = 0.02


def planar_scene(shift_px=0):
    """Camera at the world origin looking along +z; two 16x16 px squares at z = 1 m (slots 0, 1), background
    plane at z = 1.5 m, one pixel without depth."""
    depth = np.full((H, W), 1.5, np.float32)
    lab = np.full((H, W), fusion.BACKGROUND, np.int32)
    v, u = np.mgrid[0:H, 0:W]
    a = (u >= 14 + shift_px) & (u < 30 + shift_px) & (v >= 16) & (v < 32)
    b = (u >= 30 + shift_px) & (u < 46 + shift_px) & (v >= 16) & (v < 32)
    depth[a | b] = 1.0
    lab[a], lab[b] = 0, 1
    depth[0, 0] = np.nan
    return depth, lab


def _centers(st, k, p):
    r = np.arange(p.dim)
    ijk = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1)
    return np.asarray(st.origins[k]) + np.asarray(st.pitches[k]) * ijk


def make_state(p):
    st = fusion.init_state(p, [-0.8, -0.8, 0.5], 0.1)  # background grid: 16^3 x 10 cm
    # object grids centred on the squares' centres at depth 1 m (grid centre slightly behind the surface)
    st = fusion.add_object(p, st, 0, 1, [(26.0 - 31.5) / 60, 0.0, 1.065], PITCH)
    st = fusion.add_object(p, st, 1, 2, [(37.5 - 31.5) / 60, 0.0, 1.065], PITCH)
    return st


@pytest.mark.parametrize("mode", ["raymarch", "projective"])
def test_free_where_rays_pass_unknown_behind(mode):
    p = fusion.FusionParams(dim=16, max_objects=3, bg_dim=16, free_space=mode)
    st = make_state(p)
    depth, lab = planar_scene()
    st = fusion.fuse_frame(p, st, depth, lab, KMAT, np.eye(4))
    g = fusion.target_grids(p, st, 0)
    c = _centers(st, 0, p)
    # pixel coordinates of the voxel centres
    u = 60 * c[..., 0] / c[..., 2] + 31.5
    v = 60 * c[..., 1] / c[..., 2] + 23.5
    in_a = (u > 14.5) & (u < 28.5) & (v > 16.5) & (v < 30.5)  # well inside square A
    front = c[..., 2] < 1.0 - 1.6 * PITCH
    behind = c[..., 2] > 1.0 + 1.6 * PITCH
    target, free, unknown, other = (np.asarray(x) > 0.5 for x in (g.target, g.free, g.unknown, g.nontarget))
    assert in_a.sum() > 100
    assert free[in_a & front].all()  # rays pass there
    assert unknown[in_a & behind].all()  # occluded by the square
    assert not target[front | behind].any()
    plane = in_a & (np.abs(c[..., 2] - 1.0) <= PITCH / 2 + 1e-6)
    assert target[plane].mean() > 0.95
    # exactly one class per voxel
    np.testing.assert_array_equal(target.astype(int) + free + unknown + other, 1)
    # the neighbouring square B (slot 1) shows up as "other" in A's grid, and is in no-entry
    in_b = (u > 30.5) & (u < 44.5) & (v > 16.5) & (v < 30.5) & (np.abs(c[..., 2] - 1.0) <= PITCH / 2 + 1e-6)
    assert in_b.sum() > 10 and other[in_b].mean() > 0.9
    ne = np.asarray(g.no_entry)
    assert ne[in_b].min() == 1 and ne[target].max() == 0 and ne[in_a & front].min() == 1
    # background grid got the z = 1.5 m plane
    assert int((np.asarray(st.bg_grid) > 0).sum()) > 20


def test_log_odds_values_and_clamping():
    p = fusion.FusionParams(dim=16, max_objects=3, bg_dim=16)
    st = make_state(p)
    depth, lab = planar_scene()
    st1 = fusion.fuse_frame(p, st, depth, lab, KMAT, np.eye(4))
    g = np.asarray(st1.grids[0])
    np.testing.assert_allclose(np.unique(g), [p.l_miss, 0.0, p.l_hit], rtol=1e-6)
    for _ in range(9):
        st1 = fusion.fuse_frame(p, st1, depth, lab, KMAT, np.eye(4))
    g = np.asarray(st1.grids[0])
    assert g.max() == pytest.approx(p.l_max, abs=1e-5)  # 10 hits: clamped at logit(0.97)
    assert g.min() == pytest.approx(p.l_min, abs=1e-5)  # 10 misses: clamped at logit(0.12)
    assert int(st1.n_frames[0]) == 10 and int(st1.n_frames[2]) == 0
    assert np.all(np.asarray(st1.grids[2]) == 0)  # inactive slot untouched


def test_raymarch_and_projective_agree():
    depth, lab = planar_scene()
    out = {}
    for mode in ("raymarch", "projective"):
        p = fusion.FusionParams(dim=16, max_objects=3, bg_dim=16, free_space=mode)
        st = fusion.fuse_frame(p, make_state(p), depth, lab, KMAT, np.eye(4))
        out[mode] = np.asarray(st.grids[:2])
    assert np.mean(np.sign(out["raymarch"]) == np.sign(out["projective"])) > 0.97


def test_ray_window_is_exact_when_the_footprint_fits():
    # 4x the resolution: grids span ~85 px of the 256 x 192 image
    s = 4
    Kb = KMAT.copy()
    Kb[:2] *= s
    Kb[0, 2], Kb[1, 2] = (W * s - 1) / 2, (H * s - 1) / 2
    depth, lab = planar_scene()
    depth = np.repeat(np.repeat(depth, s, 0), s, 1)
    lab = np.repeat(np.repeat(lab, s, 0), s, 1)
    out = {}
    for win in (0, 96, 32):
        p = fusion.FusionParams(dim=16, max_objects=3, bg_dim=16, ray_window=win)
        st = fusion.fuse_frame(p, make_state(p), depth, lab, Kb, np.eye(4))
        out[win] = np.asarray(st.grids[:2])
    np.testing.assert_array_equal(out[96], out[0])  # footprint <= 96 px: the same rays
    assert np.mean(out[32] == out[0]) > 0.95  # subsampled rays: nearly the same free space
    assert (out[0] < 0).sum() > 1000


def test_cad_aligned_grid_is_frozen():
    p = fusion.FusionParams(dim=16, max_objects=3, bg_dim=16)
    st = make_state(p)
    occ = np.zeros((16,) * 3, np.float32)
    occ[4:8, 4:8, 4:8] = 1.0
    st = fusion.set_object_occupancy(p, st, 0, occ)
    depth, lab = planar_scene()
    st2 = fusion.fuse_frame(p, st, depth, lab, KMAT, np.eye(4))
    np.testing.assert_array_equal(np.asarray(st2.grids[0]), np.asarray(st.grids[0]))
    assert (np.asarray(st2.grids[0]) > 0).sum() == 64
    assert not np.array_equal(np.asarray(st2.grids[1]), np.asarray(st.grids[1]))


def test_associate_tracks_by_iou_and_adds_new_instances():
    p = fusion.FusionParams(dim=16, max_objects=3, bg_dim=16, render_stride=2)
    st = fusion.init_state(p, [-0.8, -0.8, 0.5], 0.1)
    depth, lab = planar_scene()
    inst = np.where(lab >= 0, lab + 5, 0)  # detector ids 5 and 6
    cls = np.where(lab == 0, 1, np.where(lab == 1, 2, 0))
    diags = {1: 16 * PITCH, 2: 16 * PITCH}
    st, slot_label, assign = fusion.associate(p, st, depth, inst, cls, KMAT, np.eye(4), diags)
    assert sorted(assign) == [5, 6] and sorted(assign.values()) == [0, 1]
    assert np.asarray(st.class_ids)[assign[5]] == 1 and np.asarray(st.class_ids)[assign[6]] == 2
    np.testing.assert_allclose(np.asarray(st.pitches[:2]), PITCH)
    st = fusion.fuse_frame(p, st, depth, slot_label, KMAT, np.eye(4))
    # next frame: shifted by 2 px, ids renumbered and swapped; a third, new object appears in the corner
    depth2, lab2 = planar_scene(shift_px=2)
    inst2 = np.where(lab2 == 0, 9, np.where(lab2 == 1, 3, 0))
    cls2 = np.where(lab2 == 0, 1, np.where(lab2 == 1, 2, 0))
    depth2[36:46, 4:14], inst2[36:46, 4:14], cls2[36:46, 4:14] = 1.2, 7, 1
    st2, slot2, assign2 = fusion.associate(p, st, depth2, inst2, cls2, KMAT, np.eye(4), diags)
    assert assign2[9] == assign[5] and assign2[3] == assign[6]
    assert assign2[7] == 2 and bool(st2.active[2])
    assert (slot2 == assign[5]).sum() == (inst2 == 9).sum()
    assert (slot2 == fusion.BACKGROUND).sum() == (inst2 == 0).sum()
    with pytest.raises(ValueError, match="max_objects"):
        inst3 = inst2.copy()
        inst3[2:10, 2:10] = 11
        depth3 = depth2.copy()
        depth3[2:10, 2:10] = 0.9
        fusion.associate(p, st2, depth3, inst3, np.where(inst3 > 0, 1, 0), KMAT, np.eye(4), diags)


def test_target_grids_in_camera_frame_matches_world_frame():
    p = fusion.FusionParams(dim=16, max_objects=3, bg_dim=16)
    depth, lab = planar_scene()
    st = fusion.fuse_frame(p, make_state(p), depth, lab, KMAT, np.eye(4))
    # camera frame rotated by 90 deg about z and shifted: the same voxels must come back
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T[:3, 3] = [0.1, -0.2, 0.3]
    o_w = np.asarray(st.origins[0])
    o_f = np.linalg.inv(T)[:3, :3] @ o_w + np.linalg.inv(T)[:3, 3]
    # with a rotated frame the voxel lattice is rotated: compare classes at the (shared) voxel centres
    gf = fusion.target_grids_in_frame(p, st, 0, o_f.astype(np.float32), np.float32(PITCH), T)
    gw = fusion.target_grids(p, st, 0)
    # frame voxel (i, j, k) centre = T^-1 (o_w + R^T-rotated lattice): map indices explicitly
    r = np.arange(16)
    ijk = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    cw = (o_f + PITCH * ijk) @ T[:3, :3].T + T[:3, 3]
    idx = np.floor((cw - o_w) / PITCH + 0.5).astype(int)
    inb = np.all((idx >= 0) & (idx < 16), 1)
    a = np.asarray(gf.target).reshape(-1)[inb]
    b = np.asarray(gw.target)[idx[inb, 0], idx[inb, 1], idx[inb, 2]]
    np.testing.assert_array_equal(a, b)
    assert a.sum() > 10


def test_bad_input_raises():
    p = fusion.FusionParams(dim=16, max_objects=3, bg_dim=16)
    st = make_state(p)
    depth, lab = planar_scene()
    with pytest.raises(ValueError, match="slot_label shape"):
        fusion.fuse_frame(p, st, depth, lab[:, :-1], KMAT, np.eye(4))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="T_world_cam"):
        fusion.fuse_frame(p, st, depth, lab, KMAT, bad)
    with pytest.raises(ValueError, match="K"):
        fusion.fuse_frame(p, st, depth, lab, KMAT[:2], np.eye(4))
    with pytest.raises(ValueError, match="not an active"):
        fusion.target_grids(p, st, 2)
    with pytest.raises(ValueError, match="center"):
        fusion.add_object(p, st, 2, 1, [np.nan, 0, 0], 0.01)
    with pytest.raises(ValueError, match="pitch"):
        fusion.add_object(p, st, 2, 1, [0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="free_space"):
        fusion.FusionParams(free_space="magic")
    with pytest.raises(ValueError, match="class id"):
        inst = np.where(lab >= 0, 1, 0)
        fusion.associate(p, fusion.init_state(p, [0, 0, 0], 0.1), depth, inst, inst * 4, KMAT, np.eye(4), {1: 0.3})


def test_add_objects_equals_repeated_add_object_and_checks_input():
    p = fusion.FusionParams(dim=8, max_objects=4, bg_dim=8)
    st0 = fusion.init_state(p, [0, 0, 0], 0.1)
    centers = np.array([[0.1, 0.2, 0.9], [-0.3, 0.0, 1.2]])
    one = fusion.add_object(p, fusion.add_object(p, st0, 3, 5, centers[0], 0.01), 1, 7, centers[1], 0.02)
    both = fusion.add_objects(p, st0, [3, 1], [5, 7], centers, [0.01, 0.02])
    for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(both)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert fusion.add_objects(p, st0, np.zeros(0, int), [], np.zeros((0, 3)), []) is st0
    with pytest.raises(ValueError, match="slots must be distinct"):
        fusion.add_objects(p, st0, [1, 1], [5, 7], centers, [0.01, 0.02])
    with pytest.raises(ValueError, match="out of range"):
        fusion.add_objects(p, st0, [1, 4], [5, 7], centers, [0.01, 0.02])
    with pytest.raises(ValueError, match="pitches must be positive"):
        fusion.add_objects(p, st0, [0, 1], [5, 7], centers, [0.01, 0.0])
    with pytest.raises(ValueError, match=r"centers: expected shape \(2, 3\)"):
        fusion.add_objects(p, st0, [0, 1], [5, 7], centers[:, :2], [0.01, 0.02])
    with pytest.raises(ValueError, match="NaN|finite"):
        fusion.add_objects(p, st0, [0, 1], [5, 7], [[np.nan, 0, 0], [0, 0, 1]], [0.01, 0.02])
