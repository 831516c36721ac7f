import os

import numpy as np
import pytest
import scipy.spatial
import trimesh

from sim import hulls, objects


@pytest.fixture(scope="module")
def prims():
    return objects.load_object_set("primitives")


@pytest.fixture(scope="module")
def ycb(ycb_dir):
    return objects.load_object_set("ycb", ycb_dir)


def _check_caps(oset):
    for c in oset:
        assert 1 <= len(c.hulls) <= 8, c.name
        for h in c.hulls:
            assert h.shape[1] == 3 and 4 <= h.shape[0] <= 32, (c.name, h.shape)
            # every stored vertex is a vertex of its own hull (no interior junk)
            assert len(scipy.spatial.ConvexHull(h).vertices) == len(h), c.name


# ---------------------------------------------------------------------------------------- primitives


def test_primitives_records(prims):
    assert len(prims) >= 10
    assert prims.ids == tuple(sorted(prims.ids)) and len(set(prims.ids)) == len(prims)
    for c in prims:
        assert objects.YCB_VIDEO_CLASSES[c.class_id] == c.name
        assert c.mass == pytest.approx(objects.YCB_MASSES[c.name])
        np.testing.assert_allclose(c.extents, c.visual_mesh.extents)
        assert c.bbox_diagonal == pytest.approx(np.linalg.norm(c.extents))
        # centred on the bbox centre
        np.testing.assert_allclose(c.visual_mesh.bounds.mean(0), 0.0, atol=1e-9)
        assert c.texture is not None and c.texture.dtype == np.uint8 and c.texture.shape[2] == 3
        assert c.visual_mesh.visual.uv.shape == (len(c.visual_mesh.vertices), 2)
        assert np.all((c.visual_mesh.visual.uv >= -1e-9) & (c.visual_mesh.visual.uv <= 1 + 1e-9))
        # geometry is watertight once vertices split for UVs are merged
        geom = c.geometry_mesh
        assert geom is c.geometry_mesh  # computed once
        assert geom.is_watertight and geom.volume > 0, c.name
        assert len(geom.vertices) < len(c.visual_mesh.vertices)  # merged across UV seams
        assert not c.surface_points.flags.writeable and not c.hulls[0].flags.writeable
    assert {c.name for c in prims if c.symmetric} == {"036_wood_block", "061_foam_brick"}
    assert prims.by_name("cracker_box") is prims.by_name("003_cracker_box") is prims.by_id(2)
    np.testing.assert_allclose(sorted(prims.by_id(2).extents), [0.07, 0.16, 0.21], atol=1e-9)
    np.testing.assert_allclose(prims.by_id(1).extents[2], 0.139, atol=1e-9)  # master chef can height
    sub = prims.subset([2, "tuna_fish_can"])
    assert sub.ids == (2, 6) and sub.classes[0] is prims.by_id(2)
    with pytest.raises(ValueError, match="duplicate"):
        prims.subset([2, "003_cracker_box"])
    with pytest.raises(KeyError, match="no class id 99"):
        prims.by_id(99)
    with pytest.raises(KeyError, match="no class 'teapot'"):
        prims.by_name("teapot")


def test_primitives_caps_and_colours(prims):
    _check_caps(prims)
    rgbs = np.array([c.rgba[:3] for c in prims])
    d = np.linalg.norm(rgbs[:, None] - rgbs[None], axis=-1) + np.eye(len(prims))
    assert d.min() > 0.05  # distinct base colours
    for i, a in enumerate(prims.classes):
        for b in prims.classes[i + 1 :]:
            assert a.texture.shape != b.texture.shape or not np.array_equal(a.texture, b.texture)
    # non-convex shapes are made of several hulls
    for name in ("011_banana", "025_mug", "035_power_drill", "006_mustard_bottle"):
        assert len(prims.by_name(name).hulls) >= 2


def test_primitives_volume_matches_hulls(prims):
    # the visual solid is the union of the hulls: union volume <= sum of hull volumes; equal if disjoint
    for c in prims:
        geom = trimesh.Trimesh(c.visual_mesh.vertices, c.visual_mesh.faces)
        hv = sum(scipy.spatial.ConvexHull(h).volume for h in c.hulls)
        assert geom.volume <= hv * (1 + 1e-6)
        assert geom.volume >= 0.95 * hv, c.name
    can = prims.by_name("002_master_chef_can")
    r, h, n = 0.051, 0.139, 16
    assert trimesh.Trimesh(can.visual_mesh.vertices, can.visual_mesh.faces).volume == pytest.approx(
        0.5 * n * r**2 * np.sin(2 * np.pi / n) * h, rel=1e-9
    )


