"""Rotations, rigid transforms and pinhole-camera geometry in pure ``jax.numpy``.

Every function is jit/vmap-safe, keeps the floating dtype of its inputs (float32 or float64; integer
inputs are promoted to JAX's default float) and accepts arbitrary leading batch dimensions ``...`` that
broadcast like NumPy. Shapes are checked statically (this works under ``jit``) and a wrong shape raises
``ValueError`` naming the argument.

Conventions
-----------
* Units: metres, radians.
* Quaternions are ``(w, x, y, z)`` (Hamilton product, like MuJoCo). Quaternions returned by this module
  are unit length with ``w >= 0``.
* Rotation matrices act on column vectors: ``p_a = R_a_b @ p_b``.
* Euler angles are roll-pitch-yaw ``rpy = (roll, pitch, yaw)`` with ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``
  (extrinsic x, then y, then z). ``mat_to_euler`` returns roll, yaw in (-pi, pi] and pitch in
  [-pi/2, pi/2]; at gimbal lock (|pitch| = pi/2, i.e. cos(pitch) below ~10 machine epsilons) roll is set
  to 0 and the whole rotation about the vertical axis is put into yaw.
* Axis-angle is a rotation vector ``axis * angle`` of shape ``(..., 3)`` with angle in [0, pi].
* Poses are homogeneous 4x4 matrices; ``T_a_b`` maps points in frame ``b`` to frame ``a``:
  ``p_a = se3_apply(T_a_b, p_b)``; ``T_a_c = se3_compose(T_a_b, T_b_c)``.
* Camera frame: OpenCV (x right, y down, z forward). Intrinsics ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
  Pixel coordinates ``uv = (u, v)`` with ``u`` the column and ``v`` the row; pixel ``(row i, col j)`` is
  centred at ``(u, v) = (j, i)``. Depth is the z coordinate in the camera frame (not the ray length), in
  metres, NaN for missing.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

__all__ = [
    "normalize",
    "skew",
    "quat_normalize",
    "quat_to_mat",
    "mat_to_quat",
    "quat_mul",
    "quat_conj",
    "quat_inv",
    "quat_apply",
    "quat_canonical",
    "quat_slerp",
    "euler_to_mat",
    "mat_to_euler",
    "axis_angle_to_mat",
    "mat_to_axis_angle",
    "axis_angle_to_quat",
    "quat_to_axis_angle",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_angle",
    "rotation_distance",
    "se3_identity",
    "se3_from_rot_trans",
    "se3_from_quat_pos",
    "se3_to_quat_pos",
    "se3_compose",
    "se3_inverse",
    "se3_apply",
    "align_vectors",
    "look_at",
    "project",
    "backproject",
    "depth_to_points",
    "organized_normals",
    "random_quat",
]


# ----------------------------------------------------------------------------------------------------
# helpers


def _f(x, name: str = "x") -> jax.Array:
    """``x`` as a floating jnp array (ints/bools promoted to the default float dtype)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        x = x.astype(jnp.result_type(float))
    if jnp.issubdtype(x.dtype, jnp.complexfloating):
        raise ValueError(f"{name} must be real, got dtype {x.dtype}")
    return x


def _check_last(x: jax.Array, dims: Sequence[int], name: str) -> None:
    dims = tuple(dims)
    if x.ndim < len(dims) or tuple(x.shape[x.ndim - len(dims):]) != dims:
        want = "(..., " + ", ".join(str(d) for d in dims) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def _broadcast_batch(name_shapes: Sequence[tuple[str, tuple[int, ...]]]) -> tuple[int, ...]:
    """Broadcast batch shapes, raising ValueError naming the arguments on mismatch."""
    try:
        return tuple(jnp.broadcast_shapes(*[s for _, s in name_shapes]))
    except ValueError:
        desc = ", ".join(f"{n} batch shape {s}" for n, s in name_shapes)
        raise ValueError(f"batch dimensions do not broadcast: {desc}") from None


def _eps(dtype) -> float:
    return float(jnp.finfo(dtype).eps)


def _safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm with a finite (zero) gradient at 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1)), 0)


