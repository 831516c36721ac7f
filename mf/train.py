"""Training machinery for the pose network: train state, augmentation, jit-compiled train step, checkpoints.

* :class:`TrainState` (frozen pytree): step, params, optax state.
* :func:`augment` (pure, jit-safe): RGB colour jitter and blur, random mask truncation, point dropout, 3 mm point
  noise -- applied on the device inside the train step.
* :func:`train_step` (jitted, state donated): augmentation + forward + confidence-weighted ADD(-S) loss + Adam update.
  Static configs are hashable dataclasses, so one compiled step is shared by every caller with the same configs.
* :func:`make_mesh` / :func:`shard_batch` / :func:`replicate`: data parallelism over all local devices with
  ``jax.sharding`` (batch split along axis 0, parameters replicated; XLA inserts the gradient all-reduce).
* :class:`Checkpointer`: orbax ``CheckpointManager`` with the network config stored next to the state; restoring a
  checkpoint of another variant / class set / width raises ValueError.
* :func:`export_params` / :func:`load_params`: bfloat16 parameter files split into parts of bounded size (to carry
  parameters off a GPU lease), loaded back as float32.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
from typing import Any

import chex
import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from mf import posenet as pn
from sim import io as sio


# ----------------------------------------------------------------------------------------------------------------
# Configs and state
# ----------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4  # Adam learning rate
    grad_clip: float = 10.0  # global-norm clip (<= 0: off)
    warmup_steps: int = 0  # linear LR warm-up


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


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32
    params: Any
    opt_state: Any


def make_optimizer(opt_cfg: OptimConfig) -> optax.GradientTransformation:
    lr = opt_cfg.lr
    if opt_cfg.warmup_steps > 0:
        lr = optax.linear_schedule(0.0, opt_cfg.lr, opt_cfg.warmup_steps)
    parts = [optax.clip_by_global_norm(opt_cfg.grad_clip)] if opt_cfg.grad_clip > 0 else []
    return optax.chain(*parts, optax.adam(lr))


def init_train_state(model_cfg: pn.PoseNetConfig, opt_cfg: OptimConfig, key: jax.Array, batch: pn.PoseBatch,
                     params=None) -> TrainState:
    """Fresh state (new parameters unless ``params`` is given, e.g. loaded with :func:`load_params`)."""
    if params is None:
        params = pn.init_params(model_cfg, key, batch)
    opt_state = make_optimizer(opt_cfg).init(params)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state)
    # commit to the default device: jit outputs and orbax restores are committed, and a jitted step called with
    # uncommitted arrays would compile a second time for them
    return jax.device_put(state, jax.devices()[0])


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
                adds_enabled: jax.Array, model_cfg: pn.PoseNetConfig, opt_cfg: OptimConfig,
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
    updates, opt_state = make_optimizer(opt_cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics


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


def enable_compile_cache(path: str | os.PathLike | None) -> None:
    """Turn on JAX's persistent compilation cache in ``path`` (None or "": leave it off): programs that took at least
    1 s to compile are kept, whatever their size, so a later process with the same shapes skips compiling them."""
    if path:
        pathlib.Path(path).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# ----------------------------------------------------------------------------------------------------------------
# Multi-device data parallelism
# ----------------------------------------------------------------------------------------------------------------


def make_mesh(devices=None) -> jax.sharding.Mesh:
    """1-D ``data`` mesh over all local devices (or ``devices``)."""
    devices = list(jax.local_devices() if devices is None else devices)
    return jax.sharding.Mesh(np.asarray(devices), ("data",))


def shard_batch(batch, mesh: jax.sharding.Mesh):
    """Put a batch (any pytree with leading batch axis) on the mesh, split along axis 0."""
    n = mesh.devices.size
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))

    def put(x):
        if x.shape[0] % n:
            raise ValueError(f"batch size {x.shape[0]} is not divisible by the {n} devices of the mesh")
        return jax.device_put(x, sharding)

    return jax.tree_util.tree_map(put, batch)


def replicate(tree, mesh: jax.sharding.Mesh):
    """Replicate a pytree (train state, model points) on every device of the mesh."""
    return jax.device_put(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


# ----------------------------------------------------------------------------------------------------------------
# Checkpoints and parameter export
# ----------------------------------------------------------------------------------------------------------------


def _check_model_meta(found: dict, model_cfg: pn.PoseNetConfig, where: str) -> None:
    want = model_cfg.to_dict()
    if found.get("variant") != want["variant"]:
        raise ValueError(
            f"{where} holds a {found.get('variant')!r} network but a {want['variant']!r} network was requested"
        )
    diff = {k: (found.get(k), v) for k, v in want.items() if found.get(k) != v}
    if diff:
        raise ValueError(f"{where} holds a network with another config: " +
                         ", ".join(f"{k}: found {a!r}, requested {b!r}" for k, (a, b) in diff.items()))


class Checkpointer:
    """Orbax checkpoints of a :class:`TrainState` in ``directory`` with the network config as JSON metadata.

    ``save(state, extra)`` writes asynchronously (call ``wait()`` / ``close()`` before exiting);
    ``restore(template_state)`` returns ``(state, extra)`` of the latest step or ``None`` when there is none, and
    raises ValueError when the directory holds a checkpoint of a different network.
    """

    def __init__(self, directory: str | os.PathLike, model_cfg: pn.PoseNetConfig, max_to_keep: int = 2):
        self.directory = pathlib.Path(directory).resolve()
        self.model_cfg = model_cfg
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, state: TrainState, extra: dict | None = None, force: bool = True) -> None:
        step = int(jax.device_get(state.step))
        meta = {"model": self.model_cfg.to_dict(), "step": step, "extra": extra or {}}
        self.manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            force=force,
        )

    def restore(self, template: TrainState) -> tuple[TrainState, dict] | None:
        step = self.manager.latest_step()
        if step is None:
            return None
        meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        _check_model_meta(meta["model"], self.model_cfg, f"checkpoint {self.directory}/{step}")
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
        restored = self.manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
        )["state"]
        return restored, meta.get("extra", {})

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def _flatten(params) -> dict[str, np.ndarray]:
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        flat["/".join(str(getattr(p, "key", p)) for p in path)] = np.asarray(jax.device_get(leaf))
    return flat


def export_params(params, model_cfg: pn.PoseNetConfig, out_dir: str | os.PathLike, prefix: str = "params",
                  max_part_mib: float = 15.0, extra: dict | None = None) -> list[pathlib.Path]:
    """Write params as bfloat16 into ``{prefix}_{i:02d}.bin`` parts of at most ``max_part_mib`` MiB each (one flat
    byte stream split anywhere, so single large kernels are fine), plus ``{prefix}.json`` (network config, leaf
    names/shapes/offsets, part list, ``extra``). Returns the written paths."""
    out_dir = pathlib.Path(out_dir)
    flat = _flatten(params)
    leaves, chunks, offset = [], [], 0
    for name, a in flat.items():
        b = np.ascontiguousarray(np.asarray(jnp.asarray(a, jnp.bfloat16)).view(np.uint16))
        leaves.append({"name": name, "shape": list(a.shape), "offset": offset, "size": int(b.size)})
        chunks.append(b.ravel())
        offset += b.size
    data = np.concatenate(chunks).tobytes() if chunks else b""
    limit = max(2, int(max_part_mib * 2**20) // 2 * 2)
    paths = []
    for i in range(max(1, -(-len(data) // limit))):
        p = out_dir / f"{prefix}_{i:02d}.bin"
        sio.atomic_write_bytes(p, data[i * limit : (i + 1) * limit])
        paths.append(p)
    meta = {"model": model_cfg.to_dict(), "dtype": "bfloat16", "parts": [p.name for p in paths], "leaves": leaves,
            "n_params": int(offset), "extra": extra or {}}
    sio.atomic_write_json(out_dir / f"{prefix}.json", meta)
    return paths + [out_dir / f"{prefix}.json"]


def load_params(model_cfg: pn.PoseNetConfig, directory: str | os.PathLike, prefix: str = "params"):
    """Load parameters written by :func:`export_params` as float32; ValueError if they belong to another network
    or files are missing / truncated."""
    directory = pathlib.Path(directory)
    meta_path = directory / f"{prefix}.json"
    if not meta_path.exists():
        raise ValueError(f"no exported parameters at {meta_path}")
    meta = json.loads(meta_path.read_text())
    _check_model_meta(meta["model"], model_cfg, str(meta_path))
    missing = [n for n in meta["parts"] if not (directory / n).exists()]
    if missing:
        raise ValueError(f"{meta_path}: parameter part files missing: {missing}")
    data = np.frombuffer(b"".join((directory / n).read_bytes() for n in meta["parts"]), np.uint16)
    if data.size != meta["n_params"]:
        raise ValueError(f"{meta_path}: parts hold {data.size} values, expected {meta['n_params']} (truncated?)")
    flat = {l["name"]: data[l["offset"] : l["offset"] + l["size"]].reshape(l["shape"]) for l in meta["leaves"]}
    template = jax.eval_shape(lambda k, b: pn.PoseNet(model_cfg).init(k, b), jax.random.key(0),
                              example_batch_for(model_cfg))

    def leaf(path, t):
        name = "/".join(str(getattr(p, "key", p)) for p in path)
        if name not in flat:
            raise ValueError(f"{meta_path}: parameter {name} missing")
        a = flat[name]
        if tuple(a.shape) != tuple(t.shape):
            raise ValueError(f"{meta_path}: parameter {name} has shape {a.shape}, expected {t.shape}")
        return jnp.asarray(a.view(jnp.bfloat16).astype(np.float32))

    return jax.tree_util.tree_map_with_path(leaf, template)


def example_batch_for(model_cfg: pn.PoseNetConfig, batch_size: int = 1, n_points: int = 8) -> pn.PoseBatch:
    """A zero batch of the right shapes (for shape inference / initialisation)."""
    S, D, B, P = model_cfg.image_size, model_cfg.grid_size, batch_size, n_points
    return pn.PoseBatch(
        rgb=jnp.zeros((B, S, S, 3), jnp.uint8), pix=jnp.zeros((B, P, 2), jnp.int32),
        points=jnp.zeros((B, P, 3), jnp.float32), class_index=jnp.zeros((B,), jnp.int32),
        origin=jnp.zeros((B, 3), jnp.float32), pitch=jnp.full((B,), 0.01, jnp.float32),
        grid=jnp.zeros((B, D, D, D), jnp.uint8), T_cam_obj=jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (B, 4, 4)),
    )


class JsonlLogger:
    """Append one JSON object per line (metrics per step); flushed every ``flush_every`` lines."""

    def __init__(self, path: str | os.PathLike, flush_every: int = 1):
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(self.path, "a")
        self.flush_every, self.n = flush_every, 0

    def log(self, **record) -> None:
        rec = {k: (float(v) if isinstance(v, (np.floating, np.integer, jax.Array, np.ndarray)) and np.ndim(v) == 0
                   else v) for k, v in record.items()}
        rec.setdefault("time", time.time())
        self.f.write(json.dumps(rec) + "\n")
        self.n += 1
        if self.n % self.flush_every == 0:
            self.f.flush()

    def close(self) -> None:
        self.f.close()


# ----------------------------------------------------------------------------------------------------------------
# Dataset glue: frames of experiments.gen_dataset -> in-memory instance arrays -> PoseBatch
# ----------------------------------------------------------------------------------------------------------------

# occupancy inputs (thesis Table 3.3): grids from the current view only or fused over all views of the scene;
# "+target": no-entry = other objects' occupancy + free space; "+bg": also the background (floor, bin) occupancy.
OCCUPANCY_LEVELS = ("none", "single_target", "single_bg", "fused_target", "fused_bg")


def class_tables(model_cfg: pn.PoseNetConfig, object_set, n_model_points: int, seed: int = 0):
    """Per output slot: model points (K, M, 3) float32 (object frame, m; subsampled surface points), bbox
    diagonals (K,) m. Raises ValueError if a network class is not in ``object_set`` or the symmetry flags differ."""
    rng = np.random.default_rng(seed)
    pts, diag = [], []
    for cid, sym in zip(model_cfg.class_ids, model_cfg.symmetric):
        try:
            oc = object_set.by_id(cid)
        except (KeyError, ValueError) as e:
            raise ValueError(f"network class id {cid} is not in object set {object_set.name!r}") from e
        if bool(oc.symmetric) != sym:
            raise ValueError(f"class {cid} ({oc.name}): symmetric={oc.symmetric} in the object set but {sym} in "
                             "the network config")
        sp = np.asarray(oc.surface_points, np.float32)
        pts.append(sp[rng.choice(len(sp), n_model_points, replace=len(sp) < n_model_points)])
        diag.append(float(oc.bbox_diagonal))
    return np.stack(pts), np.asarray(diag, np.float32)


def network_config_for(object_set, variant: str, **kw) -> pn.PoseNetConfig:
    """PoseNetConfig whose slots are all classes of ``object_set`` (ids and symmetry flags from the set)."""
    return pn.PoseNetConfig(variant=variant, class_ids=tuple(int(c.class_id) for c in object_set.classes),
                            symmetric=tuple(bool(c.symmetric) for c in object_set.classes), **kw)


def _fusion_grids_fn(fparams):
    """Jitted (state, slots (N,), origins (N, 3), pitches (N,), T_world_cam) -> (no-entry, target) grids, each
    (N, D, D, D)."""
    from mf import fusion

    def one(state, slot, origin, pitch, T):
        g = fusion.target_grids_in_frame(fparams, state, slot, origin, pitch, T)
        return g.no_entry, g.target

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None)))


class OccupancyBuilder:
    """No-entry grids of instances in the network's camera-frame voxel frames, built with ``mf.fusion``.

    Slots of the fusion map are ``instance_id - 1`` (instance ids of generated frames are 1..N). The map's
    object grids are centred on each object's first observation (median of its points); the background grid
    (``bg_dim``^3, ``bg_size`` m) is centred on the objects.
    """

    def __init__(self, grid_size: int, max_objects: int = 16, bg_dim: int = 64, bg_size: float = 1.2,
                 ray_samples: int = 64):
        from mf import fusion

        self.fusion = fusion
        self.params = fusion.FusionParams(dim=grid_size, max_objects=max_objects, bg_dim=bg_dim,
                                          ray_samples=ray_samples)
        self.bg_size = bg_size
        self._grids = _fusion_grids_fn(self.params)

    def new_map(self, centers_world: dict[int, np.ndarray], pitches: dict[int, float]):
        """Empty map with one object grid per instance id (centres (3,) world m, pitches m)."""
        if not centers_world:
            raise ValueError("OccupancyBuilder.new_map: no instances")
        if max(centers_world) > self.params.max_objects:
            raise ValueError(f"instance id {max(centers_world)} exceeds max_objects={self.params.max_objects}")
        c = np.median(np.stack(list(centers_world.values())), axis=0)
        bg_pitch = self.bg_size / self.params.bg_dim
        state = self.fusion.init_state(self.params, c - bg_pitch * (self.params.bg_dim - 1) / 2, bg_pitch)
        ids = list(centers_world)
        return self.fusion.add_objects(self.params, state, np.asarray(ids) - 1, np.zeros(len(ids), np.int32),
                                       np.stack([centers_world[i] for i in ids]), [pitches[i] for i in ids])

    def fuse(self, state, frame: dict[str, np.ndarray], with_bg: bool):
        lab = frame["instance_label"].astype(np.int32) - 1  # instance k -> slot k - 1, background -> -1
        if not with_bg:
            lab = np.where(lab < 0, self.fusion.IGNORE, lab)
        return self.fusion.fuse_frame(self.params, state, frame["depth"], lab, frame["intrinsic_matrix"],
                                      frame["T_cam2world"])

    def grids(self, state, instance_ids: np.ndarray, origins_cam: np.ndarray, pitches: np.ndarray,
              T_cam2world: np.ndarray) -> np.ndarray:
        """(N,) ids, (N, 3) camera-frame voxel-0 centres, (N,) pitches -> (no-entry, target) (N, D, D, D) uint8."""
        n = len(instance_ids)
        # pad to a multiple of 8 (few compiles; the work grows with the padded size, padded rows are dropped)
        pad = min(self.params.max_objects, -(-n // 8) * 8) - n
        slots = np.concatenate([np.asarray(instance_ids) - 1, np.zeros(pad, int)]).astype(np.int32)
        o = np.concatenate([origins_cam, np.zeros((pad, 3))]).astype(np.float32)
        p = np.concatenate([pitches, np.ones(pad)]).astype(np.float32)
        g = self._grids(state, jnp.asarray(slots), jnp.asarray(o), jnp.asarray(p),
                        jnp.asarray(T_cam2world, jnp.float32))
        return tuple((np.asarray(x[:n]) > 0.5).astype(np.uint8) for x in g)


def build_instance_arrays(frames, model_cfg: pn.PoseNetConfig, sample_cfg, diagonals: np.ndarray,
                          levels: tuple[str, ...] = ("single_bg",), max_frames: int = 0, seed: int = 0,
                          progress: bool = True, max_objects: int = 16, with_target: bool = False,
                          workers: int = 1, stats: dict | None = None) -> dict[str, np.ndarray]:
    """All eligible instances of a ``mf.data.FrameDataset`` as stacked numpy arrays (host memory).

    Keys: rgb (N, S, S, 3) uint8, pix (N, P, 2) int32, points (N, P, 3) float32, class_index (N,) int32, origin
    (N, 3), pitch (N,) float32, T_cam_obj (N, 4, 4) float32, visibility (N,), n_pixels (N,), scene (N,), frame
    (N,), instance_id (N,), class_id (N,), bbox (N, 4), T_cam2world (N, 4, 4), and ``grid_<level>`` (N, D, D, D)
    uint8 for every occupancy level (and ``target_<level>``, the target's own fused occupancy, with ``with_target``,
    for ICC). Instances below ``sample_cfg.min_visible_pixels`` are skipped; classes outside
    the network's set raise ValueError. ``max_frames`` > 0 limits the frames (first scenes first). ``workers``
    threads build scenes concurrently (host sampling overlaps the fusion on the device); the rows and their order
    do not depend on it (each frame's sampling seed is ``[seed, scene, frame]``). ``stats``: a dict that receives
    the time per stage summed over threads (read_s, sample_s, occupancy_s), wall_s, frames and workers.
    """
    import concurrent.futures as cf

    from mf import data as mdata

    for lv in levels:
        if lv not in OCCUPANCY_LEVELS:
            raise ValueError(f"unknown occupancy level {lv!r}; expected one of {OCCUPANCY_LEVELS}")
    if sample_cfg.crop_size != model_cfg.image_size:
        raise ValueError(f"sample crop_size {sample_cfg.crop_size} != network image_size {model_cfg.image_size}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    D = model_cfg.grid_size
    n = len(frames) if max_frames <= 0 else min(max_frames, len(frames))
    if n == 0:
        raise ValueError(f"no frames in {frames.root} (split {frames.split!r})")
    by_scene: dict[int, list[int]] = {}
    for i in range(n):
        by_scene.setdefault(frames.scene_id(i), []).append(i)
    occ = OccupancyBuilder(D, max_objects=max_objects) if any(lv != "none" for lv in levels) else None

    def scene_rows(scene: int, fids: list[int]) -> tuple[list[dict], dict[str, float]]:
        rows: list[dict] = []
        t = {"read": time.perf_counter()}
        frame_data = [frames[i] for i in fids]
        t["sample"] = time.perf_counter()
        samples_per_frame = []
        for fi, fr in zip(fids, frame_data):
            rng = np.random.default_rng([seed, scene, fi])
            out = []
            for iid in mdata.eligible_instances(fr, sample_cfg):
                try:
                    s = mdata.instance_sample(fr, iid, sample_cfg, rng)
                except ValueError:
                    continue  # fewer points than required after the crop: skipped, counted by the caller
                out.append(s)
            samples_per_frame.append(out)
        # grid frames: centred on the median of the instance's points, pitch = class diagonal / D
        for out in samples_per_frame:
            for s in out:
                ci = int(model_cfg.class_index([int(s["class_id"])])[0])
                pitch = float(diagonals[ci]) / D
                s["class_index"] = np.int32(ci)
                s["pitch"] = np.float32(pitch)
                s["origin"] = (np.median(s["points"], 0) - pitch * (D - 1) / 2).astype(np.float32)
        t["occupancy"] = time.perf_counter()
        fused_states = {}
        if any(lv.startswith("fused") for lv in levels):
            centers, pitches = {}, {}
            for fr, out in zip(frame_data, samples_per_frame):  # first observation of each object
                T = fr["T_cam2world"]
                for s in out:
                    iid = int(s["instance_id"])
                    if iid not in centers:
                        centers[iid] = T[:3, :3] @ np.median(s["points"], 0) + T[:3, 3]
                        pitches[iid] = float(s["pitch"])
            if centers:
                for lv in levels:
                    if lv.startswith("fused"):
                        st = occ.new_map(centers, pitches)
                        for fr in frame_data:
                            st = occ.fuse(st, fr, with_bg=lv.endswith("bg"))
                        fused_states[lv] = st
        for fi, fr, out in zip(fids, frame_data, samples_per_frame):
            if not out:
                continue
            ids = np.asarray([int(s["instance_id"]) for s in out])
            origins = np.stack([s["origin"] for s in out])
            pitches_a = np.asarray([s["pitch"] for s in out], np.float32)
            T = fr["T_cam2world"]
            grids, targets = {}, {}
            for lv in levels:
                if lv == "none":
                    grids[lv] = np.zeros((len(out), D, D, D), np.uint8)
                    targets[lv] = grids[lv]
                elif lv.startswith("single"):
                    c = {int(s["instance_id"]): T[:3, :3] @ np.median(s["points"], 0) + T[:3, 3] for s in out}
                    st = occ.new_map(c, {int(s["instance_id"]): float(s["pitch"]) for s in out})
                    st = occ.fuse(st, fr, with_bg=lv.endswith("bg"))
                    grids[lv], targets[lv] = occ.grids(st, ids, origins, pitches_a, T)
                else:
                    grids[lv], targets[lv] = occ.grids(fused_states[lv], ids, origins, pitches_a, T)
            for j, s in enumerate(out):
                row = {
                    "rgb": s["rgb"], "pix": s["pix"], "points": s["points"], "class_index": s["class_index"],
                    "origin": s["origin"], "pitch": s["pitch"], "T_cam_obj": s["T_cad2cam"].astype(np.float32),
                    "visibility": s["visibility"], "n_pixels": s["n_pixels"], "scene": np.int32(scene),
                    "frame": np.int32(fi), "instance_id": s["instance_id"], "class_id": s["class_id"],
                    "bbox": s["bbox"], "T_cam2world": T.astype(np.float32),
                }
                for lv in levels:
                    row[f"grid_{lv}"] = grids[lv][j]
                    if with_target:
                        row[f"target_{lv}"] = targets[lv][j]
                rows.append(row)
        t["end"] = time.perf_counter()
        k = list(t)
        return rows, {a: t[b] - t[a] for a, b in zip(k[:-1], k[1:])}

    try:
        from tqdm import tqdm
        bar = tqdm(total=n, desc=f"samples {frames.split}", disable=not progress)
    except ImportError:  # pragma: no cover
        bar = None
    rows: list[dict] = []
    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(workers, thread_name_prefix="mf-cache") as pool:
        futures = [pool.submit(scene_rows, scene, fids) for scene, fids in by_scene.items()]
        for fut, fids in zip(futures, by_scene.values()):  # in scene order
            r, st = fut.result()
            rows.extend(r)
            if stats is not None:
                for key, v in st.items():
                    stats[f"{key}_s"] = stats.get(f"{key}_s", 0.0) + v
            if bar is not None:
                bar.update(len(fids))
    if bar is not None:
        bar.close()
    if stats is not None:
        stats["wall_s"] = time.perf_counter() - t0
        stats["frames"], stats["workers"] = n, workers
    if not rows:
        raise ValueError(f"no instance of {frames.root} (split {frames.split!r}) passes the sample filters "
                         f"(min_visible_pixels={sample_cfg.min_visible_pixels})")
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def batch_from_arrays(arrays: dict[str, np.ndarray], idx, level: str = "single_bg") -> pn.PoseBatch:
    """PoseBatch (numpy leaves) of rows ``idx`` of :func:`build_instance_arrays` output, with grids of ``level``."""
    key = f"grid_{level}"
    if key not in arrays:
        raise ValueError(f"occupancy level {level!r} was not built; available: "
                         f"{[k[5:] for k in arrays if k.startswith('grid_')]}")
    idx = idx if isinstance(idx, slice) else np.asarray(idx)
    return pn.PoseBatch(rgb=arrays["rgb"][idx], pix=arrays["pix"][idx], points=arrays["points"][idx],
                        class_index=arrays["class_index"][idx], origin=arrays["origin"][idx],
                        pitch=arrays["pitch"][idx], grid=arrays[key][idx], T_cam_obj=arrays["T_cam_obj"][idx])


def save_arrays(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Cache instance arrays (uncompressed npz, atomic) with ``meta`` to detect stale caches."""
    sio.atomic_save_npz(path, compress=False, _meta=np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8),
                        **arrays)


