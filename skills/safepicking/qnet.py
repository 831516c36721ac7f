"""SafePicking Q networks (thesis ch. 4, design section 2) in Flax linen, like ``mf.posenet``.

Every network maps a batch of :class:`~skills.safepicking.observation.Observation` (batch shape ``(B,)``) to
``Q[B, 486, 2]``: ``Q[b, m, f]`` scores motion ``actions.MOTIONS[m]`` (m, rad; fed to the network as these raw
numbers) with terminate flag ``f`` (see ``skills.safepicking.actions`` for the layout).
Given ``motion`` (B,) integer indices, a network scores only each state's own motion and returns ``Q[B, 2]``
(equal to ``Q_all[arange(B), motion]`` up to float rounding; dropout masks differ, being drawn for other
shapes). The learner's online forward needs only the taken action's Q, and the transformer is 486x less work
then: with the backward pass over all 486 motions, a batch-128 update of fusion_net took 17 s on a 2-core CPU,
mostly that backward pass (13.6 s); the target network still scores all motions (the max).

Models (names as in the authors' code)
-------------------------------------
``fusion_net`` ("Pose+Raw", 70,686 parameters)
    Conv encoder on 2 channels (heightmap in m, target mask): 5 x [3x3 conv, pad 1 -> ReLU -> 2x2 max-pool] with
    4/8/16/24/32 channels (128 -> 4 px), 3x3 conv 64 + ReLU, 4x4 average pool -> 64 -> FC 32 + ReLU, computed
    once per state. Object token = [one-hot 7, pose 7, flag 1, flattened ee history 35, action 6] = 56 from the
    ``*_init`` (noisy, reset-time) arrays -> FC 32 + ReLU. The action is in every token, so a state is scored as
    486 sets of 8 tokens. [image 32, token 32] -> FC 32 + ReLU -> Transformer encoder -> masked mean over the
    objects -> Linear 32 -> 2.
``openloop_pose_net`` ("Pose-only", 36,066 parameters)
    The 56-d token branch only (``*_init`` arrays, ee history) -> the same transformer -> masked mean -> 2.
``closedloop_pose_net`` (35,170 parameters)
    Tokens of 28 = [one-hot 7, current true pose 7, flag 7, last ee pose 7, action 6] -> transformer -> mean -> 2.
``conv_net`` ("Raw-only", 36,030 parameters)
    [conv features 64, action 6, flattened ee history 35] -> MLP 32-32-32 (ReLU) -> 2.

Transformer: PyTorch ``nn.TransformerEncoderLayer`` semantics -- post-LN (``x = LN(x + Drop(MHA(x)))``,
``x = LN(x + Drop(W2 Drop(ReLU(W1 x))))``), LayerNorm eps 1e-5, 4 layers, d_model 32, 4 heads, FFN 64,
dropout 0.1 (also on the attention weights), no positional encoding, no final norm. The key-padding mask is the
observation's validity mask (``object_valid_init``, or ``object_valid`` for the closed-loop net): masked objects
receive zero attention weight and are left out of the mean, so their token values do not change Q. Dropout is
active only with ``train=True`` (the learner), which needs a ``'dropout'`` rng.

Differences from the authors' PyTorch code (documented choices): flax's default initialisers (LeCun normal
kernels, zero biases) instead of PyTorch's; a state with no valid object at all (everything misdetected) gives a
zero mean feature (Q = output bias) instead of PyTorch's NaN.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from mf import learning
from mf.learning import count_params
from skills.safepicking import actions as A
from skills.safepicking import observation as O

__all__ = ["MODELS", "QNetConfig", "ConvEncoder", "TransformerEncoder", "FusionNet", "PoseNet", "ConvNet",
           "make_qnet", "init_params", "make_q_fn", "count_params"]

MODELS = ("fusion_net", "openloop_pose_net", "closedloop_pose_net", "conv_net")


@dataclasses.dataclass(frozen=True)
class QNetConfig:
    """Network hyper-parameters (defaults = the authors'); hashable."""

    model: str = "fusion_net"
    d_model: int = 32
    n_heads: int = 4
    d_ff: int = 64
    n_layers: int = 4
    dropout: float = 0.1

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unknown Q-network model {self.model!r}; expected one of {MODELS}")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")


