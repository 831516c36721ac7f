"""Benchmark SafePicking: ``python -m experiments.bench_safepicking key=value ...`` (configs/bench_safepicking.yaml).

Tasks (``tasks``), written to ``out``: ``summary.json`` (rows + the hardware record) and ``table.md``.

* ``env``: environment transitions/s. **native**: ``env.workers`` processes (0 = every core of the host), one
  ``PickingEnv`` each (XLA single-threaded per process), episodes dealt round-robin. Episode e: pile
  ``ids[e % len(ids)]``, reset key ``fold_in(PRNGKey(env.seed), e)``, motions drawn once from
  ``default_rng(env.seed)`` (uniform over the 486), the terminate flag at step ``env.max_steps``. Each worker plays
  one untimed warm-up episode (compilation), then all start together. ``steps_per_s`` = transitions / wall time of
  the step calls (resets excluded: the batched env resets natively too), ``resets_per_s`` the same for resets,
  ``transitions_per_s`` = transitions / whole wall (resets included). **batched**: the same reset states (returned
  by the workers) loaded into ``BatchedPickingEnv`` of ``batched.module`` (imported only here; a missing module
  gives the row "not available"), ``batched.batch`` rows at a time (0 = every episode at once), the same motions;
  a first pass compiles, the second is timed; ``speedup`` = its steps/s over native's, ``return_diff`` the mean
  |episode return difference| on the same episodes (the physics differ, see the batched env's module doc).
* ``learner``: ``dqn.learner_step`` updates/s of each variant in ``learner.variants`` at ``learner.batch_size``
  (design 128) on a prioritized buffer of ``learner.replay_capacity`` random transitions (compact storage), after
  ``learner.warmup`` untimed steps; ``samples_per_s`` = batch x updates/s; ``replay_bytes`` per transition and
  ``replay_gb_design`` = the buffer at the design's 50,000 transitions. ``learner.online``: ``taken`` (the
  learner's: the online forward scores only each transition's taken motion) and/or ``all`` (all 486 motions
  scored and the taken one gathered, ``dqn.gather_motion``: the same loss, the old cost), side by side.
* ``eval``: seconds per episode of the evaluation protocol (``evaluate.run_episode``, reset included) for every
  method of ``eval.methods`` (baselines; variants run with freshly initialised parameters: same work as trained
  ones up to episode length) in every setting it runs in (``evaluate.runs_in``) on the first ``eval.piles`` piles
  that reset (after one untimed episode: compilation), and the
  projected time of the full table: ``eval.table_piles`` piles x those episodes, serial and spread over every core.
"""

from __future__ import annotations

import dataclasses
import importlib
import multiprocessing as mp
import os
import pathlib
import queue as queue_mod
import time
import traceback

import numpy as np

from experiments import harness

SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
DESIGN_CAPACITY = 50_000


def main(argv=None) -> dict:
    """``python -m experiments.bench_safepicking key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("bench_safepicking", run, argv)


# ------------------------------------------------------------------------------------------------ env: native


@dataclasses.dataclass(frozen=True)
class EnvJob:
    """What every native worker needs (picklable): the pile folder and ids, the episodes' motions (E, T)."""

    folder: str
    objects: str
    ids: tuple
    motions: np.ndarray
    seed: int
    return_states: bool


def play(env, pile, key, motions) -> tuple[object, list, float, float, float]:
    """One episode on a native env with fixed motions -> (reset state, rewards, reset s, step s, return)."""
    import jax  # noqa: F401  (the env's IK runs under JAX)

    T = len(motions)
    t0 = time.perf_counter()
    state, _ = env.reset(pile, key)
    t1 = time.perf_counter()
    s, rewards = state, []
    for t in range(T):
        s, _, r, done, _ = env.step(s, int(motions[t]), t == T - 1)
        rewards.append(r)
        if done:
            break
    return state, rewards, t1 - t0, time.perf_counter() - t1, float(sum(rewards))


def _worker(w: int, n_workers: int, job: EnvJob, barrier, out) -> None:
    os.environ["JAX_PLATFORMS"] = "cpu"  # workers never take a GPU
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + SINGLE_THREAD_XLA).strip()
    try:
        import dataclasses as dc

        import jax

        from skills.safepicking import env as E
        from skills.safepicking import piles as sp

        piles = sp.load_piles(job.folder, job.ids)
        env = E.PickingEnv(sp.object_set(job.objects), job.objects)
        env.cfg = dc.replace(env.cfg, max_steps=job.motions.shape[1])
        base = jax.random.PRNGKey(job.seed)
        for i, pid in enumerate(job.ids):  # warm-up (compiles IK and the observation), untimed
            try:
                play(env, piles[pid], jax.random.fold_in(base, 10_000_000 + i), job.motions[0])
                break
            except E.ResetError:
                continue
        barrier.wait()
        t0 = time.monotonic()
        recs, reset_s, step_s = [], 0.0, 0.0
        for e in range(w, len(job.motions), n_workers):
            pile = piles[job.ids[e % len(job.ids)]]
            try:
                state, rewards, tr, ts, ret = play(env, pile, jax.random.fold_in(base, e), job.motions[e])
            except E.ResetError as err:
                recs.append({"episode": e, "skipped": type(err).__name__})
                continue
            reset_s, step_s = reset_s + tr, step_s + ts
            recs.append({"episode": e, "skipped": None, "steps": len(rewards), "return": ret,
                         "state": state if job.return_states else None})
        out.put({"worker": w, "t0": t0, "t1": time.monotonic(), "reset_s": reset_s, "step_s": step_s, "records": recs})
        env.close()
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises
        barrier.abort()
        out.put({"worker": w, "error": traceback.format_exc()})


