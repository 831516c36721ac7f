"""SafePicking DQN training loop (thesis ch. 4, design section 2): actors -> prioritized replay -> learner.

    actors = NativeActors(envs, piles, pile_ids, noise=True, seed=0)      # or any object with run_episodes
    result = train(TrainConfig(variant="fusion_net"), DQNConfig(...), actors, out_dir)

The loop runs in *rounds*: each round every actor plays one whole episode with the current parameters (the
authors' actors reload the weights every episode), epsilon from the learner iteration at the round's start
(``dqn.epsilon``); the round's transitions go into the replay buffer (``replay.add_batch``), then the learner runs
the updates the replay ratio allows (``dqn.updates_due``; capped by ``max_iterations``). Episode ``e`` (round r,
actor a: ``e = r * n_actors + a``) depends only on ``(seed, e)`` and the parameters, so everything is a function of
the round count: a checkpoint after a round holds the learner state, the replay buffer and the counters as one
pytree (:class:`Carry`, orbax via ``mf.learning.Checkpointer``, meta = variant + noise); a killed run restarts
from the last checkpoint and replays the unfinished round exactly (no transition is written twice), and the
metrics log drops lines of rounds after the checkpoint.

Actor interface (small, so the batched GPU environment can replace :class:`NativeActors`)::

    actors.n                                            # episodes per round
    actors.run_episodes(policy, episode_ids, eps)       # -> (episodes: list of lists of Transition (host numpy),
                                                        #     infos: list of dicts, skipped: int)
    policy(key, obs, valid (M,) bool, last_step bool, eps) -> (motion int, terminate int)

Several local devices (``TrainConfig.devices``): the learner step is data parallel over a mesh of this process's
devices (``mf.learning.make_mesh``; learner state and replay buffer replicated, the sampled batch split over the
devices, gradients all-reduced by XLA: ``dqn.learner_step(mesh=...)``); actors and the replay writes are unchanged.

Noise training (design section 2): each episode draws one uniform u: noise scale ``1 + 4u``, miss threshold
``0.2 + 0.8u`` (``observation.sample_noise_params``). A pile whose reset fails (``env.ResetError``) is skipped and
counted; the episode then tries another pile (up to ``RESET_TRIES``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import time
from typing import Any, Callable, Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np

from mf import learning as L
from sim import io as sio
from skills.safepicking import actions as act
from skills.safepicking import dqn, qnet, replay
from skills.safepicking import observation as ob

VARIANTS = ("fusion_net", "openloop_pose_net", "conv_net")
COUNTERS = ("transitions", "updates", "episodes", "skipped")
RESET_TRIES = 10


def check_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid variants: {', '.join(VARIANTS)}")
    return variant


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """variant: Q network; noise: noise training; n_transitions: stop after this many env transitions (rounds are
    whole, so a few more may be collected); max_rounds: stop after this many rounds (0 = no limit); max_minutes:
    stop after the round that passes this many minutes of this call (0 = no limit; a checkpoint is written at the
    stop, so a long run goes on over several calls of a bounded length, like ``train_posenet``'s); seed;
    ckpt_every: rounds between checkpoints; keep: checkpoints kept; devices: local devices of the data-parallel
    learner step (N: the first N, the DQN batch divisible by N; 0: the most of this process's devices that divide
    the batch)."""

    variant: str = "fusion_net"
    noise: bool = False
    n_transitions: int = 48
    max_rounds: int = 0
    max_minutes: float = 0.0
    seed: int = 0
    ckpt_every: int = 1
    keep: int = 10
    devices: int = 0

    def __post_init__(self):
        check_variant(self.variant)
        if (self.n_transitions < 1 or self.ckpt_every < 1 or self.keep < 1 or self.max_rounds < 0 or self.devices < 0
                or not self.max_minutes >= 0):
            raise ValueError("n_transitions, ckpt_every and keep must be >= 1, max_rounds, max_minutes and devices >= 0")


def learner_devices(count: int, batch_size: int) -> int:
    """Devices of the learner step: ``count`` (checked against this process's devices and the batch) or, for 0, the
    most local devices that divide ``batch_size``."""
    n_local = jax.local_device_count()
    if count == 0:
        return max(k for k in range(1, n_local + 1) if batch_size % k == 0)
    if count > n_local or batch_size % count:
        raise ValueError(f"devices={count}: the learner needs at most the {n_local} device(s) of this process and a "
                         f"DQN batch divisible by them (dqn.batch_size={batch_size}); set devices=0 (automatic) or "
                         "a divisor of the batch")
    return count


@flax.struct.dataclass
class Carry:
    """Everything a resumed run needs: step () int32 rounds done; learner (``dqn.DQNState``); buffer
    (``replay.ReplayState``); counters (4,) int32 = transitions, updates, episodes, skipped resets."""

    step: jax.Array
    learner: dqn.DQNState
    buffer: replay.ReplayState
    counters: jax.Array

    def count(self, name: str) -> int:
        return int(self.counters[COUNTERS.index(name)])


def example_transition() -> dqn.Transition:
    """Shapes / dtypes of one stored transition (the replay buffer's template)."""
    o = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), ob.random_observation(jax.random.PRNGKey(0)))
    z = np.zeros((), np.int32)
    return dqn.Transition(obs=o, motion=z, terminate=z, reward=np.zeros((), np.float32), done=np.zeros((), bool),
                          next_obs=o, next_valid=np.zeros((act.N_MOTIONS,), bool))


@functools.lru_cache(maxsize=None)
def _mesh(devices: int):
    return L.make_mesh(jax.local_devices()[:devices]) if devices > 1 else None


@functools.lru_cache(maxsize=None)
def compiled(variant: str, dqn_cfg: dqn.DQNConfig, devices: int = 1) -> tuple[Any, Callable, Callable, Callable]:
    """(model, q_fn, policy_for, jitted learner step) of ``variant``, built once per process (reruns and resumes
    in one process reuse the compiled functions); ``devices`` > 1: the step data parallel over the first that many
    local devices."""
    model = qnet.make_qnet(check_variant(variant))
    q_fn = qnet.make_q_fn(model)
    mesh = _mesh(devices)
    step = jax.jit(lambda s, b, k: dqn.learner_step(s, b, k, q_fn, dqn_cfg, mesh=mesh))
    return model, q_fn, make_policy(q_fn, dqn_cfg), step


def init_carry(variant: str, dqn_cfg: dqn.DQNConfig, seed: int, devices: int = 1) -> tuple[Carry, Callable]:
    """Fresh :class:`Carry` and the Q function of ``variant``; on this process's first device, or replicated on
    the first ``devices`` (> 1) local devices."""
    model, q_fn = compiled(variant, dqn_cfg, devices)[:2]
    params = qnet.init_params(model, jax.random.PRNGKey(seed))
    carry = Carry(step=jnp.zeros((), jnp.int32), learner=dqn.init_state(params, dqn_cfg),
                  buffer=replay.init(example_transition(), dqn_cfg.replay_capacity),
                  counters=jnp.zeros((len(COUNTERS),), jnp.int32))
    if devices > 1:
        return L.replicate(carry, _mesh(devices)), q_fn
    return jax.device_put(carry, jax.local_devices()[0]), q_fn


def make_policy(q_fn: Callable, dqn_cfg: dqn.DQNConfig) -> Callable:
    """``policy_for(params) -> policy(key, obs, valid, last_step, eps) -> (motion, terminate)`` (jitted acting
    network, dropout off, ``dqn.select_action``)."""

    @jax.jit
    def act(params, key, obs, valid, last, eps):
        q = q_fn(params, jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], obs), None, False)
        m, f = dqn.select_action(key, q, jnp.asarray(valid)[None], jnp.asarray(last)[None], eps, dqn_cfg)
        return m[0], f[0]

    def policy_for(params):
        def policy(key, obs, valid, last_step, eps):
            m, f = act(params, key, obs, valid, bool(last_step), jnp.float32(eps))
            return int(m), int(f)

        return policy

    return policy_for


