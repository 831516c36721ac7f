"""Suction grasp candidates: surface sampling, scoring and ranking as pure, batched numpy functions.

A suction grasp is a surface point p (3,) m with its outward unit normal n (3,); the cup approaches along
-n and seals on the surface at p. The pipeline (``rank_grasps``):

1. ``sample_surface``: points and outward face normals on the object's mesh, object frame (area-uniform,
   seeded).
2. ``transform``: to the world frame with the object pose T_world_obj (4, 4).
3. ``grasp_scores``: one score per candidate (higher is better), a weighted sum of

   * ``w_up`` * n_z: upward normals (the cup comes from above),
   * - ``w_center`` * |p_xy - com_xy| (m): close to the centre of mass in top view (small moment on the seal),
   * ``w_height`` * (p_z - max p_z) (m): high on the object (the first surface the cup reaches),
   * - ``w_tilt_away`` * max(0, n_xy . u): u = unit xy direction from the robot base to p; normals tilting
     away from the robot need awkward wrist poses.

   Only normals with n_z >= ``min_normal_z`` are candidates.
4. ``select_diverse``: greedy, best first, skipping candidates within ``diverse_dist`` m *and*
   ``diverse_angle`` rad of one already chosen, so that a failed grasp is not retried in a near-copy.

``tip_targets`` turns candidates into tool-tip poses with the cup axis (tip z) along -n.

Shapes: points / normals (K, 3) float64; scores (K,); poses (K, 4, 4). Units: m, rad.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Weights and filters of the suction grasp score (module doc). Units: m, rad; weights per unit of their term."""

    min_normal_z: float = 0.5  # cos of the largest tilt of a grasp normal from vertical
    w_up: float = 1.0  # weight of the normal's z component
    w_center: float = 4.0  # 1/m, penalty on the xy distance from the centre of mass
    w_height: float = 2.0  # 1/m, reward for height (relative to the highest candidate)
    w_tilt_away: float = 0.5  # penalty on normals tilting away from the robot base
    n_samples: int = 1000  # surface samples per object before filtering
    diverse_dist: float = 0.02  # m, two chosen candidates are at least this far apart ...
    diverse_angle: float = 0.2617993877991494  # rad (15 deg), ... or their normals differ by at least this

    def __post_init__(self):
        if not -1.0 <= self.min_normal_z <= 1.0:
            raise ValueError(f"grasp.min_normal_z must be a cosine in [-1, 1], got {self.min_normal_z}")
        if self.n_samples < 1:
            raise ValueError(f"grasp.n_samples must be >= 1, got {self.n_samples}")
        if self.diverse_dist < 0 or not 0 <= self.diverse_angle <= np.pi:
            raise ValueError(f"grasp.diverse_dist must be >= 0 m and grasp.diverse_angle in [0, pi] rad, got "
                             f"{self.diverse_dist}, {self.diverse_angle}")


@dataclasses.dataclass(frozen=True)
class Grasps:
    """Ranked grasp candidates, best first: points (K, 3) m, outward unit normals (K, 3), scores (K,)."""

    points: np.ndarray
    normals: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def _check_pn(points, normals) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, dtype=float)
    n = np.asarray(normals, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise ValueError(f"points and normals must both be (K, 3), got {p.shape} and {n.shape}")
    return p, n


def sample_surface(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 3), outward unit face normals (n, 3)) sampled area-uniformly on ``mesh`` (its frame)."""
    pts, fid = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals[fid])


def transform(T: np.ndarray, points, normals=None):
    """Points (K, 3) (and normals (K, 3)) mapped by the rigid pose T (4, 4): p' = R p + t, n' = R n."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"T must be (4, 4), got {T.shape}")
    p = np.asarray(points) @ T[:3, :3].T + T[:3, 3]
    return p if normals is None else (p, np.asarray(normals) @ T[:3, :3].T)


def grasp_scores(points, normals, com, base_xy, cfg: GraspConfig = GraspConfig()) -> np.ndarray:
    """Scores (K,) of candidates (points, normals (K, 3), world frame) of one object with centre of mass
    ``com`` (3,) m, for a robot whose base is at ``base_xy`` (2,) m (module doc for the terms)."""
    p, n = _check_pn(points, normals)
    if len(p) == 0:
        return np.zeros(0)
    away = p[:, :2] - np.asarray(base_xy, dtype=float)[:2]
    away /= np.linalg.norm(away, axis=1, keepdims=True) + 1e-9
    tilt_away = np.sum(n[:, :2] * away, axis=1)
    return (cfg.w_up * n[:, 2] - cfg.w_center * np.linalg.norm(p[:, :2] - np.asarray(com)[:2], axis=1)
            + cfg.w_height * (p[:, 2] - p[:, 2].max()) - cfg.w_tilt_away * np.maximum(tilt_away, 0.0))


def select_diverse(points, normals, scores, n_max: int, cfg: GraspConfig = GraspConfig()) -> np.ndarray:
    """Indices (<= n_max,) in descending score: greedy, skipping a candidate that is within ``cfg.diverse_dist``
    m and ``cfg.diverse_angle`` rad of an already chosen one."""
    p, n = _check_pn(points, normals)
    cos_max = np.cos(cfg.diverse_angle)
    chosen: list[int] = []
    for i in np.argsort(-np.asarray(scores)):
        if all(np.linalg.norm(p[i] - p[j]) > cfg.diverse_dist or np.dot(n[i], n[j]) < cos_max for j in chosen):
            chosen.append(int(i))
        if len(chosen) == n_max:
            break
    return np.array(chosen, dtype=int)


def rank_grasps(points, normals, com, base_xy, n_max: int, cfg: GraspConfig = GraspConfig()) -> Grasps:
    """Up to ``n_max`` diverse candidates (world-frame points, normals (K, 3)), best first; the upward-facing
    ones (n_z >= ``cfg.min_normal_z``) only. Empty (0, 3) arrays when none faces up enough."""
    p, n = _check_pn(points, normals)
    keep = n[:, 2] >= cfg.min_normal_z
    if not np.any(keep):
        return Grasps(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    p, n = p[keep], n[keep]
    s = grasp_scores(p, n, com, base_xy, cfg)
    order = select_diverse(p, n, s, n_max, cfg)
    return Grasps(p[order], n[order], s[order])


def tip_targets(points, normals) -> np.ndarray:
    """Tool-tip poses (K, 4, 4) at points (K, 3) with the tip z axis along -normal (into the surface); tip x is
    perpendicular to world x (world y when the axis is within acos(0.9) of world x)."""
    p, n = _check_pn(points, normals)
    z = -n / np.linalg.norm(n, axis=1, keepdims=True)
    a = np.where((np.abs(z[:, 0]) < 0.9)[:, None], np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    x = np.cross(a, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    T = np.broadcast_to(np.eye(4), (len(p), 4, 4)).copy()
    T[:, :3, :3] = np.stack([x, np.cross(z, x), z], 2)
    T[:, :3, 3] = p
    return T
