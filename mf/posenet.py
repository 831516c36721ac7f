"""MoreFusion pose network (Wada et al. 2020 / Wada PhD thesis ch. 3) in Flax linen: model, loss, prediction.

Pipeline for one object instance (shapes with batch B, points P, crop size S, grid size D, classes K):

1. 2-D trunk: ResNet-18 (dilated stages 3 and 4, output stride 8) on the masked S x S RGB crop, pyramid-pooling
   decoder upsampled back to S x S with 32 channels -> per-pixel features, gathered at the pixels of the P points.
2. Point-wise encoders: RGB 32 -> 64 -> 128 and geometry 3 -> 8 -> 16 (on the point's offset from the grid centre
   in voxel units), concatenated per level to 72 and 144 channels.
3. ``morefusion`` / ``morefusion-occ``: average voxelization of the 144-channel features into D^3 (pitch = class bbox
   diagonal / D, grid centred on the median of the object's points), the 1-channel "no-entry" occupancy grid through two
   3-D convs (8, 16 channels) concatenated to it (160 ch), 3-D convs with stride 2 to (D/2)^3 (256 ch) and (D/4)^3
   (512 ch), both sampled back at the points by trilinear interpolation. ``morefusion-occ`` zeroes the occupancy.
   ``densefusion``: no 3-D part; per-point 72+144 features -> MLP 512 -> 1024 -> average pool -> global feature
   concatenated per point (DenseFusion).
4. Per-point heads (MLP 512 -> 256 -> 128) for quaternion (w, x, y, z), translation offset (times pitch, added to the
   point) and confidence, with one output slot per class; the slot of the instance's class is used.
   The prediction is the pose of the most confident point.

Normalisation: GroupNorm instead of the BatchNorm of torchvision's ResNet (trained from scratch with small batches,
and no mutable batch statistics in the pure train step). Widths scale with ``width_mult`` (channels rounded to
multiples of 8; the 32-channel pixel features and the point encoders keep their sizes), ``trunk_blocks`` gives the
number of basic blocks per ResNet stage (ResNet-18 = (2, 2, 2, 2)).

Frames and units: points and translations in the camera frame (metres), ``T_cam_obj`` (B, 4, 4) maps object (CAD)
frame points to the camera frame. Voxel grids follow ``mf.voxel``: voxel ``i`` of a grid with ``origin`` and
``pitch`` is centred at ``origin + i * pitch`` (points go to ``round((p - origin) / pitch)``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mf import geometry as geo
from mf import learning, voxel

VARIANTS = ("morefusion", "morefusion-occ", "densefusion")
LAMBDA_CONF = 0.015
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------------------------------------------
# Config and batch
# ----------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PoseNetConfig:
    """Static network configuration (hashable; stored with checkpoints).

    class_ids: dataset class ids (e.g. YCB-Video 1..21) of the output slots, in slot order.
    symmetric: per slot, whether the class is treated as symmetric (ADD-S loss/metric).
    """

    variant: str = "morefusion"
    class_ids: tuple[int, ...] = tuple(range(1, 22))
    symmetric: tuple[bool, ...] = (False,) * 21
    image_size: int = 256
    grid_size: int = 32
    width_mult: float = 1.0
    trunk_blocks: tuple[int, ...] = (2, 2, 2, 2)
    feat_dim: int = 32
    compute_dtype: str = "float32"

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; expected one of {VARIANTS}")
        object.__setattr__(self, "class_ids", tuple(int(c) for c in self.class_ids))
        object.__setattr__(self, "symmetric", tuple(bool(s) for s in self.symmetric))
        object.__setattr__(self, "trunk_blocks", tuple(int(b) for b in self.trunk_blocks))
        if len(self.class_ids) == 0 or len(set(self.class_ids)) != len(self.class_ids):
            raise ValueError(f"class_ids must be non-empty and unique, got {self.class_ids}")
        if len(self.symmetric) != len(self.class_ids):
            raise ValueError(
                f"symmetric has {len(self.symmetric)} entries but there are {len(self.class_ids)} classes"
            )
        if self.image_size % 8 != 0 or self.image_size < 16:
            raise ValueError(f"image_size must be a multiple of 8 and >= 16, got {self.image_size}")
        if self.grid_size % 4 != 0 or self.grid_size < 8:
            raise ValueError(f"grid_size must be a multiple of 4 and >= 8, got {self.grid_size}")
        if len(self.trunk_blocks) != 4 or min(self.trunk_blocks) < 1:
            raise ValueError(f"trunk_blocks must be 4 positive ints (ResNet stages), got {self.trunk_blocks}")
        if not self.width_mult > 0:
            raise ValueError(f"width_mult must be > 0, got {self.width_mult}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be float32 or bfloat16, got {self.compute_dtype!r}")

    @property
    def n_classes(self) -> int:
        return len(self.class_ids)

    @property
    def uses_grid(self) -> bool:
        return self.variant != "densefusion"

    def class_index(self, class_ids) -> np.ndarray:
        """Dataset class ids (any shape) -> output slot indices; ValueError for an id outside the set."""
        ids = np.asarray(class_ids)
        lut = {c: i for i, c in enumerate(self.class_ids)}
        bad = sorted({int(c) for c in ids.ravel()} - set(lut))
        if bad:
            raise ValueError(f"class id(s) {bad} not in the network's class set {self.class_ids}")
        return np.vectorize(lambda c: lut[int(c)], otypes=[np.int32])(ids) if ids.size else ids.astype(np.int32)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PoseNetConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ValueError(f"unknown PoseNetConfig fields {sorted(unknown)}; valid: {sorted(fields)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PoseBatch:
    """A batch of object instances (network inputs + ground truth).

    rgb:         (B, S, S, 3) uint8 (or float in [0, 1]) masked RGB crop (zeros outside the instance mask).
    pix:         (B, P, 2) int32 (row, col) pixel of each point in the crop.
    points:      (B, P, 3) float32 instance points in the camera frame, metres.
    class_index: (B,) int32 output slot (``PoseNetConfig.class_index`` of the dataset class id).
    origin:      (B, 3) float32 camera-frame centre of voxel (0, 0, 0), metres.
    pitch:       (B,) float32 voxel size, metres (class bbox diagonal / D).
    grid:        (B, D, D, D) uint8/float32 "no-entry" occupancy in the same voxel frame (0/1 or probability).
    T_cam_obj:   (B, 4, 4) float32 ground-truth pose (object frame -> camera frame); identity when unknown.
    """

    rgb: jax.Array
    pix: jax.Array
    points: jax.Array
    class_index: jax.Array
    origin: jax.Array
    pitch: jax.Array
    grid: jax.Array
    T_cam_obj: jax.Array

    @property
    def batch_size(self) -> int:
        return self.rgb.shape[0]

    @property
    def n_points(self) -> int:
        return self.points.shape[1]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PoseOutput:
    """Per-point predictions for the instance's class slot.

    quat:  (B, P, 4) unit quaternions (w, x, y, z) of R_cam_obj.
    trans: (B, P, 3) translations of T_cam_obj, camera frame, metres.
    conf:  (B, P) confidence in (0, 1); logit: (B, P) its pre-sigmoid value.
    """

    quat: jax.Array
    trans: jax.Array
    conf: jax.Array
    logit: jax.Array


def check_batch_shapes(cfg: PoseNetConfig, batch: PoseBatch) -> None:
    """Static (jit-safe) shape checks; raises ValueError naming the field."""
    if not isinstance(batch, PoseBatch):
        raise ValueError(f"expected a PoseBatch, got {type(batch).__name__}")
    S, D = cfg.image_size, cfg.grid_size
    B = batch.rgb.shape[0]
    if batch.rgb.ndim != 4 or batch.rgb.shape[1:] != (S, S, 3):
        raise ValueError(f"rgb must be (B, {S}, {S}, 3), got {batch.rgb.shape}")
    if batch.points.ndim != 3 or batch.points.shape[0] != B or batch.points.shape[2] != 3:
        raise ValueError(f"points must be (B={B}, P, 3), got {batch.points.shape}")
    P = batch.points.shape[1]
    if P < 1:
        raise ValueError("points has P = 0 points")
    expected = {
        "pix": (B, P, 2),
        "class_index": (B,),
        "origin": (B, 3),
        "pitch": (B,),
        "grid": (B, D, D, D),
        "T_cam_obj": (B, 4, 4),
    }
    for name, shape in expected.items():
        got = getattr(batch, name).shape
        if tuple(got) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(got)}")
    if not jnp.issubdtype(batch.pix.dtype, jnp.integer):
        raise ValueError(f"pix must be an integer array, got {batch.pix.dtype}")
    if not jnp.issubdtype(batch.class_index.dtype, jnp.integer):
        raise ValueError(f"class_index must be an integer array, got {batch.class_index.dtype}")


def check_batch_values(cfg: PoseNetConfig, batch: PoseBatch, check_pose: bool = True) -> None:
    """Host-side value checks (not jit-able): NaN/inf, class slot range, pixel range, pitch > 0, valid pose.

    Raises ValueError naming the field and the first offending batch element.
    """
    check_batch_shapes(cfg, batch)
    S = cfg.image_size
    for name in ("rgb", "points", "origin", "pitch", "grid", "T_cam_obj"):
        a = np.asarray(getattr(batch, name))
        if np.issubdtype(a.dtype, np.floating):
            bad = ~np.isfinite(a)
            if bad.any():
                b = int(np.argwhere(bad)[0][0])
                raise ValueError(f"batch field {name} contains NaN/inf (first at batch element {b})")
    ci = np.asarray(batch.class_index)
    if ((ci < 0) | (ci >= cfg.n_classes)).any():
        raise ValueError(f"class_index out of range [0, {cfg.n_classes}): {ci[(ci < 0) | (ci >= cfg.n_classes)]}")
    pix = np.asarray(batch.pix)
    if ((pix < 0) | (pix >= S)).any():
        raise ValueError(f"pix outside the {S} x {S} crop")
    if (np.asarray(batch.pitch) <= 0).any():
        raise ValueError("pitch must be > 0")
    if check_pose:
        T = np.asarray(batch.T_cam_obj, np.float64)
        R = T[:, :3, :3]
        err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
        if (err > 1e-3).any() or (np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-6).any():
            b = int(np.argmax(err))
            raise ValueError(f"T_cam_obj is not a rigid transform (batch element {b}, |RR^T - I| = {err[b]:.2e})")


# ----------------------------------------------------------------------------------------------------------------
# Grid frame helpers
# ----------------------------------------------------------------------------------------------------------------


def grid_frame(points: jax.Array, bbox_diagonal: jax.Array, grid_size: int) -> tuple[jax.Array, jax.Array]:
    """Voxel frame of an instance: centred on the median of its points, pitch = bbox diagonal / D.

    points: (..., P, 3) metres; bbox_diagonal: (...) metres -> (origin (..., 3), pitch (...)), where origin is the
    centre of voxel (0, 0, 0) so that the grid centre (D - 1) / 2 voxels away is the median point.
    """
    points = jnp.asarray(points)
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"points must be (..., P, 3), got {points.shape}")
    if points.shape[-2] == 0:
        raise ValueError("grid_frame: zero points")
    pitch = jnp.asarray(bbox_diagonal, points.dtype) / grid_size
    center = jnp.median(points, axis=-2)
    origin = center - pitch[..., None] * (grid_size - 1) / 2.0
    return origin, pitch


def grid_center(origin: jax.Array, pitch: jax.Array, grid_size: int) -> jax.Array:
    """(..., 3), (...) -> (..., 3) centre of a D^3 grid whose voxel 0 is centred at ``origin``."""
    return origin + pitch[..., None] * (grid_size - 1) / 2.0


# ----------------------------------------------------------------------------------------------------------------
# Network modules
# ----------------------------------------------------------------------------------------------------------------


def _ch(c: int, width_mult: float) -> int:
    return max(8, int(round(c * width_mult / 8.0)) * 8)


def _gn(c: int, dtype) -> nn.GroupNorm:
    return nn.GroupNorm(num_groups=math.gcd(32, c), dtype=dtype)


def _adaptive_pool_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) averaging weights of torch-style adaptive average pooling."""
    A = np.zeros((n_out, n_in), np.float32)
    for i in range(n_out):
        lo = (i * n_in) // n_out
        hi = -((-(i + 1) * n_in) // n_out)
        A[i, lo:hi] = 1.0 / (hi - lo)
    return A


def _bilinear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of bilinear resizing with half-pixel centres (as jax.image.resize / OpenCV)."""
    A = np.zeros((n_out, n_in), np.float32)
    x = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
    lo = np.floor(x).astype(int)
    hi = np.minimum(lo + 1, n_in - 1)
    f = (x - lo).astype(np.float32)
    np.add.at(A, (np.arange(n_out), lo), 1 - f)
    np.add.at(A, (np.arange(n_out), hi), f)
    return A


def _upsample2(x: jax.Array) -> jax.Array:
    """Bilinear x2 upsampling (half-pixel centres, edge clamp) of (B, H, W, C) with shifted slices: exactly
    ``jax.image.resize(x, (B, 2H, 2W, C), "bilinear")`` but a much smaller XLA graph (and gradient)."""

    def up(x, axis):
        n = x.shape[axis]
        prev = jnp.concatenate([jax.lax.slice_in_dim(x, 0, 1, axis=axis), jax.lax.slice_in_dim(x, 0, n - 1, axis=axis)], axis)
        nxt = jnp.concatenate([jax.lax.slice_in_dim(x, 1, n, axis=axis), jax.lax.slice_in_dim(x, n - 1, n, axis=axis)], axis)
        even = 0.75 * x + 0.25 * prev
        odd = 0.75 * x + 0.25 * nxt
        out = jnp.stack([even, odd], axis=axis + 1)
        return out.reshape(x.shape[:axis] + (2 * n,) + x.shape[axis + 1 :])

    return up(up(x, 1), 2)


class BasicBlock(nn.Module):
    features: int
    stride: int = 1
    dilation: int = 1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        d = self.dilation
        y = nn.Conv(self.features, (3, 3), self.stride, padding=d, kernel_dilation=d, use_bias=False, dtype=self.dtype)(x)
        y = nn.relu(_gn(self.features, self.dtype)(y))
        y = nn.Conv(self.features, (3, 3), 1, padding=d, kernel_dilation=d, use_bias=False, dtype=self.dtype)(y)
        y = _gn(self.features, self.dtype)(y)
        if self.stride != 1 or x.shape[-1] != self.features:
            x = nn.Conv(self.features, (1, 1), self.stride, use_bias=False, dtype=self.dtype)(x)
            x = _gn(self.features, self.dtype)(x)
        return nn.relu(x + y)


class ResNetTrunk(nn.Module):
    """Dilated ResNet (output stride 8): (B, S, S, 3) -> (B, S/8, S/8, 512 w)."""

    blocks: tuple[int, ...]
    width_mult: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        w = self.width_mult
        x = nn.Conv(_ch(64, w), (7, 7), 2, padding=3, use_bias=False, dtype=self.dtype)(x)
        x = nn.relu(_gn(_ch(64, w), self.dtype)(x))
        x = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        # (features, first stride, dilation): stages 3 and 4 dilated instead of strided
        stages = ((64, 1, 1), (128, 2, 1), (256, 1, 2), (512, 1, 4))
        for (c, s, d), n in zip(stages, self.blocks):
            for j in range(n):
                x = BasicBlock(_ch(c, w), s if j == 0 else 1, d, self.dtype)(x)
        return x


class PSPDecoder(nn.Module):
    """Pyramid pooling (bins 1, 2, 3, 6) + 3 bilinear x2 upsampling stages -> (B, S, S, out_dim)."""

    width_mult: float
    out_dim: int = 32
    bins: tuple[int, ...] = (1, 2, 3, 6)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        B, h, w_, C = x.shape
        w = self.width_mult
        branches = [x]
        for b in self.bins:
            Ah = jnp.asarray(_adaptive_pool_matrix(h, b), x.dtype)
            Aw = jnp.asarray(_adaptive_pool_matrix(w_, b), x.dtype)
            p = jnp.einsum("ih,jw,bhwc->bijc", Ah, Aw, x)
            p = nn.Conv(max(8, C // len(self.bins)), (1, 1), use_bias=False, dtype=self.dtype)(p)
            Uh = jnp.asarray(_bilinear_matrix(b, h), p.dtype)
            Uw = jnp.asarray(_bilinear_matrix(b, w_), p.dtype)
            p = jnp.einsum("hi,wj,bijc->bhwc", Uh, Uw, p)
            branches.append(p)
        x = jnp.concatenate(branches, axis=-1)
        x = nn.Conv(_ch(1024, w), (1, 1), dtype=self.dtype)(x)
        x = nn.relu(x)
        for c in (256, 64, 64):
            x = _upsample2(x)
            x = nn.Conv(_ch(c, w), (3, 3), padding=1, dtype=self.dtype)(x)
            x = nn.relu(_gn(_ch(c, w), self.dtype)(x))
        return nn.Conv(self.out_dim, (1, 1), dtype=self.dtype)(x)


class PoseNet(nn.Module):
    """MoreFusion / DenseFusion pose network. ``apply(params, batch) -> PoseOutput`` (GT fields ignored)."""

    cfg: PoseNetConfig

    @nn.compact
    def __call__(self, batch: PoseBatch) -> PoseOutput:
        cfg = self.cfg
        check_batch_shapes(cfg, batch)
        dt = jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else jnp.float32
        w = cfg.width_mult
        B, P = batch.points.shape[:2]
        D, K = cfg.grid_size, cfg.n_classes

        # --- 2-D trunk on the masked crop -------------------------------------------------------------------
        rgb = batch.rgb
        rgb = rgb.astype(jnp.float32) / 255.0 if rgb.dtype == jnp.uint8 else rgb.astype(jnp.float32)
        rgb = (rgb - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
        f2d = ResNetTrunk(cfg.trunk_blocks, w, dt, name="trunk")(rgb.astype(dt))
        f2d = PSPDecoder(w, cfg.feat_dim, dtype=dt, name="decoder")(f2d)  # (B, S, S, 32)
        pix = batch.pix
        f_rgb = jax.vmap(lambda f, p: f[p[:, 0], p[:, 1]])(f2d, pix).astype(jnp.float32)  # (B, P, 32)

        # --- point-wise encoders ------------------------------------------------------------------------------
        points = batch.points.astype(jnp.float32)
        pitch = batch.pitch.astype(jnp.float32)
        origin = batch.origin.astype(jnp.float32)
        center = grid_center(origin, pitch, D)
        offset = (points - center[:, None]) / pitch[:, None, None]  # voxel units
        r1 = nn.relu(nn.Dense(64, name="rgb1")(f_rgb))
        g1 = nn.relu(nn.Dense(8, name="geo1")(offset))
        r2 = nn.relu(nn.Dense(128, name="rgb2")(r1))
        g2 = nn.relu(nn.Dense(16, name="geo2")(g1))
        feat72 = jnp.concatenate([r1, g1], -1)
        feat144 = jnp.concatenate([r2, g2], -1)

        if cfg.uses_grid:
            # --- 3-D part ---------------------------------------------------------------------------------------
            vox = jax.vmap(lambda p, f, o, s: voxel.average_voxelize(p, f, o, s, D)[0])(
                points, feat144, origin, pitch
            )  # (B, D, D, D, 144)
            occ = batch.grid.astype(jnp.float32)
            if cfg.variant == "morefusion-occ":
                occ = jnp.zeros_like(occ)
            h = nn.relu(nn.Conv(8, (3, 3, 3), dtype=dt, name="occ1")(occ[..., None].astype(dt)))
            h = nn.relu(nn.Conv(16, (3, 3, 3), dtype=dt, name="occ2")(h))
            h = jnp.concatenate([vox.astype(dt), h], -1)  # (B, D, D, D, 160)
            pad = ((0, 1),) * 3
            h16 = nn.relu(nn.Conv(_ch(256, w), (3, 3, 3), 2, padding=pad, dtype=dt, name="conv3d_1")(h))
            h8 = nn.relu(nn.Conv(_ch(512, w), (3, 3, 3), 2, padding=pad, dtype=dt, name="conv3d_2")(h16))
            # stride-2 k3 convs padded (0, 1): coarse voxel i is centred on fine voxel 2i + 1
            o16 = origin + pitch[:, None]
            o8 = origin + 3.0 * pitch[:, None]
            s16 = jax.vmap(voxel.trilinear_interpolate)(h16.astype(jnp.float32), points, o16, 2 * pitch)
            s8 = jax.vmap(voxel.trilinear_interpolate)(h8.astype(jnp.float32), points, o8, 4 * pitch)
            feat = jnp.concatenate([feat72, feat144, s16, s8], -1)
        else:
            g = nn.relu(nn.Dense(_ch(512, w), name="df_conv5")(feat144))
            g = nn.relu(nn.Dense(_ch(1024, w), name="df_conv6")(g))
            glob = jnp.mean(g, axis=1, keepdims=True)  # (B, 1, C)
            feat = jnp.concatenate([feat72, feat144, jnp.broadcast_to(glob, (B, P, glob.shape[-1]))], -1)

        # --- per-point heads, one slot per class --------------------------------------------------------------
        def head(x, n_out, name):
            for i, c in enumerate((512, 256, 128)):
                x = nn.relu(nn.Dense(_ch(c, w), dtype=dt, name=f"{name}_{i}")(x))
            return nn.Dense(n_out * K, name=f"{name}_out", kernel_init=nn.initializers.normal(1e-3))(x)

        feat = feat.astype(dt)
        ci = batch.class_index.astype(jnp.int32)
        q = head(feat, 4, "quat").reshape(B, P, K, 4).astype(jnp.float32)
        t = head(feat, 3, "trans").reshape(B, P, K, 3).astype(jnp.float32)
        c = head(feat, 1, "conf").reshape(B, P, K).astype(jnp.float32)
        q = jnp.take_along_axis(q, ci[:, None, None, None], axis=2)[:, :, 0]
        t = jnp.take_along_axis(t, ci[:, None, None, None], axis=2)[:, :, 0]
        c = jnp.take_along_axis(c, ci[:, None, None], axis=2)[:, :, 0]
        q = q + jnp.asarray([1.0, 0.0, 0.0, 0.0])  # start near identity
        q = q / jnp.sqrt(jnp.sum(q * q, -1, keepdims=True) + 1e-12)
        trans = points + pitch[:, None, None] * t
        return PoseOutput(quat=q, trans=trans, conf=jax.nn.sigmoid(c), logit=c)


def init_params(cfg: PoseNetConfig, key: jax.Array, batch: PoseBatch):
    """Initial parameters for ``PoseNet(cfg)`` given an example batch (any batch size / point count).

    Shapes come from ``jax.eval_shape`` of the flax init; values are drawn on the host with the distributions of
    flax's defaults (kernels: truncated-normal LeCun, i.e. variance 1 / fan_in; output heads: normal(1e-3); biases 0;
    GroupNorm scales 1). Jit-compiling the flax init itself takes minutes on a small CPU, this takes milliseconds.
    """
    check_batch_shapes(cfg, batch)
    shapes = jax.eval_shape(lambda k, b: PoseNet(cfg).init(k, b), key, batch)

    def output_head(rng, names, shape, dtype):  # the output heads start near zero: normal(1e-3)
        return jnp.asarray(rng.normal(0.0, 1e-3, shape), dtype) if any(n.endswith("_out") for n in names) else None

    return learning.init_params_on_host(shapes, key, output_head)


count_params = learning.count_params


# ----------------------------------------------------------------------------------------------------------------
# Prediction
# ----------------------------------------------------------------------------------------------------------------


def select_pose(out: PoseOutput) -> tuple[jax.Array, jax.Array]:
    """Pose of the most confident point -> (T_cam_obj (B, 4, 4), confidence (B,))."""
    i = jnp.argmax(out.conf, axis=1)
    q = jnp.take_along_axis(out.quat, i[:, None, None], axis=1)[:, 0]
    t = jnp.take_along_axis(out.trans, i[:, None, None], axis=1)[:, 0]
    return geo.se3_from_quat_pos(q, t), jnp.take_along_axis(out.conf, i[:, None], axis=1)[:, 0]


def predict(cfg: PoseNetConfig, params, batch: PoseBatch) -> tuple[jax.Array, jax.Array]:
    """Network forward + most-confident-point selection -> (T_cam_obj (B, 4, 4), confidence (B,))."""
    return select_pose(PoseNet(cfg).apply(params, batch))


# ----------------------------------------------------------------------------------------------------------------
# Loss
# ----------------------------------------------------------------------------------------------------------------


def _safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    return jnp.sqrt(jnp.sum(x * x, axis=axis) + 1e-12)


def per_point_add(R: jax.Array, t: jax.Array, R_gt: jax.Array, t_gt: jax.Array, model_points: jax.Array) -> jax.Array:
    """ADD of per-point hypotheses.

    R (P, 3, 3), t (P, 3): hypotheses; R_gt (3, 3), t_gt (3,): ground truth; model_points (M, 3) object frame, metres
    -> (P,) mean distance (m) between model points under each hypothesis and under the ground truth.
    """
    chex.assert_rank([R, t, R_gt, t_gt, model_points], [3, 2, 2, 1, 2])
    dR = R - R_gt[None]
    diff = jnp.einsum("pij,mj->pmi", dR, model_points) + (t - t_gt[None])[:, None, :]
    return jnp.mean(_safe_norm(diff), axis=1)


def per_point_add_s(R: jax.Array, t: jax.Array, R_gt: jax.Array, t_gt: jax.Array, model_points: jax.Array) -> jax.Array:
    """ADD-S (symmetric, nearest neighbour) of per-point hypotheses; shapes as :func:`per_point_add` -> (P,).

    For every ground-truth model point the distance to the nearest predicted model point, averaged. The nearest
    neighbour index is found without gradient and the distance to it is differentiated (as DenseFusion does).
    """
    chex.assert_rank([R, t, R_gt, t_gt, model_points], [3, 2, 2, 1, 2])
    # predicted points expressed in the ground-truth object frame: x_pn = A_p m_n + b_p
    A = jnp.einsum("ji,pjk->pik", R_gt, R)
    b = jnp.einsum("ji,pj->pi", R_gt, t - t_gt[None])
    x = jnp.einsum("pij,nj->pni", A, model_points) + b[:, None, :]  # (P, M, 3)
    xs = jax.lax.stop_gradient(x)
    d2 = (
        jnp.sum(xs * xs, -1)[:, None, :]
        + jnp.sum(model_points * model_points, -1)[None, :, None]
        - 2.0 * jnp.einsum("pni,mi->pmn", xs, model_points)
    )  # (P, M_gt, M_pred)
    nn_idx = jnp.argmin(d2, axis=-1)  # (P, M)
    x_nn = jnp.take_along_axis(x, nn_idx[..., None], axis=1)  # (P, M, 3)
    return jnp.mean(_safe_norm(x_nn - model_points[None]), axis=1)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    lambda_conf: float = LAMBDA_CONF
    adds_batch: int = 4  # samples per step of the sequential ADD-S map (memory: adds_batch * P * M^2 floats)


def pose_loss(
    out: PoseOutput,
    T_gt: jax.Array,
    model_points: jax.Array,
    use_adds: jax.Array,
    lambda_conf: float = LAMBDA_CONF,
    adds_batch: int = 4,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Confidence-weighted per-point ADD(-S) loss L = mean_b mean_i (ADD_i c_i - lambda log c_i).

    out: network output (B, P, ...); T_gt: (B, 4, 4); model_points: (B, M, 3) model points of each instance's class
    (object frame, metres); use_adds: (B,) bool, ADD-S instead of ADD for that instance (symmetric class and after the
    warm-up). Returns (scalar loss, metrics) where metrics hold the per-instance ADD(-S) of the selected pose
    ``dist`` (B,), the mean per-point distance and the mean confidence.
    """
    B, P = out.conf.shape
    chex.assert_shape(out.quat, (B, P, 4))
    chex.assert_shape(out.trans, (B, P, 3))
    chex.assert_shape(T_gt, (B, 4, 4))
    chex.assert_shape(use_adds, (B,))
    if model_points.ndim != 3 or model_points.shape[0] != B or model_points.shape[2] != 3:
        raise ValueError(f"model_points must be (B={B}, M, 3), got {model_points.shape}")
    R = geo.quat_to_mat(out.quat)  # (B, P, 3, 3)
    R_gt, t_gt = T_gt[:, :3, :3], T_gt[:, :3, 3]
    d_add = jax.vmap(per_point_add)(R, out.trans, R_gt, t_gt, model_points)  # (B, P)

    def with_adds(_):
        d_s = jax.lax.map(
            lambda a: per_point_add_s(*a), (R, out.trans, R_gt, t_gt, model_points), batch_size=min(adds_batch, B)
        )
        return jnp.where(use_adds[:, None], d_s, d_add)

    d = jax.lax.cond(jnp.any(use_adds), with_adds, lambda _: d_add, None)
    log_c = jax.nn.log_sigmoid(out.logit)
    loss = jnp.mean(d * out.conf - lambda_conf * log_c)
    i = jnp.argmax(out.conf, axis=1)
    dist = jnp.take_along_axis(d, i[:, None], axis=1)[:, 0]
    metrics = {"loss": loss, "dist_selected": jnp.mean(dist), "dist_mean": jnp.mean(d), "conf_mean": jnp.mean(out.conf)}
    return loss, {**metrics, "dist": dist}


