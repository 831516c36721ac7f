import os

import numpy as np
import pytest
import scipy.spatial
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from sim import _primitives
from sim import hulls


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(40, 300), st.integers(4, 32))
def test_cap_hull_vertices_property(seed, n, cap):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * rng.uniform(0.01, 0.2, size=3)
    v = hulls.cap_hull_vertices(pts, cap)
    assert 4 <= len(v) <= cap
    # a subset of the input points, forming a hull inside the original hull
    assert np.all(np.min(np.linalg.norm(v[:, None] - pts[None], axis=-1), axis=1) == 0)
    assert hulls.points_in_hulls(v, [pts], tol=1e-12).all()
    assert len(scipy.spatial.ConvexHull(v).vertices) == len(v)


def test_cap_hull_vertices_keeps_small_hulls():
    cube = _primitives.box_part([0, 0, 0], [1, 2, 3])
    inner = np.random.default_rng(0).uniform([0.1] * 3, [0.9, 1.9, 2.9], size=(50, 3))
    v = hulls.cap_hull_vertices(np.concatenate([inner, cube]), 32)
    assert sorted(map(tuple, v)) == sorted(map(tuple, cube))
    # a 64-gon disc prism (128 vertices) is cut to 32, keeping most of the volume
    disc = _primitives.prism(_primitives.ngon(1.0, 64), 0, 1)
    v = hulls.cap_hull_vertices(disc, 32)
    assert len(v) == 32
    assert scipy.spatial.ConvexHull(v).volume > 0.9 * np.pi
    with pytest.raises(ValueError, match="NaN"):
        hulls.cap_hull_vertices(np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        hulls.cap_hull_vertices(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="degenerate"):
        hulls.cap_hull_vertices(np.c_[np.random.default_rng(0).normal(size=(10, 2)), np.zeros(10)])


def test_cap_hull_count_merges_cheapest_pair():
    # two touching unit boxes (merge adds no volume) and a far box: cap 2 merges the touching pair
    a = _primitives.box_part([0, 0, 0], [1, 1, 1])
    b = _primitives.box_part([1, 0, 0], [2, 1, 1])
    c = _primitives.box_part([5, 5, 5], [6, 6, 6])
    out = hulls.cap_hull_count([c, a, b], 2)
    assert len(out) == 2
    vols = sorted(scipy.spatial.ConvexHull(h).volume for h in out)
    np.testing.assert_allclose(vols, [1.0, 2.0])
    # below the cap, merge_volume_tol merges the touching pair (adds nothing) but not the far box
    out = hulls.cap_hull_count([a, c, b], 8, merge_volume_tol=0.05)
    np.testing.assert_allclose(sorted(scipy.spatial.ConvexHull(h).volume for h in out), [1.0, 2.0])
    assert len(hulls.cap_hull_count([a, c, b], 8, merge_volume_tol=0.0)) == 2  # adds ~0 volume: still merged
    assert len(hulls.cap_hull_count([a, c], 8, merge_volume_tol=0.0)) == 2
    # an L of two boxes is not merged at 5% (its hull adds 50% of the volume) but is at 60%
    l1 = _primitives.box_part([0, 0, 0], [2, 1, 1])
    l2 = _primitives.box_part([0, 1, 0], [1, 2, 1])
    assert len(hulls.cap_hull_count([l1, l2], 8, merge_volume_tol=0.05)) == 2
    assert len(hulls.cap_hull_count([l1, l2], 8, merge_volume_tol=0.6)) == 1
    capped = hulls.finalize_hulls([a, b, c], hulls.HullParams(max_hulls=1))
    assert len(capped) == 1 and len(capped[0]) <= 32
    assert hulls.points_in_hulls(np.concatenate([a, b, c]), capped, tol=1e-9).all()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(5, 40))
def test_points_in_hulls_matches_delaunay(seed, n):
    rng = np.random.default_rng(seed)
    parts = [rng.normal(size=(n, 3)) * rng.uniform(0.02, 0.1, 3) + rng.normal(size=3) * 0.05 for _ in range(2)]
    pts = rng.normal(size=(300, 3)) * 0.1
    tri = [scipy.spatial.Delaunay(h) for h in parts]
    ref = np.any([t.find_simplex(pts) >= 0 for t in tri], axis=0)
    got = hulls.points_in_hulls(pts, parts)
    # equal except for points within 1e-9 m of a face (none, generically)
    np.testing.assert_array_equal(got, ref)


