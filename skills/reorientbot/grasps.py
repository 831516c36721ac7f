"""ReorientBot's suction grasp sampling: pile grasps from the wrist depth image, goal-side grasps from a virtual
camera at the pre-place pose (authors' design, ``_reorient.get_grasp_poses`` / ``get_query_ocs``).

Pile grasps (:func:`pile_grasps`, pure numpy, batched over leading image dims where it can be):

1. the depth image (H, W) m (NaN = missing) is back-projected through ``K`` to an organised cloud (H, W, 3),
   camera frame (:func:`organized_points`);
2. organised normals (:func:`organized_normals`): at each pixel the 8 neighbours ``offset`` (2) px away, in
   angular order around the pixel; the sum of the cross products of consecutive neighbour vectors, normalised,
   oriented toward the camera (``n . p < 0`` in the camera frame); NaN where fewer than two consecutive
   neighbours are valid;
3. edge removal (:func:`edge_mask`): a pixel is an edge where the Laplacian of the normal map (OpenCV's 3 x 3
   aperture, ``ksize=3``, in any channel; a 90 deg crease reads 1.0, a 45 deg one 0.4) exceeds
   ``laplacian_threshold`` (0.5, the design's normal-angle test), where the depth jumps by more than ``depth_jump``
   (m) to a neighbour ``offset`` px away (depth discontinuity) or where the normal is undefined; edges are dilated
   by a ``dilate`` x ``dilate`` square (5; the design uses 15 for the cracker box, :data:`DILATE_BY_CLASS`);
4. kept: target-mask pixels that are not edges; shuffled with ``rng``; the first ``n_max`` (100) are returned in
   the world frame (``T_world_cam``) with outward normals (toward the camera).

Tool poses (:func:`tip_poses`): the cup's +z axis along the *inward* normal (``-n``), at the point, with a yaw about
that axis (0 or drawn); the JAX IK can instead leave that yaw free (``free_axis``).

Goal-side grasps (:func:`goal_grasps`): the object alone at its goal pose is ray-cast (:func:`raycast_depth`,
MuJoCo ``mj_multiRay`` against the visual mesh: the same triangles a renderer draws) from a virtual camera at the
pre-place position looking at the goal (fovy 60 deg, 240 x 240), then the same normals / edge removal (dilate 12,
twice: the design's ``12 x 12 x 2``); points and outward normals are returned in the object frame.

Differences from the design: the depth images are ray-cast (exact surfaces, no rasteriser), not rendered with
PyBullet's OpenGL; the design's pitcher median-distance filter is not applied (there is no pitcher in
``../shared/ycb/models``; its stand-ins are compact); the depth-jump test is added to the Laplacian test so that
occlusion boundaries between flat faces of the same orientation (box on box) are edges too.

Units: m, rad; poses are 4 x 4 ``T_world_x``; images H x W.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import mujoco
import numpy as np

from sim import cameras
from sim import render as srender

DILATE_BY_CLASS = {2: 15}  # YCB-Video class id -> edge dilation (px) for pile grasps (cracker box, as the design)


@dataclasses.dataclass(frozen=True)
class GraspParams:
    """Pile / goal grasp sampling settings (px, m)."""

    offset: int = 2  # neighbour distance of the organised normals (px)
    laplacian_threshold: float = 0.5  # |Laplacian of the normal map| above this is an edge
    depth_jump: float = 0.01  # m, depth change to a neighbour `offset` px away above this is an edge
    dilate: int = 5  # edge dilation square (px)
    dilate_iterations: int = 1
    n_max: int = 100  # grasps returned

    def __post_init__(self):
        if self.offset < 1 or self.dilate < 1 or self.dilate_iterations < 0 or self.n_max < 1:
            raise ValueError(f"GraspParams: offset, dilate, n_max must be >= 1 and dilate_iterations >= 0, got {self}")
        if not (self.laplacian_threshold > 0 and self.depth_jump > 0):
            raise ValueError("GraspParams: laplacian_threshold and depth_jump must be > 0")


GOAL_PARAMS = GraspParams(dilate=12, dilate_iterations=2, n_max=32)


@dataclasses.dataclass(frozen=True)
class GraspSet:
    """Grasp candidates: points (K, 3) m and unit outward surface normals (K, 3) in ``frame``; pixels (K, 2) (v, u)."""

    points: np.ndarray
    normals: np.ndarray
    pixels: np.ndarray
    frame: str = "world"

    def __len__(self) -> int:
        return len(self.points)


def organized_points(depth: np.ndarray, K) -> np.ndarray:
    """(H, W, 3) camera-frame points of depth (H, W) m (NaN stays NaN), through intrinsics K (3, 3)."""
    return srender.depth_to_points(depth, K).astype(np.float64)


_RING = ((0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1))  # (dv, du) in angular order


def _shift(a: np.ndarray, dv: int, du: int) -> np.ndarray:
    """a[..., v + dv, u + du, :] with NaN outside the image; a is (..., H, W, C)."""
    out = np.full_like(a, np.nan)
    H, W = a.shape[-3], a.shape[-2]
    sv = slice(max(dv, 0), H + min(dv, 0))
    dvs = slice(max(-dv, 0), H + min(-dv, 0))
    su = slice(max(du, 0), W + min(du, 0))
    dus = slice(max(-du, 0), W + min(-du, 0))
    out[..., dvs, dus, :] = a[..., sv, su, :]
    return out


def organized_normals(points: np.ndarray, offset: int = 2) -> np.ndarray:
    """Unit normals (..., H, W, 3) of an organised cloud (..., H, W, 3) (camera frame), oriented toward the camera
    (``n . p < 0``); NaN where the pixel or all consecutive neighbour pairs are missing."""
    p = np.asarray(points, np.float64)
    if p.ndim < 3 or p.shape[-1] != 3:
        raise ValueError(f"points must be (..., H, W, 3), got {p.shape}")
    d = [_shift(p, dv * offset, du * offset) - p for dv, du in _RING]
    n = np.zeros_like(p)
    for k in range(8):
        c = np.cross(d[k], d[(k + 1) % 8])
        n += np.where(np.isfinite(c), c, 0.0)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = (norm > 1e-12) & np.isfinite(p).all(-1, keepdims=True)
    n = np.where(ok, n / np.where(ok, norm, 1.0), np.nan)
    flip = np.sum(n * p, -1, keepdims=True) > 0
    return np.where(flip, -n, n)


def edge_mask(depth: np.ndarray, normals: np.ndarray, params: GraspParams = GraspParams(),
              dilate: int | None = None) -> np.ndarray:
    """(H, W) bool: edge pixels (see the module doc) of depth (H, W) and normals (H, W, 3), dilated."""
    depth = np.asarray(depth, np.float64)
    nm = np.asarray(normals, np.float64)
    if depth.ndim != 2 or nm.shape != depth.shape + (3,):
        raise ValueError(f"need depth (H, W) and normals (H, W, 3), got {depth.shape} and {nm.shape}")
    bad = ~np.isfinite(nm).all(-1)
    n0 = np.where(bad[..., None], 0.0, nm).astype(np.float32)
    lap = np.stack([cv2.Laplacian(n0[..., c], cv2.CV_32F, ksize=3) for c in range(3)], -1)
    edge = bad | (np.abs(lap).max(-1) > params.laplacian_threshold)
    o = params.offset
    dz = depth[..., None]
    for dv, du in _RING:
        jump = np.abs(_shift(dz, dv * o, du * o) - dz)[..., 0]
        edge |= np.where(np.isfinite(jump), jump > params.depth_jump, False)
    k = int(params.dilate if dilate is None else dilate)
    if params.dilate_iterations and k > 1:
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((k, k), np.uint8), iterations=params.dilate_iterations) > 0
    return edge


def surface_samples(depth, mask, K, rng: np.random.Generator, params: GraspParams = GraspParams(),
                    dilate: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame (points (K, 3), normals (K, 3) toward the camera, pixels (K, 2) (v, u)) of up to ``n_max``
    shuffled non-edge pixels of ``mask`` (H, W) bool in depth (H, W)."""
    depth = np.asarray(depth, np.float64)
    mask = np.asarray(mask, bool)
    if mask.shape != depth.shape:
        raise ValueError(f"mask {mask.shape} and depth {depth.shape} must have the same shape (H, W)")
    pts = organized_points(depth, K)
    nrm = organized_normals(pts, params.offset)
    keep = mask & ~edge_mask(depth, nrm, params, dilate) & np.isfinite(depth)
    vu = np.argwhere(keep)
    vu = vu[rng.permutation(len(vu))[: params.n_max]]
    return pts[vu[:, 0], vu[:, 1]], nrm[vu[:, 0], vu[:, 1]], vu


