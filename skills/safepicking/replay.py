"""Prioritized experience replay as a functional pytree (SafePicking's learner, design section 2; YARR/Dopamine
proportional variant).

* Storage: any pytree of transitions; every leaf gets a leading ``capacity`` axis (default 50,000), filled as a
  ring buffer (the oldest entries are overwritten once full).
* New transitions enter at ``max_priority``, the largest priority ever recorded (1.0 at the start).
* Sampling is with replacement, proportional to the stored priority (exponent 1): ``P(i) = p_i / sum_j p_j``;
  empty slots have priority 0 and are never drawn.
* The learner sets ``p_i = sqrt(huber_i + 1e-12)`` (:func:`priority_from_loss`) and weights the loss by the
  importance-sampling weights ``w_i = 1 / sqrt(p_i)``, normalised by the batch maximum
  (:func:`importance_weights`).

Everything is a pure function of ``ReplayState`` (jit-safe; ``capacity`` and batch sizes are static).
Sampling an empty buffer is not meaningful (the learner waits for the warm-up, see ``dqn.updates_due``).
When a batch holds the same slot twice, :func:`update_priorities` keeps one of the two values.

Storage layout (the authors' scale: 50,000 transitions of 128 x 128 heightmaps). A buffer initialised from a
:class:`Transition` of ``observation.Observation`` s stores it compactly (:class:`StoredTransition`): the heightmap
once per transition at float16 (|error| <= 2^-11 |h|: <= 0.27 mm up to 0.55 m), the target mask bit-packed
(uint8, 8 cells a byte), and of ``next_obs`` only the fields a step changes (``observation.STEP_FIELDS``: current
object poses and the ee history) -- heightmap, mask, labels, flags, ``*_init`` and origin are static per episode,
so ``next_obs`` shares them with ``obs`` (:func:`check_static` verifies this on concrete inputs). :func:`add_batch`
packs incoming transitions and :func:`sample` returns unpacked ones (float32 heightmap, bool mask), so callers see
plain :class:`Transition` s either way. Other pytrees (toy observations) are stored as given.
:func:`bytes_per_transition` gives the footprint of either layout.

Why hand-written: the sum tree of Dopamine/YARR is a host-side structure; on an accelerator a cumulative sum over
50,000 priorities per batch (``jax.random.choice`` with ``p``) is a single cheap kernel and keeps the buffer a
plain pytree that jit, donation and checkpointing handle.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from skills.safepicking import observation as ob

__all__ = ["Transition", "StoredTransition", "ReplayState", "init", "add", "add_batch", "sample",
           "update_priorities", "priority_from_loss", "importance_weights", "pack", "unpack", "check_static",
           "bytes_per_transition", "random_transitions"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Transition:
    """One step (or a batch: leading axes on every field).

    obs / next_obs: observations (any pytree the Q function takes, e.g. ``observation.Observation``);
    motion: () int32 motion index; terminate: () int32 flag 0/1; reward: () f32; done: () bool (no bootstrap:
    terminated, last step, or invalid step); next_valid: (M,) bool IK-valid motions at ``next_obs`` (used only
    with ``mask_target``).
    """

    obs: Any
    motion: jax.Array
    terminate: jax.Array
    reward: jax.Array
    done: jax.Array
    next_obs: Any
    next_valid: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StoredTransition:
    """The compact layout of a :class:`Transition` of Observations (leading axes ``...`` on every field).

    obs: the ``Observation`` with ``heightmap`` and ``maskmap`` set to None (its small fields, float32);
    heightmap (..., 128, 128) float16; mask_bits (..., 128, 16) uint8 (``jnp.packbits`` of the bool mask along
    columns); next_object_poses (..., 8, 7) and next_ee_poses (..., 5, 7) f32 (``observation.STEP_FIELDS`` of
    ``next_obs``); motion, terminate, reward, done, next_valid as in :class:`Transition`.
    """

    obs: Any
    heightmap: jax.Array
    mask_bits: jax.Array
    next_object_poses: jax.Array
    next_ee_poses: jax.Array
    motion: jax.Array
    terminate: jax.Array
    reward: jax.Array
    done: jax.Array
    next_valid: jax.Array


def _packable(t: Any) -> bool:
    return isinstance(t, Transition) and isinstance(t.obs, ob.Observation) and isinstance(t.next_obs, ob.Observation)


def check_static(t: Any) -> None:
    """Raise ValueError if a field of ``t.next_obs`` outside ``observation.STEP_FIELDS`` differs from ``t.obs``
    (the compact layout stores those fields once). Tracers (inside jit) and pytrees that are not a
    :class:`Transition` of Observations are not checked."""
    if not _packable(t):
        return
    for f in dataclasses.fields(ob.Observation):
        if f.name in ob.STEP_FIELDS:
            continue
        a, b = getattr(t.obs, f.name), getattr(t.next_obs, f.name)
        if isinstance(a, jax.core.Tracer) or isinstance(b, jax.core.Tracer):
            continue
        if np.shape(a) != np.shape(b) or not np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True):
            raise ValueError(
                f"next_obs.{f.name} differs from obs.{f.name}, but the replay buffer stores it once per transition "
                f"(only {', '.join(ob.STEP_FIELDS)} may change in a step, see observation.update_observation); "
                "build next_obs with update_observation, or store plain transitions with replay.init(..., "
                "compact=False)")


def pack(t: Transition) -> StoredTransition:
    """:class:`StoredTransition` of ``t`` (Observations, any leading axes); checks :func:`check_static`."""
    if not _packable(t):
        raise TypeError("replay.pack needs a Transition whose obs and next_obs are observation.Observation")
    check_static(t)
    mask = jnp.asarray(t.obs.maskmap) != 0
    return StoredTransition(
        obs=dataclasses.replace(t.obs, heightmap=None, maskmap=None),
        heightmap=jnp.asarray(t.obs.heightmap).astype(jnp.float16), mask_bits=jnp.packbits(mask, axis=-1),
        next_object_poses=jnp.asarray(t.next_obs.object_poses), next_ee_poses=jnp.asarray(t.next_obs.ee_poses),
        motion=t.motion, terminate=t.terminate, reward=t.reward, done=t.done, next_valid=t.next_valid)


def unpack(s: Any) -> Any:
    """The :class:`Transition` of a :class:`StoredTransition` (float32 heightmap, bool mask; ``next_obs`` = ``obs``
    with the stored step fields); any other pytree is returned as is."""
    if not isinstance(s, StoredTransition):
        return s
    obs = dataclasses.replace(s.obs, heightmap=s.heightmap.astype(jnp.float32),
                              maskmap=jnp.unpackbits(s.mask_bits, axis=-1, count=ob.HEIGHTMAP_SIZE).astype(bool))
    nxt = dataclasses.replace(obs, object_poses=s.next_object_poses, ee_poses=s.next_ee_poses)
    return Transition(obs=obs, motion=s.motion, terminate=s.terminate, reward=s.reward, done=s.done, next_obs=nxt,
                      next_valid=s.next_valid)


def random_transitions(key: jax.Array, n: int, n_motions: int = 486) -> Transition:
    """``n`` well-formed random transitions (leaves (n, ...)) for tests and benchmarks: random observations
    (``observation.random_observation``), ``next_obs`` from ``observation.update_observation`` with random object
    and tip poses (so its static fields are those of ``obs``, as in the environments)."""
    ks = jax.random.split(key, 7)
    obs = ob.random_observation(ks[0], (n,))
    pos = jax.random.uniform(ks[1], (n * ob.N_OBJECTS * 3,), minval=0.3, maxval=0.7).reshape(n, ob.N_OBJECTS, 3)
    quat = jax.random.normal(ks[2], (n * ob.N_OBJECTS * 4,)).reshape(n, ob.N_OBJECTS, 4)
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    tip = jax.random.uniform(ks[3], (n * 3,), minval=0.3, maxval=0.7).reshape(n, 3)
    nxt = ob.update_observation(obs, pos, quat, tip, jnp.tile(jnp.asarray([0.0, 1.0, 0.0, 0.0]), (n, 1)))
    return Transition(obs=obs, motion=jax.random.randint(ks[4], (n,), 0, n_motions),
                      terminate=jnp.arange(n, dtype=jnp.int32) % 2, reward=jax.random.normal(ks[5], (n,)),
                      done=jnp.arange(n) % 3 == 0, next_obs=nxt,
                      next_valid=(jax.random.uniform(ks[6], (n * n_motions,)) < 0.7).reshape(n, n_motions))


def _stored(example: Any, compact: bool) -> Any:
    return pack(example) if compact and _packable(example) else example


def bytes_per_transition(example: Any, compact: bool = True) -> int:
    """Bytes one transition shaped like ``example`` takes in a buffer (data + its float32 priority), without
    allocating one (``jax.eval_shape``)."""
    shapes = jax.eval_shape(lambda e: _stored(e, compact), example)
    return int(sum(np.prod(x.shape, dtype=np.int64) * np.dtype(x.dtype).itemsize
                   for x in jax.tree_util.tree_leaves(shapes))) + 4


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ReplayState:
    """data: pytree, leaves (capacity, ...); priority: (capacity,) f32 (0 = empty); max_priority: () f32;
    insert: () int32 next slot to write; size: () int32 number of filled slots."""

    data: Any
    priority: jax.Array
    max_priority: jax.Array
    insert: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return int(self.priority.shape[0])


def init(example: Any, capacity: int = 50_000, compact: bool = True) -> ReplayState:
    """Empty buffer for transitions shaped like ``example`` (a pytree of arrays without the capacity axis; its
    values are ignored, its dtypes kept). A :class:`Transition` of Observations is stored in the compact layout
    (module doc) unless ``compact=False``."""
    if int(capacity) < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    capacity = int(capacity)
    example = jax.eval_shape(lambda e: _stored(e, compact), example)
    data = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity, *x.shape), x.dtype), example)
    return ReplayState(data=data, priority=jnp.zeros((capacity,), jnp.float32),
                       max_priority=jnp.ones((), jnp.float32), insert=jnp.zeros((), jnp.int32),
                       size=jnp.zeros((), jnp.int32))


def add_batch(state: ReplayState, items: Any) -> ReplayState:
    """Append ``n`` transitions (leaves with a leading axis n <= capacity) at ``max_priority``; a compact buffer
    packs :class:`Transition` s (:func:`pack`, which checks :func:`check_static` outside jit)."""
    C = state.capacity
    if isinstance(state.data, StoredTransition) and not isinstance(items, StoredTransition):
        items = pack(items)
    leaves = jax.tree_util.tree_leaves(items)
    n = int(leaves[0].shape[0])
    if n > C:
        raise ValueError(f"cannot add {n} transitions at once to a replay buffer of capacity {C}")
    chex.assert_tree_shape_prefix(items, (n,))
    chex.assert_trees_all_equal_structs(items, jax.tree_util.tree_map(lambda x: x[0], state.data))
    idx = (state.insert + jnp.arange(n, dtype=jnp.int32)) % C
    data = jax.tree_util.tree_map(lambda buf, x: buf.at[idx].set(x.astype(buf.dtype)), state.data, items)
    return ReplayState(data=data, priority=state.priority.at[idx].set(state.max_priority),
                       max_priority=state.max_priority, insert=(state.insert + n) % C,
                       size=jnp.minimum(state.size + n, C).astype(jnp.int32))


def add(state: ReplayState, item: Any) -> ReplayState:
    """Append one transition (leaves without a leading axis) at ``max_priority``."""
    return add_batch(state, jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], item))


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> tuple[jax.Array, Any, jax.Array]:
    """Draw ``batch_size`` slots with replacement, ``P(i) = p_i / sum p``.

    Returns ``(indices (B,) int32, items (pytree, leaves (B, ...)), priorities (B,) of the drawn slots)``; items
    of a compact buffer are unpacked (:func:`unpack`) to :class:`Transition` s.
    """
    idx = jax.random.choice(key, state.capacity, (int(batch_size),), replace=True, p=state.priority)
    idx = idx.astype(jnp.int32)
    items = jax.tree_util.tree_map(lambda buf: buf[idx], state.data)
    return idx, unpack(items), state.priority[idx]


def update_priorities(state: ReplayState, indices: jax.Array, priorities: jax.Array) -> ReplayState:
    """Set ``priority[indices] = priorities`` (both (B,)) and raise ``max_priority`` to their maximum."""
    chex.assert_rank(indices, 1)
    chex.assert_equal_shape([indices, priorities])
    p = priorities.astype(jnp.float32)
    return dataclasses.replace(state, priority=state.priority.at[indices].set(p),
                               max_priority=jnp.maximum(state.max_priority, jnp.max(p)))


def priority_from_loss(loss: jax.Array, eps: float = 1e-12) -> jax.Array:
    """Priority ``sqrt(loss + eps)`` of per-transition (unweighted) Huber losses."""
    return jnp.sqrt(loss + eps)


def importance_weights(priorities: jax.Array) -> jax.Array:
    """IS weights ``(1 / sqrt(p)) / max_batch(1 / sqrt(p))`` of the sampled priorities ``(B,)`` (all in (0, 1])."""
    w = jax.lax.rsqrt(priorities)
    return w / jnp.max(w)
