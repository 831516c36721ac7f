"""Train a SafePicking Q network: ``python -m experiments.train_safepicking variant=fusion_net noise=true
piles.folder=DIR n_transitions=INT dqn.batch_size=128 ...`` (configs/train_safepicking.yaml).

DQN with prioritized replay (``skills.safepicking.train``: rounds of one episode per actor, then the learner
updates the replay ratio allows). Actors: ``actor_backend=native`` (``actors`` native ``PickingEnv`` instances) or
``actor_backend=batched`` (one ``BatchedPickingEnv`` of ``actors`` rows on MJX, ``actor_impl`` warp | jax;
``skills.safepicking.batched_actors``; the same episodes). Output in ``out``: ``checkpoints/`` (orbax: learner, replay
buffer and counters; meta = variant), ``metrics.jsonl`` (one line per round), ``params.npz`` (for
``eval_safepicking``), ``curve.png``, ``summary.json``. Rerunning the same command after a kill resumes from the
last checkpoint exactly; a run folder of another variant is refused.
"""

from __future__ import annotations

import dataclasses
import time

from experiments import harness


def main(argv=None) -> dict:
    """``python -m experiments.train_safepicking key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("train_safepicking", run, argv, resumable=True)


def load_or_generate_piles(pcfg, out, train_range: bool) -> tuple[dict, list[int]]:
    """(piles {id: Pile}, the ids to use) from ``pcfg.folder`` or tiny generated piles in ``out/piles``."""
    import pathlib

    from skills.safepicking import piles as sp

    folder = pcfg.folder
    if folder is None:
        params = dataclasses.replace(sp.DEFAULT_PARAMS, objects_per_pile=pcfg.objects_per_pile)
        folder = sp.generate_to_folder(pathlib.Path(out) / "piles", pcfg.generate, pcfg.objects, params=params,
                                       batch=max(1, pcfg.generate), nthread=1)
    elif not pathlib.Path(folder).is_dir():
        raise FileNotFoundError(f"pile folder {folder!r} does not exist; make one with python -m "
                                "experiments.gen_safepicking_piles out=DIR, or set piles.folder=null for tiny "
                                "generated piles")
    try:
        piles = sp.load_piles(folder, pcfg.ids or None)
    except KeyError as e:
        raise ValueError(str(e.args[0])) from None
    ids = list(pcfg.ids) or sorted(i for i in piles if (i in sp.TRAIN_IDS) == train_range) or sorted(piles)
    return piles, ids


def run(cfg) -> dict:
    if cfg.actor_backend == "batched" and cfg.actor_impl == "warp":
        from sim.backends.warp import leave_gpu_memory_for_warp

        leave_gpu_memory_for_warp()  # before JAX's first device use
    from sim import io as sio
    from skills.safepicking import dqn, train
    from skills.safepicking import env as E
    from skills.safepicking import piles as sp

    dqn_cfg = dqn.DQNConfig(**cfg.dqn.to_dict())
    tcfg = train.TrainConfig(variant=cfg.variant, noise=cfg.noise, n_transitions=cfg.n_transitions,
                             max_rounds=cfg.max_rounds, max_minutes=cfg.max_minutes, seed=cfg.seed, ckpt_every=cfg.ckpt_every, keep=cfg.keep,
                             devices=cfg.devices)
    if cfg.actors < 1:
        raise ValueError(f"actors must be >= 1, got {cfg.actors}")
    t0 = time.perf_counter()
    piles, ids = load_or_generate_piles(cfg.piles, cfg.out, train_range=True)
    oset = sp.object_set(cfg.piles.objects)
    if cfg.actor_backend == "batched":
        from skills.safepicking import batched_actors as ba
        from skills.safepicking import batched_env as be

        env_cfg = E.EnvConfig(max_steps=dqn_cfg.max_episode_steps)
        benv = be.BatchedPickingEnv(oset, cfg.piles.objects, batch=cfg.actors, cfg=env_cfg, impl=cfg.actor_impl,
                                    copies=be.slot_copies(oset, [piles[i] for i in ids]))
        envs = [benv]
        actors = ba.BatchedActors(benv, piles, ids, cfg.noise, cfg.seed, dqn_cfg.max_episode_steps)
    else:
        envs = [E.PickingEnv(oset, cfg.piles.objects) for _ in range(cfg.actors)]
        actors = train.NativeActors(envs, piles, ids, cfg.noise, cfg.seed, dqn_cfg.max_episode_steps)
    try:
        summary = train.train(tcfg, dqn_cfg, actors, cfg.out, progress=cfg.progress)
    finally:
        for e in envs:
            e.close()
    train.plot_curve(summary["log"], f"{cfg.out}/curve.png")
    summary.update(seconds=time.perf_counter() - t0, curve=f"{cfg.out}/curve.png", config=cfg.to_dict())
    sio.atomic_write_json(f"{cfg.out}/summary.json", summary)
    print(f"{cfg.variant}: {summary['transitions']} transitions, {summary['updates']} updates, "
          f"{summary['skipped']} skipped resets in {summary['seconds']:.1f} s -> {cfg.out}"
          + (f" (stopped at max_minutes={cfg.max_minutes}: rerun the same command to go on)"
             if summary["stopped_by_time"] else ""))
    return summary


if __name__ == "__main__":
    main()
