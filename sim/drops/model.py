"""Drop models: per-class MJCF on a table plane, the class-batched MJX tables and :class:`DropScene`."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from scipy.spatial import ConvexHull

from sim.drops.config import DropConfig
from sim.padding import pad_rows
from sim.scene import hull_mass_properties

_PAD_MARGIN = -1.0e3  # contact margin of padding hulls (m): dist - margin < 0 never holds
_PAD_SIZE = 1.0e-3  # half size of padding tetrahedra (m)


def _fmt(a) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.asarray(a).ravel())


def _check_class(obj) -> None:
    hulls = getattr(obj, "hulls", None)
    if not hulls:
        raise ValueError(f"object class {getattr(obj, 'name', obj)!r} has no collision hulls")
    for i, h in enumerate(hulls):
        h = np.asarray(h)
        if h.ndim != 2 or h.shape[1] != 3 or h.shape[0] < 4:
            raise ValueError(f"class {obj.name!r} hull {i}: expected (V>=4, 3) vertices, got {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError(f"class {obj.name!r} hull {i} has non-finite vertices")
    if not obj.mass > 0:
        raise ValueError(f"class {obj.name!r}: mass must be > 0 kg, got {obj.mass}")


def collision_hulls(obj, cfg: DropConfig) -> tuple[np.ndarray, ...]:
    """Collision geometry of a class for drops on a plane: (V, 3) float64 hull vertices, object frame."""
    _check_class(obj)
    if cfg.collision == "hulls":
        return tuple(np.asarray(h, np.float64) for h in obj.hulls)
    from sim.hulls import cap_hull_vertices

    pts = np.concatenate([np.asarray(h, np.float64) for h in obj.hulls])
    return (cap_hull_vertices(pts, cfg.union_max_vertices if cfg.union_max_vertices else len(pts)),)


def class_mjcf(obj, cfg: DropConfig, n_slots: int | None = None) -> str:
    """MJCF of one object class on the table plane (collision geometry from :func:`collision_hulls`).

    ``n_slots`` (>= number of hulls) pads with inert tetrahedra at the centre of mass (for the MJX
    batched model; they get a -1e3 m margin after compilation). ``None``: real hulls only (native).
    Inertia: uniform density over the union of ``obj.hulls``.
    """
    hulls = list(collision_hulls(obj, cfg))
    n = len(hulls) if n_slots is None else n_slots
    if n < len(hulls):
        raise ValueError(f"n_slots={n} < {len(hulls)} hulls of class {obj.name!r}")
    com, inertia = hull_mass_properties(obj.hulls, float(obj.mass))
    tet = com + _PAD_SIZE * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)
    meshes = hulls + [tet] * (n - len(hulls))
    flags = " ".join(f'{f}="disable"' for f in cfg.disable)
    fr = _fmt(cfg.friction)
    assets = "\n".join(f'    <mesh name="hull{i}" vertex="{_fmt(v)}"/>' for i, v in enumerate(meshes))
    geoms = "\n".join(
        f'      <geom name="hull{i}" type="mesh" mesh="hull{i}" condim="{cfg.condim}" friction="{fr}"/>'
        for i in range(n)
    )
    full = _fmt([inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]])
    return f"""<mujoco model="drop_{obj.name}">
  <compiler inertiafromgeom="false" autolimits="true"/>
  <option timestep="{cfg.timestep}" iterations="{cfg.iterations}" ls_iterations="{cfg.ls_iterations}"
          solver="{'Newton' if cfg.solver == 'newton' else 'CG'}" cone="{cfg.cone}" jacobian="{cfg.jacobian}"
          integrator="{'Euler' if cfg.integrator == 'euler' else 'implicitfast'}">
    <flag {flags}/>
  </option>
  <custom>
    <numeric name="max_contact_points" data="{cfg.max_contact_points}"/>
  </custom>
  <asset>
{assets}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0 0 1" pos="0 0 {cfg.table_z}" condim="{cfg.condim}" friction="{fr}"/>
    <body name="object" pos="0 0 {cfg.table_z + 1.0}">
      <freejoint name="object"/>
      <inertial pos="{_fmt(com)}" mass="{float(obj.mass):.9g}" fullinertia="{full}"/>
{geoms}
    </body>
  </worldbody>