def _check_obs(obs: O.Observation) -> int:
    if not isinstance(obs, O.Observation):
        raise ValueError(f"expected an Observation, got {type(obs).__name__}")
    obs.check()
    if len(obs.batch_shape) != 1:
        raise ValueError(f"Q networks take a batch of observations with batch shape (B,), got {obs.batch_shape}; "
                         "add or flatten leading dimensions first")
    return obs.batch_shape[0]


def _motions() -> jax.Array:
    return jnp.asarray(A.MOTIONS)  # (486, 6)


class ConvEncoder(nn.Module):
    """(B, 128, 128) heightmap (m) + target mask -> (B, 64) features."""

    @nn.compact
    def __call__(self, heightmap: jax.Array, maskmap: jax.Array) -> jax.Array:
        x = jnp.stack([heightmap.astype(jnp.float32), maskmap.astype(jnp.float32)], -1)  # (B, H, W, 2)
        for i, c in enumerate((4, 8, 16, 24, 32)):
            x = nn.relu(nn.Conv(c, (3, 3), padding=1, name=f"conv{i}")(x))
            x = nn.max_pool(x, (2, 2), (2, 2))
        x = nn.relu(nn.Conv(64, (3, 3), padding=1, name="conv5")(x))  # (B, 4, 4, 64)
        return jnp.mean(x, axis=(1, 2))  # 4x4 average pool


class _EncoderLayer(nn.Module):
    d_model: int
    n_heads: int
    d_ff: int
    dropout: float

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array, train: bool) -> jax.Array:
        det = not train
        a = nn.MultiHeadDotProductAttention(num_heads=self.n_heads, qkv_features=self.d_model,
                                            out_features=self.d_model, dropout_rate=self.dropout, name="attn")(
            x, mask=mask, deterministic=det)
        x = nn.LayerNorm(epsilon=1e-5, name="norm1")(x + nn.Dropout(self.dropout)(a, deterministic=det))
        h = nn.relu(nn.Dense(self.d_ff, name="linear1")(x))
        h = nn.Dense(self.d_model, name="linear2")(nn.Dropout(self.dropout)(h, deterministic=det))
        return nn.LayerNorm(epsilon=1e-5, name="norm2")(x + nn.Dropout(self.dropout)(h, deterministic=det))


class TransformerEncoder(nn.Module):
    """Post-LN transformer encoder over tokens ``x[..., K, d]`` with key-padding mask ``valid[..., K]`` bool,
    followed by the masked mean over the K tokens -> ``[..., d]``."""

    cfg: QNetConfig

    @nn.compact
    def __call__(self, x: jax.Array, valid: jax.Array, train: bool) -> jax.Array:
        c = self.cfg
        valid = jnp.broadcast_to(valid, x.shape[:-1])
        mask = valid[..., None, None, :]  # (..., heads=1, q=1, k): keys only, like PyTorch's key_padding_mask
        for i in range(c.n_layers):
            x = _EncoderLayer(c.d_model, c.n_heads, c.d_ff, c.dropout, name=f"layer{i}")(x, mask, train)
        w = valid[..., None].astype(x.dtype)
        return jnp.sum(x * w, axis=-2) / jnp.maximum(jnp.sum(w, axis=-2), 1.0)


def _object_features(labels, poses, flags, ee) -> jax.Array:
    """(B, 8, 7), (B, 8, 7), (B, 8), ee (B, E) -> (B, 8, 15 + E)."""
    B, K = flags.shape
    ee = jnp.broadcast_to(ee[:, None, :], (B, K, ee.shape[-1]))
    return jnp.concatenate([labels, poses, flags[..., None], ee], -1).astype(jnp.float32)


