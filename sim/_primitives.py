"""Private helpers of ``sim.objects``: the embedded ``primitives`` object set, generated from dimensions.

Every class is a union of convex parts (each <= 32 vertices, object frame, metres). The parts are the
collision hulls; the visual mesh is their boolean union (manifold3d via trimesh, watertight) with a
box-projected UV map and a small procedural texture (base colour, label band, stripes and, for classes not
marked symmetric, a dark corner marker that breaks the shape's symmetry in RGB).

Names and ids follow YCB-Video (``002_master_chef_can`` is id 1, ...), so configs and per-class tables carry
over between the ``primitives`` and ``ycb`` sets. Dimensions and axes roughly follow the YCB meshes' own
frames; masses are the published YCB values.

Symmetric classes (``symmetric=True``) follow the YCB-Video ADD-S convention: only ``036_wood_block`` and
``061_foam_brick`` here (plain, uniformly textured boxes). Boxes and cans with labels are *not* symmetric:
their texture breaks the geometric symmetry, as for the real YCB objects.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

# --------------------------------------------------------------------------------------------------
# convex part builders (all return (V, 3) float64 vertex arrays of a convex solid)
# --------------------------------------------------------------------------------------------------


def box_part(lo, hi) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box [lo, hi] (metres)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
        raise ValueError(f"box_part needs lo < hi, shapes (3,), got {lo}, {hi}")
    idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.where(idx == 0, lo, hi)


def ngon(radius: float, n: int, phase: float = 0.0) -> np.ndarray:
    """(n, 2) vertices of a regular n-gon of circumradius ``radius`` (m)."""
    a = phase + 2 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(a), np.sin(a)], -1)


def rounded_rect(sx: float, sy: float, r: float, per_corner: int = 4) -> np.ndarray:
    """(4 * per_corner, 2) outline of a rectangle sx x sy (m) with corner radius r."""
    if not 0 < r < min(sx, sy) / 2:
        raise ValueError(f"corner radius {r} must be in (0, {min(sx, sy) / 2})")
    pts = []
    for cx, cy, a0 in [(1, 1, 0.0), (-1, 1, 0.5 * np.pi), (-1, -1, np.pi), (1, -1, 1.5 * np.pi)]:
        c = np.array([cx * (sx / 2 - r), cy * (sy / 2 - r)])
        for a in a0 + np.linspace(0, 0.5 * np.pi, per_corner):
            pts.append(c + r * np.array([np.cos(a), np.sin(a)]))
    return np.array(pts)


def prism(outline_xy: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """(2N, 3) vertices of the prism of a convex (N, 2) outline between heights z0 < z1 (m)."""
    n = len(outline_xy)
    bot = np.concatenate([outline_xy, np.full((n, 1), z0)], 1)
    top = np.concatenate([outline_xy, np.full((n, 1), z1)], 1)
    return np.concatenate([bot, top], 0)


def frustum(r0: float, r1: float, z0: float, z1: float, n: int) -> np.ndarray:
    """(2n, 3) vertices of an n-gon frustum, radius r0 at z0 and r1 at z1 (m)."""
    bot = np.concatenate([ngon(r0, n), np.full((n, 1), z0)], 1)
    top = np.concatenate([ngon(r1, n), np.full((n, 1), z1)], 1)
    return np.concatenate([bot, top], 0)


def swept_rings(centres: np.ndarray, radii: np.ndarray, plane_normal, n: int = 8) -> np.ndarray:
    """(K, n, 3) rings of a tube swept along a planar polyline.

    centres: (K, 3) points of the centre line (m); radii: (K,) tube radius at each point (m);
    plane_normal: (3,) normal of the plane holding the centre line. Ring k is an n-gon of radius radii[k]
    around centres[k], normal to the local tangent.
    """
    centres = np.asarray(centres, float)
    radii = np.asarray(radii, float)
    if centres.ndim != 2 or centres.shape[1] != 3 or len(centres) < 2 or radii.shape != (len(centres),):
        raise ValueError(f"swept_rings: centres (K>=2, 3) and radii (K,), got {centres.shape}, {radii.shape}")
    b = np.asarray(plane_normal, float)
    b = b / np.linalg.norm(b)
    tang = np.gradient(centres, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    rings = []
    a = 2 * np.pi * np.arange(n) / n
    for c, r, t in zip(centres, radii, tang):
        u = np.cross(b, t)
        u /= np.linalg.norm(u)
        rings.append(c + r * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * b))
    return np.stack(rings)


def tube_parts(rings: np.ndarray) -> list[np.ndarray]:
    """K-1 convex parts of a swept tube: part k is the (2n, 3) vertices of rings k and k+1."""
    return [np.concatenate([rings[k], rings[k + 1]], 0) for k in range(len(rings) - 1)]


def tube_mesh(rings: np.ndarray) -> trimesh.Trimesh:
    """Watertight triangle mesh of a swept tube (K, n, 3) rings, end caps fanned from the ring centres."""
    k, n, _ = rings.shape
    verts = np.concatenate([rings.reshape(-1, 3), rings[0].mean(0)[None], rings[-1].mean(0)[None]])
    faces = []
    for i in range(k - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            c, d = a + n, b + n
            faces += [[a, b, d], [a, d, c]]
    c0, c1 = k * n, k * n + 1
    for j in range(n):
        faces.append([c0, (j + 1) % n, j])
        faces.append([c1, (k - 1) * n + j, (k - 1) * n + (j + 1) % n])
    mesh = trimesh.Trimesh(verts, np.array(faces), process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


# --------------------------------------------------------------------------------------------------
# procedural textures
# --------------------------------------------------------------------------------------------------


def make_texture(base, accent, pattern: str, stripes: int, marker: bool, size: int = 128) -> np.ndarray:
    """(size, size, 3) uint8 texture: base colour + ``pattern`` in the accent colour.

    pattern: "label" (a band with text-like dashes), "hstripes", "vstripes", "checker" or "grain".
    marker: draw a dark square in one corner (breaks symmetry in RGB).
    """
    base = np.asarray(base, float)[:3]
    accent = np.asarray(accent, float)[:3]
    v, u = np.mgrid[0:size, 0:size] / size  # image rows (v) and columns (u) in [0, 1)
    img = np.broadcast_to(base, (size, size, 3)).copy()
    if pattern == "label":
        band = (v > 0.3) & (v < 0.7)
        img[band] = accent
        dashes = band & (np.abs(v - 0.5) < 0.04) & ((u * stripes * 2) % 2 < 1.2) & (u > 0.1) & (u < 0.9)
        img[dashes] = 0.15 + 0.2 * base
    elif pattern == "hstripes":
        img[(v * stripes) % 1 < 0.5] = accent
    elif pattern == "vstripes":
        img[(u * stripes) % 1 < 0.5] = accent
    elif pattern == "checker":
        img[((u * stripes).astype(int) + (v * stripes).astype(int)) % 2 == 0] = accent
    elif pattern == "grain":
        w = 0.5 + 0.5 * np.sin(2 * np.pi * (v * stripes + 0.05 * np.sin(2 * np.pi * u * 3)))
        img = base * (1 - 0.25 * w[..., None]) + accent * 0.25 * w[..., None]
    else:
        raise ValueError(f"unknown texture pattern {pattern!r}")
    if marker:
        img[(u < 0.22) & (v < 0.22)] = 0.1
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------
# class specs
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PrimitiveSpec:
    class_id: int
    name: str
    parts: tuple  # of (V, 3) float64 convex vertex sets, object frame before re-centring (m)
    mass: float  # kg
    base: tuple  # rgb in [0, 1]
    accent: tuple  # rgb in [0, 1]
    pattern: str
    stripes: int
    symmetric: bool = False
    visual: tuple | None = None  # watertight meshes whose union is the visual mesh (default: hulls of parts)


def _can(r, h, n=16):
    return (prism(ngon(r, n), 0.0, h),)


def _bottle():
    body = frustum(0.032, 0.032, 0.0, 0.125, 16)
    shoulder = frustum(0.032, 0.013, 0.125, 0.158, 16)
    neck = frustum(0.013, 0.013, 0.158, 0.19, 12)
    return (body, shoulder, neck)


def _mug():
    body = prism(ngon(0.040, 16), 0.0, 0.095)
    # handle: half ring in the x-z plane, outside the body at +x
    a = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 5)
    centre = np.array([0.036, 0.0, 0.0475])
    R = 0.030
    centres = centre + R * np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], -1)
    rings = swept_rings(centres, np.full(len(a), 0.0065), plane_normal=[0, 1, 0], n=8)
    return (body, *tube_parts(rings)), (trimesh.convex.convex_hull(body), tube_mesh(rings))


def _drill():
    barrel = box_part([-0.09, -0.03, 0.0], [0.07, 0.03, 0.057])
    chuck = prism(ngon(0.016, 12), 0.0, 0.04)[:, [2, 0, 1]] + np.array([0.07, 0.0, 0.0285])
    handle = box_part([-0.055, -0.13, 0.006], [-0.005, -0.025, 0.051])
    battery = box_part([-0.085, -0.175, 0.0], [0.025, -0.125, 0.057])
    return (barrel, chuck, handle, battery)


def _banana():
    a = np.linspace(-0.9, 0.9, 7)  # radians along the arc
    R = 0.11
    centres = np.stack([R * np.sin(a), R * (1 - np.cos(a)), np.zeros_like(a)], -1)
    t = np.linspace(0, 1, 7)
    radii = 0.006 + 0.013 * np.sin(np.pi * t) ** 0.6
    rings = swept_rings(centres, radii, plane_normal=[0, 0, 1], n=8)
    return tuple(tube_parts(rings)), (tube_mesh(rings),)


def _box(sx, sy, sz):
    return (box_part([0, 0, 0], [sx, sy, sz]),)


def primitive_specs() -> tuple[PrimitiveSpec, ...]:
    """The classes of the ``primitives`` set (YCB-Video names/ids, YCB masses in kg)."""
    S = PrimitiveSpec
    banana_parts, banana_visual = _banana()
    mug_parts, mug_visual = _mug()
    potted = (prism(rounded_rect(0.097, 0.05, 0.01), 0.0, 0.082),)
    # fmt: off
    return (
        #  id  name                   convex parts             kg     base rgb            accent rgb       pattern stripes
        S(1, "002_master_chef_can", _can(0.051, 0.139), 0.414, (0.15, 0.35, 0.75), (0.95, 0.85, 0.3), "label", 6),
        S(2, "003_cracker_box", _box(0.07, 0.16, 0.21), 0.411, (0.85, 0.12, 0.1), (0.98, 0.9, 0.2), "label", 4),
        S(3, "004_sugar_box", _box(0.045, 0.09, 0.175), 0.514, (0.95, 0.93, 0.85), (0.9, 0.75, 0.1), "hstripes", 5),
        S(4, "005_tomato_soup_can", _can(0.0335, 0.101), 0.349, (0.8, 0.1, 0.12), (0.95, 0.95, 0.95), "label", 5),
        S(5, "006_mustard_bottle", _bottle(), 0.603, (0.98, 0.85, 0.1), (0.2, 0.3, 0.7), "label", 3),
        S(6, "007_tuna_fish_can", _can(0.043, 0.033), 0.171, (0.7, 0.7, 0.72), (0.1, 0.25, 0.6), "vstripes", 8),
        S(7, "008_pudding_box", _box(0.11, 0.089, 0.035), 0.187, (0.45, 0.25, 0.1), (0.95, 0.95, 0.9), "checker", 4),
        S(8, "009_gelatin_box", _box(0.085, 0.073, 0.028), 0.097, (0.9, 0.3, 0.55), (1.0, 1.0, 1.0), "hstripes", 3),
        S(9, "010_potted_meat_can", potted, 0.370, (0.2, 0.3, 0.65), (0.95, 0.85, 0.6), "label", 4),
        S(10, "011_banana", banana_parts, 0.066, (0.95, 0.85, 0.2), (0.55, 0.45, 0.1), "grain", 6,
          visual=banana_visual),
        S(14, "025_mug", mug_parts, 0.118, (0.2, 0.6, 0.3), (0.95, 0.95, 0.95), "hstripes", 2, visual=mug_visual),
        S(15, "035_power_drill", _drill(), 0.895, (0.1, 0.45, 0.55), (0.1, 0.1, 0.1), "checker", 2),
        S(16, "036_wood_block", _box(0.085, 0.085, 0.2), 0.729, (0.75, 0.58, 0.35), (0.45, 0.3, 0.15), "grain", 7, True),
        S(21, "061_foam_brick", _box(0.05, 0.075, 0.05), 0.028, (0.85, 0.15, 0.15), (0.7, 0.1, 0.1), "grain", 3, True),
    )
    # fmt: on
