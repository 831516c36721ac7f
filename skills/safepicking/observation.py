"""SafePicking observation (thesis ch. 4): object tokens, end-effector history, heightmap; pose-noise model.

Layout (trailing shapes; any leading batch shape ``...`` shared by all fields)
-----------------------------------------------------------------------------
==========================  ==================  =================================================================
field                       shape               meaning
==========================  ==================  =================================================================
``object_labels``           (..., 8, 7) f32     class one-hot in the order ``CLASS_IDS`` = YCB ids (2, 3, 5, 11, 12, 15, 16)
``object_poses``            (..., 8, 7) f32     (x, y, z, qw, qx, qy, qz): position (m) and unit quaternion
``grasp_flags``             (..., 8) f32        1 for the target (the grasped object), else 0
``object_valid``            (..., 8) bool       the row holds an object (key-padding mask: False rows are ignored)
``*_init`` (4 fields)       as above            the same captured once at reset, with pose noise and misdetection
``ee_poses``                (..., 5, 7) f32     last 5 tip poses (x, y, z, qw, qx, qy, qz), newest last, zero padded
``heightmap``               (..., 128, 128) f32 max height + 0.05 m per 4 mm cell (0 = empty), rows +y, cols +x
``maskmap``                 (..., 128, 128)     1 where a cell's top point is the target (bool or float)
``origin_xy``               (..., 2) f32        post-grasp tip xy (m, world); not a network input
==========================  ==================  =================================================================

Frames: x, y of object and tip positions are relative to ``origin_xy`` (the tip xy right after the grasp);
z is absolute (world). Orientations are world-frame.

Differences from the authors' layout (deliberate):

* **Quaternion order (w, x, y, z)**, like MuJoCo and ``mf.geometry`` (the authors' PyBullet arrays are
  (x, y, z, w)), canonicalised to ``w >= 0`` before noise is added. The network sees a fixed permutation of the
  same numbers, so nothing is lost; weights trained on the authors' layout would not transfer (none are used).
* The key-padding masks are explicit fields (``object_valid``, ``object_valid_init``) instead of being inferred
  from all-zero rows; a misdetected row is still all zero, as in the design.
* ``origin_xy`` is carried so that the environment can re-encode poses at every step.

Current (true) vs ``*_init``: ``object_*`` come from the current true state at every step (the closed-loop
PoseNet uses them); ``object_*_init`` are captured once at reset by :func:`detect` (noise + misdetection) and
never change in the episode (FusionNet and the open-loop PoseNet use them).

Pose-noise model (design section 5): an object is misdetected (whole row zeroed, masked out) if its pile
visibility is below the miss threshold -- this can hit the target too; every detected object's position gets
per-axis noise N(0, (0.01 s)^2) m and each quaternion component N(0, (0.03 s)^2), with no renormalisation;
the noise does not depend on visibility. Noise training (:func:`sample_noise_params`) draws one uniform u per
episode and sets s = 1 + 4u, miss = 0.2 + 0.8u (perfectly correlated, as in the authors' code).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from mf import geometry as geo

__all__ = [
    "CLASS_IDS",
    "N_OBJECTS",
    "N_CLASSES",
    "POSE_DIM",
    "HISTORY",
    "HEIGHTMAP_SIZE",
    "HEIGHTMAP_RESOLUTION",
    "POS_NOISE_STD",
    "QUAT_NOISE_STD",
    "Observation",
    "class_one_hot",
    "encode_poses",
    "decode_poses",
    "init_ee_history",
    "push_ee_history",
    "sample_noise_params",
    "detect",
    "make_observation",
    "update_observation",
    "STEP_FIELDS",
    "random_observation",
]

CLASS_IDS = (2, 3, 5, 11, 12, 15, 16)  # YCB-Video ids: cracker, sugar, mustard, pitcher, bleach, drill, wood block
N_OBJECTS = 8
N_CLASSES = 7
POSE_DIM = 7
HISTORY = 5
HEIGHTMAP_SIZE = 128
HEIGHTMAP_RESOLUTION = 0.004  # m per cell
POS_NOISE_STD = 0.01  # m, times the noise scale s
QUAT_NOISE_STD = 0.03  # per quaternion component, times s



def _flat(sample, key: jax.Array, shape: tuple[int, ...], **kw) -> jax.Array:
    """``sample(key, (prod(shape),), **kw).reshape(shape)``: the same distribution, drawn flat (XLA's CPU compile of
    threefry over small multi-dimensional shapes is slow, over flat ones fast)."""
    x = sample(key, (int(np.prod(shape)),), **kw)
    return x.reshape(*shape, *x.shape[1:])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Observation:
    """One SafePicking observation (or a batch of them: all fields share a leading batch shape).

    See the module docstring for the layout; :meth:`check` validates the shapes (static, works under jit).
    """

    object_labels: jax.Array
    object_poses: jax.Array
    grasp_flags: jax.Array
    object_valid: jax.Array
    object_labels_init: jax.Array
    object_poses_init: jax.Array
    grasp_flags_init: jax.Array
    object_valid_init: jax.Array
    ee_poses: jax.Array
    heightmap: jax.Array
    maskmap: jax.Array
    origin_xy: jax.Array

    @staticmethod
    def trailing_shapes() -> dict[str, tuple[int, ...]]:
        K, C, P = N_OBJECTS, N_CLASSES, POSE_DIM
        obj = {"object_labels": (K, C), "object_poses": (K, P), "grasp_flags": (K,), "object_valid": (K,)}
        return {**obj, **{f"{k}_init": v for k, v in obj.items()}, "ee_poses": (HISTORY, P),
                "heightmap": (HEIGHTMAP_SIZE, HEIGHTMAP_SIZE), "maskmap": (HEIGHTMAP_SIZE, HEIGHTMAP_SIZE),
                "origin_xy": (2,)}

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.grasp_flags.shape[:-1])

    def check(self) -> "Observation":
        """Raise ValueError naming the field whose shape is wrong (or whose batch shape differs); returns self."""
        batch = None
        for name, tail in self.trailing_shapes().items():
            shape = tuple(jnp.shape(getattr(self, name)))
            n = len(tail)
            if len(shape) < n or shape[len(shape) - n:] != tail:
                want = "(..., " + ", ".join(map(str, tail)) + ")"
                raise ValueError(f"Observation.{name} must have shape {want}, got {shape}")
            b = shape[: len(shape) - n]
            if batch is None:
                batch = b
            elif b != batch:
                raise ValueError(
                    f"Observation.{name} has batch shape {b} but object_labels has {batch}; all fields must share "
                    "the same leading batch shape"
                )
        return self


def class_one_hot(class_ids: jax.Array) -> jax.Array:
    """One-hot ``[..., 7]`` (float32) of YCB class ids ``[...]`` in the order ``CLASS_IDS``.

    A concrete array with an id outside ``CLASS_IDS`` raises ValueError; under jit such an id gives a zero row.
    """
    ids = jnp.asarray(class_ids)
    if not isinstance(ids, jax.core.Tracer):
        bad = sorted(set(np.asarray(ids).ravel().tolist()) - set(CLASS_IDS))
        if bad:
            raise ValueError(f"class id(s) {bad} are not SafePicking classes; valid YCB ids: {CLASS_IDS}")
    return (ids[..., None] == jnp.asarray(CLASS_IDS)).astype(jnp.float32)


def encode_poses(positions: jax.Array, quats: jax.Array, origin_xy: jax.Array) -> jax.Array:
    """Pose rows ``[..., 7]`` = (x - ox, y - oy, z, qw, qx, qy, qz) from world ``positions[..., 3]`` (m),
    ``quats[..., 4]`` (w, x, y, z; canonicalised to w >= 0) and ``origin_xy[..., 2]`` (broadcast)."""
    p, q, o = geo._f(positions, "positions"), geo._f(quats, "quats"), geo._f(origin_xy, "origin_xy")
    geo._check_last(p, (3,), "positions")
    geo._check_last(o, (2,), "origin_xy")
    q = geo.quat_canonical(q)
    shift = jnp.concatenate([o, jnp.zeros_like(o[..., :1])], -1)
    return jnp.concatenate([p - shift, q], -1).astype(jnp.float32)


def decode_poses(poses: jax.Array, origin_xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Inverse of :func:`encode_poses`: world ``positions[..., 3]`` (m) and unit quaternions ``[..., 4]`` (w, x, y,
    z) of pose rows ``poses[..., 7]`` and ``origin_xy[..., 2]`` (broadcast). Quaternions are normalised (the noise
    model leaves them unnormalised); an all-zero row (misdetected) gives the identity."""
    p, o = geo._f(poses, "poses"), geo._f(origin_xy, "origin_xy")
    geo._check_last(p, (POSE_DIM,), "poses")
    geo._check_last(o, (2,), "origin_xy")
    pos = p[..., :3] + jnp.concatenate([o, jnp.zeros_like(o[..., :1])], -1)
    q = p[..., 3:]
    n = jnp.linalg.norm(q, axis=-1, keepdims=True)
    ident = jnp.asarray([1.0, 0.0, 0.0, 0.0], q.dtype)
    return pos, jnp.where(n > 1e-12, q / jnp.maximum(n, 1e-12), ident)


