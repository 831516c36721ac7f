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

__all__ = ["ReplayState", "init", "add", "add_batch", "sample", "update_priorities", "priority_from_loss",
           "importance_weights"]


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


def init(example: Any, capacity: int = 50_000) -> ReplayState:
    """Empty buffer for transitions shaped like ``example`` (a pytree of arrays without the capacity axis; its
    values are ignored, its dtypes kept -- e.g. a bool or float16 heightmap halves the memory)."""
    if int(capacity) < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    capacity = int(capacity)
    data = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example)
    return ReplayState(data=data, priority=jnp.zeros((capacity,), jnp.float32),
                       max_priority=jnp.ones((), jnp.float32), insert=jnp.zeros((), jnp.int32),
                       size=jnp.zeros((), jnp.int32))


def add_batch(state: ReplayState, items: Any) -> ReplayState:
    """Append ``n`` transitions (leaves with a leading axis n <= capacity) at ``max_priority``."""
    C = state.capacity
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

    Returns ``(indices (B,) int32, items (pytree, leaves (B, ...)), priorities (B,) of the drawn slots)``.
    """
    idx = jax.random.choice(key, state.capacity, (int(batch_size),), replace=True, p=state.priority)
    idx = idx.astype(jnp.int32)
    items = jax.tree_util.tree_map(lambda buf: buf[idx], state.data)
    return idx, items, state.priority[idx]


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
