"""ReorientBot's learned scorers (Flax linen): the pose model and the waypoint model, their losses and batched scoring.

Architecture (authors' design, ``pickable_train.py`` / ``reorientable_train.py``), shared by both models:

* Heightmap encoder: (B, 128, 128) heightmap (absolute world z in m, 0 where empty; 4 mm/px centred on the pile)
  -> six 3x3 convolutions (stride 1, padding 1) with 4, 8, 16, 24, 32, 64 channels and ReLU; a 2x max-pool after each
  of the first five (128 -> 4 px), then a 4x average pool -> (B, 64).
* Inputs concatenated to 91 = 64 + 7 + 7 + 6 + 7:
  heightmap feature (64); target class one-hot (7, order ``CLASS_IDS`` = [2, 3, 5, 11, 12, 15, 16]); target's
  initial pose (7: world xyz + quaternion); per query the grasp (6: grasp point in the object frame and the point
  1 m along the tool's z axis in the object frame, :func:`grasp_input`); per query the reorient pose (7).
* MLP 91 -> 128 -> 128 -> 128 with ReLU (the first layer as :class:`SplitDense`: the same parameters as a Dense
  over the concatenation, applied to the parts before they are broadcast, so that N poses x G grasps cost an
  (N + G)-row product there).
* Pose model ("pickable" in the authors' code): Linear -> 1 logit; probability that a goal grasp is executable after
  the object settles at the reorient pose; binary cross-entropy.
* Waypoint model ("reorientable"): Linear -> 3 logits (graspable, placable, reorientable), binary cross-entropy, and
  Linear -> 1 trajectory length (rad), smooth-L1 (Huber, beta = 1) on the positives only; total loss
  ``lambda1 * BCE + lambda2 * smooth-L1`` with lambda1 = lambda2 = 1.

Inference (``reorient_dynamic.py``): :func:`score_reorient_poses` scores every reorient pose x goal grasp with the
pose model and averages over the grasps; :func:`select_poses` keeps the poses above the first threshold in
0.9, 0.81, ..., 0.1 (``linspace(0.9, 0.1, 10)``) that leaves more than 100 and samples at most 1000 of them;
:func:`score_waypoints` scores pile grasp x pose pairs with the waypoint model, score = product of the three
probabilities. The heightmap is encoded once per call; the MLP runs over the queries in chunks (``chunk``).

Differences from the design: quaternions are (w, x, y, z) (the project's convention; the design feeds x, y, z, w;
a network trained here is consistent with itself); the models return logits (probabilities are their sigmoid) so
the losses use the numerically stable ``optax.sigmoid_binary_cross_entropy``; "positives" for the length loss are
the samples whose three labels are all 1 (a found transport path implies the grasp and place IKs succeeded in the
design's label generation). Parameter counts: 75,353 (pose model), 75,740 (waypoint model).

Shapes: B batch of samples; in scoring, G grasps, N poses. Units: m, rad.
"""

from __future__ import annotations

import functools

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mf import learning

CLASS_IDS = (2, 3, 5, 11, 12, 15, 16)  # one-hot order (YCB-Video ids)
HEIGHTMAP_SIZE = 128
ENCODER_CHANNELS = (4, 8, 16, 24, 32, 64)
MLP_WIDTHS = (128, 128, 128)
IN_DIM = 64 + len(CLASS_IDS) + 7 + 6 + 7  # 91
WAYPOINT_HEADS = ("graspable", "placable", "reorientable")


def class_one_hot(class_ids) -> np.ndarray:
    """(..., 7) float32 one-hot of YCB-Video class ids in ``CLASS_IDS`` order; ValueError for any other id."""
    ids = np.asarray(class_ids)
    lut = {c: i for i, c in enumerate(CLASS_IDS)}
    bad = sorted({int(c) for c in ids.ravel()} - set(lut))
    if bad:
        raise ValueError(f"class id(s) {bad} are not ReorientBot classes; valid ids: {list(CLASS_IDS)}")
    idx = np.vectorize(lambda c: lut[int(c)], otypes=[np.int64])(ids) if ids.size else ids.astype(np.int64)
    return np.eye(len(CLASS_IDS), dtype=np.float32)[idx]


