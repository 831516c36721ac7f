"""Object sets: one record per object class (visual mesh, texture, convex collision hulls, point samples, mass).

Usage::

    from sim import objects
    oset = objects.load_object_set("primitives")          # embedded, generated from dimensions
    ycb = objects.load_object_set("ycb", "/work/shared/ycb/models")
    cls = ycb.by_name("003_cracker_box")                     # or ycb.by_name("cracker_box"), ycb.by_id(2)
    cls.hulls          # tuple of (V<=32, 3) float64 convex-hull vertices, object frame (m)
    cls.surface_points # (Ns, 3) float32, on the visual mesh (m)
    cls.solid_points   # (Ni, 3) float32, regular grid inside the hulls (m)

Conventions: SI units; every geometric quantity is in the object (CAD) frame of the class's visual mesh.
``primitives`` meshes are centred on their bbox centre; ``ycb`` meshes keep their own frame (not re-centred).
Class ids and names follow the YCB-Video list (ids 1..21, so a set's ids need not be contiguous).

Collision hulls (``sim.hulls``): ``ycb`` meshes (not watertight) are decomposed by CoACD, then capped
(``sim.hulls.finalize_hulls``: <= ``HullParams.max_hulls`` parts of <= ``max_hull_vertices`` vertices each).
``primitives`` hulls are designed convex parts (boxes, 16-gon prisms, tube segments), only capped.

Caches: on disk in ``cache_dir`` (default ``sim.hulls.default_cache_dir()``: ``$CLUTTERBOT_CACHE/hulls`` or
``~/.cache/clutterbot/hulls``), written atomically: the hull caches of ``sim.hulls.convex_decomposition``
(``coacd-<sha256>.npz``, ``hulls-<sha256>.npz``) and ``mesh-<sha256>.npz`` parsed YCB meshes + downsampled
textures (keyed by the files' bytes). In-process: whole sets (``functools.cache`` on (name, dir, cache, params));
``clear_cache()`` empties it. The returned records are shared: treat them (and their trimesh meshes) as
read-only, ``mesh.copy()`` before changing one. Arrays are flagged read-only.

New sets: ``register_object_set(name, loader)`` with ``loader(objects_dir, cache_dir, hull_params) ->
Sequence[ObjectClass]``; ``make_object_class`` computes the derived fields from a mesh and its hulls.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import os
import pathlib
import re
import warnings
from typing import Callable, Iterator, Sequence

import numpy as np
import trimesh
from PIL import Image

from sim import _primitives
from sim.hulls import MAX_HULL_VERTICES, HullParams, convex_decomposition, default_cache_dir, finalize_hulls
from sim.hulls import solid_grid_points
from sim.io import save_cache_npz

YCB_TEXTURE_SIZE = 1024  # YCB textures (4096^2) are downsampled to at most this many pixels a side

# YCB-Video classes: id -> name (Xiang et al. 2018) and published YCB masses (kg).
YCB_VIDEO_CLASSES: dict[int, str] = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
    13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
    18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}
YCB_MASSES: dict[str, float] = {
    "002_master_chef_can": 0.414, "003_cracker_box": 0.411, "004_sugar_box": 0.514,
    "005_tomato_soup_can": 0.349, "006_mustard_bottle": 0.603, "007_tuna_fish_can": 0.171,
    "008_pudding_box": 0.187, "009_gelatin_box": 0.097, "010_potted_meat_can": 0.370, "011_banana": 0.066,
    "019_pitcher_base": 0.178, "021_bleach_cleanser": 1.131, "024_bowl": 0.147, "025_mug": 0.118,
    "035_power_drill": 0.895, "036_wood_block": 0.729, "037_scissors": 0.082, "040_large_marker": 0.016,
    "051_large_clamp": 0.125, "052_extra_large_clamp": 0.202, "061_foam_brick": 0.028,
}
# YCB-Video ADD-S convention.
YCB_SYMMETRIC = frozenset({"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"})


# --------------------------------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------------------------------


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)  # own copy
    a.flags.writeable = False
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectClass:
    """One object class. All geometry in the object frame of ``visual_mesh`` (metres).

    class_id: 1-based (YCB-Video ids); name: e.g. "003_cracker_box";
    visual_mesh: trimesh.Trimesh, may carry a texture (TextureVisuals with UVs; vertices split at UV seams,
        so use ``geometry_mesh`` for watertight geometry queries);
    rgba: (4,) base colour in [0, 1]; texture: (H, W, 3) uint8 or None;
    hulls: tuple of (V, 3) float64 convex-hull vertices, 4 <= V <= 32;
    surface_points: (Ns, 3) float32 on the visual surface; solid_points: (Ni, 3) float32 inside the hulls;
    mass: kg; symmetric: YCB-Video ADD-S flag; extents: (3,) bbox size of the visual mesh;
    bbox_diagonal: |extents| (m).
    """

    class_id: int
    name: str
    visual_mesh: trimesh.Trimesh
    rgba: tuple
    texture: np.ndarray | None
    hulls: tuple
    surface_points: np.ndarray
    solid_points: np.ndarray
    mass: float
    symmetric: bool
    bbox_diagonal: float
    extents: np.ndarray

    @functools.cached_property
    def geometry_mesh(self) -> trimesh.Trimesh:
        """The visual mesh's geometry with vertices merged across UV seams, no texture (watertight for
        ``primitives``; YCB scans have holes). Use it for ``contains`` / ``volume`` / proximity queries."""
        return trimesh.Trimesh(np.asarray(self.visual_mesh.vertices), np.asarray(self.visual_mesh.faces), process=True)

    def __post_init__(self):
        n = f"object class {self.name!r} (id {self.class_id})"
        if not isinstance(self.class_id, (int, np.integer)) or self.class_id < 1:
            raise ValueError(f"{n}: class_id must be an int >= 1")
        if not isinstance(self.visual_mesh, trimesh.Trimesh) or len(self.visual_mesh.faces) == 0:
            raise ValueError(f"{n}: visual_mesh must be a non-empty trimesh.Trimesh")
        if len(self.rgba) != 4 or not all(0.0 <= float(c) <= 1.0 for c in self.rgba):
            raise ValueError(f"{n}: rgba must be 4 floats in [0, 1], got {self.rgba}")
        if self.texture is not None and (
            self.texture.ndim != 3 or self.texture.shape[2] != 3 or self.texture.dtype != np.uint8
        ):
            raise ValueError(f"{n}: texture must be (H, W, 3) uint8, got {self.texture.shape} {self.texture.dtype}")
        if len(self.hulls) == 0:
            raise ValueError(f"{n}: needs at least one collision hull")
        for i, h in enumerate(self.hulls):
            if h.ndim != 2 or h.shape[1] != 3 or not 4 <= h.shape[0] <= MAX_HULL_VERTICES:
                raise ValueError(f"{n}: hull {i} must be (4..{MAX_HULL_VERTICES}, 3), got {h.shape}")
            if not np.all(np.isfinite(h)):
                raise ValueError(f"{n}: hull {i} has non-finite vertices")
        for key in ("surface_points", "solid_points"):
            p = getattr(self, key)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.all(np.isfinite(p)):
                raise ValueError(f"{n}: {key} must be a non-empty finite (N, 3) array, got {p.shape}")
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"{n}: mass must be > 0 kg, got {self.mass}")
        if np.shape(self.extents) != (3,) or not np.all(np.asarray(self.extents) > 0):
            raise ValueError(f"{n}: extents must be (3,) > 0, got {self.extents}")


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectSet:
    """An ordered tuple of ``ObjectClass`` records with unique ids and names."""

    name: str
    classes: tuple

    def __post_init__(self):
        ids = [c.class_id for c in self.classes]
        names = [c.name for c in self.classes]
        if len(self.classes) == 0:
            raise ValueError(f"object set {self.name!r} is empty")
        if len(set(ids)) != len(ids) or len(set(names)) != len(names):
            raise ValueError(f"object set {self.name!r}: duplicate class ids or names: {ids} {names}")

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(c.class_id for c in self.classes)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.classes)

    def __len__(self) -> int:
        return len(self.classes)

    def __iter__(self) -> Iterator[ObjectClass]:
        return iter(self.classes)

    def by_id(self, class_id: int) -> ObjectClass:
        for c in self.classes:
            if c.class_id == class_id:
                return c
        raise KeyError(f"object set {self.name!r} has no class id {class_id}; ids: {self.ids}")

    def subset(self, keys: Sequence[int | str], name: str | None = None) -> "ObjectSet":
        """New set of the classes given by id or name (in that order)."""
        classes = tuple(self.by_id(int(k)) if isinstance(k, (int, np.integer)) else self.by_name(k) for k in keys)
        return ObjectSet(name if name is not None else f"{self.name}{list(keys)}", classes)

    def by_name(self, name: str) -> ObjectClass:
        """Exact name ("003_cracker_box"), or the name without its YCB number prefix ("cracker_box")."""
        for c in self.classes:
            if c.name == name:
                return c
        for c in self.classes:
            if re.sub(r"^\d+_", "", c.name) == name:
                return c
        raise KeyError(f"object set {self.name!r} has no class {name!r}; names: {self.names}")


# --------------------------------------------------------------------------------------------------
# building records
# --------------------------------------------------------------------------------------------------


def make_object_class(
    class_id: int,
    name: str,
    visual_mesh: trimesh.Trimesh,
    hulls: Sequence[np.ndarray],
    mass: float,
    symmetric: bool,
    rgba=None,
    texture: np.ndarray | None = None,
    n_surface: int = 2000,
    solid_spacing: float = 0.005,
    seed: int = 0,
) -> ObjectClass:
    """Builds an ``ObjectClass``: samples ``n_surface`` surface points on ``visual_mesh`` (fixed ``seed``),
    a regular grid of solid points inside ``hulls`` (see ``solid_grid_points``), bbox extents/diagonal and,
    if ``rgba`` is None, the mean surface colour (from the texture where there is one)."""
    if n_surface < 1:
        raise ValueError(f"{name}: n_surface must be >= 1")
    if not isinstance(visual_mesh, trimesh.Trimesh) or len(visual_mesh.faces) == 0:
        raise ValueError(f"{name}: visual_mesh must be a non-empty trimesh.Trimesh")
    if len(hulls) == 0:
        raise ValueError(f"{name}: needs at least one collision hull")
    for i, h in enumerate(hulls):
        if np.ndim(h) != 2 or np.shape(h)[1] != 3 or not 4 <= len(h) <= MAX_HULL_VERTICES:
            raise ValueError(f"{name}: hull {i} must be (4..{MAX_HULL_VERTICES}, 3), got {np.shape(h)}")
    hulls = tuple(_readonly(np.asarray(h, np.float64)) for h in hulls)
    if rgba is None:
        try:
            pts, _, col = trimesh.sample.sample_surface(visual_mesh, 512, sample_color=True, seed=seed)
            rgba = tuple(float(c) for c in np.asarray(col, float).mean(0)[:3] / 255.0) + (1.0,)
        except Exception:  # no usable colour information
            rgba = (0.6, 0.6, 0.6, 1.0)
    surface, _ = trimesh.sample.sample_surface(visual_mesh, n_surface, seed=seed)
    extents = np.asarray(visual_mesh.extents, np.float64)
    return ObjectClass(
        class_id=int(class_id),
        name=name,
        visual_mesh=visual_mesh,
        rgba=tuple(float(c) for c in rgba),
        texture=None if texture is None else _readonly(texture),
        hulls=hulls,
        surface_points=_readonly(np.asarray(surface, np.float32)),
        solid_points=_readonly(solid_grid_points(hulls, solid_spacing)),
        mass=float(mass),
        symmetric=bool(symmetric),
        bbox_diagonal=float(np.linalg.norm(extents)),
        extents=_readonly(extents),
    )


def box_uv_mesh(mesh: trimesh.Trimesh, texture: np.ndarray) -> trimesh.Trimesh:
    """Copy of ``mesh`` with box-projected UVs and ``texture`` (H, W, 3) uint8 attached.

    Each face is projected along its dominant normal axis onto the bbox-normalised other two axes
    (x-faces: (y, z), y-faces: (x, z), z-faces: (x, y)); vertices are split per face so UVs have no seams.
    """
    v = np.asarray(mesh.vertices)[np.asarray(mesh.faces)].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    lo, ext = mesh.bounds[0], np.maximum(mesh.extents, 1e-9)
    axis = np.repeat(np.argmax(np.abs(mesh.face_normals), axis=1), 3)
    uv_axes = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    q = (v - lo) / ext
    uv = np.take_along_axis(q, uv_axes, axis=1)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
    return trimesh.Trimesh(v, f, visual=visual, process=False)


def _primitive_class(spec: _primitives.PrimitiveSpec, params: HullParams) -> ObjectClass:
    parts = [np.asarray(p, np.float64) for p in spec.parts]
    meshes = list(spec.visual) if spec.visual is not None else [trimesh.convex.convex_hull(p) for p in parts]
    solid = meshes[0].copy() if len(meshes) == 1 else trimesh.boolean.union(meshes, engine="manifold")
    centre = solid.bounds.mean(0)
    solid.apply_translation(-centre)
    parts = [p - centre for p in parts]
    hulls = finalize_hulls(parts, dataclasses.replace(params, merge_volume_tol=0.0))  # designed parts: caps only
    tex = _primitives.make_texture(spec.base, spec.accent, spec.pattern, spec.stripes, marker=not spec.symmetric)
    mesh = box_uv_mesh(solid, tex)
    return make_object_class(
        spec.class_id, spec.name, mesh, hulls, spec.mass, spec.symmetric, rgba=(*spec.base, 1.0), texture=tex
    )


def _load_primitives(objects_dir, cache_dir, params: HullParams) -> list[ObjectClass]:
    if objects_dir is not None:
        raise ValueError("object set 'primitives' is generated from dimensions; objects_dir must be None")
    return [_primitive_class(s, params) for s in _primitives.primitive_specs()]


def default_ycb_dir() -> pathlib.Path:
    """``$CLUTTERBOT_YCB_DIR`` or ``<repo>/../shared/ycb/models``."""
    env = os.environ.get("CLUTTERBOT_YCB_DIR")
    if env:
        return pathlib.Path(env)
    return pathlib.Path(__file__).resolve().parent.parent.parent / "shared" / "ycb" / "models"


def load_mesh(path: pathlib.Path) -> trimesh.Trimesh:
    """Loads one mesh file as a single ``trimesh.Trimesh`` (texture kept); ValueError naming the file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {path} does not exist")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mesh = trimesh.load(str(path), force="mesh")
    except Exception as e:
        raise ValueError(f"could not load mesh file {path}: {type(e).__name__}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) < 4:
        raise ValueError(f"mesh file {path} holds no triangles (corrupt or not a mesh)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"mesh file {path} has NaN/inf vertices")
    if np.any(mesh.extents <= 0):
        raise ValueError(f"mesh file {path} is flat (extents {mesh.extents})")
    return mesh


def _flat_color_visual(rgba, n_faces: int) -> "trimesh.visual.ColorVisuals":
    """One colour on every face (an (n_faces, 4) uint8 array: trimesh cannot broadcast a single colour)."""
    c = np.round(np.asarray(rgba, dtype=np.float64) * 255).astype(np.uint8)
    return trimesh.visual.ColorVisuals(face_colors=np.tile(c, (n_faces, 1)))

def _texture_of(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(H, W, 3) uint8 texture of a textured mesh (downsampled to <= YCB_TEXTURE_SIZE), replacing it in place."""
    vis = mesh.visual
    if not isinstance(vis, trimesh.visual.TextureVisuals) or vis.uv is None:
        return None
    img = getattr(vis.material, "image", None)
    if img is None:
        return None
    img = img.convert("RGB")
    if max(img.size) > YCB_TEXTURE_SIZE:
        scale = YCB_TEXTURE_SIZE / max(img.size)
        img = img.resize((max(1, round(img.size[0] * scale)), max(1, round(img.size[1] * scale))), Image.BOX)
    mesh.visual = trimesh.visual.TextureVisuals(uv=vis.uv, image=img)
    return np.asarray(img, np.uint8)


def _main_color(mesh: trimesh.Trimesh) -> tuple:
    """(4,) rgba in [0, 1] of an untextured mesh (material diffuse or face colours)."""
    vis = mesh.visual
    mat = getattr(vis, "material", None)
    if mat is not None and hasattr(mat, "main_color"):
        c = np.asarray(mat.main_color, float)
    else:
        c = np.asarray(vis.main_color, float)
    c = c / 255.0
    return (float(c[0]), float(c[1]), float(c[2]), 1.0)


def _load_ycb(objects_dir, cache_dir, params: HullParams) -> list[ObjectClass]:
    root = pathlib.Path(objects_dir) if objects_dir is not None else default_ycb_dir()
    if not root.exists():
        raise FileNotFoundError(f"YCB objects folder {root} does not exist")
    if not root.is_dir():
        raise ValueError(f"YCB objects folder {root} is not a folder")
    entries = sorted(p.name for p in root.iterdir())
    if not entries:
        raise ValueError(f"YCB objects folder {root} is empty")
    known = {name: cid for cid, name in YCB_VIDEO_CLASSES.items()}
    found = [n for n in entries if n in known and (root / n).is_dir()]
    if not found:
        raise ValueError(
            f"YCB objects folder {root} has no recognised class folders (found {entries[:10]}); "
            f"expected some of {sorted(known)}"
        )
    from sim.io import progress

    loaded = [_load_ycb_mesh(root / name, pathlib.Path(cache_dir)) for name in found]
    # CoACD releases the GIL: decompose the classes in threads (cache hits return at once)
    with concurrent.futures.ThreadPoolExecutor(max_workers=min(len(found), os.cpu_count() or 1)) as pool:
        futures = [
            pool.submit(convex_decomposition, gv, gf, params, cache_dir, str(root / name))
            for name, (_, _, _, gv, gf) in zip(found, loaded)
        ]
        out = []
        for name, (mesh, texture, rgba, _, _), fut in progress(  # reported on a non-terminal too (CoACD: minutes)
            list(zip(found, loaded, futures)), desc="ycb objects (convex hulls)", leave=False, mininterval=5.0
        ):
            cid = known[name]
            sym = name in YCB_SYMMETRIC
            out.append(
                make_object_class(cid, name, mesh, fut.result(), YCB_MASSES[name], sym, rgba=rgba, texture=texture)
            )
    return out


MESH_CACHE_VERSION = 1


def _load_ycb_mesh(folder: pathlib.Path, cache_dir: pathlib.Path):
    """Loads ``folder/textured_simple.obj`` (+ .mtl, texture) through an on-disk cache of the parsed result.

    Returns (visual mesh, texture (H, W, 3) uint8 | None, rgba | None (None: mean texture colour),
    merged geometry vertices (V, 3), faces (F, 3)); the merged geometry joins vertices split at UV seams.
    Cache file ``<cache_dir>/mesh-<sha256 of the files>.npz``.
    """
    obj = folder / "textured_simple.obj"
    if not obj.is_file():
        raise FileNotFoundError(f"mesh file {obj} does not exist")
    h = hashlib.sha256(f"v{MESH_CACHE_VERSION} tex{YCB_TEXTURE_SIZE}".encode())
    for f in (obj, folder / "textured_simple.obj.mtl", folder / "texture_map.png"):
        h.update(f.name.encode())
        h.update(f.read_bytes() if f.is_file() else b"<missing>")
    path = cache_dir / f"mesh-{h.hexdigest()}.npz"
    if path.exists():
        try:
            with np.load(path) as z:
                d = {k: z[k] for k in z.files}
            if "texture" in d:
                texture = d["texture"]
                visual = trimesh.visual.TextureVisuals(uv=d["uv"], image=Image.fromarray(texture))
                rgba = None
            else:
                texture, rgba = None, tuple(float(c) for c in d["rgba"])
                visual = _flat_color_visual(rgba, len(d["faces"]))
            mesh = trimesh.Trimesh(d["vertices"], d["faces"], visual=visual, process=False)
            return mesh, texture, rgba, d["geom_vertices"], d["geom_faces"]
        except Exception as e:
            warnings.warn(f"ignoring unreadable mesh cache {path}: {e}")
    mesh = load_mesh(obj)
    texture = _texture_of(mesh)
    rgba = None
    if texture is None:  # untextured (e.g. 061_foam_brick): the material's diffuse colour
        rgba = _main_color(mesh)
        mesh.visual = _flat_color_visual(rgba, len(mesh.faces))
    geom = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # merged across UV seams
    arrays = dict(
        vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces),
        geom_vertices=np.asarray(geom.vertices), geom_faces=np.asarray(geom.faces),
    )
    if texture is not None:
        arrays.update(uv=np.asarray(mesh.visual.uv), texture=texture)
    else:
        arrays.update(rgba=np.array(rgba))
    save_cache_npz(path, compress=False, **arrays)  # faster to read than compressed
    return mesh, texture, rgba, arrays["geom_vertices"], arrays["geom_faces"]


# --------------------------------------------------------------------------------------------------
# registry
# --------------------------------------------------------------------------------------------------

Loader = Callable[[object, pathlib.Path, HullParams], Sequence[ObjectClass]]
_REGISTRY: dict[str, Loader] = {"primitives": _load_primitives, "ycb": _load_ycb}


def register_object_set(name: str, loader: Loader, overwrite: bool = False) -> None:
    """Adds an object set: ``loader(objects_dir, cache_dir, hull_params) -> Sequence[ObjectClass]``."""
    if not isinstance(name, str) or not name:
        raise ValueError("object set name must be a non-empty string")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"object set {name!r} already registered (pass overwrite=True to replace it)")
    if not callable(loader):
        raise ValueError(f"loader for object set {name!r} is not callable")
    _REGISTRY[name] = loader
    clear_cache()


def object_set_names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


@functools.cache
def _load_cached(name: str, objects_dir: str | None, cache_dir: str, params: HullParams) -> ObjectSet:
    odir = None if objects_dir is None else pathlib.Path(objects_dir)
    classes = _REGISTRY[name](odir, pathlib.Path(cache_dir), params)
    return ObjectSet(name=name, classes=tuple(classes))


def clear_cache() -> None:
    """Empties the in-process cache of loaded sets (the on-disk hull cache stays)."""
    _load_cached.cache_clear()


def load_object_set(
    name: str, objects_dir: str | os.PathLike | None = None, cache_dir: str | os.PathLike | None = None,
    hull_params: HullParams | None = None,
) -> ObjectSet:
    """Loads (once per process) the object set ``name`` ("primitives" | "ycb" | registered).

    objects_dir: folder of the set's files (ycb: ``<objects_dir>/<class>/textured_simple.obj``; default
    ``default_ycb_dir()``); must be None for "primitives". cache_dir: hull cache (default ``default_cache_dir()``).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown object set {name!r}; valid names: {', '.join(object_set_names())}")
    params = hull_params if hull_params is not None else HullParams()
    if not isinstance(params, HullParams):
        raise ValueError(f"hull_params must be a HullParams, got {type(params).__name__}")
    d = None if objects_dir is None else str(pathlib.Path(objects_dir).expanduser().resolve())
    c = str(pathlib.Path(cache_dir).expanduser().resolve()) if cache_dir is not None else str(default_cache_dir())
    return _load_cached(name, d, c, params)
