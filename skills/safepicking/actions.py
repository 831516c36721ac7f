"""SafePicking action space (Wada et al. 2022, thesis ch. 4): 486 tip motions x a terminate flag.

Motion table
------------
``MOTIONS`` is a (486, 6) float32 table, one row ``(dx, dy, dz, roll, pitch, yaw)`` per motion, with
dx, dy in {-0.05, 0, +0.05} m, dz in {0, +0.05} m (no downward motion) and roll, pitch, yaw in
{-22.5, 0, +22.5} degrees, stored in **radians**. Rows are in ``itertools.product`` order over
``(DXY, DXY, DZ, ANGLES, ANGLES, ANGLES)`` with the values in increasing order, so the last column (yaw)
varies fastest::

    index = ((((ix * 3 + iy) * 2 + iz) * 3 + iroll) * 3 + ipitch) * 3 + iyaw

``ZERO_MOTION`` (229) is the row of all zeros (hold still).

Q layout
--------
Every motion comes with a binary terminate flag (0: continue, 1: terminate after this motion, i.e. lift and go
home), so a Q network outputs ``Q[..., 486, 2]`` = 972 values: ``Q[..., m, f]`` scores motion ``m`` with flag
``f``. Flattened row-major, the pair ``(m, f)`` is entry ``2 * m + f`` (:func:`flat_index` /
:func:`unflat_index`).

Semantics (world frame at the tip)
----------------------------------
:func:`apply_action` moves the tip pose ``T_world_tip`` (4x4) by a motion: the position is translated by
``(dx, dy, dz)`` in the **world** frame and the orientation is pre-multiplied by
``R_delta = Rx(roll) @ Ry(pitch) @ Rz(yaw)`` (rotating-xyz Euler angles, the rotation acting about world
axes through the tip point, so the tip position is unchanged by the rotation)::

    R' = R_delta @ R,    p' = p + (dx, dy, dz)

Note ``R_delta`` is *not* ``mf.geometry.euler_to_mat`` (that is ``Rz Ry Rx``); it is built from
``mf.geometry.rot_x/rot_y/rot_z``. :func:`apply_action_quat_pos` does the same on a (position, quaternion
``(w, x, y, z)``) pair, the form an MJX environment keeps.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from mf import geometry as geo

__all__ = [
    "DXY",
    "DZ",
    "ANGLES",
    "N_MOTIONS",
    "N_FLAGS",
    "N_Q",
    "MOTIONS",
    "ZERO_MOTION",
    "flat_index",
    "unflat_index",
    "motion_index",
    "delta_rotation",
    "delta_quat",
    "apply_action",
    "apply_action_quat_pos",
    "apply_motion_index",
]

DXY = (-0.05, 0.0, 0.05)  # m, for dx and dy
DZ = (0.0, 0.05)  # m
ANGLES = tuple(float(np.deg2rad(a)) for a in (-22.5, 0.0, 22.5))  # rad, for roll, pitch and yaw
_AXES = (DXY, DXY, DZ, ANGLES, ANGLES, ANGLES)

N_MOTIONS = 486
N_FLAGS = 2
N_Q = N_MOTIONS * N_FLAGS  # 972

_TABLE = np.asarray(list(itertools.product(*_AXES)), np.float32)
_TABLE.setflags(write=False)
assert _TABLE.shape == (N_MOTIONS, 6)
MOTIONS = _TABLE  # (486, 6) read-only numpy; jnp.asarray(MOTIONS) on device
ZERO_MOTION = int(np.flatnonzero(np.all(_TABLE == 0, axis=1))[0])  # 229


def flat_index(motion: jax.Array, flag: jax.Array) -> jax.Array:
    """Index ``2 * motion + flag`` into the flattened (972,) Q vector."""
    return jnp.asarray(motion) * N_FLAGS + jnp.asarray(flag)


def unflat_index(index: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Inverse of :func:`flat_index`: ``(motion, flag)``."""
    index = jnp.asarray(index)
    return index // N_FLAGS, index % N_FLAGS