def grasp_input(T_obj_grasp: jax.Array) -> jax.Array:
    """(..., 6) grasp features from grasp poses (..., 4, 4) in the object frame: the point and point + tool z (1 m)."""
    chex.assert_axis_dimension(T_obj_grasp, -1, 4)
    p = T_obj_grasp[..., :3, 3]
    return jnp.concatenate([p, p + T_obj_grasp[..., :3, 2]], -1)


class HeightmapEncoder(nn.Module):
    """(B, H, W) or (B, H, W, 1) heightmap -> (B, 64). H = W = 128 (any multiple of 128 / 32 * 4 also works)."""

    @nn.compact
    def __call__(self, x):
        if x.ndim == 3:
            x = x[..., None]
        chex.assert_rank(x, 4)
        if x.shape[1] % 128 or x.shape[2] % 128 or x.shape[3] != 1:
            raise ValueError(f"heightmap must be (B, 128k, 128k[, 1]), got {x.shape}")
        for i, c in enumerate(ENCODER_CHANNELS):
            x = nn.relu(nn.Conv(c, (3, 3), padding=1, name=f"conv{i}")(x))
            if i < 5:
                x = nn.max_pool(x, (2, 2), (2, 2))
        x = nn.avg_pool(x, (4, 4), (4, 4))  # (B, H / 128, W / 128, 64)
        return jnp.mean(x, axis=(1, 2))