def bench_native(job: EnvJob, workers: int, timeout: float) -> tuple[dict, list]:
    """Native row and the episode records (reset states included when ``job.return_states``)."""
    ctx = mp.get_context("spawn")  # JAX and EGL do not survive fork
    W = max(1, min(workers or os.cpu_count() or 1, len(job.motions)))
    barrier, out = ctx.Barrier(W), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(w, W, job, barrier, out), daemon=True) for w in range(W)]
    for p in procs:
        p.start()
    results = []
    try:
        deadline = time.monotonic() + timeout
        while len(results) < W:
            try:
                r = out.get(timeout=5.0)
            except queue_mod.Empty:
                if time.monotonic() > deadline or not any(p.is_alive() for p in procs):
                    raise RuntimeError(f"native env workers: {len(results)} of {W} reported before the timeout "
                                       f"({timeout:.0f} s) or their exit") from None
                continue
            if "error" in r:
                raise RuntimeError(f"native env worker {r['worker']} failed:\n{r['error']}")
            results.append(r)
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    recs = sorted((x for r in results for x in r["records"]), key=lambda x: x["episode"])
    done = [x for x in recs if not x["skipped"]]
    n_tr = sum(x["steps"] for x in done)
    wall = max(r["t1"] for r in results) - min(r["t0"] for r in results)
    # per-worker busy time (steps / resets) summed over workers, divided by the workers: the wall share of each
    step_wall = sum(r["step_s"] for r in results) / W
    reset_wall = sum(r["reset_s"] for r in results) / W
    row = {"task": "env", "impl": "native", "workers": W, "episodes": len(recs), "skipped": len(recs) - len(done),
           "transitions": n_tr, "wall_s": wall, "steps_per_s": n_tr / step_wall if step_wall > 0 else None,
           "resets_per_s": len(done) / reset_wall if reset_wall > 0 else None,
           "transitions_per_s": n_tr / wall if wall > 0 else None}
    return row, recs


# ------------------------------------------------------------------------------------------------ env: batched


def batched_module(name: str):
    """The batched env module, or None when it does not import (not built on this branch / missing dependency)."""
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def bench_batched(mod, cfg, recs: list, motions: np.ndarray, native_row: dict, oset) -> dict:
    """Batched row on the native workers' reset states (same episodes, same motions)."""
    import jax

    from skills.safepicking import env as E

    done = [x for x in recs if not x["skipped"]]
    if not done:
        return {"task": "env", "impl": "batched", "status": "no episode reset"}
    T = motions.shape[1]
    B = cfg.batched.batch or len(done)
    chunks = [done[i:i + B] for i in range(0, len(done), B)]
    benv = mod.BatchedPickingEnv(oset, cfg.piles.objects, batch=B, copies=_copies(mod, oset, cfg),
                                 cfg=E.EnvConfig(max_steps=T), impl=cfg.batched.impl)
    n_tr, step_s, compile_s, diffs = 0, 0.0, 0.0, []
    try:
        for chunk in chunks:
            rows = chunk + [None] * (B - len(chunk))
            s0 = benv.load([x["state"] if x else None for x in rows])
            m = np.stack([motions[x["episode"]] if x else motions[0] for x in rows])
            for timed in (False, True):  # the first pass compiles
                s, live, ret, t0 = s0, np.array([x is not None for x in rows]), np.zeros(B), time.perf_counter()
                count = 0
                for t in range(T):
                    was = live & ~np.asarray(s.done)
                    s, r, d, _ = benv.step(s, m[:, t], np.full(B, t == T - 1))
                    jax.block_until_ready(s)
                    count += int(was.sum())
                    ret += np.where(was, np.asarray(r), 0.0)
                dt = time.perf_counter() - t0
                if timed:
                    step_s, n_tr = step_s + dt, n_tr + count
                    diffs += [abs(ret[i] - x["return"]) for i, x in enumerate(chunk)]
                else:
                    compile_s += dt
    finally:
        benv.close()
    rate = n_tr / step_s if step_s > 0 else None
    nat = native_row.get("steps_per_s")
    return {"task": "env", "impl": f"batched/{cfg.batched.impl}", "batch": B, "episodes": len(done),
            "transitions": n_tr, "wall_s": step_s, "steps_per_s": rate, "compile_s": compile_s - step_s,
            "speedup": rate / nat if rate and nat else None, "return_diff": float(np.mean(diffs)) if diffs else None}


