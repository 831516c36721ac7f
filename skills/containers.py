"""Open box containers on the floor and the release poses for placing a held object in one.

* ``Container``: inner footprint, wall height, centre; ``contains(p)``.
* ``add_container``: adds one as static geoms (floor plate + 4 walls) to an ``MjSpec``.
* ``release_poses``: tool-down release poses over a container (a 3x3 grid over its floor, the spots farthest
  from the objects already inside first, at several heights) with a pre-place pose above each.

Units: m; poses 4x4 ``T_world_tip``.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np

@dataclasses.dataclass(frozen=True)
class Container:
    """Open box on the floor: inner half extents (hx, hy) m, wall height m, centre (x, y) m (world)."""

    name: str
    center: tuple[float, float]
    half_size: tuple[float, float] = (0.12, 0.12)
    height: float = 0.08
    thickness: float = 0.01
    rgba: tuple[float, float, float, float] = (0.35, 0.5, 0.7, 1.0)

    def contains(self, p) -> bool:
        """Whether world point p (3,) lies inside the box (inner footprint, below the wall top)."""
        p = np.asarray(p)
        d = np.abs(p[:2] - np.asarray(self.center))
        return bool(np.all(d <= np.asarray(self.half_size)) and -0.01 <= p[2] <= self.height + 0.05)


def add_container(spec: mujoco.MjSpec, c: Container) -> None:
    """Add an open box (floor plate + 4 walls, static) to the spec's world body."""
    b = spec.worldbody.add_body(name=c.name, pos=[c.center[0], c.center[1], 0.0])
    hx, hy, t, h = c.half_size[0], c.half_size[1], c.thickness, c.height
    parts = {
        "floor": ([0, 0, t / 2], [hx + t, hy + t, t / 2]),
        "xp": ([hx + t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
        "xn": ([-hx - t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
        "yp": ([0, hy + t / 2, h / 2], [hx, t / 2, h / 2]),
        "yn": ([0, -hy - t / 2, h / 2], [hx, t / 2, h / 2]),
    }
    for k, (pos, size) in parts.items():
        b.add_geom(name=f"{c.name}_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, rgba=list(c.rgba))


# tool pointing straight down: tip x = world x, tip z = -world z
R_TOOL_DOWN = np.diag([1.0, -1.0, -1.0])


def release_poses(cont: Container, points_cup, occupied_xy, drop: float,
                  heights: Sequence[float] = (0.0, 0.06, 0.12, 0.2), above: float = 0.12) -> tuple[np.ndarray, np.ndarray]:
    """(T_place (K, 4, 4), T_pre (K, 4, 4)): tool-down tip poses releasing a held object over ``cont``.

    points_cup: (N, 3) the held object's surface points in the cup (tip) frame; occupied_xy: (M, 2) xy of
    objects already in the container (the farthest spots come first); drop: m between the object's bottom and
    the container floor at the lowest release. Spots: a 3x3 grid over the floor inset by the object's footprint
    radius about the cup axis (+1 cm), tried at each of ``heights`` (m above the lowest release; the higher
    ones drop the object onto what is already there), ordered height-major. Each pre-place pose is ``above``
    m over its release pose (plan there through open space, then descend straight down).
    """
    pts_cup = np.asarray(points_cup, dtype=float)
    if pts_cup.ndim != 2 or pts_cup.shape[1] != 3:
        raise ValueError(f"points_cup must be (N, 3), got {pts_cup.shape}")
    # tool pointing down: object bottom z = tip z - max(p_cup z); footprint radius about the cup axis
    tip_z0 = cont.thickness + drop + float(pts_cup[:, 2].max())
    radius = float(np.max(np.linalg.norm(pts_cup[:, :2], axis=1)))
    hx, hy = (max(0.0, h - radius - 0.01) for h in cont.half_size)
    spots = np.unique(np.round(np.array([(cont.center[0] + dx, cont.center[1] + dy)
                                         for dx in (-hx, 0.0, hx) for dy in (-hy, 0.0, hy)]), 4), axis=0)
    occupied = np.asarray(occupied_xy, dtype=float).reshape(-1, 2)
    if len(occupied):
        free = np.min(np.linalg.norm(spots[:, None] - occupied[None], axis=-1), axis=1)
        spots = spots[np.argsort(-free)]
    T_place, T_pre = [], []
    for dz in heights:
        for x, y in spots:
            Tt = np.eye(4)
            Tt[:3, :3] = R_TOOL_DOWN
            Tt[:3, 3] = (x, y, tip_z0 + dz)
            T_place.append(Tt)
            Tu = Tt.copy()
            Tu[2, 3] += above
            T_pre.append(Tu)
    return np.stack(T_place), np.stack(T_pre)