def _motion_rows(B: int, motion: jax.Array | None) -> jax.Array:
    """The motions a forward scores: all 486 (``motion`` None) -> (B, 486, 6); ``motion (B,)`` int indices ->
    (B, 1, 6), each state's own motion."""
    M = _motions()
    if motion is None:
        return jnp.broadcast_to(M[None], (B,) + M.shape)
    motion = jnp.asarray(motion)
    if motion.shape != (B,) or not jnp.issubdtype(motion.dtype, jnp.integer):
        raise ValueError(f"motion must be (B,) = ({B},) integer indices into the {A.N_MOTIONS} motions, got shape "
                         f"{motion.shape} dtype {motion.dtype}")
    return M[motion][:, None, :]


def _with_actions(feat: jax.Array, motions: jax.Array) -> jax.Array:
    """(B, 8, F) object features, motions (B, Mq, 6) -> (B, Mq, 8, F + 6) tokens, the motion in every token."""
    B, K, F = feat.shape
    Mq = motions.shape[1]
    return jnp.concatenate([jnp.broadcast_to(feat[:, None], (B, Mq, K, F)),
                            jnp.broadcast_to(motions[:, :, None, :], (B, Mq, K, 6))], -1)


def _squeeze(q: jax.Array, motion: jax.Array | None) -> jax.Array:
    return q if motion is None else q[:, 0]


class FusionNet(nn.Module):
    """"Pose+Raw": conv features of the heightmap fused into every object token.
    ``(obs (B,), train, motion) -> (B, 486, 2)``, or ``(B, 2)`` for ``motion (B,)`` (see the module docstring)."""

    cfg: QNetConfig = QNetConfig()

    @nn.compact
    def __call__(self, obs: O.Observation, train: bool = False, motion: jax.Array | None = None) -> jax.Array:
        B = _check_obs(obs)
        d = self.cfg.d_model
        img = nn.relu(nn.Dense(d, name="img_fc")(ConvEncoder(name="conv")(obs.heightmap, obs.maskmap)))  # (B, d)
        ee = obs.ee_poses.reshape(B, -1)
        tok = _with_actions(_object_features(obs.object_labels_init, obs.object_poses_init, obs.grasp_flags_init, ee),
                            _motion_rows(B, motion))
        tok = nn.relu(nn.Dense(d, name="token_fc")(tok))  # (B, Mq, 8, d)
        img = jnp.broadcast_to(img[:, None, None, :], tok.shape)
        h = nn.relu(nn.Dense(d, name="fuse_fc")(jnp.concatenate([img, tok], -1)))
        h = TransformerEncoder(self.cfg, name="transformer")(h, obs.object_valid_init[:, None, :], train)
        return _squeeze(nn.Dense(A.N_FLAGS, name="out")(h), motion)  # (B, 486, 2) or (B, 2)


class PoseNet(nn.Module):
    """"Pose-only": object tokens only. Open loop (default): ``*_init`` arrays + ee history (56-d tokens);
    closed loop: current true poses + last ee pose (28-d tokens). ``(obs (B,), train, motion) -> (B, 486, 2)``,
    or ``(B, 2)`` for ``motion (B,)``."""

    cfg: QNetConfig = QNetConfig(model="openloop_pose_net")
    closed_loop: bool = False

    @nn.compact
    def __call__(self, obs: O.Observation, train: bool = False, motion: jax.Array | None = None) -> jax.Array:
        B = _check_obs(obs)
        if self.closed_loop:
            feat = _object_features(obs.object_labels, obs.object_poses, obs.grasp_flags, obs.ee_poses[:, -1])
            valid = obs.object_valid
        else:
            feat = _object_features(obs.object_labels_init, obs.object_poses_init, obs.grasp_flags_init,
                                    obs.ee_poses.reshape(B, -1))
            valid = obs.object_valid_init
        tok = nn.relu(nn.Dense(self.cfg.d_model, name="token_fc")(_with_actions(feat, _motion_rows(B, motion))))
        h = TransformerEncoder(self.cfg, name="transformer")(tok, valid[:, None, :], train)
        return _squeeze(nn.Dense(A.N_FLAGS, name="out")(h), motion)


