"""CAD alignment: accept an object's pose once successive hypotheses agree, then map it with its CAD model.

Per object slot the last ``history`` (6) world-frame pose hypotheses ``T_world_cad`` are kept. When a new one
arrives it is compared with the earlier ones; if at least ``min_agree`` (2) of them agree with the newest within
ADD < 2 cm (ADD-S < 1 cm for symmetric classes), the newest pose is accepted. An accepted object switches from
its fused grid to its CAD model in the map (:func:`switch_to_cad`: the grid becomes the voxelized model at the
accepted pose and is frozen). Accepted objects ignore further hypotheses.

State is a frozen pytree (:class:`CADState`); :func:`add_hypothesis` is jittable (slot may be traced).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mf import fusion, metrics, voxel
from mf.voxel import check_finite, check_shape

__all__ = ["CADParams", "CADState", "init_state", "add_hypothesis", "cad_occupancy", "switch_to_cad"]


@dataclasses.dataclass(frozen=True)
class CADParams:
    history: int = 6  # hypotheses kept per object (including the newest)
    min_agree: int = 2  # earlier hypotheses that must agree with the newest
    add_threshold: float = 0.02  # m, ADD for non-symmetric classes
    adds_threshold: float = 0.01  # m, ADD-S for symmetric classes

    def __post_init__(self):
        if not 1 <= self.min_agree < self.history:
            raise ValueError(f"CADParams: need 1 <= min_agree < history, got {self.min_agree}, {self.history}")
        if self.add_threshold <= 0 or self.adds_threshold <= 0:
            raise ValueError("CADParams: thresholds must be > 0")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CADState:
    """K object slots, H = history."""

    poses: jax.Array  # (K, H, 4, 4) world-frame hypotheses, oldest first, newest at [:, -1]
    count: jax.Array  # (K,) int32 hypotheses received so far
    accepted: jax.Array  # (K,) bool
    T_accepted: jax.Array  # (K, 4, 4) accepted pose (identity until accepted)
    n_agree: jax.Array  # (K,) int32 agreeing earlier hypotheses at the last update


def init_state(params: CADParams, max_objects: int) -> CADState:
    K, H = int(max_objects), params.history
    eye = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (K, 4, 4))
    return CADState(
        poses=jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (K, H, 4, 4)),
        count=jnp.zeros((K,), jnp.int32),
        accepted=jnp.zeros((K,), bool),
        T_accepted=eye,
        n_agree=jnp.zeros((K,), jnp.int32),
    )


def add_hypothesis(
    params: CADParams,
    state: CADState,
    slot: int | jax.Array,
    T_world_cad: jax.Array,  # (4, 4)
    points: jax.Array,  # (P, 3) model points, object frame, m
    symmetric: bool | jax.Array,
    point_mask: jax.Array | None = None,  # (P,) bool
) -> tuple[CADState, jax.Array]:
    """Record a new pose hypothesis of ``slot``; returns (state, accepted_now () bool: accepted by this call)."""
    T_world_cad = jnp.asarray(T_world_cad, jnp.float32)
    check_shape("T_world_cad", T_world_cad, (4, 4))
    check_finite("T_world_cad", T_world_cad)
    points = jnp.asarray(points, jnp.float32)
    check_shape("points", points, (None, 3))
    if points.shape[0] == 0:
        raise ValueError("points: zero model points")
    if point_mask is not None:
        check_shape("point_mask", point_mask, (points.shape[0],))
        if not isinstance(point_mask, jax.core.Tracer) and not np.any(np.asarray(point_mask)):
            raise ValueError("point_mask: no valid model points")
    if isinstance(slot, (int, np.integer)) and not 0 <= slot < state.count.shape[0]:
        raise ValueError(f"slot {slot} out of range [0, {state.count.shape[0]})")
    return _add_jit(params, state, jnp.asarray(slot, jnp.int32), T_world_cad, points,
                    jnp.asarray(symmetric, bool), point_mask)


@jax.jit(static_argnums=0)
def _add_jit(params: CADParams, state: CADState, slot, T, points, symmetric, point_mask):
    H = params.history
    frozen = state.accepted[slot]
    hist = jnp.concatenate([state.poses[slot, 1:], T[None]], axis=0)  # (H, 4, 4), newest last
    count = state.count[slot] + 1
    earlier = hist[:-1]  # (H - 1, 4, 4)
    valid = jnp.arange(H - 1) >= (H - 1) - jnp.minimum(count - 1, H - 1)  # filled entries
    err = metrics.add_or_adds(earlier, jnp.broadcast_to(T, earlier.shape), points, symmetric, point_mask)
    thr = jnp.where(symmetric, params.adds_threshold, params.add_threshold)
    n_agree = jnp.sum(valid & (err < thr)).astype(jnp.int32)
    accept = ~frozen & (n_agree >= params.min_agree)
    new = CADState(
        poses=jnp.where(frozen, state.poses, state.poses.at[slot].set(hist)),
        count=jnp.where(frozen, state.count, state.count.at[slot].set(count)),
        accepted=state.accepted.at[slot].set(state.accepted[slot] | accept),
        T_accepted=jnp.where(accept, state.T_accepted.at[slot].set(T), state.T_accepted),
        n_agree=jnp.where(frozen, state.n_agree, state.n_agree.at[slot].set(n_agree)),
    )
    return new, accept


def cad_occupancy(points_world: jax.Array, origin: jax.Array, pitch, dim: int, threshold: float = 1.0,
                  mask=None) -> jax.Array:
    """Occupancy (dim, dim, dim) float32 {0, 1} of a posed CAD model, world frame: voxels whose centre is within
    ``threshold`` voxels of one of its solid points (P, 3). With solid points on a lattice no coarser than the voxel
    pitch (``sim.objects`` solid grids) this covers the whole solid without holes, overshooting the surface by at
    most ~half a voxel."""
    g = voxel.occupancy_voxelize(points_world, origin, pitch, dim, threshold=threshold, mask=mask)
    return (g > 0).astype(jnp.float32)


def switch_to_cad(
    fparams: fusion.FusionParams,
    fstate: fusion.FusionState,
    slot: int,
    T_world_cad: jax.Array,  # (4, 4)
    model_points: jax.Array,  # (P, 3) solid points (ObjectClass.solid_points), object frame
) -> fusion.FusionState:
    """Replace the fused grid of ``slot`` by the CAD model voxelized at ``T_world_cad`` and freeze it."""
    T = jnp.asarray(T_world_cad, jnp.float32)
    check_shape("T_world_cad", T, (4, 4))
    check_finite("T_world_cad", T)
    model_points = jnp.asarray(model_points, jnp.float32)
    check_shape("model_points", model_points, (None, 3))
    if model_points.shape[0] == 0:
        raise ValueError("model_points: zero points")
    pw = model_points @ T[:3, :3].T + T[:3, 3]
    occ = cad_occupancy(pw, fstate.origins[slot], fstate.pitches[slot], fparams.dim)
    if not isinstance(occ, jax.core.Tracer) and float(occ.sum()) == 0:
        raise ValueError(f"switch_to_cad: the CAD model at this pose lies outside the grid of slot {slot}")
    return fusion.set_object_occupancy(fparams, fstate, slot, occ, freeze=True)
