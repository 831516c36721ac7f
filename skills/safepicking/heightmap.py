"""SafePicking heightmap: a top-down max-height grid and a target mask, from points or from convex hulls.

The observation of SafePicking (design section 1, "Heightmap") is a ``cells x cells`` grid (default 128 x 128
cells of 4 mm, a 0.512 m square) centred on ``center_xy`` (the post-grasp tip xy) with

* ``height[i, j]`` = highest z (m, world) of the scene in the cell, plus ``offset`` (0.05): the floor
  (z = 0) reads 0.05, a cell with nothing in the height window ``[z_window[0], z_window[1])`` reads 0;
* ``mask[i, j]`` = the cell's top point belongs to the target object;
* rows follow world +y and columns world +x: cell ``(i, j)`` covers
  ``x in [x0 + j cell, x0 + (j + 1) cell)``, ``y in [y0 + i cell, y0 + (i + 1) cell)`` with
  ``(x0, y0) = center_xy - cells * cell / 2`` (so row 0 is the most negative y).

Two ways to build it, same layout:

1. :func:`heightmap_from_points` (and :func:`heightmap_from_depth`): from a labelled point cloud, e.g. the
   wrist camera's depth + segmentation back-projected to the world (the authors' way). Each point falls in
   one cell; the cell keeps the maximum z (``jax.ops.segment_max``). Points with NaN coordinates, outside the
   grid or outside the height window are ignored.
2. :func:`heightmap_from_hulls`: ray casting from the objects' convex collision hulls, for the batched GPU
   environment where rendering would be the bottleneck. One vertical ray per cell centre; each hull is a
   set of halfspaces ``n . p <= d`` (object frame, from :func:`hull_table`, the same hulls MuJoCo collides
   with). At ``(x, y)`` the vertical line meets a halfspace where ``n_z z <= r`` with
   ``r = d - n_x x - n_y y``: planes with ``n_z > 0`` give upper bounds ``z <= r / n_z``, planes with
   ``n_z < 0`` lower bounds ``z >= r / n_z``, (near) vertical planes (``|n_z| <= eps``) no bound but need
   ``r >= 0``. The line's segment inside the polytope is ``[max lower, min upper]``; if non-empty its top,
   ``min upper``, is the hull's entry height for a ray cast downward. The cell's top is the maximum over
   hulls and the floor plane ``z = 0``; the window is then applied to that top (a top above the window
   leaves the cell empty, as for the camera, which sees that top and drops it).

Both are pure ``jax.numpy``, jit-able (``cells`` static) and vmap-able over environments, e.g.
``jax.vmap(heightmap_from_hulls, in_axes=(None, 0, 0, 0))(planes, poses, target, center_xy)`` for one
plane table shared by all environments (or ``in_axes=0`` for per-environment tables).

Units: metres; poses are ``(x, y, z, qw, qx, qy, qz)`` (MuJoCo free-joint qpos layout, quaternion w first).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial

from mf import geometry as geo

__all__ = [
    "CELLS",
    "CELL",
    "Z_WINDOW",
    "OFFSET",
    "grid_origin",
    "cell_centers",
    "heightmap_from_points",
    "heightmap_from_depth",
    "HullTable",
    "hull_planes",
    "collision_hull_vertices",
    "hull_table",
    "world_planes",
    "hull_top_surface",
    "heightmap_from_hulls",
]

CELLS = 128  # cells per side
CELL = 0.004  # cell size (m)
Z_WINDOW = (-0.05, 0.5)  # heights kept: z_window[0] <= z < z_window[1] (m, world)
OFFSET = 0.05  # added to the top z of a non-empty cell (m): the floor reads 0.05, empty cells 0
_VERTICAL_EPS = 1e-6  # |n_z| at or below this: the plane is treated as vertical (no bound on z)
_VERTICAL_SCALE = 1e30  # stands in for 1 / n_z of a vertical plane (finite in float32: 0 * scale = 0, not NaN)


# --------------------------------------------------------------------------------------------------
# grid
# --------------------------------------------------------------------------------------------------


def _center(center_xy) -> jax.Array:
    c = jnp.asarray(center_xy)
    if c.shape != (2,):
        raise ValueError(f"center_xy must have shape (2,) (world x, y in m), got {tuple(c.shape)}")
    if not jnp.issubdtype(c.dtype, jnp.floating):
        c = c.astype(jnp.float32)
    return c


def _check_cells(cells) -> int:
    if isinstance(cells, bool) or not isinstance(cells, (int, np.integer)) or cells < 1:
        raise ValueError(f"cells must be a positive Python int (a static shape), got {cells!r}")
    return int(cells)


def grid_origin(center_xy, cells: int = CELLS, cell: float = CELL) -> jax.Array:
    """(2,) world xy (m) of the grid's lower corner: cell ``(i, j)`` starts at ``origin + (j, i) * cell``."""
    return _center(center_xy) - 0.5 * _check_cells(cells) * cell