class SplitDense(nn.Module):
    """``nn.Dense`` over the concatenation of ``parts``, computed without building it.

    ``SplitDense(f)(parts)`` equals ``nn.Dense(f)(concatenate(broadcast(parts), -1))`` and has the same parameters
    (``kernel`` (sum of the parts' widths, f), ``bias`` (f,), flax's default initializers), so checkpoints of either
    load in the other. Each part is multiplied by its rows of the kernel at its own shape and the products are summed
    with broadcasting: in scoring, N poses x G grasps, the (N, G, 91) input is never built and the matrix product
    runs on N + G rows instead of N x G (written by hand because flax has no broadcasting Dense over split inputs).
    parts: arrays (..., d_i) whose leading shapes broadcast -> (broadcast shape, f)."""

    features: int

    @nn.compact
    def __call__(self, parts):
        dims = [x.shape[-1] for x in parts]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (sum(dims), self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        y, start = bias, 0
        for x, d in zip(parts, dims):
            y = y + jnp.dot(x, kernel[start:start + d])
            start += d
        return y


class _Scorer(nn.Module):
    """Encoder + MLP trunk; ``encode`` and ``head`` can be applied separately (``method=``) for batched scoring."""

    def setup(self):
        self.encoder = HeightmapEncoder()
        self.fc0 = SplitDense(MLP_WIDTHS[0])
        self.mlp = [nn.Dense(w, name=f"fc{i}") for i, w in enumerate(MLP_WIDTHS) if i > 0]

    def encode(self, heightmap):
        return self.encoder(heightmap)

    def trunk(self, feat, class_onehot, init_pose, grasp, pose):
        """All inputs broadcast over leading dims: feat (..., 64), class_onehot (..., 7), init_pose (..., 7),
        grasp (..., 6), pose (..., 7) -> (..., 128)."""
        parts = (feat, class_onehot, init_pose, grasp, pose)
        for x, d, n in zip(parts, (64, len(CLASS_IDS), 7, 6, 7), ("feat", "class_onehot", "init_pose", "grasp", "pose")):
            if x.shape[-1] != d:
                raise ValueError(f"{n} must have last dimension {d}, got shape {x.shape}")
        shape = jnp.broadcast_shapes(*(x.shape[:-1] for x in parts))
        h = nn.relu(self.fc0(parts))  # the first layer on the parts (SplitDense): no (..., 91) concatenation
        h = jnp.broadcast_to(h, (*shape, h.shape[-1]))
        for layer in self.mlp:
            h = nn.relu(layer(h))
        return h


class PoseModel(_Scorer):
    """``apply(params, heightmap (B, 128, 128), class_onehot (B, 7), init_pose (B, 7), grasp (B, 6), pose (B, 7))``
    -> logit (B,) that the goal grasp is executable after the object settles at ``pose``."""

    def setup(self):
        super().setup()
        self.out = nn.Dense(1, name="out")

    def head(self, feat, class_onehot, init_pose, grasp, pose):
        return self.out(self.trunk(feat, class_onehot, init_pose, grasp, pose))[..., 0]

    def __call__(self, heightmap, class_onehot, init_pose, grasp, pose):
        return self.head(self.encode(heightmap), class_onehot, init_pose, grasp, pose)


class WaypointModel(_Scorer):
    """Same inputs (grasp = a pile grasp) -> (logits (B, 3) graspable / placable / reorientable, length (B,) rad)."""

    def setup(self):
        super().setup()
        self.out = nn.Dense(3, name="out")
        self.out_length = nn.Dense(1, name="out_length")

    def head(self, feat, class_onehot, init_pose, grasp, pose):
        h = self.trunk(feat, class_onehot, init_pose, grasp, pose)
        return self.out(h), self.out_length(h)[..., 0]

    def __call__(self, heightmap, class_onehot, init_pose, grasp, pose):
        return self.head(self.encode(heightmap), class_onehot, init_pose, grasp, pose)


def init_params(model: nn.Module, key: jax.Array, batch_size: int = 1):
    """Initial parameters of ``model`` (PoseModel or WaypointModel) with the distributions of flax's defaults
    (kernels truncated-normal LeCun, variance 1 / fan_in; biases 0), drawn on the host from a seed taken from ``key``.

    Shapes come from ``jax.eval_shape`` of the flax init; compiling the flax init itself (its threefry draws for the
    convolution kernels) takes over a minute on a small CPU, this takes milliseconds (as ``mf.posenet.init_params``)."""
    z = lambda d: jnp.zeros((batch_size, d), jnp.float32)
    hm = jnp.zeros((batch_size, HEIGHTMAP_SIZE, HEIGHTMAP_SIZE), jnp.float32)
    shapes = jax.eval_shape(model.init, key, hm, z(len(CLASS_IDS)), z(7), z(6), z(7))
    return learning.init_params_on_host(shapes, key)


count_params = learning.count_params


# --------------------------------------------------------------------------------------------------------------
# losses (pure)
# --------------------------------------------------------------------------------------------------------------


def pose_model_loss(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """Mean binary cross-entropy of logits (B,) against labels (B,) in {0, 1}."""
    chex.assert_equal_shape([logits, labels])
    return jnp.mean(optax.sigmoid_binary_cross_entropy(logits, labels.astype(logits.dtype)))


def waypoint_model_loss(
    logits: jax.Array, length: jax.Array, labels: jax.Array, length_true: jax.Array,
    lambda1: float = 1.0, lambda2: float = 1.0,
) -> tuple[jax.Array, dict]:
    """``lambda1 * BCE(logits (B, 3), labels (B, 3)) + lambda2 * smooth-L1(length (B,), length_true (B,))``.

    BCE: mean over samples and the three heads. Smooth-L1 (beta = 1): mean over the positives (all three labels 1);
    0 when the batch has none. Returns (loss, {"bce", "length", "n_pos"})."""
    chex.assert_shape(logits, (None, 3))
    chex.assert_equal_shape([logits, labels])
    chex.assert_equal_shape([length, length_true])
    chex.assert_shape(length, (logits.shape[0],))
    bce = jnp.mean(optax.sigmoid_binary_cross_entropy(logits, labels.astype(logits.dtype)))
    pos = jnp.all(labels > 0.5, axis=-1).astype(length.dtype)
    n_pos = jnp.sum(pos)
    huber = optax.huber_loss(length, length_true, delta=1.0)
    l_len = jnp.sum(huber * pos) / jnp.maximum(n_pos, 1.0)
    return lambda1 * bce + lambda2 * l_len, {"bce": bce, "length": l_len, "n_pos": n_pos}


# --------------------------------------------------------------------------------------------------------------
# batched scoring (inference)
# --------------------------------------------------------------------------------------------------------------


def _check_scene(heightmap, class_onehot, init_pose):
    chex.assert_rank(heightmap, 2)
    chex.assert_shape(class_onehot, (len(CLASS_IDS),))
    chex.assert_shape(init_pose, (7,))


def _chunked(f, poses: jax.Array, chunk: int):
    """Map ``f`` over ``poses`` (N, 7) in chunks of ``chunk`` rows (last chunk padded); results stacked on axis 0."""
    N = poses.shape[0]
    n_chunks = -(-N // chunk)
    pad = n_chunks * chunk - N
    p = jnp.concatenate([poses, jnp.broadcast_to(poses[:1], (pad, 7))], 0) if pad else poses
    out = jax.lax.map(f, p.reshape(n_chunks, chunk, 7))
    return jax.tree_util.tree_map(lambda x: x.reshape(n_chunks * chunk, *x.shape[2:])[:N], out)


@functools.partial(jax.jit, static_argnames=("chunk",))
def score_reorient_poses(params, heightmap, class_onehot, init_pose, goal_grasps, poses, chunk: int = 4096):
    """Pose-model probability per reorient pose, averaged over goal grasps.

    heightmap (128, 128); class_onehot (7,); init_pose (7,); goal_grasps (G, 6); poses (N, 7) -> (N,) in [0, 1]."""
    _check_scene(heightmap, class_onehot, init_pose)
    chex.assert_shape(goal_grasps, (None, 6))
    chex.assert_shape(poses, (None, 7))
    model = PoseModel()
    feat = model.apply(params, heightmap[None], method=PoseModel.encode)[0]

    def f(p):  # (c, 7) -> (c,)
        logit = model.apply(params, feat, class_onehot, init_pose, goal_grasps[None], p[:, None], method=PoseModel.head)
        return jnp.mean(jax.nn.sigmoid(logit), axis=1)

    return _chunked(f, poses, min(chunk, poses.shape[0]))


@functools.partial(jax.jit, static_argnames=("chunk",))
def score_waypoints(params, heightmap, class_onehot, init_pose, pile_grasps, poses, chunk: int = 256):
    """Waypoint-model scores of every pile grasp x reorient pose.

    pile_grasps (G, 6); poses (N, 7) -> (score (G, N) = product of the three probabilities, probs (G, N, 3),
    length (G, N) rad)."""
    _check_scene(heightmap, class_onehot, init_pose)
    chex.assert_shape(pile_grasps, (None, 6))
    chex.assert_shape(poses, (None, 7))
    model = WaypointModel()
    feat = model.apply(params, heightmap[None], method=WaypointModel.encode)[0]

    def f(p):  # (c, 7) -> (c, G, 3), (c, G)
        logits, length = model.apply(
            params, feat, class_onehot, init_pose, pile_grasps[None], p[:, None], method=WaypointModel.head
        )
        return jax.nn.sigmoid(logits), length

    probs, length = _chunked(f, poses, min(chunk, poses.shape[0]))
    probs, length = jnp.swapaxes(probs, 0, 1), jnp.swapaxes(length, 0, 1)
    return jnp.prod(probs, axis=-1), probs, length


def select_poses(scores: jax.Array, key: jax.Array, min_count: int = 100, max_count: int = 1000,
                 valid: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Indices of reorient poses to pass to the waypoint model (design's step 2).

    The first threshold t in ``linspace(0.9, 0.1, 10)`` with more than ``min_count`` poses of score >= t (the last one
    if none), then ``max_count`` of those drawn without replacement (uniformly, by ``key``). scores (N,), valid (N,)
    bool (pre-check mask; invalid poses never selected). Returns (idx (max_count,) int32, mask (max_count,) bool:
    False where fewer than ``max_count`` poses passed and the slot is padding)."""
    chex.assert_rank(scores, 1)
    ok = jnp.ones_like(scores, bool) if valid is None else valid
    thresholds = jnp.linspace(0.9, 0.1, 10)
    counts = jnp.sum((scores[None] >= thresholds[:, None]) & ok[None], axis=1)
    i = jnp.argmax(counts > min_count)
    i = jnp.where(jnp.any(counts > min_count), i, len(thresholds) - 1)
    keep = (scores >= thresholds[i]) & ok
    # random order among kept poses: kept ones get uniform keys in [0, 1), others 2; take the smallest
    u = jnp.where(keep, jax.random.uniform(key, scores.shape), 2.0)
    m = min(max_count, scores.shape[0])
    idx = jnp.argsort(u)[:m].astype(jnp.int32)
    return idx, keep[idx]