def test_primitives_points(prims):
    for c in prims:
        geom = trimesh.Trimesh(c.visual_mesh.vertices, c.visual_mesh.faces)
        _, dist, _ = trimesh.proximity.closest_point(geom, c.surface_points[:300])
        assert dist.max() < 1e-6, c.name
        assert 1000 <= len(c.surface_points) <= 2000
        assert hulls.points_in_hulls(c.solid_points, c.hulls).all(), c.name
        assert geom.contains(c.solid_points[::7]).all(), c.name
        assert 256 * 0.5 <= len(c.solid_points) <= 4096, (c.name, len(c.solid_points))
        # solid points are a regular grid: nearest-neighbour spacing is constant
        nn = scipy.spatial.cKDTree(c.solid_points).query(c.solid_points, k=2)[0][:, 1]
        assert nn.max() - nn.min() < 1e-6 and 0.0015 < nn.min() < 0.0101, (c.name, nn.min())
        # the grid fills the solid: its count is about volume / spacing^3
        assert len(c.solid_points) == pytest.approx(geom.volume / nn.min() ** 3, rel=0.6)


def test_primitives_deterministic_and_cached(prims):
    again = objects.load_object_set("primitives")
    assert again is prims
    objects.clear_cache()
    fresh = objects.load_object_set("primitives")
    assert fresh is not prims
    for a, b in zip(prims, fresh):
        np.testing.assert_array_equal(a.surface_points, b.surface_points)
        np.testing.assert_array_equal(a.solid_points, b.solid_points)
        for ha, hb in zip(a.hulls, b.hulls):
            np.testing.assert_array_equal(ha, hb)


def test_object_class_validation(prims):
    c = prims.by_id(1)
    import dataclasses

    with pytest.raises(ValueError, match="hull 0 must be"):
        dataclasses.replace(c, hulls=(np.random.default_rng(0).normal(size=(40, 3)),))
    with pytest.raises(ValueError, match="mass"):
        dataclasses.replace(c, mass=0.0)
    with pytest.raises(ValueError, match="solid_points"):
        dataclasses.replace(c, solid_points=np.zeros((0, 3), np.float32))
    with pytest.raises(ValueError, match="duplicate"):
        objects.ObjectSet("dup", (c, c))
    box = trimesh.creation.box([0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="at least one collision hull"):
        objects.make_object_class(1, "b", box, [], 0.1, False)
    with pytest.raises(ValueError, match="hull 0 must be"):
        objects.make_object_class(1, "b", box, [np.zeros((3, 3))], 0.1, False)


def test_register_object_set():
    def loader(objects_dir, cache_dir, params):
        mesh = trimesh.creation.box([0.1, 0.2, 0.3])
        return [objects.make_object_class(1, "block", mesh, [mesh.vertices], 0.5, True)]

    objects.register_object_set("test_block", loader)
    try:
        s = objects.load_object_set("test_block")
        assert s.names == ("block",) and len(s) == 1
        c = s.by_name("block")
        assert c.bbox_diagonal == pytest.approx(np.sqrt(0.01 + 0.04 + 0.09))
        assert np.all(np.abs(c.solid_points) <= np.array([0.05, 0.1, 0.15]) + 1e-7)
        with pytest.raises(ValueError, match="already registered"):
            objects.register_object_set("test_block", loader)
    finally:
        objects._REGISTRY.pop("test_block", None)
        objects.clear_cache()


# ---------------------------------------------------------------------------------------- errors


def test_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown object set 'nope'.*primitives.*ycb"):
        objects.load_object_set("nope")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        objects.load_object_set("ycb", tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="is empty"):
        objects.load_object_set("ycb", empty)
    other = tmp_path / "other"
    (other / "teapot").mkdir(parents=True)
    with pytest.raises(ValueError, match="no recognised class folders"):
        objects.load_object_set("ycb", other)
    corrupt = tmp_path / "corrupt"
    (corrupt / "003_cracker_box").mkdir(parents=True)
    bad = corrupt / "003_cracker_box" / "textured_simple.obj"
    bad.write_text("this is not\nan obj file\nf 1 2 x\n")
    with pytest.raises(ValueError, match="003_cracker_box/textured_simple.obj"):
        objects.load_object_set("ycb", corrupt)
    noobj = tmp_path / "noobj"
    (noobj / "011_banana").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="011_banana/textured_simple.obj"):
        objects.load_object_set("ycb", noobj)
    with pytest.raises(ValueError, match="objects_dir must be None"):
        objects.load_object_set("primitives", tmp_path)


# ---------------------------------------------------------------------------------------- ycb


def _obj_vertices(path):
    return np.array([line.split()[1:4] for line in open(path) if line.startswith("v ")], float)