def cell_centers(center_xy, cells: int = CELLS, cell: float = CELL) -> tuple[jax.Array, jax.Array]:
    """World coordinates (m) of the cell centres: ``xs`` (cells,) of the columns, ``ys`` (cells,) of the rows."""
    o = grid_origin(center_xy, cells, cell)
    k = jnp.arange(cells, dtype=o.dtype) + 0.5
    return o[0] + k * cell, o[1] + k * cell


# --------------------------------------------------------------------------------------------------
# from points
# --------------------------------------------------------------------------------------------------


def heightmap_from_points(
    points_world,
    labels,
    target_label,
    center_xy,
    cells: int = CELLS,
    cell: float = CELL,
    z_window: tuple[float, float] = Z_WINDOW,
    offset: float = OFFSET,
) -> tuple[jax.Array, jax.Array]:
    """Max-height grid of a labelled point cloud.

    Args:
      points_world: (N, 3) or organised (H, W, 3) world points (m); NaN/inf points are ignored.
      labels: (N,) or (H, W) int label of each point (e.g. object instance, 0 background).
      target_label: int scalar (may be traced): points with this label are the target.
      center_xy: (2,) world xy (m) of the grid centre.
      cells: cells per side (static Python int); cell: cell size (m).
      z_window: (lo, hi) m; points with z < lo or z >= hi are ignored. offset: added to the top z (m).

    Returns:
      height (cells, cells) float32 m: top z + offset, 0 where no point falls; rows +y, columns +x.
      mask (cells, cells) bool: the cell's top point has ``target_label`` (ties in z count as target).
    """
    cells = _check_cells(cells)
    p = jnp.asarray(points_world)
    lab = jnp.asarray(labels)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(f"points_world must have shape (N, 3) or (H, W, 3) (m), got {tuple(p.shape)}")
    if lab.shape != p.shape[:-1]:
        raise ValueError(
            f"labels must have the points' leading shape {tuple(p.shape[:-1])} (one label per point), "
            f"got {tuple(lab.shape)}"
        )
    if not jnp.issubdtype(lab.dtype, jnp.integer):
        raise ValueError(f"labels must be integers (instance ids), got dtype {lab.dtype}")
    p = p.reshape(-1, 3).astype(jnp.float32)
    lab = lab.reshape(-1)
    o = grid_origin(center_xy, cells, cell).astype(jnp.float32)
    ij = jnp.floor((p[:, :2] - o) / jnp.float32(cell))  # (N, 2): column j from x, row i from y
    z = p[:, 2]
    ok = jnp.all(jnp.isfinite(p), axis=1)
    ok &= jnp.all((ij >= 0) & (ij < cells), axis=1)
    ok &= (z >= z_window[0]) & (z < z_window[1])
    ij = jnp.where(ok[:, None], ij, 0).astype(jnp.int32)
    flat = jnp.where(ok, ij[:, 1] * cells + ij[:, 0], cells * cells)  # dropped points go to an extra bin
    n = cells * cells + 1
    zmax = jax.ops.segment_max(jnp.where(ok, z, -jnp.inf), flat, num_segments=n)[:-1]
    ztgt = jax.ops.segment_max(jnp.where(ok & (lab == target_label), z, -jnp.inf), flat, num_segments=n)[:-1]
    full = zmax > -jnp.inf
    height = jnp.where(full, zmax + jnp.float32(offset), 0.0).astype(jnp.float32).reshape(cells, cells)
    mask = (full & (ztgt >= zmax)).reshape(cells, cells)
    return height, mask


def heightmap_from_depth(
    depth,
    K,
    T_world_cam,
    labels,
    target_label,
    center_xy,
    cells: int = CELLS,
    cell: float = CELL,
    z_window: tuple[float, float] = Z_WINDOW,
    offset: float = OFFSET,
) -> tuple[jax.Array, jax.Array]:
    """:func:`heightmap_from_points` of a depth image: depth (H, W) m (camera z, NaN missing), K (3, 3),
    T_world_cam (4, 4) (OpenCV camera), labels (H, W) int per pixel. Back-projection with
    ``mf.geometry.depth_to_points`` and ``se3_apply``. Returns (height, mask) as there."""
    depth = jnp.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W) (m), got {tuple(depth.shape)}")
    T = jnp.asarray(T_world_cam)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_cam must have shape (4, 4), got {tuple(T.shape)}")
    pts = geo.se3_apply(T, geo.depth_to_points(depth, K))  # (H, W, 3) world
    return heightmap_from_points(pts, labels, target_label, center_xy, cells, cell, z_window, offset)