</mujoco>
"""


@dataclasses.dataclass(frozen=True, eq=False)
class DropScene:
    """Everything a batch of drops needs; build with :func:`make_drop_scene`.

    class_ids (C,): object-set class ids in table order. n_hulls (C,): collision geoms per class.
    hull_verts (C, Vt, 3) float64: vertices of the convex hull of all of a class's hulls (same lowest
    point as the parts in any pose), object frame, padded by repeating the class's first vertex.
    native_models: per-class MjModel with real hulls only. mjx_template / mjx_tables: template MJX model and the (C, ...) tables of
    every model leaf that differs between classes (``mjx_leaf_index`` says which flattened leaf); None / ()
    with impl="warp". warp_models (C,): per-class MJX models with impl="warp" (of ``native_models``); () unless
    impl="warp".
    """

    config: DropConfig
    class_ids: tuple[int, ...]
    names: tuple[str, ...]
    n_hulls: tuple[int, ...]
    hull_verts: np.ndarray
    native_models: tuple[mujoco.MjModel, ...]
    mjx_template: Any
    mjx_leaf_index: tuple[int, ...]
    mjx_tables: tuple[jax.Array, ...]
    mjx_batched_paths: tuple[str, ...]
    warp_models: tuple[Any, ...] = ()

    @property
    def n_classes(self) -> int:
        return len(self.class_ids)

    def class_index(self, class_ids) -> np.ndarray:
        """Map object-set class ids (B,) to table rows (B,); raises ValueError on unknown ids."""
        ids = np.asarray(class_ids)
        if ids.ndim != 1:
            raise ValueError(f"class_ids must have shape (B,), got {ids.shape}")
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"class_ids must be integers, got dtype {ids.dtype}")
        known = np.asarray(self.class_ids)
        lut = np.full(int(known.max()) + 1, -1, np.int32)
        lut[known] = np.arange(len(known), dtype=np.int32)
        ok = (ids >= 0) & (ids < len(lut))
        rows = np.where(ok, lut[np.where(ok, ids, 0)], -1).astype(np.int32)
        if np.any(rows < 0):
            unknown = sorted({int(c) for c in ids[rows < 0]})
            raise ValueError(f"unknown class ids {unknown}; this drop scene has {list(self.class_ids)}")
        return rows

    @functools.cached_property
    def _mjx_fn(self):
        from sim.drops.mjx_loops import build_mjx_fn

        return build_mjx_fn(self)

    @functools.cached_property
    def _warp_fns(self) -> dict:
        """impl="warp": {(class row, bucket): (jitted settle loop, batched Data template)}, filled on first use."""
        return {}

    @functools.cached_property
    def _stream(self):
        from sim.drops.mjx_loops import stream_fn

        return stream_fn(self, "slim")

    @functools.cached_property
    def _stream_full(self):
        from sim.drops.mjx_loops import stream_fn

        return stream_fn(self, "full")


def _outer_vertices(hulls) -> np.ndarray:
    pts = np.concatenate([np.asarray(h, np.float64) for h in hulls])
    return pts[ConvexHull(pts).vertices]


def make_drop_scene(classes: Sequence[Any], config: DropConfig = DropConfig(), mjx_backend: bool = True) -> DropScene:
    """Compile per-class drop models and the batched MJX tables.

    classes: object classes (``sim.objects.ObjectClass``: class_id, name, hulls, mass). mjx_backend=False
    skips the MJX tables (native-only scene). ``config.impl="warp"``: no tables; one MuJoCo Warp model per
    class instead (RuntimeError if warp-lang is missing).
    """
    classes = list(classes)
    if not classes:
        raise ValueError("make_drop_scene needs at least one object class")
    ids = [int(c.class_id) for c in classes]
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate class ids {ids}")
    for c in classes:
        _check_class(c)
    n_coll = [len(collision_hulls(c, config)) for c in classes]
    n_slots = max(n_coll)

    native = tuple(mujoco.MjModel.from_xml_string(class_mjcf(c, config)) for c in classes)
    # vertices of the convex hull of all parts: same lowest point as the parts for any pose
    outer = [_outer_vertices(c.hulls) for c in classes]
    vt = max(len(v) for v in outer)
    hull_verts = np.stack([pad_rows(v, vt) for v in outer])

    template, leaf_index, tables, paths, warp_models = None, (), (), (), ()
    if mjx_backend and config.impl == "warp":
        from sim.drops.warp_loops import warp_model

        warp_models = tuple(warp_model(m) for m in native)
    elif mjx_backend:
        template, leaf_index, tables, paths = _mjx_tables(classes, config, n_slots)
    return DropScene(
        config=config,
        class_ids=tuple(ids),
        names=tuple(c.name for c in classes),
        n_hulls=tuple(n_coll),
        hull_verts=hull_verts,
        native_models=native,
        mjx_template=template,
        mjx_leaf_index=leaf_index,
        mjx_tables=tables,
        mjx_batched_paths=paths,
        warp_models=warp_models,
    )


# Leaves that may differ in shape between classes and are not used by MJX dynamics of a convex body on
# a plane (convex-convex face/edge data); they keep the template's value.
_SHAPE_FREE = ("mesh_convex", "_sizes")


def _mjx_tables(classes, cfg: DropConfig, n_slots: int):
    models = []
    for c in classes:
        models.append(mujoco.MjModel.from_xml_string(class_mjcf(c, cfg, n_slots=n_slots)))
    put = [mjx.put_model(m, impl=cfg.impl) for m in models]
    # padding hulls: margin -1e3 m so their contacts are never active (set after put_model, which
    # rejects non-zero plane-mesh margins; MJX reads geom_margin only to form includemargin)
    for i, (c, m) in enumerate(zip(classes, models)):
        pad = [m.geom(f"hull{g}").id for g in range(len(collision_hulls(c, cfg)), n_slots)]
        if pad:
            put[i] = put[i].replace(geom_margin=put[i].geom_margin.at[np.array(pad)].set(_PAD_MARGIN))
    # pad every hull slot's convex vertices to the slot's max count (repeat vertex 0)
    for s in range(n_slots):
        nmax = max(p._impl.mesh_convex[s].vert.shape[0] for p in put)
        for i, p in enumerate(put):
            cm = p._impl.mesh_convex[s]
            v = np.asarray(cm.vert)
            if v.shape[0] < nmax:
                v = np.concatenate([v, np.repeat(v[:1], nmax - v.shape[0], axis=0)])
                convex = list(p._impl.mesh_convex)
                convex[s] = cm.replace(vert=jnp.asarray(v))
                put[i] = p.tree_replace({"_impl.mesh_convex": tuple(convex)})
    flat = [jax.tree_util.tree_flatten_with_path(p) for p in put]
    leaves0 = flat[0][0]
    index, tables, paths = [], [], []
    for j, (path, leaf0) in enumerate(leaves0):
        name = jax.tree_util.keystr(path)
        vals = [np.asarray(f[0][j][1]) for f in flat]
        is_vert = "mesh_convex" in name and name.endswith(".vert")
        if any(v.shape != vals[0].shape for v in vals):
            if any(s in name for s in _SHAPE_FREE) and not is_vert:
                continue
            raise ValueError(f"MJX model leaf {name} differs in shape between classes: {[v.shape for v in vals]}")
        if all(np.array_equal(v, vals[0]) for v in vals[1:]):
            continue  # same for every class (always so with one class): stays unbatched
        if name == "._sizes":
            continue  # size bookkeeping for the C/Warp implementations; JAX dynamics never read it
        index.append(j)
        tables.append(jnp.asarray(np.stack(vals)))
        paths.append(name)
    return put[0], tuple(index), tuple(tables), tuple(paths)


def mjx_batched_model(scene: DropScene):
    """Return ``gather(tables, cidx) -> Model`` (leaves batched (B, ...) by class row) and the vmap
    ``in_axes`` tree for that model (0 on batched leaves, None elsewhere)."""
    if scene.mjx_template is None:
        if scene.warp_models:
            raise ValueError("this drop scene uses impl='warp' (per-class Warp models, no class-batched MJX model)")
        raise ValueError("this drop scene was built with mjx_backend=False")
    leaves, treedef = jax.tree_util.tree_flatten(scene.mjx_template)
    index = scene.mjx_leaf_index
    axes = [None] * len(leaves)
    for j in index:
        axes[j] = 0
    in_axes = jax.tree_util.tree_unflatten(treedef, axes)

    def gather(tables, cidx):
        lv = list(leaves)
        for j, t in zip(index, tables):
            lv[j] = t[cidx]
        return jax.tree_util.tree_unflatten(treedef, lv)

    return gather, in_axes