def normalize(v: jax.Array, axis: int = -1) -> jax.Array:
    """``v / |v|`` along ``axis``. Zero vectors give NaN (they have no direction)."""
    v = _f(v, "v")
    return v / jnp.linalg.norm(v, axis=axis, keepdims=True)


def skew(v: jax.Array) -> jax.Array:
    """Cross-product matrix: ``skew(v)[..., 3, 3] @ p == cross(v, p)`` for ``v[..., 3]``."""
    v = _f(v, "v")
    _check_last(v, (3,), "v")
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def _matvec(R: jax.Array, p: jax.Array) -> jax.Array:
    """``R[..., n, m] @ p[..., m]`` with NumPy broadcasting of the batch dims."""
    return jnp.sum(R * p[..., None, :], axis=-1)


# ----------------------------------------------------------------------------------------------------
# quaternions


def quat_normalize(q: jax.Array) -> jax.Array:
    """Unit quaternion ``q / |q|`` for ``q[..., 4]`` (zero quaternion gives NaN)."""
    q = _f(q, "q")
    _check_last(q, (4,), "q")
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q: jax.Array) -> jax.Array:
    """Unit quaternion with ``w >= 0`` representing the same rotation as ``q[..., 4]``."""
    q = quat_normalize(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix ``R[..., 3, 3]`` of quaternion ``q[..., 4]`` (w, x, y, z).

    ``q`` need not be unit: it is normalised (a zero quaternion gives NaN).
    """
    q = _f(q, "q")
    _check_last(q, (4,), "q")
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = 2.0 / jnp.sum(q * q, axis=-1)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    row0 = jnp.stack([1 - (yy + zz), xy - wz, xz + wy], -1)
    row1 = jnp.stack([xy + wz, 1 - (xx + zz), yz - wx], -1)
    row2 = jnp.stack([xz - wy, yz + wx, 1 - (xx + yy)], -1)
    return jnp.stack([row0, row1, row2], -2)


@jax.custom_jvp
def _top_eigvec(K: jax.Array) -> jax.Array:
    """Eigenvector of the largest eigenvalue of symmetric ``K[..., n, n]``."""
    _, V = jnp.linalg.eigh(K)
    return V[..., :, -1]


@_top_eigvec.defjvp
def _top_eigvec_jvp(primals, tangents):
    # First-order perturbation of a simple eigenvalue's eigenvector: only the gaps between the top
    # eigenvalue and the others enter, so degenerate lower eigenvalues (the K matrix of an exact rotation
    # has eigenvalues 1, -1/3, -1/3, -1/3) do not produce NaN gradients as the generic eigh JVP would.
    (K,), (dK,) = primals, tangents
    w, V = jnp.linalg.eigh(K)
    n = K.shape[-1]
    v = V[..., :, -1]
    dK = 0.5 * (dK + jnp.swapaxes(dK, -1, -2))
    c = jnp.einsum("...ji,...jk,...k->...i", V, dK, v)  # V^T dK v
    gap = w[..., -1:] - w
    top = jnp.arange(n) == n - 1
    coef = jnp.where(top, 0, c / jnp.where(top, 1, gap))
    return v, jnp.einsum("...ij,...j->...i", V, coef)


def mat_to_quat(R: jax.Array) -> jax.Array:
    """Unit quaternion ``q[..., 4]`` (w, x, y, z), ``w >= 0``, of rotation matrix ``R[..., 3, 3]``.

    Bar-Itzhack's method: ``q`` is the eigenvector of the largest eigenvalue of the symmetric 4x4 matrix
    ``K(R)``. It is accurate for every rotation (no branch on the trace) and, for a slightly
    non-orthogonal ``R``, returns the quaternion of the nearest rotation. Differentiable (custom JVP).
    When ``w == 0`` exactly (180 degree rotations) the overall sign is that of the eigen solver.
    """
    R = _f(R, "R")
    _check_last(R, (3, 3), "R")
    r = lambda i, j: R[..., i, j]  # noqa: E731
    k00 = r(0, 0) + r(1, 1) + r(2, 2)
    k11 = r(0, 0) - r(1, 1) - r(2, 2)
    k22 = r(1, 1) - r(0, 0) - r(2, 2)
    k33 = r(2, 2) - r(0, 0) - r(1, 1)
    k01 = r(2, 1) - r(1, 2)
    k02 = r(0, 2) - r(2, 0)
    k03 = r(1, 0) - r(0, 1)
    k12 = r(0, 1) + r(1, 0)
    k13 = r(0, 2) + r(2, 0)
    k23 = r(1, 2) + r(2, 1)
    K = jnp.stack(
        [
            jnp.stack([k00, k01, k02, k03], -1),
            jnp.stack([k01, k11, k12, k13], -1),
            jnp.stack([k02, k12, k22, k23], -1),
            jnp.stack([k03, k13, k23, k33], -1),
        ],
        -2,
    ) / 3.0
    q = _top_eigvec(K)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_mul(q1: jax.Array, q2: jax.Array) -> jax.Array:
    """Hamilton product ``q1 * q2`` of ``q1[..., 4]``, ``q2[..., 4]`` (rotation q2 first, then q1)."""
    q1, q2 = _f(q1, "q1"), _f(q2, "q2")
    _check_last(q1, (4,), "q1")
    _check_last(q2, (4,), "q2")
    _broadcast_batch([("q1", q1.shape[:-1]), ("q2", q2.shape[:-1])])
    w1, x1, y1, z1 = (q1[..., i] for i in range(4))
    w2, x2, y2, z2 = (q2[..., i] for i in range(4))
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    """Conjugate ``(w, -x, -y, -z)`` of ``q[..., 4]`` (the inverse rotation for unit ``q``)."""
    q = _f(q, "q")
    _check_last(q, (4,), "q")
    return q * jnp.asarray([1, -1, -1, -1], q.dtype)


def quat_inv(q: jax.Array) -> jax.Array:
    """Inverse ``conj(q) / |q|^2`` of ``q[..., 4]``."""
    return quat_conj(q) / jnp.sum(_f(q) ** 2, axis=-1, keepdims=True)


def quat_apply(q: jax.Array, p: jax.Array) -> jax.Array:
    """Rotate points ``p[..., 3]`` by quaternion ``q[..., 4]`` (normalised first): ``R(q) @ p``."""
    q, p = _f(q, "q"), _f(p, "p")
    _check_last(q, (4,), "q")
    _check_last(p, (3,), "p")
    _broadcast_batch([("q", q.shape[:-1]), ("p", p.shape[:-1])])
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, v = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(v, p)
    return p + w * t + jnp.cross(v, t)


def quat_slerp(q0: jax.Array, q1: jax.Array, t: jax.Array) -> jax.Array:
    """Spherical linear interpolation ``[..., 4]`` (w >= 0) from ``q0[..., 4]`` (t=0) to ``q1[..., 4]`` (t=1).

    Takes the shorter arc (``q1`` is sign-flipped if needed), constant angular velocity in ``t[...]``
    (any real, extrapolates outside [0, 1]). Angle via ``2 atan2(|q0 - q1|, |q0 + q1|)``; normalised lerp
    for nearly equal inputs.
    """
    q0, q1, t = quat_normalize(q0), quat_normalize(q1), _f(t, "t")
    _broadcast_batch([("q0", q0.shape[:-1]), ("q1", q1.shape[:-1]), ("t", t.shape)])
    q1 = jnp.where(jnp.sum(q0 * q1, -1, keepdims=True) < 0, -q1, q1)
    half = 2.0 * jnp.arctan2(jnp.linalg.norm(q0 - q1, axis=-1), jnp.linalg.norm(q0 + q1, axis=-1))
    half = half[..., None]  # angle between the 4-vectors (half the rotation angle)
    t = t[..., None]
    small = half < (1e-4 if half.dtype == jnp.float64 else 1e-2)
    sin_h = jnp.sin(jnp.where(small, 1, half))
    s0 = jnp.where(small, 1 - t, jnp.sin((1 - t) * half) / sin_h)
    s1 = jnp.where(small, t, jnp.sin(t * half) / sin_h)
    return quat_canonical(s0 * q0 + s1 * q1)


# ----------------------------------------------------------------------------------------------------
# Euler angles and elementary rotations


def _rot(angle: jax.Array, axis: int) -> jax.Array:
    angle = _f(angle, "angle")
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, i = jnp.zeros_like(c), jnp.ones_like(c)
    if axis == 0:
        rows = [[i, o, o], [o, c, -s], [o, s, c]]
    elif axis == 1:
        rows = [[c, o, s], [o, i, o], [-s, o, c]]
    else:
        rows = [[c, -s, o], [s, c, o], [o, o, i]]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def rot_x(angle: jax.Array) -> jax.Array:
    """Rotation ``R[..., 3, 3]`` about +x by ``angle[...]`` radians."""
    return _rot(angle, 0)


def rot_y(angle: jax.Array) -> jax.Array:
    """Rotation ``R[..., 3, 3]`` about +y by ``angle[...]`` radians."""
    return _rot(angle, 1)


def rot_z(angle: jax.Array) -> jax.Array:
    """Rotation ``R[..., 3, 3]`` about +z by ``angle[...]`` radians."""
    return _rot(angle, 2)


def euler_to_mat(rpy: jax.Array) -> jax.Array:
    """``R[..., 3, 3] = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` for ``rpy[..., 3] = (roll, pitch, yaw)`` radians."""
    rpy = _f(rpy, "rpy")
    _check_last(rpy, (3,), "rpy")
    cr, sr = jnp.cos(rpy[..., 0]), jnp.sin(rpy[..., 0])
    cp, sp = jnp.cos(rpy[..., 1]), jnp.sin(rpy[..., 1])
    cy, sy = jnp.cos(rpy[..., 2]), jnp.sin(rpy[..., 2])
    row0 = jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = jnp.stack([-sp, cp * sr, cp * cr], -1)
    return jnp.stack([row0, row1, row2], -2)


def mat_to_euler(R: jax.Array) -> jax.Array:
    """Roll-pitch-yaw ``rpy[..., 3]`` of ``R[..., 3, 3]`` with ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    pitch in [-pi/2, pi/2], roll and yaw in (-pi, pi]. Gimbal lock (cos(pitch) < 10 eps of the dtype):
    roll = 0 and yaw carries the rotation about z. Yaw is taken first; pitch and roll are then read from
    ``Rz(-yaw) @ R``, so ``euler_to_mat(mat_to_euler(R))`` reproduces ``R`` to rounding error even near
    the lock.
    """
    R = _f(R, "R")
    _check_last(R, (3, 3), "R")
    cp_est = jnp.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    lock = cp_est < 10 * _eps(R.dtype)
    yaw = jnp.where(
        lock,
        jnp.arctan2(-R[..., 0, 1], R[..., 1, 1]),
        jnp.arctan2(R[..., 1, 0], jnp.where(lock, 1, R[..., 0, 0])),
    )
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    # M = Rz(-yaw) R = Ry(pitch) Rx(roll)
    m00 = cy * R[..., 0, 0] + sy * R[..., 1, 0]
    m11 = cy * R[..., 1, 1] - sy * R[..., 0, 1]
    m12 = cy * R[..., 1, 2] - sy * R[..., 0, 2]
    pitch = jnp.arctan2(-R[..., 2, 0], m00)
    roll = jnp.where(lock, 0, jnp.arctan2(-m12, m11))
    return jnp.stack([roll, pitch, yaw], -1).astype(R.dtype)


# ----------------------------------------------------------------------------------------------------
# axis-angle


def axis_angle_to_quat(axis_angle: jax.Array, angle: jax.Array | None = None) -> jax.Array:
    """Unit quaternion ``q[..., 4]`` (w >= 0 for angles in [-pi, pi]) of a rotation vector.

    ``axis_angle_to_quat(rotvec[..., 3])`` with ``rotvec = axis * angle``; or
    ``axis_angle_to_quat(axis[..., 3], angle[...])`` with any non-zero ``axis`` (normalised).
    Stable at angle 0 (Taylor series of sin(x/2)/x).
    """
    v = _f(axis_angle, "axis_angle")
    _check_last(v, (3,), "axis_angle")
    if angle is not None:
        angle = _f(angle, "angle")
        _broadcast_batch([("axis", v.shape[:-1]), ("angle", angle.shape)])
        v = v / jnp.linalg.norm(v, axis=-1, keepdims=True) * angle[..., None]
    theta = _safe_norm(v, keepdims=True)
    small = theta < 1e-3 if v.dtype == jnp.float64 else theta < 3e-2
    t_safe = jnp.where(small, 1, theta)
    t2 = theta * theta
    sinc_half = jnp.where(small, 0.5 - t2 / 48 + t2 * t2 / 3840, jnp.sin(t_safe / 2) / t_safe)
    return jnp.concatenate([jnp.cos(theta / 2), v * sinc_half], -1)


def axis_angle_to_mat(axis_angle: jax.Array, angle: jax.Array | None = None) -> jax.Array:
    """Rotation ``R[..., 3, 3]`` of a rotation vector ``axis_angle[..., 3]`` (axis * angle, radians).

    Also ``axis_angle_to_mat(axis[..., 3], angle[...])``. Rodrigues' formula evaluated through the unit
    quaternion, which is stable at 0 and at pi.
    """
    return quat_to_mat(axis_angle_to_quat(axis_angle, angle))


def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """Rotation vector ``axis * angle`` ``[..., 3]`` (angle in [0, pi]) of quaternion ``q[..., 4]``."""
    q = quat_canonical(q)
    w, v = q[..., :1], q[..., 1:]
    n = _safe_norm(v, keepdims=True)
    small = n < (1e-4 if q.dtype == jnp.float64 else 1e-2)
    n_safe = jnp.where(small, 1, n)
    w_safe = jnp.where(small, w, 1)  # w > 0.99 when small
    # 2 atan2(n, w) / n, Taylor in (n / w) when n is small
    r2 = (n / w_safe) ** 2
    scale = jnp.where(small, 2.0 / w_safe * (1 - r2 / 3 + r2 * r2 / 5), 2.0 * jnp.arctan2(n, w) / n_safe)
    return v * scale


def mat_to_axis_angle(R: jax.Array) -> jax.Array:
    """Rotation vector ``axis * angle`` ``[..., 3]`` (angle in [0, pi]) of ``R[..., 3, 3]``.

    Goes through ``mat_to_quat`` (eigenvector method), so it is accurate near 0 and near pi. At exactly pi
    the sign of the axis is arbitrary (both represent the same rotation).
    """
    return quat_to_axis_angle(mat_to_quat(R))


def rotation_angle(R: jax.Array) -> jax.Array:
    """Rotation angle ``[...]`` in [0, pi] of ``R[..., 3, 3]`` (accurate near 0 and pi)."""
    q = mat_to_quat(R)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(q[..., 1:], axis=-1), jnp.abs(q[..., 0]))


def rotation_distance(R1: jax.Array, R2: jax.Array) -> jax.Array:
    """Geodesic angle ``[...]`` (radians, [0, pi]) between rotations ``R1[..., 3, 3]`` and ``R2[..., 3, 3]``."""
    R1, R2 = _f(R1, "R1"), _f(R2, "R2")
    _check_last(R1, (3, 3), "R1")
    _check_last(R2, (3, 3), "R2")
    _broadcast_batch([("R1", R1.shape[:-2]), ("R2", R2.shape[:-2])])
    return rotation_angle(jnp.swapaxes(R1, -1, -2) @ R2)


# ----------------------------------------------------------------------------------------------------
# SE(3)


def se3_identity(shape: Sequence[int] = (), dtype=None) -> jax.Array:
    """Identity transforms ``T[*shape, 4, 4]``."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    return jnp.broadcast_to(jnp.eye(4, dtype=dtype), (*tuple(shape), 4, 4))


def se3_from_rot_trans(R: jax.Array, t: jax.Array) -> jax.Array:
    """Homogeneous ``T[..., 4, 4]`` from rotation ``R[..., 3, 3]`` and translation ``t[..., 3]`` (m)."""
    R, t = _f(R, "R"), _f(t, "t")
    _check_last(R, (3, 3), "R")
    _check_last(t, (3,), "t")
    batch = _broadcast_batch([("R", R.shape[:-2]), ("t", t.shape[:-1])])
    dtype = jnp.result_type(R, t)
    R = jnp.broadcast_to(R, (*batch, 3, 3)).astype(dtype)
    t = jnp.broadcast_to(t, (*batch, 3)).astype(dtype)
    top = jnp.concatenate([R, t[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], dtype), (*batch, 1, 4))
    return jnp.concatenate([top, bottom], -2)


def se3_from_quat_pos(q: jax.Array, t: jax.Array) -> jax.Array:
    """Homogeneous ``T[..., 4, 4]`` from quaternion ``q[..., 4]`` (w, x, y, z) and position ``t[..., 3]`` (m)."""
    q = _f(q, "q")
    _check_last(q, (4,), "q")
    return se3_from_rot_trans(quat_to_mat(q), t)


def _check_se3(T: jax.Array, name: str) -> jax.Array:
    T = _f(T, name)
    _check_last(T, (4, 4), name)
    return T


def se3_to_quat_pos(T: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(q[..., 4], t[..., 3])`` of ``T[..., 4, 4]``; q is unit with w >= 0."""
    T = _check_se3(T, "T")
    return mat_to_quat(T[..., :3, :3]), T[..., :3, 3]


def se3_compose(T1: jax.Array, T2: jax.Array) -> jax.Array:
    """``T1 @ T2`` for ``T1[..., 4, 4]``, ``T2[..., 4, 4]`` (``T_a_c = se3_compose(T_a_b, T_b_c)``)."""
    T1, T2 = _check_se3(T1, "T1"), _check_se3(T2, "T2")
    _broadcast_batch([("T1", T1.shape[:-2]), ("T2", T2.shape[:-2])])
    return T1 @ T2


def se3_inverse(T: jax.Array) -> jax.Array:
    """Inverse of a rigid transform ``T[..., 4, 4]``: ``[R^T, -R^T t]`` (exact for rotations, no solve)."""
    T = _check_se3(T, "T")
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    return se3_from_rot_trans(Rt, -_matvec(Rt, T[..., :3, 3]))


def se3_apply(T: jax.Array, p: jax.Array) -> jax.Array:
    """``R p + t`` for ``T[..., 4, 4]`` and points ``p[..., 3]`` (metres).

    Batch dims broadcast like NumPy (aligned from the right): one ``T[4, 4]`` with ``p[N, 3]`` works;
    for ``T[B, 4, 4]`` and ``p[B, N, 3]`` pass ``T[:, None]``.
    """
    T, p = _check_se3(T, "T"), _f(p, "p")
    _check_last(p, (3,), "p")
    _broadcast_batch([("T", T.shape[:-2]), ("p", p.shape[:-1])])
    return _matvec(T[..., :3, :3], p) + T[..., :3, 3]


# ----------------------------------------------------------------------------------------------------
# vectors


def _any_perpendicular(a: jax.Array) -> jax.Array:
    """A unit vector perpendicular to unit ``a[..., 3]``."""
    idx = jnp.argmin(jnp.abs(a), axis=-1)
    e = jax.nn.one_hot(idx, 3, dtype=a.dtype)
    return normalize(jnp.cross(a, e))


def align_vectors(a: jax.Array, b: jax.Array) -> jax.Array:
    """Minimal rotation ``R[..., 3, 3]`` with ``R @ a_hat = b_hat`` for non-zero ``a[..., 3]``, ``b[..., 3]``.

    The axis is ``a x b`` and the angle ``atan2(|a x b|, a . b)``. The axis is computed as
    ``a_hat x (a_hat + b_hat)``, which keeps full relative accuracy near ``a = -b``. For ``a == -b`` (no
    unique minimal rotation) it is a 180 degree rotation about a vector perpendicular to ``a``; for
    ``a == b`` the identity. Zero vectors give NaN.
    """
    a, b = _f(a, "a"), _f(b, "b")
    _check_last(a, (3,), "a")
    _check_last(b, (3,), "b")
    batch = _broadcast_batch([("a", a.shape[:-1]), ("b", b.shape[:-1])])
    dtype = jnp.result_type(a, b)
    a = jnp.broadcast_to(normalize(a), (*batch, 3)).astype(dtype)
    b = jnp.broadcast_to(normalize(b), (*batch, 3)).astype(dtype)
    axis = jnp.cross(a, a + b)
    s = _safe_norm(axis, keepdims=True)
    c = jnp.sum(a * b, axis=-1, keepdims=True)
    degenerate = s <= 8 * _eps(dtype)
    n = jnp.where(degenerate, _any_perpendicular(a), axis / jnp.where(degenerate, 1, s))
    theta = jnp.where(degenerate, jnp.where(c > 0, 0, jnp.pi), jnp.arctan2(s, c))
    q = jnp.concatenate([jnp.cos(theta / 2), jnp.sin(theta / 2) * n], -1)
    return quat_to_mat(q)


def look_at(eye: jax.Array, target: jax.Array, up: jax.Array | None = None) -> jax.Array:
    """Camera pose ``T_world_cam[..., 4, 4]`` (OpenCV camera: z forward, x right, y down) at ``eye[..., 3]``
    looking at ``target[..., 3]``, image-up roughly along ``up[..., 3]`` (default world +z).

    Raises ValueError only for shapes; ``up`` parallel to the viewing direction gives NaN.
    """
    eye, target = _f(eye, "eye"), _f(target, "target")
    _check_last(eye, (3,), "eye")
    _check_last(target, (3,), "target")
    up = jnp.asarray([0.0, 0.0, 1.0], eye.dtype) if up is None else _f(up, "up")
    _check_last(up, (3,), "up")
    _broadcast_batch([("eye", eye.shape[:-1]), ("target", target.shape[:-1]), ("up", up.shape[:-1])])
    z = normalize(target - eye)
    x = normalize(jnp.cross(z, up))  # right = forward x up  (with y down, z forward)
    y = jnp.cross(z, x)
    R = jnp.stack([x, y, z], -1)
    return se3_from_rot_trans(R, eye)


# ----------------------------------------------------------------------------------------------------
# pinhole camera


def _check_K(K: jax.Array) -> jax.Array:
    K = _f(K, "K")
    _check_last(K, (3, 3), "K")
    return K


def project(K: jax.Array, p_cam: jax.Array) -> jax.Array:
    """Pixel coordinates ``uv[..., 2]`` of camera-frame points ``p_cam[..., 3]`` (m) with intrinsics ``K[..., 3, 3]``.

    ``u = (fx x + s y) / z + cx``, ``v = fy y / z + cy``. Points with ``z <= 0`` (behind the camera)
    give NaN.
    """
    K, p = _check_K(K), _f(p_cam, "p_cam")
    _check_last(p, (3,), "p_cam")
    _broadcast_batch([("K", K.shape[:-2]), ("p_cam", p.shape[:-1])])
    z = p[..., 2:3]
    front = z > 0
    xy = p[..., :2] / jnp.where(front, z, 1)
    u = K[..., 0, 0, None] * xy[..., :1] + K[..., 0, 1, None] * xy[..., 1:] + K[..., 0, 2, None]
    v = K[..., 1, 1, None] * xy[..., 1:] + K[..., 1, 2, None]
    uv = jnp.concatenate([u, v], -1)
    return jnp.where(front, uv, jnp.nan)


def backproject(K: jax.Array, uv: jax.Array, depth: jax.Array) -> jax.Array:
    """Camera-frame points ``p_cam[..., 3]`` (m) at pixels ``uv[..., 2]`` with z-depth ``depth[...]`` (m).

    Inverse of :func:`project` for ``depth > 0``: ``project(K, backproject(K, uv, d)) == uv``. NaN depth
    gives NaN points.
    """
    K, uv, d = _check_K(K), _f(uv, "uv"), _f(depth, "depth")
    _check_last(uv, (2,), "uv")
    batch = _broadcast_batch([("K", K.shape[:-2]), ("uv", uv.shape[:-1]), ("depth", d.shape)])
    dtype = jnp.result_type(K, uv, d)
    fx, s, cx = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    fy, cy = K[..., 1, 1], K[..., 1, 2]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    p = [jnp.broadcast_to(c, batch).astype(dtype) for c in (x * d, y * d, d)]
    return jnp.stack(p, -1)


def depth_to_points(depth: jax.Array, K: jax.Array) -> jax.Array:
    """Organized point cloud ``points[..., H, W, 3]`` (camera frame, m) of a z-depth image ``depth[..., H, W]`` (m).

    Pixel (row i, col j) maps to ``backproject(K, (j, i), depth[i, j])``. Missing depth (NaN, inf or
    ``<= 0``) gives NaN points. ``K[..., 3, 3]`` broadcasts against the batch dims of ``depth``.
    """
    depth, K = _f(depth, "depth"), _check_K(K)
    if depth.ndim < 2:
        raise ValueError(f"depth must have shape (..., H, W), got {tuple(depth.shape)}")
    _broadcast_batch([("depth", depth.shape[:-2]), ("K", K.shape[:-2])])
    H, W = depth.shape[-2:]
    dtype = jnp.result_type(depth, K)
    vv, uu = jnp.meshgrid(jnp.arange(H, dtype=dtype), jnp.arange(W, dtype=dtype), indexing="ij")
    uv = jnp.stack([uu, vv], -1)  # (H, W, 2)
    valid = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(valid, depth, jnp.nan)
    return backproject(K[..., None, None, :, :], uv, d)


def organized_normals(
    points: jax.Array, viewpoint: jax.Array | None = None, max_dist: float | None = None
) -> jax.Array:
    """Unit normals ``normals[..., H, W, 3]`` of an organized cloud ``points[..., H, W, 3]``.

    ``n = (p[i, j+1] - p[i, j-1]) x (p[i+1, j] - p[i-1, j])``, normalised and oriented toward
    ``viewpoint[..., 3]`` (default: the origin, i.e. the camera for a camera-frame cloud, so
    ``n . p < 0``). NaN on the one-pixel border, where a neighbour is NaN, where the cross product
    vanishes, and (if ``max_dist`` is given, metres) where a neighbour is farther than ``max_dist`` from
    the centre point (depth discontinuities).
    """
    p = _f(points, "points")
    if p.ndim < 3 or p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., H, W, 3), got {tuple(p.shape)}")
    H, W = p.shape[-3], p.shape[-2]
    if H < 3 or W < 3:
        raise ValueError(f"points image must be at least 3x3 to compute normals, got H={H}, W={W}")
    nanrow = jnp.full((*p.shape[:-3], 1, W, 3), jnp.nan, p.dtype)
    nancol = jnp.full((*p.shape[:-3], H, 1, 3), jnp.nan, p.dtype)
    right = jnp.concatenate([p[..., :, 1:, :], nancol], -2)
    left = jnp.concatenate([nancol, p[..., :, :-1, :]], -2)
    down = jnp.concatenate([p[..., 1:, :, :], nanrow], -3)
    up = jnp.concatenate([nanrow, p[..., :-1, :, :]], -3)
    n = jnp.cross(right - left, down - up)
    norm = jnp.linalg.norm(n, axis=-1, keepdims=True)
    ok = jnp.isfinite(norm) & (norm > 0) & jnp.all(jnp.isfinite(p), -1, keepdims=True)
    if max_dist is not None:
        for nb in (right, left, down, up):
            dist = jnp.linalg.norm(nb - p, axis=-1, keepdims=True)
            ok = ok & (dist <= max_dist)
    n = n / jnp.where(ok, norm, 1)
    if viewpoint is None:
        to_view = -p
    else:
        vp = _f(viewpoint, "viewpoint")
        _check_last(vp, (3,), "viewpoint")
        to_view = vp[..., None, None, :] - p
    flip = jnp.sum(n * to_view, -1, keepdims=True) < 0
    n = jnp.where(flip, -n, n)
    return jnp.where(ok, n, jnp.nan)


# ----------------------------------------------------------------------------------------------------
# sampling


def random_quat(key: jax.Array, shape: Sequence[int] | int = (), dtype=None) -> jax.Array:
    """Unit quaternions ``q[*shape, 4]`` uniform on SO(3) (Shoemake 1992), canonicalised to ``w >= 0``.

    ``dtype`` defaults to JAX's default float (float32, or float64 with x64 enabled).
    """
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    dtype = jnp.result_type(float) if dtype is None else dtype
    u = jax.random.uniform(key, (*shape, 3), dtype=dtype)
    u1, u2, u3 = u[..., 0], u[..., 1], u[..., 2]
    a, b = jnp.sqrt(1 - u1), jnp.sqrt(u1)
    t2, t3 = 2 * jnp.pi * u2, 2 * jnp.pi * u3
    q = jnp.stack([a * jnp.sin(t2), a * jnp.cos(t2), b * jnp.sin(t3), b * jnp.cos(t3)], -1)
    return jnp.where(q[..., :1] < 0, -q, q)