# --------------------------------------------------------------------------------------------------
# hull plane tables (host side, numpy)
# --------------------------------------------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HullTable:
    """Padded halfspace tables of the collision hulls of K object classes (object frames, m).

    planes: (K, H, P, 4) float32 rows ``(n_x, n_y, n_z, d)`` meaning ``n . p <= d`` inside, |n| = 1.
      Padding planes are ``(0, 0, 0, 1)`` (always satisfied); padding hulls (a class with fewer than H hulls)
      hold ``(0, 0, 0, -1)`` rows (never satisfied: no hit).
    class_ids: (K,) int32 class id of each row (YCB-Video ids).
    """

    planes: jax.Array
    class_ids: jax.Array

    def rows(self, class_ids: Sequence[int]) -> np.ndarray:
        """(M,) int32 row index in this table of each class id (ValueError naming unknown ids)."""
        ids = np.asarray(self.class_ids).tolist()
        bad = [int(c) for c in class_ids if int(c) not in ids]
        if bad:
            raise ValueError(
                f"class ids {bad} are not in the hull table (its ids: {ids}); rebuild it with those classes"
            )
        return np.asarray([ids.index(int(c)) for c in class_ids], np.int32)

    def planes_for(self, class_ids: Sequence[int]) -> jax.Array:
        """(M, H, P, 4) plane rows of the objects with these class ids (one object per id)."""
        return jnp.asarray(self.planes)[self.rows(class_ids)]


def hull_planes(vertices, tol: float = 1e-7) -> np.ndarray:
    """(F, 4) float64 unique facet planes ``(n, d)``, ``n . p <= d`` inside, |n| = 1, of the convex hull of
    ``vertices`` (V, 3) (m). Coplanar triangles of the hull (same plane within ``tol``) give one row."""
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.all(np.isfinite(v)):
        raise ValueError(f"hull vertices must be a finite (V >= 4, 3) array (m), got shape {v.shape}")
    try:
        eq = scipy.spatial.ConvexHull(v).equations  # (n, c) with n . p + c <= 0 inside
    except scipy.spatial.QhullError as e:
        raise ValueError(f"degenerate hull ({len(v)} points, flat or too few): {str(e).splitlines()[0]}") from None
    planes = np.concatenate([eq[:, :3], -eq[:, 3:]], axis=1)
    out: list[np.ndarray] = []
    for pl in planes:
        if not any(np.all(np.abs(pl - q) <= tol) for q in out):
            out.append(pl)
    return np.stack(out)


def collision_hull_vertices(classes: Sequence, collision: str = "hulls") -> list[list[np.ndarray]]:
    """Vertices of the convex polytopes MuJoCo collides with, per class: ``out[k][h]`` (V, 3) float64, object
    frame (m), for the geoms that ``sim.scene`` builds (``collision`` "hulls": one convex mesh per
    ``ObjectClass.hulls`` entry; "convex": one hull of all hull vertices, at most 32 vertices).

    The meshes are compiled by MuJoCo with the settings of ``sim.scene`` and the hull vertices read back from
    the compiled model (its convex-hull graph, with the mesh frame offset undone), so the polytopes are the
    ones the simulator uses, including MuJoCo's own vertex cap in "convex" mode.
    """
    import mujoco

    if collision not in ("hulls", "convex"):
        raise ValueError(f"collision must be 'hulls' or 'convex' (as in sim.scene), got {collision!r}")
    from sim import scene

    classes = list(classes)
    ids = [int(c.class_id) for c in classes]
    if len(set(ids)) != len(ids):
        raise ValueError(f"collision_hull_vertices: class ids must be unique, got {ids}")
    spec = mujoco.MjSpec()
    owner = []  # class index k of each geom
    for k, cls in enumerate(classes):
        names = scene._class_meshes(spec, cls, collision, visual=False)  # the scene's own mesh settings
        for mesh_name in names["hulls"]:
            g = spec.worldbody.add_geom()
            g.type = mujoco.mjtGeom.mjGEOM_MESH
            g.meshname = mesh_name
            owner.append(k)
    model = spec.compile()
    out: list[list[np.ndarray]] = [[] for _ in classes]
    for gi, k in enumerate(owner):
        mid = int(model.geom_dataid[gi])
        adr = int(model.mesh_graphadr[mid])
        if adr < 0:
            raise ValueError(f"MuJoCo built no convex hull for hull mesh {gi} of class {classes[k].name}")
        nv = int(model.mesh_graph[adr])
        gid = model.mesh_graph[adr + 2 + nv : adr + 2 + 2 * nv]  # hull vertex ids within the mesh
        v0 = int(model.mesh_vertadr[mid])
        verts = np.asarray(model.mesh_vert[v0 : v0 + int(model.mesh_vertnum[mid])], np.float64)[gid]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, model.geom_quat[gi])
        out[k].append(verts @ R.reshape(3, 3).T + model.geom_pos[gi])  # mesh frame -> object frame
    return out