def init_ee_history(ee_pose: jax.Array) -> jax.Array:
    """History ``[..., 5, 7]`` holding only ``ee_pose[..., 7]`` (newest last, zeros before)."""
    ee_pose = jnp.asarray(ee_pose, jnp.float32)
    geo._check_last(ee_pose, (POSE_DIM,), "ee_pose")
    zeros = jnp.zeros((*ee_pose.shape[:-1], HISTORY - 1, POSE_DIM), jnp.float32)
    return jnp.concatenate([zeros, ee_pose[..., None, :]], -2)


def push_ee_history(history: jax.Array, ee_pose: jax.Array) -> jax.Array:
    """Drop the oldest entry of ``history[..., 5, 7]`` and append ``ee_pose[..., 7]`` as the newest (last)."""
    history, ee_pose = jnp.asarray(history, jnp.float32), jnp.asarray(ee_pose, jnp.float32)
    geo._check_last(history, (HISTORY, POSE_DIM), "history")
    geo._check_last(ee_pose, (POSE_DIM,), "ee_pose")
    return jnp.concatenate([history[..., 1:, :], ee_pose[..., None, :]], -2)


def sample_noise_params(key: jax.Array, shape=()) -> tuple[jax.Array, jax.Array]:
    """Noise-training draw ``(noise_scale, miss_threshold)`` of ``shape``: one uniform u gives both,
    ``s = 1 + 4u`` in [1, 5) and ``miss = 0.2 + 0.8u`` in [0.2, 1.0)."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    u = _flat(jax.random.uniform, key, shape)
    return 1.0 + 4.0 * u, 0.2 + 0.8 * u


def detect(key: jax.Array, labels: jax.Array, poses: jax.Array, flags: jax.Array, valid: jax.Array,
           visibility: jax.Array, noise_scale: jax.Array | float, miss_threshold: jax.Array | float):
    """Noisy detections of the objects (applied once at reset to make the ``*_init`` arrays).

    labels (..., 8, 7), poses (..., 8, 7), flags (..., 8), valid (..., 8) bool, visibility (..., 8) in [0, 1];
    noise_scale s and miss_threshold broadcast against the batch shape ``...``. Rows with
    ``visibility < miss_threshold`` are zeroed (label, pose, flag) and marked invalid; detected rows get
    N(0, (0.01 s)^2) on each position axis and N(0, (0.03 s)^2) on each quaternion component (no
    renormalisation). Returns ``(labels, poses, flags, valid)``. s = 0 and miss = 0 return the inputs.
    """
    labels, poses = jnp.asarray(labels, jnp.float32), jnp.asarray(poses, jnp.float32)
    flags, valid, vis = jnp.asarray(flags, jnp.float32), jnp.asarray(valid, bool), jnp.asarray(visibility)
    geo._check_last(labels, (N_OBJECTS, N_CLASSES), "labels")
    geo._check_last(poses, (N_OBJECTS, POSE_DIM), "poses")
    for name, x in (("flags", flags), ("valid", valid), ("visibility", vis)):
        geo._check_last(x, (N_OBJECTS,), name)
    s = jnp.asarray(noise_scale, jnp.float32)[..., None, None]
    miss = jnp.asarray(miss_threshold, jnp.float32)[..., None]
    std = jnp.asarray([POS_NOISE_STD] * 3 + [QUAT_NOISE_STD] * 4, jnp.float32)
    noisy = poses + s * std * _flat(jax.random.normal, key, poses.shape, dtype=jnp.float32)
    seen = valid & ~(vis < miss)
    keep = seen[..., None].astype(jnp.float32)
    return labels * keep, noisy * keep, flags * seen, seen


def make_observation(key: jax.Array, class_ids: jax.Array, positions: jax.Array, quats: jax.Array,
                     target: jax.Array, visibility: jax.Array, tip_pos: jax.Array, tip_quat: jax.Array,
                     heightmap: jax.Array, maskmap: jax.Array, noise_scale: jax.Array | float = 0.0,
                     miss_threshold: jax.Array | float = 0.0, present: jax.Array | None = None) -> Observation:
    """Observation at reset (right after the grasp) for one pile or a batch of them.

    class_ids (..., 8) YCB ids; positions (..., 8, 3) world m; quats (..., 8, 4) (w, x, y, z); target (...) int
    index of the grasped object; visibility (..., 8); tip_pos (..., 3), tip_quat (..., 4) the post-grasp tip pose
    (its xy becomes ``origin_xy``); heightmap, maskmap (..., 128, 128); noise_scale / miss_threshold as in
    :func:`detect` (0 = ground truth); present (..., 8) bool rows that hold an object (default all).
    """
    tip_pos = geo._f(tip_pos, "tip_pos")
    geo._check_last(tip_pos, (3,), "tip_pos")
    origin = tip_pos[..., :2].astype(jnp.float32)
    labels = class_one_hot(class_ids)
    poses = encode_poses(positions, quats, origin[..., None, :])
    flags = jax.nn.one_hot(jnp.asarray(target), N_OBJECTS, dtype=jnp.float32)
    valid = jnp.ones(flags.shape, bool) if present is None else jnp.asarray(present, bool)
    labels, poses, flags = labels * valid[..., None], poses * valid[..., None], flags * valid
    l0, p0, f0, v0 = detect(key, labels, poses, flags, valid, visibility, noise_scale, miss_threshold)
    ee = init_ee_history(encode_poses(tip_pos, tip_quat, origin))
    obs = Observation(labels, poses, flags, valid, l0, p0, f0, v0, ee, jnp.asarray(heightmap, jnp.float32),
                      jnp.asarray(maskmap), origin)
    return obs.check()


STEP_FIELDS = ("object_poses", "ee_poses")  # the only fields update_observation changes; the rest are per episode


def update_observation(obs: Observation, positions: jax.Array, quats: jax.Array, tip_pos: jax.Array,
                       tip_quat: jax.Array) -> Observation:
    """Observation after a step: current true object poses (positions (..., 8, 3), quats (..., 8, 4), world) and
    the new tip pose pushed onto the history; ``*_init``, heightmap and maskmap are kept (static per episode)."""
    origin = obs.origin_xy
    valid = obs.object_valid[..., None]
    poses = encode_poses(positions, quats, origin[..., None, :]) * valid
    ee = push_ee_history(obs.ee_poses, encode_poses(tip_pos, tip_quat, origin))
    return dataclasses.replace(obs, object_poses=poses, ee_poses=ee).check()


def random_observation(key: jax.Array, batch_shape=(), noise_scale: float = 0.0,
                       miss_threshold: float = 0.0) -> Observation:
    """A random but well-formed observation (random classes, poses in a 0.4 m box, random heightmap and target
    mask), for tests and benchmarks; not a physically settled pile. Jit-compiled once per batch shape."""
    batch_shape = (batch_shape,) if isinstance(batch_shape, int) else tuple(batch_shape)
    return _random_observation(key, batch_shape, jnp.float32(noise_scale), jnp.float32(miss_threshold))


@functools.partial(jax.jit, static_argnums=1)
def _random_observation(key, batch_shape, noise_scale, miss_threshold) -> Observation:
    ks = jax.random.split(key, 8)
    K = N_OBJECTS
    cls = jnp.asarray(CLASS_IDS)[_flat(jax.random.randint, ks[0], (*batch_shape, K), minval=0, maxval=N_CLASSES)]
    lo, hi = jnp.asarray([0.3, -0.2, 0.0]), jnp.asarray([0.7, 0.2, 0.3])
    pos = lo + (hi - lo) * _flat(jax.random.uniform, ks[1], (*batch_shape, K, 3))
    quat = _flat(jax.random.normal, ks[2], (*batch_shape, K, 4))  # normalised Gaussian: uniform on SO(3)
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    target = _flat(jax.random.randint, ks[3], batch_shape, minval=0, maxval=K)
    vis = _flat(jax.random.uniform, ks[4], (*batch_shape, K))
    tip = jnp.take_along_axis(pos, target[..., None, None], axis=-2)[..., 0, :] + jnp.asarray([0, 0, 0.05])
    tip_quat = jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0, 0.0]), (*batch_shape, 4))  # pointing down
    S = HEIGHTMAP_SIZE
    hm = 0.05 + 0.3 * _flat(jax.random.uniform, ks[5], (*batch_shape, S, S))
    mask = _flat(jax.random.uniform, ks[6], (*batch_shape, S, S)) < 0.05
    return make_observation(ks[7], cls, pos, quat, target, vis, tip, tip_quat, hm, mask, noise_scale, miss_threshold)