def _copies(mod, oset, cfg):
    from skills.safepicking import piles as sp

    return mod.slot_copies(oset, list(sp.load_piles(_folder(cfg)).values()))


def _folder(cfg) -> str:
    return cfg.piles.folder or str(pathlib.Path(cfg.out) / "piles")


# ------------------------------------------------------------------------------------------------ learner


ONLINE = ("taken", "all")


def bench_learner(variant: str, lcfg, online: str = "taken") -> dict:
    import jax

    from skills.safepicking import dqn, replay
    from skills.safepicking import train as tr

    dcfg = dqn.DQNConfig(batch_size=lcfg.batch_size, replay_capacity=lcfg.replay_capacity, warmup_transitions=0)
    carry, _ = tr.init_carry(variant, dcfg, 0)
    buf, key = carry.buffer, jax.random.PRNGKey(1)
    add = jax.jit(replay.add_batch)
    for i in range(0, lcfg.replay_capacity, 4096):  # fill in chunks (a full batch of observations is large)
        n = min(4096, lcfg.replay_capacity - i)
        buf = add(buf, replay.random_transitions(jax.random.fold_in(key, i), n))
    if online == "taken":
        step = tr.compiled(variant, dcfg)[3]
    else:
        q_all = tr.compiled(variant, dcfg)[1]
        q_fn = dqn.gather_motion(lambda p, o, k, t: q_all(p, o, k, t))
        step = jax.jit(lambda s, b, k: dqn.learner_step(s, b, k, q_fn, dcfg))
    state = carry.learner
    for i in range(lcfg.warmup):
        state, buf, _ = step(state, buf, jax.random.fold_in(key, i))
    jax.block_until_ready((state, buf))
    t0 = time.perf_counter()
    for i in range(lcfg.steps):
        state, buf, m = step(state, buf, jax.random.fold_in(key, lcfg.warmup + i))
    jax.block_until_ready((state, buf))
    secs = time.perf_counter() - t0
    one = jax.tree_util.tree_map(lambda x: x[0], replay.random_transitions(key, 1))
    nb = replay.bytes_per_transition(one)
    return {"task": "learner", "impl": variant, "online": online, "batch": lcfg.batch_size, "replay_capacity": lcfg.replay_capacity,
            "steps": lcfg.steps, "wall_s": secs, "updates_per_s": lcfg.steps / secs,
            "samples_per_s": lcfg.steps * lcfg.batch_size / secs, "replay_bytes": nb,
            "replay_bytes_plain": replay.bytes_per_transition(one, compact=False),
            "replay_gb_design": nb * DESIGN_CAPACITY / 1e9, "loss": float(m["loss"])}


# ------------------------------------------------------------------------------------------------ eval


def bench_eval(cfg, piles: dict, ids: list) -> list[dict]:
    import jax

    from skills.safepicking import dqn, qnet
    from skills.safepicking import evaluate as ev
    from skills.safepicking import piles as sp
    from skills.safepicking import train as tr
    from skills.safepicking.env import PickingEnv

    T = cfg.env.max_steps
    methods = []
    for name in cfg.eval.methods:
        if name in ev.BASELINES:
            methods.append(ev.Method(name, name))
        elif name in tr.VARIANTS:
            params = qnet.init_params(qnet.make_qnet(name), jax.random.PRNGKey(0))
            methods.append(ev.Method(name, "learned", name, params))
        else:
            raise ValueError(f"eval.methods: unknown method {name!r}; valid: {', '.join(ev.BASELINES + tr.VARIANTS)}")
    dcfg = dqn.DQNConfig(max_episode_steps=T)
    env = PickingEnv(sp.object_set(cfg.piles.objects), cfg.piles.objects)
    rows = []
    try:
        for m in methods:
            policy = tr.compiled(m.variant, dcfg)[2](m.params) if m.kind == "learned" else None
            for sname, noise, miss in ev.settings(True):
                if not ev.runs_in(m, sname):
                    continue
                secs, skipped, warm = [], 0, True
                for p in ids:  # the first eval.piles piles that reset (piles without a valid target are counted)
                    t0 = time.perf_counter()
                    rec = ev.run_episode(env, piles[p], m, noise, miss, policy, T)
                    if rec["skipped"]:
                        skipped += 1
                    elif warm:  # the first episode compiles (IK, policy): untimed, then the same pile again
                        warm, t1 = False, time.perf_counter()
                        ev.run_episode(env, piles[p], m, noise, miss, policy, T)
                        secs.append(time.perf_counter() - t1)
                    else:
                        secs.append(time.perf_counter() - t0)
                    if len(secs) >= cfg.eval.piles:
                        break
                rows.append({"task": "eval", "impl": m.name, "setting": sname, "episodes": len(secs),
                             "skipped": skipped, "s_per_episode": float(np.mean(secs)) if secs else None})
    finally:
        env.close()
    per_pile = sum(r["s_per_episode"] for r in rows if r["s_per_episode"] is not None)
    cores = os.cpu_count() or 1
    rows.append({"task": "eval", "impl": "full table (projected)", "episodes": cfg.eval.table_piles * len(rows),
                 "wall_s": per_pile * cfg.eval.table_piles, "wall_s_all_cores": per_pile * cfg.eval.table_piles / cores,
                 "cores": cores})
    return rows


