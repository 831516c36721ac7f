"""Pinhole cameras and camera trajectories (host-side numpy).

Conventions
-----------
* ``K`` (3, 3): pinhole intrinsics in pixels, OpenCV convention: pixel ``(u, v)`` = (column, row), the
  centre of pixel (0, 0) is at ``(0, 0)``, so the image centre of a W x H image is ``((W-1)/2, (H-1)/2)``.
  This matches what MuJoCo's OpenGL rasteriser does for a symmetric frustum (tested by back-projection
  in ``tests/sim/test_render.py``).
* ``T_world_cam`` (4, 4): maps camera-frame points to the world frame; the camera frame is OpenCV's
  (x right, y down, z forward). MuJoCo/OpenGL cameras look along -z with y up:
  ``R_cv = R_gl @ diag(1, -1, -1)``.
* Angles in radians unless the name ends in ``_deg``; lengths in metres.

Trajectories follow the MoreFusion data generation: the camera sits at a fixed distance from a look-at
target, at an elevation in [45, 90] deg and a random azimuth; a few (azimuth, elevation, target) key
views are drawn and smoothly (monotone cubic) interpolated over the frames.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import PchipInterpolator

# OpenCV camera axes expressed in the OpenGL/MuJoCo camera frame (and back: it is its own inverse).
R_GL_CV = np.diag([1.0, -1.0, -1.0])


def _as_vec3(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} has non-finite values: {x}")
    return x


def check_K(K, width: int | None = None, height: int | None = None) -> np.ndarray:
    """Validate a pinhole intrinsic matrix (3, 3) and return it as float64."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsic matrix K must have shape (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("intrinsic matrix K has non-finite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"intrinsic matrix K needs positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[0, 1] != 0:
        raise ValueError(f"intrinsic matrix K must be [[fx,0,cx],[0,fy,cy],[0,0,1]], got\n{K}")
    return K


def check_pose(T, name: str = "T_world_cam", atol: float = 1e-5) -> np.ndarray:
    """Validate a rigid transform (4, 4): finite, orthonormal rotation with det +1, last row 0 0 0 1."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} has NaN/inf entries")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=atol) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation is not a proper rotation matrix:\n{R}")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=atol):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3]}")
    return T


def intrinsics_from_fovy(fovy_deg: float = 45.0, width: int = 640, height: int = 480) -> np.ndarray:
    """K (3, 3) of a pinhole camera with vertical field of view ``fovy_deg`` and square pixels.

    fx = fy = (H / 2) / tan(fovy / 2), cx = (W - 1) / 2, cy = (H - 1) / 2 (pixel centres at integers).
    """
    if not (0.0 < fovy_deg < 180.0):
        raise ValueError(f"fovy_deg must be in (0, 180), got {fovy_deg}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got {width} x {height}")
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam (4, 4), OpenCV axes, for a camera at ``eye`` (3,) looking at ``target`` (3,).

    ``up`` (3,) is the world direction that should point up in the image (-y of the camera); it must not
    be parallel to the viewing direction.
    """
    eye, target, up = _as_vec3(eye, "eye"), _as_vec3(target, "target"), _as_vec3(up, "up")
    z = target - eye  # viewing direction
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z = z / n
    x = np.cross(z, up)
    nx = np.linalg.norm(x)
    if nx < 1e-6 * max(np.linalg.norm(up), 1e-12):
        raise ValueError(f"look_at: up {up} is parallel to the viewing direction {z}")
    x = x / nx
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def spherical_look_at(target, distance: float, elevation: float, azimuth: float) -> np.ndarray:
    """T_world_cam (4, 4) of a camera ``distance`` m from ``target`` (3,), at ``elevation`` (rad, 0 =
    horizontal, pi/2 = straight above) and ``azimuth`` (rad, about world +z from +x).

    Well defined at elevation = pi/2: image-up is the horizontal direction from the eye towards the target
    (so the image rotates smoothly with the azimuth).
    """
    target = _as_vec3(target, "target")
    if not distance > 0:
        raise ValueError(f"distance must be > 0, got {distance}")
    if not (-np.pi / 2 <= elevation <= np.pi / 2):
        raise ValueError(f"elevation must be in [-pi/2, pi/2] rad, got {elevation}")
    ce, se = np.cos(elevation), np.sin(elevation)
    ca, sa = np.cos(azimuth), np.sin(azimuth)
    eye = target + distance * np.array([ce * ca, ce * sa, se])
    # image-up hint: world +z when horizontal, the horizontal direction towards the target when looking
    # straight down; this blend gives the same image as world +z wherever that is defined.
    up = se * np.array([-ca, -sa, 0.0]) + ce * np.array([0.0, 0.0, 1.0])
    return look_at(eye, target, up=up)