def load_arrays(path: str | os.PathLike, meta: dict) -> dict[str, np.ndarray] | None:
    """Cached arrays if ``path`` exists and was built with the same ``meta``, else None."""
    path = pathlib.Path(path)
    if not path.exists():
        return None
    with np.load(path) as z:
        if bytes(z["_meta"]).decode() != json.dumps(meta, sort_keys=True):
            return None
        return {k: z[k] for k in z.files if k != "_meta"}


def instance_batch(samples, model_cfg: pn.PoseNetConfig, diagonals: np.ndarray, min_points: int = 50,
                   grids: np.ndarray | None = None, pad_to: int | None = None) -> tuple[pn.PoseBatch, dict]:
    """Network input for instance samples of ``mf.data.instance_sample`` (e.g. all objects of one frame).

    Returns (PoseBatch with numpy leaves, extra) where extra holds ``origin``/``pitch`` (the voxel frames, for the
    occupancy grids), ``n`` (real instances) and ``index`` (row -> sample, padded rows repeat sample 0).
    ``grids``: (N, D, D, D) no-entry grids in those frames (None: zeros). ``pad_to``: pad the batch to this size
    (fixed shapes, one compile). Raises ValueError for a class outside the network's set, an instance with fewer
    than ``min_points`` visible points, or NaN points.
    """
    if len(samples) == 0:
        raise ValueError("instance_batch: no samples")
    D = model_cfg.grid_size
    for s in samples:
        if int(s["n_pixels"]) < min_points:
            raise ValueError(f"instance {int(s['instance_id'])} has {int(s['n_pixels'])} visible points with depth, "
                             f"fewer than the required {min_points}")
        if not np.all(np.isfinite(s["points"])):
            raise ValueError(f"instance {int(s['instance_id'])} has NaN/inf points")
    ci = model_cfg.class_index([int(s["class_id"]) for s in samples])
    pitch = (np.asarray(diagonals)[ci] / D).astype(np.float32)
    origin = (np.stack([np.median(s["points"], 0) for s in samples]) - pitch[:, None] * (D - 1) / 2).astype(np.float32)
    n = len(samples)
    B = n if pad_to is None else pad_to
    if B < n:
        raise ValueError(f"pad_to={pad_to} < {n} instances")
    idx = np.concatenate([np.arange(n), np.zeros(B - n, int)])
    if grids is None:
        grids = np.zeros((n, D, D, D), np.uint8)
    if grids.shape != (n, D, D, D):
        raise ValueError(f"grids must be ({n}, {D}, {D}, {D}), got {grids.shape}")
    batch = pn.PoseBatch(
        rgb=np.stack([s["rgb"] for s in samples])[idx], pix=np.stack([s["pix"] for s in samples])[idx],
        points=np.stack([s["points"] for s in samples])[idx].astype(np.float32), class_index=ci[idx],
        origin=origin[idx], pitch=pitch[idx], grid=grids[idx],
        T_cam_obj=np.stack([s["T_cad2cam"] for s in samples])[idx].astype(np.float32))
    return batch, {"origin": origin, "pitch": pitch, "n": n, "index": idx}