# ------------------------------------------------------------------------------------------------ run


COLS = ["task", "impl", "online", "setting", "workers", "batch", "episodes", "skipped", "transitions", "steps", "wall_s",
        "steps_per_s", "resets_per_s", "transitions_per_s", "compile_s", "speedup", "return_diff", "updates_per_s",
        "samples_per_s", "replay_bytes", "replay_gb_design", "s_per_episode", "wall_s_all_cores", "status"]
TASKS = ("env", "learner", "eval")


def run(cfg) -> dict:
    from experiments.train_safepicking import load_or_generate_piles
    from skills.safepicking import piles as sp

    bad = sorted(set(cfg.tasks) - set(TASKS))
    if bad:
        raise ValueError(f"tasks: unknown {bad}; valid: {', '.join(TASKS)}")
    if cfg.env.episodes < 1 or cfg.env.max_steps < 1 or cfg.env.workers < 0:
        raise ValueError(f"env.episodes and env.max_steps must be >= 1 and env.workers >= 0 (0: every core), got "
                         f"{cfg.env.episodes}, {cfg.env.max_steps}, {cfg.env.workers}")
    if cfg.learner.batch_size < 1 or cfg.learner.replay_capacity < 1 or cfg.learner.steps < 1:
        raise ValueError("learner.batch_size, learner.replay_capacity and learner.steps must be >= 1")
    bad = sorted(set(cfg.learner.online) - set(ONLINE))
    if bad or not cfg.learner.online:
        raise ValueError(f"learner.online: unknown or empty {bad or []}; give one or both of {', '.join(ONLINE)} "
                         "(taken: the learner's taken-motion online forward; all: all motions scored, then gathered)")
    out = pathlib.Path(cfg.out)
    t_start = time.perf_counter()
    piles, ids = load_or_generate_piles(cfg.piles, cfg.out, train_range=False)
    rows = []
    say = lambda msg: print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)  # noqa: E731
    say(f"{len(ids)} piles")
    if "env" in cfg.tasks:
        mod = batched_module(cfg.batched.module)
        motions = np.random.default_rng(cfg.env.seed).integers(0, 486, (cfg.env.episodes, cfg.env.max_steps))
        job = EnvJob(_folder(cfg), cfg.piles.objects, tuple(ids), motions, cfg.env.seed, mod is not None)
        native, recs = bench_native(job, cfg.env.workers, cfg.env.timeout_s)
        rows.append(native)
        say(f"native env: {harness.fmt(native['steps_per_s'])} steps/s on {native['workers']} workers")
        if mod is None:
            rows.append({"task": "env", "impl": "batched", "status": f"not available ({cfg.batched.module} does not "
                                                                     "import)"})
        else:
            try:
                rows.append(bench_batched(mod, cfg, recs, motions, native, sp.object_set(cfg.piles.objects)))
            except Exception as e:  # noqa: BLE001 - the benchmark reports it and goes on
                rows.append({"task": "env", "impl": "batched", "status": f"failed: {type(e).__name__}: {e}"[:300]})
    if "learner" in cfg.tasks:
        for v in cfg.learner.variants:
            for online in cfg.learner.online:
                rows.append(bench_learner(v, cfg.learner, online))
                say(f"learner {v} (online forward: {online}): {harness.fmt(rows[-1]['updates_per_s'])} updates/s")
    if "eval" in cfg.tasks:
        rows += bench_eval(cfg, piles, ids)
        say(f"eval: full table projected {harness.fmt(rows[-1]['wall_s'])} s serial")
    cols = [c for c in COLS if any(c in r for r in rows)]
    text = harness.table(rows, cols)
    summary = {"rows": rows, "hardware": harness.hardware(), "config": cfg.to_dict(),
               "seconds": time.perf_counter() - t_start}
    harness.write_bench(out, summary, text)
    return summary


if __name__ == "__main__":
    main()
