import os

import numpy as np
import pytest
import scipy.spatial
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from sim import objects
from sim import _primitives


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
        assert objects.points_in_hulls(c.solid_points, c.hulls).all(), c.name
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


# ---------------------------------------------------------------------------------------- hull helpers


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(40, 300), st.integers(4, 32))
def test_cap_hull_vertices_property(seed, n, cap):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * rng.uniform(0.01, 0.2, size=3)
    v = objects.cap_hull_vertices(pts, cap)
    assert 4 <= len(v) <= cap
    # a subset of the input points, forming a hull inside the original hull
    assert np.all(np.min(np.linalg.norm(v[:, None] - pts[None], axis=-1), axis=1) == 0)
    assert objects.points_in_hulls(v, [pts], tol=1e-12).all()
    assert len(scipy.spatial.ConvexHull(v).vertices) == len(v)


def test_cap_hull_vertices_keeps_small_hulls():
    cube = _primitives.box_part([0, 0, 0], [1, 2, 3])
    inner = np.random.default_rng(0).uniform([0.1] * 3, [0.9, 1.9, 2.9], size=(50, 3))
    v = objects.cap_hull_vertices(np.concatenate([inner, cube]), 32)
    assert sorted(map(tuple, v)) == sorted(map(tuple, cube))
    # a 64-gon disc prism (128 vertices) is cut to 32, keeping most of the volume
    disc = _primitives.prism(_primitives.ngon(1.0, 64), 0, 1)
    v = objects.cap_hull_vertices(disc, 32)
    assert len(v) == 32
    assert scipy.spatial.ConvexHull(v).volume > 0.9 * np.pi
    with pytest.raises(ValueError, match="NaN"):
        objects.cap_hull_vertices(np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        objects.cap_hull_vertices(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="degenerate"):
        objects.cap_hull_vertices(np.c_[np.random.default_rng(0).normal(size=(10, 2)), np.zeros(10)])


def test_cap_hull_count_merges_cheapest_pair():
    # two touching unit boxes (merge adds no volume) and a far box: cap 2 merges the touching pair
    a = _primitives.box_part([0, 0, 0], [1, 1, 1])
    b = _primitives.box_part([1, 0, 0], [2, 1, 1])
    c = _primitives.box_part([5, 5, 5], [6, 6, 6])
    out = objects.cap_hull_count([c, a, b], 2)
    assert len(out) == 2
    vols = sorted(scipy.spatial.ConvexHull(h).volume for h in out)
    np.testing.assert_allclose(vols, [1.0, 2.0])
    # below the cap, merge_volume_tol merges the touching pair (adds nothing) but not the far box
    out = objects.cap_hull_count([a, c, b], 8, merge_volume_tol=0.05)
    np.testing.assert_allclose(sorted(scipy.spatial.ConvexHull(h).volume for h in out), [1.0, 2.0])
    assert len(objects.cap_hull_count([a, c, b], 8, merge_volume_tol=0.0)) == 2  # adds ~0 volume: still merged
    assert len(objects.cap_hull_count([a, c], 8, merge_volume_tol=0.0)) == 2
    # an L of two boxes is not merged at 5% (its hull adds 50% of the volume) but is at 60%
    l1 = _primitives.box_part([0, 0, 0], [2, 1, 1])
    l2 = _primitives.box_part([0, 1, 0], [1, 2, 1])
    assert len(objects.cap_hull_count([l1, l2], 8, merge_volume_tol=0.05)) == 2
    assert len(objects.cap_hull_count([l1, l2], 8, merge_volume_tol=0.6)) == 1
    hulls = objects.finalize_hulls([a, b, c], objects.HullParams(max_hulls=1))
    assert len(hulls) == 1 and len(hulls[0]) <= 32
    assert objects.points_in_hulls(np.concatenate([a, b, c]), hulls, tol=1e-9).all()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(5, 40))
def test_points_in_hulls_matches_delaunay(seed, n):
    rng = np.random.default_rng(seed)
    hulls = [rng.normal(size=(n, 3)) * rng.uniform(0.02, 0.1, 3) + rng.normal(size=3) * 0.05 for _ in range(2)]
    pts = rng.normal(size=(300, 3)) * 0.1
    tri = [scipy.spatial.Delaunay(h) for h in hulls]
    ref = np.any([t.find_simplex(pts) >= 0 for t in tri], axis=0)
    got = objects.points_in_hulls(pts, hulls)
    # equal except for points within 1e-9 m of a face (none, generically)
    np.testing.assert_array_equal(got, ref)


def test_points_in_hulls_analytic():
    cube = _primitives.box_part([-1, -1, -1], [1, 1, 1])
    pts = np.array([[0, 0, 0], [0.99, 0.5, -0.99], [1.01, 0, 0], [0, 0, -1.5]])
    np.testing.assert_array_equal(objects.points_in_hulls(pts, [cube]), [True, True, False, False])
    np.testing.assert_array_equal(objects.points_in_hulls(pts, [cube], tol=0.02), [True, True, True, False])