# ----------------------------------------------------------------------------------------------------------------
# Synthetic batches (tests, benchmarks)
# ----------------------------------------------------------------------------------------------------------------


def synthetic_batch(cfg: PoseNetConfig, seed: int, batch_size: int, n_points: int, model_points: np.ndarray,
                    distance: float = 0.7) -> PoseBatch:
    """A geometrically consistent random batch, without rendering.

    Each instance: a random class, a uniformly random rotation, a translation ~``distance`` m in front of the camera;
    its points are the class's model points (``model_points`` (K, M, 3), object frame, m) posed into the camera
    frame; pixels are their pinhole projections mapped onto the crop, coloured by the object-frame coordinate (so
    RGB carries pose information); the no-entry grid marks a floor below the object. For shape, gradient, overfit
    tests and speed benchmarks.
    """
    from scipy.spatial.transform import Rotation

    model_points = np.asarray(model_points, np.float32)
    K = cfg.n_classes
    if model_points.ndim != 3 or model_points.shape[0] != K or model_points.shape[2] != 3:
        raise ValueError(f"model_points must be (K={K}, M, 3), got {model_points.shape}")
    rng = np.random.default_rng(seed)
    B, P, S, D = batch_size, n_points, cfg.image_size, cfg.grid_size
    ci = rng.integers(0, K, B).astype(np.int32)
    R = Rotation.random(B, random_state=rng).as_matrix().astype(np.float32)
    t = np.concatenate([rng.normal(0, 0.05, (B, 2)), distance + rng.normal(0, 0.05, (B, 1))], 1).astype(np.float32)
    sel = rng.integers(0, model_points.shape[1], (B, P))
    m = model_points[ci[:, None], sel]  # (B, P, 3)
    points = np.einsum("bij,bpj->bpi", R, m) + t[:, None]
    uv = points[..., :2] / points[..., 2:3]
    lo, hi = uv.min(1, keepdims=True), uv.max(1, keepdims=True)
    ext = np.maximum((hi - lo).max(-1, keepdims=True), 1e-6)
    pix = np.clip(((uv - lo) / ext * (S - 1)).round(), 0, S - 1).astype(np.int32)[..., ::-1]  # (row, col)
    pix = np.ascontiguousarray(pix)
    ext_m = np.abs(model_points).max(axis=(1, 2))[ci][:, None, None]
    colour = np.clip(127.5 + 127.0 * m / ext_m, 1, 255).astype(np.uint8)
    rgb = np.zeros((B, S, S, 3), np.uint8)
    rgb[np.arange(B)[:, None], pix[..., 0], pix[..., 1]] = colour
    diag = np.linalg.norm(model_points.max(1) - model_points.min(1), axis=-1)[ci]
    pitch = (diag / D).astype(np.float32)
    center = np.median(points, axis=1)
    origin = (center - pitch[:, None] * (D - 1) / 2).astype(np.float32)
    ys = origin[:, 1, None] + pitch[:, None] * np.arange(D)  # voxel centre y (camera y points down)
    floor = ys > points[..., 1].max(1, keepdims=True) + pitch[:, None]
    grid = np.broadcast_to(floor[:, None, :, None], (B, D, D, D)).astype(np.uint8)
    T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    return PoseBatch(rgb=jnp.asarray(rgb), pix=jnp.asarray(pix), points=jnp.asarray(points, jnp.float32),
                     class_index=jnp.asarray(ci), origin=jnp.asarray(origin), pitch=jnp.asarray(pitch),
                     grid=jnp.asarray(np.ascontiguousarray(grid)), T_cam_obj=jnp.asarray(T))


def box_model_points(extents: Sequence[Sequence[float]], n: int, seed: int = 0) -> np.ndarray:
    """(K, n, 3) points sampled uniformly on the surfaces of centred boxes with the given (K, 3) extents (m)."""
    rng = np.random.default_rng(seed)
    out = []
    for e in np.asarray(extents, np.float64):
        p = rng.uniform(-0.5, 0.5, (n, 3))
        ax = rng.integers(0, 3, n)
        p[np.arange(n), ax] = np.sign(rng.uniform(-1, 1, n)) * 0.5
        out.append(p * e)
    return np.asarray(out, np.float32)