def pile_grasps(depth, mask, K, T_world_cam, rng: np.random.Generator, params: GraspParams = GraspParams(),
                class_id: int | None = None) -> GraspSet:
    """Pile grasps of the target whose pixels are ``mask`` (H, W) bool in the wrist depth image ``depth`` (H, W) m
    taken with ``K`` (3, 3) from ``T_world_cam`` (4, 4): world points and outward (toward the camera) normals,
    shuffled by ``rng``, at most ``params.n_max``. ``class_id`` (YCB-Video id) selects the dilation of
    :data:`DILATE_BY_CLASS`. Empty when no target pixel survives the edge removal."""
    T = cameras.check_pose(T_world_cam)
    p, n, vu = surface_samples(depth, mask, K, rng, params, DILATE_BY_CLASS.get(int(class_id or 0)))
    return GraspSet(p @ T[:3, :3].T + T[:3, 3], n @ T[:3, :3].T, vu, "world")


def tip_poses(points, normals, yaw=None) -> np.ndarray:
    """Tool-tip poses (K, 4, 4) at points (K, 3) with tip +z along the inward normal ``-normals`` (K, 3) and
    ``yaw`` (K,) rad about it (default 0: tip x perpendicular to world x, or to world y near world x)."""
    from skills import grasping

    T = grasping.tip_targets(points, normals)
    if yaw is None:
        return T
    yaw = np.broadcast_to(np.asarray(yaw, np.float64), (len(T),))
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.zeros((len(T), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    T[:, :3, :3] = T[:, :3, :3] @ Rz
    return T


def pose_matrix(pose7) -> np.ndarray:
    """(..., 4, 4) float64 of poses (..., 7) = position m + quaternion (w, x, y, z) (normalised here)."""
    p = np.asarray(pose7, np.float64)
    if p.shape[-1] != 7:
        raise ValueError(f"poses must be (..., 7) = position + quaternion wxyz, got {p.shape}")
    q = p[..., 3:] / np.linalg.norm(p[..., 3:], axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    T = np.zeros(p.shape[:-1] + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    T[..., 2, 0], T[..., 2, 1], T[..., 2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    T[..., :3, 3] = p[..., :3]
    T[..., 3, 3] = 1.0
    return T


def pose7_of(T) -> np.ndarray:
    """(..., 7) position + quaternion wxyz (w >= 0) of poses (..., 4, 4)."""
    T = np.asarray(T, np.float64)
    flat = T.reshape(-1, 4, 4)
    q = np.empty((len(flat), 4))
    for i, Ti in enumerate(flat):
        mujoco.mju_mat2Quat(q[i], np.ascontiguousarray(Ti[:3, :3]).reshape(-1))
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return np.concatenate([flat[:, :3, 3], q], 1).reshape(T.shape[:-2] + (7,))


# ------------------------------------------------------------------------------------------------- ray casting


def camera_rays(K, width: int, height: int) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions (z = 1) through the pixel centres."""
    K = cameras.check_K(K)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def raycast_depth(model: mujoco.MjModel, data: mujoco.MjData, K, T_world_cam, width: int, height: int,
                  groups=(0, 1, 2), zfar: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) m (camera z, NaN where nothing is hit within ``zfar``) and geom id (H, W) int32 (-1: none) of
    the scene in ``data`` (after ``mj_kinematics``) seen from ``T_world_cam`` with ``K``, by ``mj_multiRay``
    against the geoms of ``groups`` (visual groups by default; meshes are intersected as triangles)."""
    T = cameras.check_pose(T_world_cam)
    d_cam = camera_rays(K, width, height).reshape(-1, 3)
    scale = np.linalg.norm(d_cam, axis=1)
    vec = (d_cam / scale[:, None]) @ T[:3, :3].T
    gg = np.zeros(6, np.uint8)
    gg[list(groups)] = 1
    n = len(vec)
    geomid = np.full(n, -1, np.int32)
    dist = np.full(n, -1.0)
    mujoco.mj_multiRay(model, data, np.ascontiguousarray(T[:3, 3], np.float64), np.ascontiguousarray(vec.reshape(-1)),
                       gg, 1, -1, geomid, dist, None, n, float(zfar))
    hit = (geomid >= 0) & (dist >= 0)
    depth = np.where(hit, dist / scale, np.nan).reshape(height, width)
    return depth, np.where(hit, geomid, -1).reshape(height, width).astype(np.int32)


@functools.lru_cache(maxsize=32)
def _single_object_model(obj) -> tuple[mujoco.MjModel, int]:
    from sim import scene as sim_scene

    model, info = sim_scene.build_scene([obj], visual=True)
    return model, int(info.qpos_adr[0])


def render_object_alone(obj, pose7, K, T_world_cam, width: int, height: int) -> np.ndarray:
    """Depth (H, W) m of object class ``obj`` alone (no floor) at ``pose7`` (pos m + quat wxyz), ray-cast."""
    model, adr = _single_object_model(obj)
    data = mujoco.MjData(model)
    data.qpos[adr : adr + 7] = np.asarray(pose7, np.float64)
    mujoco.mj_kinematics(model, data)
    depth, gid = raycast_depth(model, data, K, T_world_cam, width, height, groups=(1,))
    return np.where(gid >= 0, depth, np.nan)


def goal_camera(goal_pose, preplace_pose) -> np.ndarray:
    """T_world_cam (4, 4) of the virtual camera at the pre-place position looking at the goal (image up = world z)."""
    return cameras.look_at(np.asarray(preplace_pose)[:3], np.asarray(goal_pose)[:3], up=(0.0, 0.0, 1.0))


def goal_grasps(obj, goal_pose, preplace_pose, rng: np.random.Generator, params: GraspParams = GOAL_PARAMS,
                fovy_deg: float = 60.0, size: int = 240) -> GraspSet:
    """Goal-side grasps of ``obj`` at ``goal_pose`` (7,) seen from ``preplace_pose`` (7,): object-frame points and
    outward normals (module doc); at most ``params.n_max``, shuffled by ``rng``."""
    K = cameras.intrinsics_from_fovy(fovy_deg, size, size)
    T_wc = goal_camera(goal_pose, preplace_pose)
    depth = render_object_alone(obj, goal_pose, K, T_wc, size, size)
    p, n, vu = surface_samples(depth, np.isfinite(depth), K, rng, params)
    T_oc = np.linalg.inv(pose_matrix(goal_pose)) @ T_wc
    return GraspSet(p @ T_oc[:3, :3].T + T_oc[:3, 3], n @ T_oc[:3, :3].T, vu, "object")