def _l_shape():
    a = trimesh.creation.box([0.1, 0.03, 0.03])
    b = trimesh.creation.box([0.03, 0.1, 0.03])
    a.apply_translation([0.035, 0, 0])
    b.apply_translation([0, 0.035, 0])
    return trimesh.boolean.union([a, b], engine="manifold")


def test_convex_decomposition_cache(tmp_path):
    mesh = _l_shape()
    params = objects.HullParams(max_hulls=4)
    n0 = objects.coacd_call_count()
    h1 = objects.convex_decomposition(mesh.vertices, mesh.faces, params, tmp_path)
    assert objects.coacd_call_count() == n0 + 1
    files = sorted(tmp_path.glob("*.npz"))
    assert [f.name.split("-")[0] for f in files] == ["coacd", "hulls"]
    mtimes = [f.stat().st_mtime_ns for f in files]
    h2 = objects.convex_decomposition(mesh.vertices, mesh.faces, params, tmp_path)
    assert objects.coacd_call_count() == n0 + 1  # cache hit: no second coacd run
    assert [f.stat().st_mtime_ns for f in files] == mtimes and len(list(tmp_path.glob("*.npz"))) == 2
    assert len(h1) == len(h2) and all(np.array_equal(a, b) for a, b in zip(h1, h2))
    # other caps reuse the raw CoACD parts (no coacd run), only a new capped-hulls file
    small = objects.HullParams(max_hulls=4, max_hull_vertices=8)
    h_cap = objects.convex_decomposition(mesh.vertices, mesh.faces, small, tmp_path)
    assert objects.coacd_call_count() == n0 + 1 and len(list(tmp_path.glob("hulls-*.npz"))) == 2
    assert all(len(h) <= 8 for h in h_cap)
    assert 2 <= len(h1) <= 4 and all(4 <= len(h) <= 32 for h in h1)
    # the decomposition covers the L shape: solid points of the mesh are (nearly) all inside the hulls
    inside = trimesh.sample.volume_mesh(mesh, 2000)
    assert objects.points_in_hulls(inside, h1, tol=2e-3).mean() > 0.98
    # and is not just the convex hull of the L (the empty corner stays mostly empty)
    corner = np.array([[0.06, 0.06, 0.0]])
    assert not objects.points_in_hulls(corner, h1, tol=1e-3).any()
    # other CoACD params -> another CoACD run and cache entry
    objects.convex_decomposition(mesh.vertices, mesh.faces, objects.HullParams(max_hulls=3), tmp_path)
    assert objects.coacd_call_count() == n0 + 2 and len(list(tmp_path.glob("coacd-*.npz"))) == 2
    # corrupt cache files are recomputed, not trusted
    for f in files:
        f.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="unreadable hull cache"):
        h3 = objects.convex_decomposition(mesh.vertices, mesh.faces, params, tmp_path)
    assert objects.coacd_call_count() == n0 + 3
    assert all(np.array_equal(a, b) for a, b in zip(h1, h3))  # CoACD is deterministic (seed)


def test_unwritable_cache_warns(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores permissions: make the "folder" a file instead
            ro.chmod(0o700)
            ro.rmdir()
            ro.write_text("not a folder")
        mesh = trimesh.creation.box([0.1, 0.1, 0.1])
        with pytest.warns(UserWarning, match="could not write cache file"):
            h = objects.convex_decomposition(mesh.vertices, mesh.faces, objects.HullParams(max_hulls=1), ro)
        assert len(h) == 1 and len(h[0]) == 8  # a box: its 8 corners
    finally:
        if ro.is_dir():
            ro.chmod(0o700)


def test_convex_decomposition_bad_input(tmp_path):
    v = np.zeros((8, 3))
    with pytest.raises(ValueError, match="out of range"):
        objects.convex_decomposition(v, np.array([[0, 1, 9]]), cache_dir=tmp_path)
    with pytest.raises(ValueError, match="NaN"):
        objects.convex_decomposition(np.full((8, 3), np.nan), np.array([[0, 1, 2]]), cache_dir=tmp_path)
    with pytest.raises(ValueError, match="max_hull_vertices"):
        objects.HullParams(max_hull_vertices=64)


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
        assert objects.points_in_hulls(c.solid_points, c.hulls).all(), c.name
        assert len(c.solid_points) >= 128, c.name
        # hulls approximate the surface: nearly all surface points within 2 mm of a hull
        frac = objects.points_in_hulls(c.surface_points, c.hulls, tol=0.002).mean()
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
    n0 = objects.coacd_call_count()
    s = objects.load_object_set("ycb", sub)
    assert objects.coacd_call_count() == n0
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