class ConvNet(nn.Module):
    """"Raw-only": [conv features 64, action 6, ee history 35] -> MLP 32-32-32 -> 2.
    ``(obs (B,), train, motion) -> (B, 486, 2)``, or ``(B, 2)`` for ``motion (B,)``."""

    cfg: QNetConfig = QNetConfig(model="conv_net")

    @nn.compact
    def __call__(self, obs: O.Observation, train: bool = False, motion: jax.Array | None = None) -> jax.Array:
        del train  # no dropout in this model
        B = _check_obs(obs)
        f = ConvEncoder(name="conv")(obs.heightmap, obs.maskmap)  # (B, 64), once per state
        ee = obs.ee_poses.reshape(B, -1).astype(jnp.float32)
        M = _motion_rows(B, motion)
        Mq = M.shape[1]
        x = jnp.concatenate([jnp.broadcast_to(f[:, None], (B, Mq, f.shape[-1])), M,
                             jnp.broadcast_to(ee[:, None], (B, Mq, ee.shape[-1]))], -1)  # (B, Mq, 105)
        for i in range(3):
            x = nn.relu(nn.Dense(self.cfg.d_model, name=f"fc{i}")(x))
        return _squeeze(nn.Dense(A.N_FLAGS, name="out")(x), motion)


def make_qnet(cfg: QNetConfig | str) -> nn.Module:
    """The flax module of ``cfg.model`` (a config or just a model name)."""
    cfg = QNetConfig(model=cfg) if isinstance(cfg, str) else cfg
    if cfg.model == "fusion_net":
        return FusionNet(cfg)
    if cfg.model == "conv_net":
        return ConvNet(cfg)
    return PoseNet(cfg, closed_loop=cfg.model == "closedloop_pose_net")


def init_params(model: nn.Module, key: jax.Array, obs: O.Observation | None = None):
    """Initial parameters for ``model`` with the distributions of flax's defaults, drawn on the host.

    Shapes come from ``jax.eval_shape`` of the flax init (``obs`` an example batch, default one random
    observation); kernels are truncated-normal LeCun (variance 1 / fan_in, fan_in = the input axes, as flax's
    ``Dense``/``DenseGeneral``/``Conv``), biases 0, LayerNorm scales 1. Same reason as ``mf.posenet.init_params``:
    XLA's CPU compile of the jitted flax init (threefry over many small kernel shapes) takes minutes on a small CPU,
    this takes milliseconds. Deterministic in ``key``.
    """
    if obs is None:
        obs = O.random_observation(jax.random.PRNGKey(0), (1,))
    _check_obs(obs)
    shapes = jax.eval_shape(lambda k, o: model.init(k, o, train=False), key, obs)

    def attention(rng, names, shape, dtype):  # q/k/v kernels are (d_in, heads, head_dim): fan_in is the first axis
        return learning.lecun_normal_host(rng, shape, shape[0], dtype) if names[-2] in ("query", "key", "value") else None

    return learning.init_params_on_host(shapes, key, attention)


def make_q_fn(model: nn.Module) -> Callable[..., jax.Array]:
    """``q_fn(params, obs, key, train, motion=None) -> Q (B, 486, 2)``, or ``Q (B, 2)`` of each state's own motion
    for ``motion (B,)`` int: the form ``skills.safepicking.dqn`` takes (``key`` feeds dropout when ``train``; it
    may be None when not training, or for a model without dropout)."""

    def q_fn(params, obs: O.Observation, key: jax.Array | None = None, train: bool = False,
             motion: jax.Array | None = None) -> jax.Array:
        rngs = {"dropout": key} if train and key is not None else {}
        return model.apply(params, obs, train=train, motion=motion, rngs=rngs)

    return q_fn