def motion_index(motion: jax.Array) -> jax.Array:
    """Row index ``[...]`` (int32) of the table entry nearest to ``motion[..., 6]`` (m, rad).

    Each component is snapped to its nearest grid value, so exact table rows map back to their index.
    """
    motion = jnp.asarray(motion)
    if motion.ndim < 1 or motion.shape[-1] != 6:
        raise ValueError(f"motion must have shape (..., 6) = (dx, dy, dz, roll, pitch, yaw), got {motion.shape}")
    index = jnp.zeros(motion.shape[:-1], jnp.int32)
    for i, values in enumerate(_AXES):
        v = jnp.asarray(values, motion.dtype)
        k = jnp.argmin(jnp.abs(motion[..., i, None] - v), axis=-1).astype(jnp.int32)
        index = index * len(values) + k
    return index


def _check_motion(motion) -> jax.Array:
    motion = geo._f(motion, "motion")
    geo._check_last(motion, (6,), "motion")
    return motion


def delta_rotation(motion: jax.Array) -> jax.Array:
    """``R_delta[..., 3, 3] = Rx(roll) @ Ry(pitch) @ Rz(yaw)`` of ``motion[..., 6]`` (world-frame rotation)."""
    motion = _check_motion(motion)
    return geo.rot_x(motion[..., 3]) @ geo.rot_y(motion[..., 4]) @ geo.rot_z(motion[..., 5])


def delta_quat(motion: jax.Array) -> jax.Array:
    """Quaternion ``[..., 4]`` (w, x, y, z) of :func:`delta_rotation`: ``qx(roll) * qy(pitch) * qz(yaw)``."""
    motion = _check_motion(motion)
    eye = jnp.eye(3, dtype=motion.dtype)
    qx, qy, qz = (geo.axis_angle_to_quat(eye[i] * motion[..., 3 + i, None]) for i in range(3))
    return geo.quat_mul(qx, geo.quat_mul(qy, qz))


def apply_action(T_world_tip: jax.Array, motion: jax.Array) -> jax.Array:
    """New tip pose ``T_world_tip'[..., 4, 4]`` after ``motion[..., 6]`` (batch dims broadcast).

    ``R' = Rx(roll) Ry(pitch) Rz(yaw) R`` (about world axes at the tip), ``p' = p + (dx, dy, dz)`` (world).
    """
    T = geo._check_se3(T_world_tip, "T_world_tip")
    motion = _check_motion(motion)
    geo._broadcast_batch([("T_world_tip", T.shape[:-2]), ("motion", motion.shape[:-1])])
    R = delta_rotation(motion) @ T[..., :3, :3]
    p = T[..., :3, 3] + motion[..., :3]
    return geo.se3_from_rot_trans(R, p)


def apply_action_quat_pos(pos: jax.Array, quat: jax.Array, motion: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`apply_action` on ``pos[..., 3]`` (m) and ``quat[..., 4]`` (w, x, y, z) -> ``(pos', quat')``.

    ``quat' = delta_quat(motion) * quat``, canonicalised to unit length with w >= 0.
    """
    pos, quat = geo._f(pos, "pos"), geo._f(quat, "quat")
    geo._check_last(pos, (3,), "pos")
    geo._check_last(quat, (4,), "quat")
    motion = _check_motion(motion)
    geo._broadcast_batch([("pos", pos.shape[:-1]), ("quat", quat.shape[:-1]), ("motion", motion.shape[:-1])])
    return pos + motion[..., :3], geo.quat_canonical(geo.quat_mul(delta_quat(motion), quat))


def apply_motion_index(T_world_tip: jax.Array, index: jax.Array) -> jax.Array:
    """:func:`apply_action` with the table row ``MOTIONS[index]`` (index ``[...]`` int)."""
    T = geo._check_se3(T_world_tip, "T_world_tip")
    return apply_action(T, jnp.asarray(MOTIONS, T.dtype)[jnp.asarray(index)])