def top_down_camera(center, height: float = 1.0, yaw: float = 0.0) -> np.ndarray:
    """Fixed top-down T_world_cam (4, 4): ``height`` m above ``center`` (3,) looking straight down.

    With yaw = 0, image up is world +x and image right is world -y; ``yaw`` (rad) rotates that about world +z.
    Equal to ``spherical_look_at(center, height, pi/2, azimuth=pi + yaw)``.
    """
    return spherical_look_at(center, height, np.pi / 2, np.pi + yaw)


def random_trajectory(
    rng: np.random.Generator,
    bbox_min,
    bbox_max,
    n_frames: int = 15,
    distance: float = 1.0,
    elevation_range_deg: tuple[float, float] = (45.0, 90.0),
    n_keyframes: int = 3,
    max_azimuth_step_deg: float = 60.0,
) -> np.ndarray:
    """Smooth camera trajectory looking into a scene: T_world_cams (n_frames, 4, 4), OpenCV axes.

    ``n_keyframes`` key views are drawn: look-at target uniform in the box [bbox_min, bbox_max] (each (3,),
    metres), elevation uniform in ``elevation_range_deg``, azimuth = uniform start + a random walk of steps in
    [-max_azimuth_step_deg, max_azimuth_step_deg]. Targets, elevation and azimuth are interpolated with a
    monotone cubic (PCHIP, no overshoot: elevations stay inside the range) over the frames; every camera is
    ``distance`` m from its target.
    """
    bmin, bmax = _as_vec3(bbox_min, "bbox_min"), _as_vec3(bbox_max, "bbox_max")
    if np.any(bmax < bmin):
        raise ValueError(f"bbox_max {bmax} < bbox_min {bmin}")
    if int(n_frames) < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if int(n_keyframes) < 2:
        raise ValueError(f"n_keyframes must be >= 2, got {n_keyframes}")
    lo, hi = elevation_range_deg
    if not (0.0 <= lo <= hi <= 90.0):
        raise ValueError(f"elevation_range_deg must satisfy 0 <= lo <= hi <= 90, got {elevation_range_deg}")
    targets = rng.uniform(bmin, bmax, size=(n_keyframes, 3))
    elev = np.deg2rad(rng.uniform(lo, hi, size=n_keyframes))
    az0 = rng.uniform(0.0, 2 * np.pi)
    steps = np.deg2rad(rng.uniform(-max_azimuth_step_deg, max_azimuth_step_deg, size=n_keyframes - 1))
    azim = az0 + np.concatenate([[0.0], np.cumsum(steps)])
    s_key = np.linspace(0.0, 1.0, n_keyframes)
    s = np.linspace(0.0, 1.0, int(n_frames)) if n_frames > 1 else np.zeros(1)
    t_s = PchipInterpolator(s_key, targets, axis=0)(s)
    e_s = np.clip(PchipInterpolator(s_key, elev)(s), np.deg2rad(lo), np.deg2rad(hi))
    a_s = PchipInterpolator(s_key, azim)(s)
    return np.stack([spherical_look_at(t, distance, e, a) for t, e, a in zip(t_s, e_s, a_s)])


def gl_camera_from_pose(T_world_cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pos, forward, up), each (3,), of the OpenGL camera equal to OpenCV pose ``T_world_cam`` (4, 4)."""
    T = check_pose(T_world_cam)
    R = T[:3, :3]
    return T[:3, 3].copy(), R[:, 2].copy(), -R[:, 1].copy()


def frustum_corners(K, width: int, height: int, depth: float) -> np.ndarray:
    """Camera-frame corners (4, 3) of the image rectangle at ``depth`` m: TL, TR, BR, BL (pixel edges)."""
    K = check_K(K)
    uv = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, np.full(4, depth)], axis=1)
