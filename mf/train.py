"""Training of the pose network: augmentation, loss, jit-compiled train step, eval loss, parameter files.

Generic learning plumbing (optimizer, train state, checkpoints, metrics log, meshes) is in :mod:`mf.learning`;
the dataset glue (instance arrays, occupancy grids, class tables) in :mod:`mf.instances`.

* :func:`init_train_state`: a :class:`mf.learning.TrainState` of fresh (or given) pose-network parameters.
* :func:`augment` (pure, jit-safe): RGB colour jitter and blur, random mask truncation, point dropout, 3 mm point
  noise -- applied on the device inside the train step.
* :func:`train_step` (jitted, state donated): augmentation + forward + confidence-weighted ADD(-S) loss + Adam update.
  Static configs are hashable dataclasses, so one compiled step is shared by every caller with the same configs.
* :func:`export_params` / :func:`load_params`: bfloat16 parameter files split into parts of bounded size (to carry
  parameters off a GPU machine), loaded back as float32; a file of another network config raises ValueError.
"""

from __future__ import annotations

import dataclasses
import os

import chex
import jax
import jax.numpy as jnp
import optax

from mf import learning
from mf import posenet as pn
from mf.learning import TrainState



# ----------------------------------------------------------------------------------------------------------------
# Configs and state
# ----------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    enabled: bool = True
    brightness: float = 0.2  # multiplicative, uniform in [1 - b, 1 + b]
    contrast: float = 0.2
    saturation: float = 0.2
    blur_prob: float = 0.3  # Gaussian blur with sigma uniform in [0.3, blur_sigma_max] px
    blur_sigma_max: float = 1.5
    point_noise: float = 0.003  # metres, Gaussian std
    point_dropout: float = 0.1  # fraction of points dropped (replaced by copies of kept points)
    truncate_prob: float = 0.3  # cut a random side of the mask
    truncate_max: float = 0.5  # at most this fraction of the crop

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "enabled" and not (0.0 <= v):
                raise ValueError(f"augment.{f.name} must be >= 0, got {v}")
        if self.point_dropout >= 1 or self.truncate_max >= 1:
            raise ValueError("augment.point_dropout and augment.truncate_max must be < 1")


@dataclasses.dataclass(frozen=True)
class LossSettings:
    lambda_conf: float = pn.LAMBDA_CONF
    adds_batch: int = 4


def init_train_state(model_cfg: pn.PoseNetConfig, opt_cfg: learning.OptimConfig, key: jax.Array, batch: pn.PoseBatch,
                     params=None) -> TrainState:
    """Fresh state (new parameters unless ``params`` is given, e.g. loaded with :func:`load_params`)."""
    if params is None:
        params = pn.init_params(model_cfg, key, batch)
    return learning.make_train_state(params, learning.make_optimizer(opt_cfg))


# ----------------------------------------------------------------------------------------------------------------
# Augmentation
# ----------------------------------------------------------------------------------------------------------------


def _blur(img: jax.Array, sigma: jax.Array) -> jax.Array:
    """Separable 5-tap Gaussian blur. img (S, S, 3) float, sigma () px."""
    k = jnp.arange(-2, 3, dtype=img.dtype)
    w = jnp.exp(-0.5 * (k / jnp.maximum(sigma, 1e-3)) ** 2)
    w = w / jnp.sum(w)
    pad = jnp.pad(img, ((2, 2), (2, 2), (0, 0)), mode="edge")
    S0, S1 = img.shape[:2]
    rows = sum(w[i] * pad[i : i + S0, 2 : 2 + S1] for i in range(5))
    pad = jnp.pad(rows, ((0, 0), (2, 2), (0, 0)), mode="edge")
    return sum(w[i] * pad[:, i : i + S1] for i in range(5))