class NativeActors:
    """Episodes on native-MuJoCo ``PickingEnv`` instances (one per actor, played in turn). ``piles``: {id: Pile};
    ``pile_ids``: the ids episodes draw from; ``max_steps``: motions per episode (the env's and the DQN's)."""

    def __init__(self, envs: Sequence, piles: dict, pile_ids: Sequence[int], noise: bool, seed: int, max_steps: int):
        if not envs or not pile_ids:
            raise ValueError("NativeActors needs at least one env and one pile id")
        self.envs, self.piles, self.pile_ids = list(envs), piles, list(pile_ids)
        self.noise, self.seed, self.max_steps = noise, int(seed), int(max_steps)
        for e in self.envs:
            e.cfg = dataclasses.replace(e.cfg, max_steps=self.max_steps)

    @property
    def n(self) -> int:
        return len(self.envs)

    def reset(self, env, episode: int):
        """(state, obs, pile id, skipped resets) of episode ``episode``; state None when every try failed."""
        from skills.safepicking.env import ResetError

        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), episode)
        k_noise, k_pile, k_reset = jax.random.split(key, 3)
        s, miss = ob.sample_noise_params(k_noise) if self.noise else (0.0, 0.0)
        env.cfg = dataclasses.replace(env.cfg, noise_scale=float(s), miss_threshold=float(miss))
        for t in range(RESET_TRIES):
            pid = self.pile_ids[int(jax.random.randint(jax.random.fold_in(k_pile, t), (), 0, len(self.pile_ids)))]
            try:
                state, obs = env.reset(self.piles[pid], jax.random.fold_in(k_reset, t))
                return state, obs, pid, t
            except ResetError:
                continue
        return None, None, None, RESET_TRIES

    def run_episodes(self, policy: Callable, episode_ids: Sequence[int], eps: float):
        episodes, infos, skipped = [], [], 0
        for env, e in zip(self.envs, episode_ids):
            state, obs, pid, n_skip = self.reset(env, e)
            skipped += n_skip
            if state is None:
                continue
            k_act = jax.random.fold_in(jax.random.PRNGKey(self.seed + 1), e)
            valid, steps, ret = env.valid_motions(state), [], 0.0
            while True:
                last = state.step + 1 >= self.max_steps
                m, f = policy(jax.random.fold_in(k_act, state.step), obs, valid, last, eps)
                state, nobs, r, done, info = env.step(state, m, f)
                nvalid = np.zeros_like(valid) if done else env.valid_motions(state)
                steps.append(dqn.Transition(obs=_host(obs), motion=np.int32(m), terminate=np.int32(f),
                                            reward=np.float32(r), done=np.bool_(done), next_obs=_host(nobs),
                                            next_valid=nvalid))
                ret += r
                obs, valid = nobs, nvalid
                if done:
                    break
            episodes.append(steps)
            infos.append({"episode": int(e), "pile": int(pid), "return": ret, "steps": len(steps),
                          "noise_scale": env.cfg.noise_scale, **info.get("metrics", {})})
        return episodes, infos, skipped


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _stack(items: list) -> Any:
    return jax.tree_util.tree_map(lambda *x: np.stack(x), *items)


