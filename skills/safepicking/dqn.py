"""SafePicking 1-step DQN (thesis ch. 4, design section 2): pure functions in the rlax + chex style.

Q functions have the form ``q_fn(params, obs, key, train, motion=None) -> Q[B, M, 2]``, and ``Q[B, 2]`` of each
state's own motion for ``motion (B,)`` int (``skills.safepicking.qnet.make_q_fn``; M = 486 motions x terminate flag,
``actions`` documents the layout; nothing here assumes M = 486). :func:`gather_motion` gives a Q function of the
form ``q_fn(params, obs, key, train) -> Q[B, M, 2]`` the ``motion`` argument (all motions scored, then gathered).

Learning (one learner iteration, :func:`learner_step` = sample + :func:`update` + priority write-back):

* target ``y = r + gamma (1 - done) max_{m', f'} Q_target(s', m', f')`` -- max over the target network, no
  double-Q, gamma 0.9, over all M x 2 outputs as in the design (``mask_target=True`` restricts the max to the
  IK-valid motions stored with the transition);
* loss ``mean_b w_b huber(Q(s_b, m_b, f_b) - y_b)`` with smooth-L1 / Huber (delta = beta = 1) and the PER weights
  ``w`` (``replay.importance_weights``); new priorities ``sqrt(huber_b + 1e-12)``;
* Adam (lr 1e-3, no gradient clipping), then the Polyak update ``target <- tau online + (1 - tau) target`` with
  tau 0.005 after every gradient step.

Choice not fixed by the design: the online forward runs in training mode (dropout on, as the authors' learner);
the target forward runs with dropout off (a deterministic bootstrap target).

Acting: :func:`select_action` is epsilon-greedy over the IK-valid motions: with probability epsilon a uniformly
random valid motion with terminate flag ~ Bernoulli(0.2), otherwise the best valid (motion, flag) pair; at the
last step of an episode the flag is forced to 1. Epsilon falls linearly from 1.0 to 0.01 over the first 5,000
learner iterations (:func:`epsilon`). A state with no valid motion has no action: the environment ends the
episode (reward -1) and must not use the returned motion.

Throttling: replay ratio 16 = (batch x updates) / new transitions, i.e. ``ratio / batch`` = 1/8 learner update per
new transition after a warm-up of 1,000 transitions (:func:`updates_due`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import chex
import jax
import jax.numpy as jnp
import optax

from mf import learning
from skills.safepicking import replay

__all__ = ["DQNConfig", "Transition", "DQNState", "make_optimizer", "init_state", "epsilon", "gather_motion",
           "updates_per_transition", "updates_due", "soft_update", "td_target", "td_loss", "update",
           "learner_step", "greedy_action", "select_action"]

QFn = Callable[..., jax.Array]


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    """DQN and replay hyper-parameters (defaults = the authors' ``train.py``); hashable, overridable from configs."""

    gamma: float = 0.9  # discount (train.py overrides the class default 0.99)
    learning_rate: float = 1e-3  # Adam
    tau: float = 0.005  # Polyak soft target update, every gradient step
    huber_delta: float = 1.0  # smooth-L1 beta
    batch_size: int = 128
    replay_capacity: int = 50_000
    replay_ratio: float = 16.0  # (batch x updates) / new transitions
    warmup_transitions: int = 1000
    priority_eps: float = 1e-12  # priority = sqrt(huber + eps)
    epsilon_start: float = 1.0
    epsilon_end: float = 0.01
    epsilon_decay_iterations: int = 5000  # learner iterations
    explore_terminate_prob: float = 0.2  # P(flag = 1) for an exploratory action
    max_episode_steps: int = 5  # the flag is forced to 1 at this step
    max_iterations: int = 100_000  # learner iterations of a training run
    mask_target: bool = False  # max over IK-valid next motions only (the design takes the max over all)

    def __post_init__(self):
        errors = []
        if not 0.0 <= self.gamma <= 1.0:
            errors.append(f"gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            errors.append(f"tau must be in (0, 1], got {self.tau}")
        for name in ("learning_rate", "huber_delta", "replay_ratio"):
            if not getattr(self, name) > 0:
                errors.append(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("batch_size", "replay_capacity", "epsilon_decay_iterations", "max_episode_steps"):
            if int(getattr(self, name)) < 1:
                errors.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.warmup_transitions < 0:
            errors.append(f"warmup_transitions must be >= 0, got {self.warmup_transitions}")
        for name in ("epsilon_start", "epsilon_end", "explore_terminate_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                errors.append(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if errors:
            raise ValueError("invalid DQNConfig: " + "; ".join(errors))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DQNConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown DQNConfig key(s) {unknown}; valid keys: {sorted(fields)}")
        return cls(**d)


Transition = replay.Transition  # one step (fields documented there)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DQNState:
    """step: () int32 learner iterations done; params / target_params: network parameters; opt_state: Adam."""

    step: jax.Array
    params: Any
    target_params: Any
    opt_state: Any


def make_optimizer(cfg: DQNConfig) -> optax.GradientTransformation:
    """Adam with the configured learning rate, no clipping."""
    return optax.adam(cfg.learning_rate)


def init_state(params: Any, cfg: DQNConfig) -> DQNState:
    """Learner state with the target network a copy of ``params``."""
    return DQNState(step=jnp.zeros((), jnp.int32), params=params,
                    target_params=jax.tree_util.tree_map(jnp.array, params),
                    opt_state=make_optimizer(cfg).init(params))


def epsilon(cfg: DQNConfig, iteration: jax.Array | int) -> jax.Array:
    """Exploration rate at a learner iteration: linear from ``epsilon_start`` to ``epsilon_end`` over
    ``epsilon_decay_iterations``, constant after."""
    return optax.linear_schedule(cfg.epsilon_start, cfg.epsilon_end, cfg.epsilon_decay_iterations)(iteration)


def updates_per_transition(cfg: DQNConfig) -> float:
    """Learner updates per new env transition: ``replay_ratio / batch_size`` (16 / 128 = 0.125)."""
    return cfg.replay_ratio / cfg.batch_size


def updates_due(cfg: DQNConfig, n_transitions: int, n_updates: int) -> int:
    """How many learner updates may run now, given ``n_transitions`` added in total and ``n_updates`` done:
    ``floor((n_transitions - warmup) * ratio / batch) - n_updates`` (0 before the warm-up; never negative, so a
    learner ahead of the actors waits)."""
    if n_transitions < cfg.warmup_transitions:
        return 0
    allowed = math.floor((n_transitions - cfg.warmup_transitions) * cfg.replay_ratio / cfg.batch_size + 1e-9)
    return max(0, allowed - int(n_updates))


def soft_update(target_params: Any, params: Any, tau: float) -> Any:
    """Polyak update ``tau * params + (1 - tau) * target_params`` (``optax.incremental_update``)."""
    return optax.incremental_update(params, target_params, tau)


def td_target(q_next: jax.Array, reward: jax.Array, done: jax.Array, gamma: float,
              next_valid: jax.Array | None = None) -> jax.Array:
    """``r + gamma (1 - done) max Q_next`` for ``q_next (B, M, 2)``, ``reward``/``done`` (B,); ``next_valid (B, M)``
    restricts the max to valid motions (a state with none valid bootstraps 0)."""
    B, M, F = q_next.shape
    chex.assert_shape([reward, done], (B,))
    if next_valid is not None:
        chex.assert_shape(next_valid, (B, M))
        q_next = jnp.where(next_valid[..., None], q_next, -jnp.inf)
    best = jnp.max(q_next.reshape(B, M * F), axis=-1)
    best = jnp.where(jnp.isfinite(best), best, 0.0)
    return reward.astype(jnp.float32) + gamma * (1.0 - done.astype(jnp.float32)) * jax.lax.stop_gradient(best)


def td_loss(params: Any, target_params: Any, batch: Transition, weights: jax.Array, key: jax.Array, q_fn: QFn,
            cfg: DQNConfig) -> tuple[jax.Array, dict[str, jax.Array]]:
    """PER-weighted Huber TD loss of a batch -> ``(loss, aux)``, aux: per-sample ``huber`` (B,), ``q`` (B,) of the
    taken actions, ``target`` (B,)."""
    B = batch.reward.shape[0]
    chex.assert_shape([batch.motion, batch.terminate, batch.done, weights], (B,))
    q = q_fn(params, batch.obs, key, True, motion=batch.motion)  # (B, 2): the taken motion only, dropout on
    chex.assert_shape(q, (B, 2))
    q_sa = q[jnp.arange(B), batch.terminate]
    q_next = q_fn(target_params, batch.next_obs, None, False)
    y = td_target(q_next, batch.reward, batch.done, cfg.gamma, batch.next_valid if cfg.mask_target else None)
    huber = optax.huber_loss(q_sa, y, delta=cfg.huber_delta)
    return jnp.mean(weights * huber), {"huber": huber, "q": q_sa, "target": y}


def gather_motion(q_fn: Callable[..., jax.Array]) -> QFn:
    """A Q function with the ``motion`` argument from one without (``q_fn(params, obs, key, train) -> Q[B, M, 2]``):
    all motions are scored and each state's own is gathered (the same numbers, none of the saving)."""

    def with_motion(params, obs, key=None, train=False, motion=None):
        q = q_fn(params, obs, key, train)
        return q if motion is None else q[jnp.arange(q.shape[0]), motion]

    return with_motion


def update(state: DQNState, batch: Transition, weights: jax.Array, key: jax.Array, q_fn: QFn,
           cfg: DQNConfig) -> tuple[DQNState, jax.Array, dict[str, jax.Array]]:
    """One gradient step (Adam) and soft target update -> ``(state, huber (B,), metrics)``."""
    (loss, aux), grads = jax.value_and_grad(td_loss, has_aux=True)(
        state.params, state.target_params, batch, weights, key, q_fn, cfg)
    updates, opt_state = make_optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new = DQNState(step=state.step + 1, params=params, target_params=soft_update(state.target_params, params, cfg.tau),
                   opt_state=opt_state)
    metrics = {"loss": loss, "huber_mean": jnp.mean(aux["huber"]), "q_mean": jnp.mean(aux["q"]),
               "target_mean": jnp.mean(aux["target"]), "grad_norm": optax.tree.norm(grads)}
    return new, aux["huber"], metrics


def learner_step(state: DQNState, buffer: replay.ReplayState, key: jax.Array, q_fn: QFn,
                 cfg: DQNConfig, mesh: jax.sharding.Mesh | None = None
                 ) -> tuple[DQNState, replay.ReplayState, dict[str, jax.Array]]:
    """Sample ``cfg.batch_size`` transitions by priority, :func:`update`, write ``sqrt(huber + eps)`` back.

    ``mesh`` (``mf.learning.make_mesh``; state and buffer replicated on it, ``cfg.batch_size`` divisible by its
    devices): data parallel, the sampled batch split over the devices (:func:`mf.learning.constrain_batch`), the
    same step as on one device."""
    k_sample, k_drop = jax.random.split(key)
    idx, batch, prio = replay.sample(buffer, k_sample, cfg.batch_size)
    batch, weights = learning.constrain_batch((batch, replay.importance_weights(prio)), mesh)
    state, huber, metrics = update(state, batch, weights, k_drop, q_fn, cfg)
    buffer = replay.update_priorities(buffer, idx, replay.priority_from_loss(huber, cfg.priority_eps))
    return state, buffer, metrics


def _masked_q(q: jax.Array, valid: jax.Array, last_step: jax.Array) -> jax.Array:
    B, M, F = q.shape
    chex.assert_shape(valid, (B, M))
    chex.assert_shape(last_step, (B,))
    flag_ok = jnp.stack([~last_step, jnp.ones_like(last_step)], -1)  # (B, 2): flag 0 not allowed at the last step
    return jnp.where(valid[..., None] & flag_ok[:, None, :], q, -jnp.inf)


def greedy_action(q: jax.Array, valid: jax.Array, last_step: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Best valid (motion, flag) pair per row of ``q (B, M, 2)`` with ``valid (B, M)`` bool and ``last_step (B,)``
    bool (flag forced to 1) -> ``(motion (B,) int32, terminate (B,) int32)``."""
    B, M, F = q.shape
    i = jnp.argmax(_masked_q(q, valid, last_step).reshape(B, M * F), axis=-1)
    return (i // F).astype(jnp.int32), (i % F).astype(jnp.int32)


def select_action(key: jax.Array, q: jax.Array, valid: jax.Array, last_step: jax.Array, eps: jax.Array | float,
                  cfg: DQNConfig) -> tuple[jax.Array, jax.Array]:
    """Epsilon-greedy over the valid motions -> ``(motion (B,), terminate (B,))`` (int32).

    q (B, M, 2) from the acting network (dropout off); valid (B, M) bool IK-valid motions; last_step (B,) bool,
    True on the episode's final step (step ``max_episode_steps``); eps () or (B,) from :func:`epsilon`.
    Exploration: a uniform valid motion, flag ~ Bernoulli(``explore_terminate_prob``); the flag is 1 at the last
    step either way."""
    B, M, _ = q.shape
    greedy_m, greedy_f = greedy_action(q, valid, last_step)
    k1, k2, k3 = jax.random.split(key, 3)
    explore = jax.random.uniform(k1, (B,)) < eps
    # the k-th valid motion with k uniform in [0, n_valid): flat draws only
    n_valid = jnp.sum(valid, axis=-1)
    k = jnp.floor(jax.random.uniform(k2, (B,)) * n_valid).astype(jnp.int32)
    rand_m = jnp.argmax(jnp.cumsum(valid, axis=-1) > k[:, None], axis=-1).astype(jnp.int32)
    rand_f = (jax.random.uniform(k3, (B,)) < cfg.explore_terminate_prob) | last_step
    motion = jnp.where(explore, rand_m, greedy_m)
    terminate = jnp.where(explore, rand_f.astype(jnp.int32), greedy_f)
    return motion, terminate