def test_points_in_hulls_analytic():
    cube = _primitives.box_part([-1, -1, -1], [1, 1, 1])
    pts = np.array([[0, 0, 0], [0.99, 0.5, -0.99], [1.01, 0, 0], [0, 0, -1.5]])
    np.testing.assert_array_equal(hulls.points_in_hulls(pts, [cube]), [True, True, False, False])
    np.testing.assert_array_equal(hulls.points_in_hulls(pts, [cube], tol=0.02), [True, True, True, False])


def _l_shape():
    a = trimesh.creation.box([0.1, 0.03, 0.03])
    b = trimesh.creation.box([0.03, 0.1, 0.03])
    a.apply_translation([0.035, 0, 0])
    b.apply_translation([0, 0.035, 0])
    return trimesh.boolean.union([a, b], engine="manifold")


def test_convex_decomposition_cache(tmp_path):
    mesh = _l_shape()
    params = hulls.HullParams(max_hulls=4)
    n0 = hulls.coacd_call_count()
    h1 = hulls.convex_decomposition(mesh.vertices, mesh.faces, params, tmp_path)
    assert hulls.coacd_call_count() == n0 + 1
    files = sorted(tmp_path.glob("*.npz"))
    assert [f.name.split("-")[0] for f in files] == ["coacd", "hulls"]
    mtimes = [f.stat().st_mtime_ns for f in files]
    h2 = hulls.convex_decomposition(mesh.vertices, mesh.faces, params, tmp_path)
    assert hulls.coacd_call_count() == n0 + 1  # cache hit: no second coacd run
    assert [f.stat().st_mtime_ns for f in files] == mtimes and len(list(tmp_path.glob("*.npz"))) == 2
    assert len(h1) == len(h2) and all(np.array_equal(a, b) for a, b in zip(h1, h2))
    # other caps reuse the raw CoACD parts (no coacd run), only a new capped-hulls file
    small = hulls.HullParams(max_hulls=4, max_hull_vertices=8)
    h_cap = hulls.convex_decomposition(mesh.vertices, mesh.faces, small, tmp_path)
    assert hulls.coacd_call_count() == n0 + 1 and len(list(tmp_path.glob("hulls-*.npz"))) == 2
    assert all(len(h) <= 8 for h in h_cap)
    assert 2 <= len(h1) <= 4 and all(4 <= len(h) <= 32 for h in h1)
    # the decomposition covers the L shape: solid points of the mesh are (nearly) all inside the hulls
    inside = trimesh.sample.volume_mesh(mesh, 2000)
    assert hulls.points_in_hulls(inside, h1, tol=2e-3).mean() > 0.98
    # and is not just the convex hull of the L (the empty corner stays mostly empty)
    corner = np.array([[0.06, 0.06, 0.0]])
    assert not hulls.points_in_hulls(corner, h1, tol=1e-3).any()
    # other CoACD params -> another CoACD run and cache entry
    hulls.convex_decomposition(mesh.vertices, mesh.faces, hulls.HullParams(max_hulls=3), tmp_path)
    assert hulls.coacd_call_count() == n0 + 2 and len(list(tmp_path.glob("coacd-*.npz"))) == 2
    # corrupt cache files are recomputed, not trusted
    for f in files:
        f.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="unreadable hull cache"):
        h3 = hulls.convex_decomposition(mesh.vertices, mesh.faces, params, tmp_path)
    assert hulls.coacd_call_count() == n0 + 3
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
            h = hulls.convex_decomposition(mesh.vertices, mesh.faces, hulls.HullParams(max_hulls=1), ro)
        assert len(h) == 1 and len(h[0]) == 8  # a box: its 8 corners
    finally:
        if ro.is_dir():
            ro.chmod(0o700)


def test_convex_decomposition_bad_input(tmp_path):
    v = np.zeros((8, 3))
    with pytest.raises(ValueError, match="out of range"):
        hulls.convex_decomposition(v, np.array([[0, 1, 9]]), cache_dir=tmp_path)
    with pytest.raises(ValueError, match="NaN"):
        hulls.convex_decomposition(np.full((8, 3), np.nan), np.array([[0, 1, 2]]), cache_dir=tmp_path)
    with pytest.raises(ValueError, match="max_hull_vertices"):
        hulls.HullParams(max_hull_vertices=64)