def _augment_one(aug: AugmentConfig, rgb, pix, points, key):
    S = rgb.shape[0]
    P = points.shape[0]
    k = jax.random.split(key, 10)
    img = rgb.astype(jnp.float32) / 255.0 if rgb.dtype == jnp.uint8 else rgb.astype(jnp.float32)
    mask = jnp.any(img > 0, axis=-1)  # instance mask of the masked crop

    # colour: brightness, contrast, saturation (within the mask), then blur
    u = jax.random.uniform(k[0], (3,), minval=-1.0, maxval=1.0)
    img = img * (1.0 + aug.brightness * u[0])
    m = mask[..., None].astype(jnp.float32)
    mean = jnp.sum(img * m) / jnp.maximum(3.0 * jnp.sum(m), 1.0)
    img = (img - mean) * (1.0 + aug.contrast * u[1]) + mean
    gray = jnp.mean(img, axis=-1, keepdims=True)
    img = (img - gray) * (1.0 + aug.saturation * u[2]) + gray
    sigma = jax.random.uniform(k[1], (), minval=0.3, maxval=max(aug.blur_sigma_max, 0.3))
    img = jnp.where(jax.random.uniform(k[2]) < aug.blur_prob, _blur(img, sigma), img)

    # random mask truncation: cut rows/cols from one side of the crop
    side = jax.random.randint(k[3], (), 0, 4)
    frac = jax.random.uniform(k[4], (), maxval=aug.truncate_max)
    r = jnp.arange(S, dtype=jnp.float32)[:, None] / S
    c = jnp.arange(S, dtype=jnp.float32)[None, :] / S
    cut = jnp.select([side == 0, side == 1, side == 2], [r < frac, r >= 1 - frac, c < frac], c >= 1 - frac)
    cut = cut & (jax.random.uniform(k[5]) < aug.truncate_prob)
    keep_pix = mask & ~cut
    keep_pt = keep_pix[pix[:, 0], pix[:, 1]] | ~mask[pix[:, 0], pix[:, 1]]  # points off the mask are not cut
    truncate_ok = jnp.sum(keep_pt) >= max(1, P // 4)  # never cut away most of the object
    keep_pix = jnp.where(truncate_ok, keep_pix, mask)
    keep_pt = jnp.where(truncate_ok, keep_pt, True)
    img = jnp.clip(img, 0.0, 1.0) * keep_pix[..., None]

    # point dropout + replacement by copies of kept points (P stays fixed)
    keep_pt = keep_pt & (jax.random.uniform(k[6], (P,)) >= aug.point_dropout)
    keep_pt = jnp.where(jnp.any(keep_pt), keep_pt, True)
    src = jax.random.categorical(k[7], jnp.where(keep_pt, 0.0, -jnp.inf), shape=(P,))
    idx = jnp.where(keep_pt, jnp.arange(P), src)
    pix = pix[idx]
    points = points[idx] + aug.point_noise * jax.random.normal(k[8], points.shape, points.dtype)
    return img, pix, points


def augment(aug: AugmentConfig, batch: pn.PoseBatch, key: jax.Array) -> pn.PoseBatch:
    """Randomly augmented copy of ``batch`` (rgb becomes float32 in [0, 1]); identity when ``aug.enabled`` is False."""
    if not aug.enabled:
        return batch
    # one threefry draw seeds a counter-based "rbg" key: same statistics for augmentation, far smaller XLA graph
    # (the threefry rounds of ~10 draws per sample double the CPU compile time of the train step)
    key = jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")
    keys = jax.random.split(key, batch.batch_size)
    rgb, pix, points = jax.vmap(lambda r, p, x, k: _augment_one(aug, r, p, x, k))(
        batch.rgb, batch.pix, batch.points, keys
    )
    return dataclasses.replace(batch, rgb=rgb, pix=pix, points=points)


# ----------------------------------------------------------------------------------------------------------------
# Train / eval steps
# ----------------------------------------------------------------------------------------------------------------


def loss_fn(params, model_cfg: pn.PoseNetConfig, batch: pn.PoseBatch, model_points: jax.Array,
            adds_enabled: jax.Array, loss_cfg: LossSettings = LossSettings()):
    """Loss of a batch. model_points: (K, M, 3) per-class model points (object frame, m); adds_enabled: () bool
    (False during the ADD warm-up) -> (loss, metrics)."""
    K = model_cfg.n_classes
    if model_points.ndim != 3 or model_points.shape[0] != K or model_points.shape[2] != 3:
        raise ValueError(f"model_points must be (K={K}, M, 3), got {model_points.shape}")
    out = pn.PoseNet(model_cfg).apply(params, batch)
    sym = jnp.asarray(model_cfg.symmetric)[batch.class_index] & adds_enabled
    return pn.pose_loss(out, batch.T_cam_obj, model_points[batch.class_index], sym, loss_cfg.lambda_conf,
                        loss_cfg.adds_batch)


def _train_step(state: TrainState, batch: pn.PoseBatch, key: jax.Array, model_points: jax.Array,
                adds_enabled: jax.Array, model_cfg: pn.PoseNetConfig, opt_cfg: learning.OptimConfig,
                aug_cfg: AugmentConfig, loss_cfg: LossSettings):
    pn.check_batch_shapes(model_cfg, batch)
    chex.assert_shape(adds_enabled, ())
    batch = augment(aug_cfg, batch, key)
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params, model_cfg, batch, model_points, adds_enabled, loss_cfg
    )
    metrics = dict(metrics)
    metrics.pop("dist")
    metrics["grad_norm"] = optax.tree.norm(grads)
    metrics["grads_finite"] = jnp.all(jnp.asarray([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)]))
    updates, opt_state = learning.make_optimizer(opt_cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


train_step = jax.jit(
    _train_step, static_argnames=("model_cfg", "opt_cfg", "aug_cfg", "loss_cfg"), donate_argnames=("state",)
)
train_step.__doc__ = """(state, batch, key, model_points (K, M, 3), adds_enabled () bool, *, model_cfg, opt_cfg, aug_cfg,
loss_cfg) -> (new state, metrics dict of scalars). Jitted; ``state`` is donated (do not reuse it)."""


_eval_loss = jax.jit(loss_fn, static_argnames=("model_cfg", "loss_cfg"))


def eval_loss(params, model_cfg: pn.PoseNetConfig, batch: pn.PoseBatch, model_points: jax.Array,
              adds_enabled: bool = True, loss_cfg: LossSettings = LossSettings()):
    """Loss and metrics of a batch without augmentation or update (jitted) -> (loss, metrics)."""
    return _eval_loss(params, model_cfg, batch, model_points, jnp.asarray(adds_enabled), loss_cfg)


predict = jax.jit(pn.predict, static_argnums=(0,))
predict.__doc__ = "(model_cfg, params, batch) -> (T_cam_obj (B, 4, 4), confidence (B,)), jitted."


# ----------------------------------------------------------------------------------------------------------------
# Parameter files
# ----------------------------------------------------------------------------------------------------------------


def export_params(params, model_cfg: pn.PoseNetConfig, out_dir: str | os.PathLike, prefix: str = "params",
                  max_part_mib: float = 15.0, extra: dict | None = None):
    """Pose-network parameters as bfloat16 parts (:func:`mf.learning.export_params_bf16`) with the network config as
    meta. Returns the written paths."""
    return learning.export_params_bf16(params, out_dir, model_cfg.to_dict(), prefix=prefix,
                                       max_part_mib=max_part_mib, extra=extra)


def load_params(model_cfg: pn.PoseNetConfig, directory: str | os.PathLike, prefix: str = "params"):
    """Load parameters written by :func:`export_params` as float32; ValueError if they belong to another network
    or files are missing / truncated."""
    template = jax.eval_shape(lambda k, b: pn.PoseNet(model_cfg).init(k, b), jax.random.key(0),
                              example_batch_for(model_cfg))
    return learning.load_params_bf16(directory, template, model_cfg.to_dict(), prefix=prefix)


def example_batch_for(model_cfg: pn.PoseNetConfig, batch_size: int = 1, n_points: int = 8) -> pn.PoseBatch:
    """A zero batch of the right shapes (for shape inference / initialisation)."""
    S, D, B, P = model_cfg.image_size, model_cfg.grid_size, batch_size, n_points
    return pn.PoseBatch(
        rgb=jnp.zeros((B, S, S, 3), jnp.uint8), pix=jnp.zeros((B, P, 2), jnp.int32),
        points=jnp.zeros((B, P, 3), jnp.float32), class_index=jnp.zeros((B,), jnp.int32),
        origin=jnp.zeros((B, 3), jnp.float32), pitch=jnp.full((B,), 0.01, jnp.float32),
        grid=jnp.zeros((B, D, D, D), jnp.uint8), T_cam_obj=jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (B, 4, 4)),
    )
