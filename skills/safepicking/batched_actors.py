"""DQN actors on the batched SafePicking environment: one round = one batch of B episodes stepped together.

    benv = BatchedPickingEnv(oset, "primitives", batch=B, copies=slot_copies(oset, piles.values()), cfg=EnvConfig(max_steps=5))
    actors = BatchedActors(benv, piles, pile_ids, noise=True, seed=0, max_steps=5)
    train.train(tcfg, dqn_cfg, actors, out)         # the interface of skills.safepicking.train (NativeActors)

Episode ``e`` is the native actors' episode ``e``: the same pile draws, reset keys, noise parameters and skipped
resets (``train.NativeActors.reset`` on the batched env's native env), and the same policy keys
(``fold_in(fold_in(PRNGKey(seed + 1), e), step)``); only the physics of the steps runs batched. Each step the
policy is called per live row with its observation and IK-valid motions (``BatchedPickingEnv.valid_motions``); rows
whose episode ended are frozen until the whole batch is done. Transitions and infos are host numpy, as
``NativeActors.run_episodes`` returns them.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import numpy as np

from skills.safepicking import dqn
from skills.safepicking import train as tr

__all__ = ["BatchedActors"]


class BatchedActors:
    """Actors of the training loop on a :class:`skills.safepicking.batched_env.BatchedPickingEnv` (module doc).
    ``piles``: {id: Pile}; ``pile_ids``: the ids episodes draw from; ``max_steps``: motions per episode (must be the
    env's ``cfg.max_steps``, compiled into its step)."""

    def __init__(self, benv, piles: dict, pile_ids: Sequence[int], noise: bool, seed: int, max_steps: int):
        if int(max_steps) != benv.cfg.max_steps:
            raise ValueError(f"BatchedActors: max_steps={max_steps} but the batched env was built with "
                             f"cfg.max_steps={benv.cfg.max_steps}; build it with EnvConfig(max_steps={max_steps})")
        self.benv, self.seed, self.max_steps = benv, int(seed), int(max_steps)
        self._resets = tr.NativeActors([benv.native], piles, pile_ids, noise, seed, max_steps)

    @property
    def n(self) -> int:
        return self.benv.batch

    def run_episodes(self, policy: Callable, episode_ids: Sequence[int], eps: float):
        ids = list(episode_ids)
        if len(ids) > self.n:
            raise ValueError(f"run_episodes: {len(ids)} episodes for a batch of {self.n}")
        benv, native = self.benv, self.benv.native
        rows, skipped = [], 0
        for e in ids:
            state, _, pid, n_skip = self._resets.reset(native, e)
            skipped += n_skip
            if state is not None:
                rows.append((e, pid, state, float(native.cfg.noise_scale)))
        if not rows:
            return [], [], skipped
        bs = benv.load([r[2] for r in rows] + [None] * (self.n - len(rows)))
        k_act = [jax.random.fold_in(jax.random.PRNGKey(self.seed + 1), e) for e, *_ in rows]
        valid = benv.valid_motions(bs)
        steps = [[] for _ in rows]
        rets = np.zeros(len(rows))
        last_info: dict = {}
        while not np.all(np.asarray(bs.done)[: len(rows)]):
            live = ~np.asarray(bs.done)
            step_no = np.asarray(bs.step)
            obs = tr._host(bs.obs)
            M, F = np.zeros(self.n, np.int32), np.zeros(self.n, np.int32)
            for b in range(len(rows)):
                if live[b]:
                    last = step_no[b] + 1 >= self.max_steps
                    M[b], F[b] = policy(jax.random.fold_in(k_act[b], int(step_no[b])), _row(obs, b), valid[b], last, eps)
            bs, reward, done, info = benv.step(bs, M, F)
            reward, done = np.asarray(reward), np.asarray(done)
            nvalid = benv.valid_motions(bs) & ~done[:, None]
            nobs = tr._host(bs.obs)
            info = tr._host(info)
            for b in range(len(rows)):
                if live[b]:
                    steps[b].append(dqn.Transition(obs=_row(obs, b), motion=np.int32(M[b]), terminate=np.int32(F[b]),
                                                   reward=np.float32(reward[b]), done=np.bool_(done[b]),
                                                   next_obs=_row(nobs, b), next_valid=nvalid[b]))
                    rets[b] += reward[b]
                    if done[b]:
                        last_info[b] = {"translation": float(info["translation"][b]),
                                        "max_speed": float(info["max_speed"][b])}
            valid = nvalid
        infos = [{"episode": int(e), "pile": int(pid), "return": float(rets[b]), "steps": len(steps[b]),
                  "noise_scale": noise, **last_info.get(b, {})} for b, (e, pid, _, noise) in enumerate(rows)]
        return steps, infos, skipped


def _row(tree, b: int):
    return jax.tree_util.tree_map(lambda x: x[b], tree)