def hull_table(
    classes: Sequence, collision: str = "hulls", max_hulls: int | None = None, max_planes: int | None = None
) -> HullTable:
    """:class:`HullTable` of ``classes`` (``sim.objects.ObjectClass`` records, e.g. an ``ObjectSet``).

    H = ``max_hulls`` (default: the most hulls of any class), P = ``max_planes`` (default: the most unique
    facet planes of any hull); ValueError if a class needs more. ``collision`` as in ``sim.scene``.
    """
    classes = list(classes)
    if not classes:
        raise ValueError("hull_table needs at least one object class")
    verts = collision_hull_vertices(classes, collision)
    planes = [[hull_planes(v) for v in vs] for vs in verts]
    need_h = max(len(p) for p in planes)
    need_p = max(len(q) for p in planes for q in p)
    H = need_h if max_hulls is None else int(max_hulls)
    P = need_p if max_planes is None else int(max_planes)
    if H < need_h or P < need_p:
        raise ValueError(
            f"hull_table: the classes need max_hulls >= {need_h} and max_planes >= {need_p}, got {H} and {P}; "
            "pass larger values or None"
        )
    table = np.zeros((len(classes), H, P, 4), np.float32)
    table[..., 3] = 1.0  # padding planes: 0 <= 1, always satisfied
    for k, hulls in enumerate(planes):
        table[k, len(hulls):, :, 3] = -1.0  # padding hulls: 0 <= -1, never satisfied
        for h, pl in enumerate(hulls):
            table[k, h, : len(pl)] = pl
    ids = np.asarray([int(c.class_id) for c in classes], np.int32)
    return HullTable(planes=jnp.asarray(table), class_ids=jnp.asarray(ids))


# --------------------------------------------------------------------------------------------------
# from hulls (ray casting, pure JAX)
# --------------------------------------------------------------------------------------------------


def _check_planes_poses(planes, poses) -> tuple[jax.Array, jax.Array]:
    planes = jnp.asarray(planes)
    poses = jnp.asarray(poses)
    if planes.ndim != 4 or planes.shape[-1] != 4:
        raise ValueError(
            f"planes must have shape (M, H, P, 4) (one table row per object, e.g. HullTable.planes_for), "
            f"got {tuple(planes.shape)}"
        )
    if poses.shape != (planes.shape[0], 7):
        raise ValueError(
            f"poses must have shape (M={planes.shape[0]}, 7) (x, y, z, qw, qx, qy, qz per object), "
            f"got {tuple(poses.shape)}"
        )
    return planes, poses


def world_planes(planes, poses) -> jax.Array:
    """(M, H, P, 4) world-frame planes of object-frame ``planes`` (M, H, P, 4) at ``poses`` (M, 7).

    With ``p_obj = R^T (p_world - t)``: ``n . p_obj <= d`` iff ``(R n) . p_world <= d + (R n) . t``.
    """
    planes, poses = _check_planes_poses(planes, poses)
    R = geo.quat_to_mat(poses[:, 3:7])  # (M, 3, 3)
    n = jnp.einsum("mij,mhpj->mhpi", R, planes[..., :3])
    d = planes[..., 3] + jnp.einsum("mhpi,mi->mhp", n, poses[:, :3])
    return jnp.concatenate([n, d[..., None]], axis=-1)