def test_ycb_records(ycb, ycb_dir):
    present = sorted(p.name for p in ycb_dir.iterdir() if p.name in objects.YCB_VIDEO_CLASSES.values())
    assert sorted(ycb.names) == present and len(ycb) == len(present)
    for c in ycb:
        assert objects.YCB_VIDEO_CLASSES[c.class_id] == c.name
        assert c.mass == pytest.approx(objects.YCB_MASSES[c.name])
        sym = {"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"}
        assert c.symmetric == (c.name in sym)
        png = ycb_dir / c.name / "texture_map.png"
        if png.exists():
            assert c.texture is not None and max(c.texture.shape[:2]) <= objects.YCB_TEXTURE_SIZE
            assert c.visual_mesh.visual.uv is not None
            assert np.asarray(c.visual_mesh.visual.material.image).shape[:2] == c.texture.shape[:2]
        else:
            assert c.texture is None
        # own frame, not re-centred
        raw = _obj_vertices(ycb_dir / c.name / "textured_simple.obj")
        np.testing.assert_allclose(c.visual_mesh.bounds, [raw.min(0), raw.max(0)], atol=1e-9)
        assert c.bbox_diagonal == pytest.approx(np.linalg.norm(raw.max(0) - raw.min(0)))
    _check_caps(ycb)
    if "003_cracker_box" in ycb.names:
        assert ycb.by_name("cracker_box").class_id == 2
        np.testing.assert_allclose(sorted(ycb.by_id(2).extents), [0.072, 0.164, 0.213], atol=2e-3)
    if "061_foam_brick" in ycb.names:  # untextured: colour from the .mtl diffuse (Kd 0.85 0.2 0.15)
        assert ycb.by_id(21).symmetric
        np.testing.assert_allclose(ycb.by_id(21).rgba, [0.85, 0.2, 0.15, 1.0], atol=0.01)


def test_ycb_points_and_hulls(ycb):
    for c in ycb:
        geom = trimesh.Trimesh(c.visual_mesh.vertices, c.visual_mesh.faces)
        _, dist, _ = trimesh.proximity.closest_point(geom, c.surface_points[:100])
        assert dist.max() < 1e-6, c.name
        assert hulls.points_in_hulls(c.solid_points, c.hulls).all(), c.name
        assert len(c.solid_points) >= 128, c.name
        # hulls approximate the surface: nearly all surface points within 2 mm of a hull
        frac = hulls.points_in_hulls(c.surface_points, c.hulls, tol=0.002).mean()
        assert frac > 0.97, (c.name, frac)
        # and do not bloat it: bbox within 1 cm, hull volume at most 1.5x the mesh's convex hull volume
        allv = np.concatenate(c.hulls)
        lo, hi = c.visual_mesh.bounds
        assert np.all(allv.min(0) >= lo - 0.01) and np.all(allv.max(0) <= hi + 0.01)
        hull_vol = sum(scipy.spatial.ConvexHull(h).volume for h in c.hulls)
        assert hull_vol < 1.5 * geom.convex_hull.volume, c.name
        if c.name in ("011_banana", "035_power_drill", "037_scissors"):  # non-convex: decomposition pays off
            assert len(c.hulls) >= 2 and hull_vol < 0.85 * geom.convex_hull.volume, c.name
        assert 0.0 < np.mean(c.rgba[:3]) < 1.0


def test_ycb_cache_reuse(ycb, ycb_dir, tmp_path):
    # a second folder holding two of the classes (symlinks) hits the on-disk hull cache: no coacd run
    names = list(ycb.names[:2])
    sub = tmp_path / "sub"
    sub.mkdir()
    for n in names:
        os.symlink(ycb_dir / n, sub / n)
    n0 = hulls.coacd_call_count()
    s = objects.load_object_set("ycb", sub)
    assert hulls.coacd_call_count() == n0
    assert s.names == tuple(names)
    for n in names:
        for a, b in zip(s.by_name(n).hulls, ycb.by_name(n).hulls):
            np.testing.assert_array_equal(a, b)
    assert objects.load_object_set("ycb", sub) is s  # in-process cache
    # the parsed-mesh cache gives the same visual mesh and texture as the first load
    for n in names:
        a, b = s.by_name(n), ycb.by_name(n)
        np.testing.assert_array_equal(a.visual_mesh.vertices, b.visual_mesh.vertices)
        np.testing.assert_array_equal(a.visual_mesh.faces, b.visual_mesh.faces)
        if b.texture is not None:
            np.testing.assert_array_equal(a.texture, b.texture)
            np.testing.assert_array_equal(a.visual_mesh.visual.uv, b.visual_mesh.visual.uv)
        np.testing.assert_array_equal(a.surface_points, b.surface_points)


def test_every_visual_mesh_copies_with_colours(ycb_dir):
    """Regression: an untextured YCB class (foam brick) once carried a (4,) face colour that broke mesh.copy()."""
    for set_name, d in (("primitives", None), ("ycb", ycb_dir)):
        for c in objects.load_object_set(set_name, d).classes:
            m = c.visual_mesh.copy()
            if c.texture is None:
                assert m.visual.face_colors.shape == (len(m.faces), 4)