def train(cfg: TrainConfig, dqn_cfg: dqn.DQNConfig, actors, out_dir, progress: bool = True,
          meta_extra: dict | None = None) -> dict:
    """Train (module doc) into ``out_dir``: ``checkpoints/`` (orbax), ``metrics.jsonl`` (one line per round),
    ``params.npz`` (final online parameters, meta = variant). Resumes from the last checkpoint there. Returns a
    summary dict (counters, last metrics, paths)."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"variant": cfg.variant, "noise": bool(cfg.noise), **(meta_extra or {})}
    n_dev = learner_devices(cfg.devices, dqn_cfg.batch_size)
    carry, q_fn = init_carry(cfg.variant, dqn_cfg, cfg.seed, n_dev)
    ckpt = L.Checkpointer(out / "checkpoints", meta, max_to_keep=cfg.keep)
    restored = ckpt.restore(carry)
    if restored is not None:
        carry = restored[0]
    log_path = out / "metrics.jsonl"
    L.read_jsonl(log_path, int(carry.step) - 1, key="round")  # rounds < the checkpoint's count
    policy_for, step_fn = compiled(cfg.variant, dqn_cfg, n_dev)[2:]
    learn_key = jax.random.PRNGKey(cfg.seed + 2)
    add = jax.jit(replay.add_batch)
    bar = sio.progress(total=cfg.n_transitions, initial=min(carry.count("transitions"), cfg.n_transitions),
                       desc=f"train {cfg.variant}", unit="tr", disable=not progress)
    last_metrics: dict = {}
    t_start = time.monotonic()
    stopped_by_time = False
    try:
        with L.JsonlLogger(log_path) as log:
            while (carry.count("transitions") < cfg.n_transitions and carry.count("updates") < dqn_cfg.max_iterations
                   and not (cfg.max_rounds and int(carry.step) >= cfg.max_rounds)):
                r, n_up = int(carry.step), carry.count("updates")
                eps = float(dqn.epsilon(dqn_cfg, n_up))
                ids = range(r * actors.n, (r + 1) * actors.n)
                episodes, infos, skipped = actors.run_episodes(policy_for(carry.learner.params), ids, eps)
                buffer = carry.buffer
                for steps in episodes:
                    for i in range(0, len(steps), buffer.capacity):
                        items = _stack(steps[i:i + buffer.capacity])
                        replay.check_static(items)  # on the host: the jitted add cannot check
                        buffer = add(buffer, items)
                n_new = sum(len(s) for s in episodes)
                n_tr = carry.count("transitions") + n_new
                due = min(dqn.updates_due(dqn_cfg, n_tr, n_up), dqn_cfg.max_iterations - n_up)
                learner, mets = carry.learner, []
                for i in range(due):
                    learner, buffer, m = step_fn(learner, buffer, jax.random.fold_in(learn_key, n_up + i))
                    mets.append(m)
                counters = np.asarray(carry.counters) + np.array([n_new, due, len(episodes), skipped])
                carry = Carry(step=carry.step + 1, learner=learner, buffer=buffer,
                              counters=jax.device_put(np.asarray(counters, np.int32), carry.counters.sharding))
                last_metrics = {k: float(np.mean([float(m[k]) for m in mets])) for k in mets[0]} if mets else {}
                rets = [i["return"] for i in infos]
                log.log(round=r, epsilon=eps, **dict(zip(COUNTERS, counters.tolist())),
                        mean_return=float(np.mean(rets)) if rets else None,
                        translation=_mean(infos, "translation"), max_speed=_mean(infos, "max_speed"), **last_metrics)
                bar.update(min(n_new, max(0, cfg.n_transitions - bar.n)))
                if int(carry.step) % cfg.ckpt_every == 0:
                    ckpt.save(carry, extra=dict(zip(COUNTERS, counters.tolist())))
                if cfg.max_minutes and time.monotonic() - t_start >= 60.0 * cfg.max_minutes:
                    stopped_by_time = carry.count("transitions") < cfg.n_transitions
                    break
            if ckpt.latest_step() != int(carry.step):
                ckpt.save(carry, extra={k: carry.count(k) for k in COUNTERS})
    finally:
        bar.close()
        ckpt.close()
    L.save_params_npz(out / "params.npz", carry.learner.params, meta)
    return {"rounds": int(carry.step), **{k: carry.count(k) for k in COUNTERS}, "devices": n_dev, "metrics": last_metrics,
            "checkpoints": str(out / "checkpoints"), "params": str(out / "params.npz"), "log": str(log_path),
            "resumed_from": None if restored is None else int(restored[1].get("transitions", 0)),
            "stopped_by_time": stopped_by_time}


def _mean(infos: list, key: str):
    v = [i[key] for i in infos if key in i]
    return float(np.mean(v)) if v else None


def running_mean(y: np.ndarray, w: int) -> np.ndarray:
    """Trailing running mean of ``y`` (n,) over the last ``w`` values (fewer at the start) -> (n,)."""
    y = np.asarray(y, float)
    c = np.concatenate([[0.0], np.cumsum(y)])
    i = np.arange(1, len(y) + 1)
    lo = np.maximum(i - int(w), 0)
    return (c[i] - c[lo]) / (i - lo)


def plot_curve(log_path, png_path, size: tuple[int, int] = (640, 240)) -> None:
    """Training curve PNG from ``metrics.jsonl``: mean episode return (left) and TD loss (right) against env
    transitions, each round's value in a light line and their running mean (:func:`running_mean`, a window of
    about a 25th of the rounds) in a dark one (OpenCV drawing: matplotlib is not a dependency)."""
    import cv2

    rows = [json.loads(l) for l in pathlib.Path(log_path).read_text().splitlines() if l.strip()]
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    x = np.array([r["transitions"] for r in rows], float)
    for k, (key, title) in enumerate((("mean_return", "mean episode return"), ("loss", "TD loss"))):
        y = np.array([np.nan if r.get(key) is None else r[key] for r in rows], float)
        x0, x1, y0, y1 = k * W // 2 + 40, (k + 1) * W // 2 - 10, 25, H - 30
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        cv2.putText(img, title, (x0, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, "env transitions", (x0, H - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        ok = np.isfinite(y)
        if ok.sum() == 0:
            continue
        lo, hi = float(y[ok].min()), float(y[ok].max())
        hi = hi if hi > lo else lo + 1.0
        for v, yy in ((lo, y1), (hi, y0 + 8)):
            cv2.putText(img, f"{v:.3g}", (x0 - 38, yy), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1)
        xr = max(x.max() - x.min(), 1.0)

        def to_px(yv):
            return np.stack([x0 + (x[ok] - x.min()) / xr * (x1 - x0), y1 - (yv - lo) / (hi - lo) * (y1 - y0)],
                            1).astype(np.int32)

        pts = to_px(y[ok])
        few = len(pts) < 100
        cv2.polylines(img, [pts], False, (200, 80, 0) if few else (235, 200, 170), 1, cv2.LINE_AA)
        if few:
            for p in pts:
                cv2.circle(img, tuple(int(c) for c in p), 2, (200, 80, 0), -1)
        w = max(1, int(ok.sum()) // 25)
        if w > 1:
            cv2.polylines(img, [to_px(running_mean(y[ok], w))], False, (140, 40, 0), 2, cv2.LINE_AA)
            cv2.putText(img, f"running mean of {w} rounds", (x1 - 150, y0 + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.33,
                        (140, 40, 0), 1)
    png_path = pathlib.Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", img)
    sio.atomic_write_bytes(png_path, buf.tobytes())


def load_policy_params(path, variant: str):
    """Online parameters of a trained ``variant`` from a run folder (its ``params.npz``) or a ``params.npz``;
    ValueError naming both variants if the file holds another network, FileNotFoundError if there is none."""
    check_variant(variant)
    p = pathlib.Path(path)
    p = p / "params.npz" if p.is_dir() else p
    if not p.exists():
        raise FileNotFoundError(f"no trained parameters at {p} (give a train_safepicking output folder or its "
                                "params.npz)")
    model = qnet.make_qnet(variant)
    return L.load_params_npz(p, qnet.init_params(model, jax.random.PRNGKey(0)), {"variant": variant})