def hull_top_surface(planes_world, xs, ys) -> jax.Array:
    """(len(ys), len(xs), Q) top z (m) of each of Q world-frame hulls ``planes_world`` (Q, P, 4) on the vertical
    lines through ``(xs[j], ys[i])``; -inf where the line misses the hull.

    Per plane and line: ``r = d - n_x x - n_y y`` and the bound ``r / n_z``. A (near) vertical plane
    (``|n_z| <= eps``) is an upper bound with ``1 / n_z`` replaced by a huge factor: ``r > 0`` (inside) then
    bounds nothing, ``r < 0`` (outside) empties the segment, and a line exactly on the face (``r == 0``) gets
    the bound 0, i.e. no object hit above the floor. ``r`` is formed before scaling so that its sign is exact
    up to float rounding of the pose (a separable ``a - b_x x - b_y y`` form would lose it near faces).
    """
    n, d = planes_world[..., :3], planes_world[..., 3]  # (Q, P, 3), (Q, P)
    nz = n[..., 2]
    vertical = jnp.abs(nz) <= _VERTICAL_EPS
    up = (vertical | (nz > 0))[..., None]
    inv = jnp.where(vertical, _VERTICAL_SCALE, 1.0 / jnp.where(vertical, 1.0, nz))
    coef = jnp.stack([d, n[..., 0], n[..., 1], inv], -1)  # (Q, P, 4)
    # the other set's planes become (+-inf, 0, 0, 1): constant +-inf bounds; two separate expressions so that
    # each fuses into its reduction (one shared (Y, X, Q, P) array would be materialised)
    pos_inf = jnp.asarray([jnp.inf, 0.0, 0.0, 1.0], coef.dtype)
    neg_inf = jnp.asarray([-jnp.inf, 0.0, 0.0, 1.0], coef.dtype)
    c_up, c_dn = jnp.where(up, coef, pos_inf), jnp.where(up, neg_inf, coef)

    def bound(c):  # (Y, X, Q, P)
        return (c[..., 0] - c[..., 1] * xs[None, :, None, None] - c[..., 2] * ys[:, None, None, None]) * c[..., 3]

    ub = bound(c_up).min(-1)
    lb = bound(c_dn).max(-1)
    return jnp.where(ub >= lb, ub, -jnp.inf)


def heightmap_from_hulls(
    planes,
    poses,
    target,
    center_xy,
    object_valid=None,
    cells: int = CELLS,
    cell: float = CELL,
    z_window: tuple[float, float] = Z_WINDOW,
    offset: float = OFFSET,
    floor: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """Max-height grid by vertical rays (one per cell centre) against the objects' convex hulls.

    Args:
      planes: (M, H, P, 4) object-frame halfspaces of each object's hulls (``HullTable.planes_for``).
      poses: (M, 7) world poses (x, y, z m, qw, qx, qy, qz).
      target: int scalar (may be traced): index in [0, M) of the target object (-1: none).
      center_xy: (2,) world xy (m) of the grid centre.
      object_valid: optional (M,) bool; False objects are left out (absent slots).
      cells (static), cell, z_window, offset: as in :func:`heightmap_from_points`.
      floor: include the floor plane z = 0 (never the target).

    Returns:
      height (cells, cells) float32 m: top z + offset where the top is inside the window, else 0.
      mask (cells, cells) bool: the cell's top is on the target (equal tops: the lower object index wins).
    """
    cells = _check_cells(cells)
    planes, poses = _check_planes_poses(planes, poses)
    M, H = planes.shape[:2]
    pw = world_planes(planes.astype(jnp.float32), poses.astype(jnp.float32)).reshape(M * H, *planes.shape[2:])
    xs, ys = cell_centers(center_xy, cells, cell)
    xs, ys = xs.astype(jnp.float32), ys.astype(jnp.float32)
    top = hull_top_surface(pw, xs, ys)  # (cells, cells, M * H)
    if object_valid is not None:
        valid = jnp.asarray(object_valid)
        if valid.shape != (M,):
            raise ValueError(f"object_valid must have shape (M={M},) bool, got {tuple(valid.shape)}")
        top = jnp.where(jnp.repeat(valid.astype(bool), H), top, -jnp.inf)
    k = jnp.argmax(top, axis=-1)
    ztop = jnp.max(top, axis=-1)
    obj = jnp.where(ztop > -jnp.inf, k // H, -1)
    if floor:
        on_floor = ztop < 0.0
        obj = jnp.where(on_floor, -1, obj)
        ztop = jnp.where(on_floor, 0.0, ztop)
    keep = (ztop >= z_window[0]) & (ztop < z_window[1])
    height = jnp.where(keep, ztop + jnp.float32(offset), 0.0).astype(jnp.float32)
    mask = keep & (obj == target) & (obj >= 0)
    return height, mask
