"""SafePicking evaluation protocol (design section 4): every method on the same test episodes, paired.

Episode ``(pile, setting)``: ``env.reset(pile, PRNGKey(pile id))`` for every method, so target and grasp are the
same (the reset's target / grasp keys do not depend on the noise; only the observation's ``*_init`` poses do).
Settings: ``clean`` (noise 0) and, for the pose-error table, noise scale 0.3 with each miss threshold in
0.2 ... 0.5 (:data:`NOISE_SCALE`, :data:`MISS_THRESHOLDS`). A pile whose reset fails is skipped and counted.

Methods: ``idle`` / ``naive`` / ``heuristic`` / ``rrt_connect`` (``skills.safepicking.baselines``, run from the
reset state; ``idle`` moves nothing for ``baselines.IDLE_SECONDS``: the control whose metrics are the background,
what the pile does by itself over an episode's duration, outside the thesis orderings), ``random`` (each step a
uniformly random IK-valid motion, terminate with probability 0.2, forced at the last step: the DQN's exploration
policy at epsilon 1, keyed by the pile; the control a learned policy must beat, outside the thesis orderings)
and learned policies ``variant:path`` (a ``train_safepicking`` run folder or its ``params.npz``; greedy over the
IK-valid motions, epsilon 0, flag forced at the last step). Learned policies and ``rrt_connect`` (which plans
against the observation's estimated poses) run in every setting; ``naive`` and ``heuristic`` do not read the
observation, so they run in the ``clean`` setting only (:func:`runs_in`), as ``idle`` does. Baseline records also
hold ``duration`` (s of physics of the extraction).

Metrics per episode (over the whole extraction, non-target objects): ``translation`` (m, summed path length of
their positions) and ``max_speed`` (m/s, summed per-object peak speed). Summaries keep the piles every method
finished in every setting it runs (paired), optionally only the first ``table_piles`` of them in id order (the
design's ``summarize_logs.py`` takes the first 600 scene ids valid in every configuration), average a pile over the
miss thresholds for "with errors", and give the mean with a 95 % percentile bootstrap interval over piles (:func:`bootstrap_ci`); :func:`orderings` tests the
thesis' orderings on the same piles by paired bootstrap intervals of the per-pile differences.

Running: :func:`run_piles` runs a pile's episodes (every method and setting, in :func:`pile_jobs` order) in this
process (``workers=1``) or in spawned worker processes, each with its own env and policies built from an
:class:`EvalSetup`; it yields the records per pile, the caller writes them. The physics does not depend on the
process, so the records equal the in-process ones.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Callable, Collection, Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mf import stats
from sim import parallel
from sim import video as svideo
from skills.safepicking import baselines as bl
from skills.safepicking import dqn
from skills.safepicking import train as tr
from skills.safepicking.env import PickingEnv, ResetError

NOISE_SCALE = 0.3
MISS_THRESHOLDS = (0.2, 0.3, 0.4, 0.5)
METRICS = ("translation", "max_speed")
RANDOM = "random"  # the exploration policy (epsilon 1) as a method
BASELINES = tuple(bl.METHODS) + (RANDOM,)
OBSERVING_BASELINES = ("rrt_connect",)  # baselines that use the (noisy) observation


def settings(with_errors: bool = True) -> list[tuple[str, float, float]]:
    """(name, noise scale, miss threshold) of the evaluation settings."""
    out = [("clean", 0.0, 0.0)]
    if with_errors:
        out += [(f"noise{NOISE_SCALE:g}_miss{m:g}", NOISE_SCALE, m) for m in MISS_THRESHOLDS]
    return out


@dataclasses.dataclass(frozen=True)
class Method:
    """name (table label); kind: a baseline name or "learned"; variant and params for learned ones."""

    name: str
    kind: str
    variant: str | None = None
    params: object = None


def parse_methods(specs: Sequence[str]) -> list[Method]:
    """Methods from strings: a baseline name or ``variant:path``; ValueError listing the valid forms."""
    out = []
    for s in specs:
        if s in BASELINES:
            out.append(Method(s, s))  # a baseline of skills.safepicking.baselines, or random
        elif ":" in s and s.split(":", 1)[0] in tr.VARIANTS:
            variant, path = s.split(":", 1)
            out.append(Method(variant if variant not in [m.name for m in out] else f"{variant}@{path}", "learned",
                              variant, tr.load_policy_params(path, variant)))
        else:
            raise ValueError(f"unknown method {s!r}; valid: {', '.join(BASELINES)} or VARIANT:PATH with VARIANT one "
                             f"of {', '.join(tr.VARIANTS)} and PATH a train_safepicking output folder or params.npz")
    if len({m.name for m in out}) != len(out):
        raise ValueError(f"methods must be distinct, got {list(specs)}")
    return out


def runs_in(method: Method, setting: str) -> bool:
    """Whether ``method`` is evaluated in ``setting`` (a name from :func:`settings`)."""
    return setting == "clean" or method.kind == "learned" or method.kind in OBSERVING_BASELINES


FrameRecorder = svideo.FrameRecorder  # qpos every few physics steps, for the GIFs (sim.video)


@functools.cache
def random_policy() -> Callable:
    """``policy(key, obs, valid, last_step, eps)`` of ``random``: ``dqn.select_action`` at epsilon 1 (a uniformly
    random valid motion, terminate with probability ``DQNConfig.explore_terminate_prob``, forced at the last step);
    ``obs`` and ``eps`` are not used."""
    cfg = dqn.DQNConfig()

    @jax.jit
    def act(key, valid, last):
        q = jnp.zeros((1,) + valid.shape + (2,), jnp.float32)
        m, f = dqn.select_action(key, q, valid[None], last[None], 1.0, cfg)
        return m[0], f[0]

    def policy(key, obs, valid, last_step, eps):
        m, f = act(key, jnp.asarray(valid), jnp.asarray(bool(last_step)))
        return int(m), int(f)

    return policy


def run_learned(env: PickingEnv, state, obs, policy: Callable, max_steps: int, key: jax.Array | None = None,
                eps: float = 0.0) -> dict:
    """Rollout of ``policy`` from a reset state -> {metrics, extracted, steps, return, ik_failed}: greedy by default
    (epsilon 0); step t draws with ``fold_in(key, t)`` (default key 0)."""
    key = jax.random.PRNGKey(0) if key is None else key
    ret, info, n = 0.0, {}, 0
    done = False
    while not done:
        valid = env.valid_motions(state)
        m, f = policy(jax.random.fold_in(key, n), obs, valid, state.step + 1 >= max_steps, eps)
        state, obs, r, done, info = env.step(state, m, f)
        ret, n = ret + r, n + 1
    return {"metrics": info["metrics"], "extracted": bool(info["extracted"]), "steps": n, "return": ret,
            "ik_failed": not info["ik_success"]}


def run_episode(env: PickingEnv, pile, method: Method, noise: float, miss: float, policy: Callable | None,
                max_steps: int, recorder: FrameRecorder | None = None) -> dict:
    """One (pile, method, setting) episode -> JSON-able record (``skipped`` with the reason if the reset fails)."""
    env.cfg = dataclasses.replace(env.cfg, noise_scale=float(noise), miss_threshold=float(miss), max_steps=max_steps)
    rec = {"pile": int(pile.index), "method": method.name, "noise_scale": noise, "miss_threshold": miss}
    try:
        state, obs = env.reset(pile, jax.random.PRNGKey(int(pile.index)))
    except ResetError as e:
        return {**rec, "skipped": type(e).__name__, "message": str(e)}
    env.extra_callbacks = (recorder,) if recorder is not None else ()
    try:
        if recorder is not None:
            recorder.qpos.append(env.data.qpos.copy())
        if method.kind == "learned":
            out = run_learned(env, state, obs, policy, max_steps)
        elif method.kind == RANDOM:
            out = run_learned(env, state, obs, random_policy(), max_steps, jax.random.PRNGKey(int(pile.index)), 1.0)
        else:
            res = bl.METHODS[method.kind](env, state)
            out = {"metrics": res["metrics"], "extracted": bool(res["extracted"]), "reached": bool(res["reached"]),
                   "duration": float(res["duration"])}
    finally:
        env.extra_callbacks = ()
    return {**rec, "target": int(state.target), "skipped": None, **out["metrics"],
            **{k: v for k, v in out.items() if k != "metrics"}}


bootstrap_ci = stats.mean_interval  # (mean, lo, hi) of per-pile values: mf.stats.mean_interval


def summarize(records: Sequence[dict], methods: Sequence[str], n_resamples: int = 2000, table_piles: int = 0) -> dict:
    """Tables (module doc) from episode records: {"piles": paired pile ids, "skipped": {pile: reason},
    "rows": [{method, setting ("clean" | "with errors"), n, <metric>, <metric>_lo, <metric>_hi}]}.
    ``table_piles`` > 0: only the first this many paired piles (by id); 0: all of them."""
    ok, paired, skipped = _paired(records, methods, table_piles)
    rows = []
    for m in methods:
        for group in ("clean", "with errors"):
            a = per_pile(ok, paired, m, group)
            if a is None:
                continue
            row = {"method": m, "setting": group, "n": len(a)}
            for j, k in enumerate(METRICS):
                row[k], row[f"{k}_lo"], row[f"{k}_hi"] = bootstrap_ci(a[:, j], n_resamples=n_resamples)
            rows.append(row)
    return {"piles": paired, "skipped": skipped, "rows": rows}


def _paired(records: Sequence[dict], methods: Sequence[str], table_piles: int = 0) -> tuple[list[dict], list[int], dict]:
    """(finished records, the piles every method finished in every setting it ran (the first ``table_piles`` by id
    when > 0), {skipped pile: reason})."""
    if table_piles < 0:
        raise ValueError(f"table_piles must be >= 0 (0 = every paired pile; the design's tables: 600), got "
                         f"{table_piles}")
    ok = [r for r in records if not r.get("skipped")]
    skipped = {r["pile"]: r["skipped"] for r in records if r.get("skipped")}
    runs: dict[str, set] = {}  # method -> setting names it ran
    for r in ok:
        runs.setdefault(r["method"], set()).add(_setting(r))
    have = {(r["pile"], r["method"], _setting(r)) for r in ok}
    paired = [p for p in sorted({r["pile"] for r in ok})
              if all((p, m, s) in have for m in methods for s in runs.get(m, ()))]
    return ok, paired[:table_piles] if table_piles else paired, skipped


def paired_piles(records: Sequence[dict], methods: Sequence[str], table_piles: int = 0) -> list[int]:
    """The pile ids every method finished in every setting it ran, in id order (the first ``table_piles`` when > 0)."""
    return _paired(records, methods, table_piles)[1]


def per_pile(ok: Sequence[dict], paired: Sequence[int], method: str, group: str) -> np.ndarray | None:
    """(P, len(METRICS)) per-pile metrics of ``method`` over the ``paired`` piles in ``group`` ("clean" | "with
    errors": the mean over the miss thresholds); None where the method did not run in that group."""
    by = {}
    for r in ok:
        if r["method"] == method and (_setting(r) == "clean") == (group == "clean"):
            by.setdefault(r["pile"], []).append([r[k] for k in METRICS])
    if not by:
        return None
    return np.asarray([np.mean(by[p], axis=0) for p in paired], np.float64).reshape(len(paired), len(METRICS))


def thesis_claims(methods: Sequence[Method]) -> list[tuple[str, str, str]]:
    """The thesis' orderings among ``methods`` as (kind, worse, better): kind "clean" / "with errors" (``worse``
    disturbs the pile more than ``better``) or "degradation" (``worse`` loses more from clean to with errors).
    Methods: naive > heuristic > rrt_connect > each learned policy; observation ablation: Pose+Raw (fusion_net)
    ahead of Pose-only and Raw-only, clean and with errors, and degrading least. With ``random`` evaluated, our
    control (not the thesis'): random > each learned policy (clean)."""
    names = [m.name for m in methods]
    base = [b for b in ("naive", "heuristic", "rrt_connect") if b in names]
    learned = [m for m in methods if m.kind == "learned"]
    out = [("clean", a, b) for a, b in zip(base, base[1:])]
    if base:
        out += [("clean", base[-1], m.name) for m in learned]
    if "rrt_connect" in names:
        out += [("with errors", "rrt_connect", m.name) for m in learned]
    for f in [m for m in learned if m.variant == "fusion_net"]:
        for o in [m for m in learned if m.variant != "fusion_net"]:
            out += [("clean", o.name, f.name), ("with errors", o.name, f.name), ("degradation", o.name, f.name)]
    if RANDOM in names:
        out += [("clean", RANDOM, m.name) for m in learned]
    return out


def orderings(records: Sequence[dict], methods: Sequence[Method], n_resamples: int = 2000,
              table_piles: int = 0) -> list[dict]:
    """Each thesis claim (:func:`thesis_claims`) tested on the paired piles (``table_piles``: as in
    :func:`summarize`), per metric: the mean per-pile
    difference worse - better (for "degradation": (worse with errors - worse clean) - (better with errors -
    better clean)) with its paired 95 % bootstrap interval and verdict (``mf.stats.paired_difference``): "held"
    (the interval above 0), "reversed" (below 0) or "not resolved"."""
    names = [m.name for m in methods]
    ok, paired, _ = _paired(records, names, table_piles)
    rows = []
    for kind, worse, better in thesis_claims(methods):
        if kind == "degradation":
            parts = [per_pile(ok, paired, n, g) for n in (worse, better) for g in ("with errors", "clean")]
            if any(x is None for x in parts):
                continue
            a, b = parts[0] - parts[1], parts[2] - parts[3]
        else:
            a, b = per_pile(ok, paired, worse, kind), per_pile(ok, paired, better, kind)
            if a is None or b is None:
                continue
        if len(a) < 2:
            continue
        for j, k in enumerate(METRICS):
            d = stats.paired_difference(a[:, j], b[:, j], n_boot=n_resamples)
            rows.append({"claim": f"{worse} > {better}", "kind": kind, "metric": k, **d})
    return rows


def _setting(r: dict) -> str:
    return "clean" if r["noise_scale"] == 0 else f"noise{r['noise_scale']:g}_miss{r['miss_threshold']:g}"


def render_frames(env: PickingEnv, qpos_list: Sequence[np.ndarray], size=(160, 120), n_frames: int = 12) -> list:
    """RGB frames (H, W, 3) uint8 of recorded ``qpos`` snapshots (a fixed oblique camera over the pile; the env's
    renderer, resized to ``size``)."""
    from sim import cameras

    K = cameras.intrinsics_from_fovy(50.0, *env.cfg.wrist_size)
    T = cameras.look_at(np.array([1.05, -0.55, 0.65]), np.array([0.45, 0.0, 0.2]))
    return svideo.render_frames(env.model, qpos_list, K, T, size, n_frames, renderer=env.renderer)


side_by_side_gif = svideo.side_by_side_gif  # labelled methods side by side in one GIF (sim.video)


# ------------------------------------------------------------------------------------------------ running piles

@dataclasses.dataclass(frozen=True)
class EvalSetup:
    """What a process running piles builds its env and policies from (strings and numbers, sent to spawned workers
    as they are): method specs (:func:`parse_methods`), the piles' object set, motions per learned episode, GIF tile
    size (W, H) px and frames per GIF, JAX compile-cache folder (None: off)."""

    methods: tuple[str, ...]
    objects: str = "primitives"
    max_steps: int = 2
    with_errors: bool = True
    gif_size: tuple[int, int] = (160, 120)
    gif_frames: int = 8
    compile_cache: str | None = None


@dataclasses.dataclass(frozen=True)
class PileResult:
    """One pile's run: {episode key: record} of the episodes it ran, the methods' GIF frames {name: frames} when
    this pile's GIF is due (else None); ``first``: its first run in :func:`run_piles` (a later one only adds the
    GIF frames of a pile whose episodes were already yielded)."""

    pile: int
    records: dict
    frames: dict | None = None
    first: bool = True


def episode_key(pile: int, method: str, setting: str) -> str:
    """File stem of an episode record (``PPPPP_method_setting``; ``:`` and ``/`` of a method name -> ``_``)."""
    return f"{pile:05d}_{method.replace(':', '_').replace('/', '_')}_{setting}"


def pile_jobs(methods: Sequence[Method], with_errors: bool) -> list[tuple[int, tuple[str, float, float]]]:
    """A pile's episodes in run order: (method index, setting (name, noise scale, miss threshold))."""
    return [(i, st) for i, m in enumerate(methods) for st in settings(with_errors) if runs_in(m, st[0])]


class PileEvaluator:
    """The env and learned policies of one process running piles; ``self((pile id, Pile, jobs, frames))`` runs the
    ``jobs`` [(method index, setting, key)] on the pile -> :class:`PileResult` (frames: record the clean episodes
    for a GIF; kept only when every method's reset succeeded)."""

    def __init__(self, setup: EvalSetup):
        from skills.safepicking import piles as sp
        from skills.safepicking.dqn import DQNConfig

        if setup.compile_cache:
            from mf.learning import enable_compile_cache

            enable_compile_cache(setup.compile_cache)
        self.setup = setup
        self.methods = parse_methods(setup.methods)
        self.env = PickingEnv(sp.object_set(setup.objects), setup.objects)
        dcfg = DQNConfig(max_episode_steps=setup.max_steps)
        self.policies = {m.name: tr.compiled(m.variant, dcfg)[2](m.params) for m in self.methods if m.kind == "learned"}

    def __call__(self, task) -> PileResult:
        p, pile, jobs, want = task
        records, frames = {}, {}
        for i, (sname, noise, miss), key in jobs:
            m, rec_ = self.methods[i], FrameRecorder(every=25) if want and sname == "clean" else None
            rec = run_episode(self.env, pile, m, noise, miss, self.policies.get(m.name), self.setup.max_steps, rec_)
            if rec_ is not None and not rec["skipped"]:
                frames[m.name] = render_frames(self.env, rec_.qpos, tuple(self.setup.gif_size), self.setup.gif_frames)
            records[key] = rec
        return PileResult(p, records, frames if want and len(frames) == len(self.methods) else None)

    def close(self) -> None:
        self.env.close()


n_workers = functools.partial(parallel.n_workers, what="piles")  # (workers, n_tasks) -> processes (sim.parallel)


def run_piles(setup: EvalSetup, piles: dict, ids: Sequence[int], done: Collection[str] = frozenset(), gifs: int = 0,
              gif_candidates: Sequence[int] | None = None, workers: int = 1) -> Iterator[PileResult]:
    """Run the episodes of piles ``ids`` (``piles``: {id: Pile}) whose keys (:func:`episode_key`) are not in
    ``done``, a pile per task -> one :class:`PileResult` with ``first`` per pile, in completion order (a pile with
    nothing to run at once, without records), then the GIF-only ones. Close the iterator (``contextlib.closing``)
    to stop early; the workers are terminated.

    ``workers``: 1 = in this process, N = N spawned processes, 0 = one per core (:func:`n_workers`); each process
    builds a :class:`PileEvaluator` from ``setup``: its env, and its policies from the method specs (each worker
    loads the parameters itself, nothing large is pickled).

    GIFs, the serial loop's rule: frames of the first ``gifs`` piles of ``gif_candidates`` (id order; default
    ``ids``) that reset. The first ``gifs`` candidates record their clean episodes (rerun if done); for each that
    fails its reset, the next candidate reruns its clean episodes in a later round, until ``gifs`` GIFs are made or
    no candidate is left."""
    methods = parse_methods(setup.methods)
    jobs = pile_jobs(methods, setup.with_errors)
    done = set(done)
    cands = iter(ids if gif_candidates is None else gif_candidates)
    want = set(itertools.islice(cands, max(0, int(gifs))))

    def task(p, wanted, clean_only=False):  # (pile id, Pile, jobs, frames); clean_only: a later GIF round
        todo = [(i, st, k) for i, st in jobs for k in [episode_key(p, methods[i].name, st[0])]
                if (wanted and st[0] == "clean") or (not clean_only and k not in done)]
        return p, piles[p], todo, wanted

    tasks = [task(p, p in want) for p in ids]
    n = n_workers(workers, sum(1 for t in tasks if t[2] or t[3]))
    return _run_rounds(setup, tasks, task, cands, int(gifs), n)


def _run_rounds(setup, tasks, task, cands, gifs, n) -> Iterator[PileResult]:
    with parallel.worker_pool(n, PileEvaluator, setup) as run:
        yield from (PileResult(t[0], {}) for t in tasks if not (t[2] or t[3]))
        made = 0
        for r in run([t for t in tasks if t[2] or t[3]]):
            made += r.frames is not None
            yield r
        while made < gifs and (more := list(itertools.islice(cands, gifs - made))):
            for r in run([task(p, True, clean_only=True) for p in more]):
                made += r.frames is not None
                yield PileResult(r.pile, {}, r.frames, first=False)
