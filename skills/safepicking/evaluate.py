"""SafePicking evaluation protocol (design section 4): every method on the same test episodes, paired.

Episode ``(pile, setting)``: ``env.reset(pile, PRNGKey(pile id))`` for every method, so target and grasp are the
same (the reset's target / grasp keys do not depend on the noise; only the observation's ``*_init`` poses do).
Settings: ``clean`` (noise 0) and, for the pose-error table, noise scale 0.3 with each miss threshold in
0.2 ... 0.5 (:data:`NOISE_SCALE`, :data:`MISS_THRESHOLDS`). A pile whose reset fails is skipped and counted.

Methods: ``naive`` / ``heuristic`` / ``rrt_connect`` (``skills.safepicking.baselines``, run from the reset state)
and learned policies ``variant:path`` (a ``train_safepicking`` run folder or its ``params.npz``; greedy over the
IK-valid motions, epsilon 0, flag forced at the last step). Learned policies and ``rrt_connect`` (which plans
against the observation's estimated poses) run in every setting; ``naive`` and ``heuristic`` do not read the
observation, so they run in the ``clean`` setting only (:func:`runs_in`).

Metrics per episode (over the whole extraction, non-target objects): ``translation`` (m, summed path length of
their positions) and ``max_speed`` (m/s, summed per-object peak speed). Summaries keep the piles every method
finished in every setting it runs (paired), average a pile over the miss thresholds for "with errors", and give
the mean with a 95 % percentile bootstrap interval over piles (:func:`bootstrap_ci`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import jax
import numpy as np

from mf import stats
from sim import video as svideo
from skills.safepicking import baselines as bl
from skills.safepicking import train as tr
from skills.safepicking.env import PickingEnv, ResetError

NOISE_SCALE = 0.3
MISS_THRESHOLDS = (0.2, 0.3, 0.4, 0.5)
METRICS = ("translation", "max_speed")
BASELINES = tuple(bl.METHODS)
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
            out.append(Method(s, s))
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


def run_learned(env: PickingEnv, state, obs, policy: Callable, max_steps: int) -> dict:
    """Greedy rollout from a reset state -> {metrics, extracted, steps, return, ik_failed}."""
    ret, info, n = 0.0, {}, 0
    done = False
    while not done:
        valid = env.valid_motions(state)
        m, f = policy(jax.random.PRNGKey(0), obs, valid, state.step + 1 >= max_steps, 0.0)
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
        else:
            res = bl.METHODS[method.kind](env, state)
            out = {"metrics": res["metrics"], "extracted": bool(res["extracted"]), "reached": bool(res["reached"])}
    finally:
        env.extra_callbacks = ()
    return {**rec, "target": int(state.target), "skipped": None, **out["metrics"],
            **{k: v for k, v in out.items() if k != "metrics"}}


bootstrap_ci = stats.mean_interval  # (mean, lo, hi) of per-pile values: mf.stats.mean_interval


def summarize(records: Sequence[dict], methods: Sequence[str], n_resamples: int = 2000) -> dict:
    """Tables (module doc) from episode records: {"piles": paired pile ids, "skipped": {pile: reason},
    "rows": [{method, setting ("clean" | "with errors"), n, <metric>, <metric>_lo, <metric>_hi}]}."""
    ok = [r for r in records if not r.get("skipped")]
    skipped = {r["pile"]: r["skipped"] for r in records if r.get("skipped")}
    runs: dict[str, set] = {}  # method -> setting names it ran
    for r in ok:
        runs.setdefault(r["method"], set()).add(_setting(r))
    piles = sorted({r["pile"] for r in ok})
    have = {(r["pile"], r["method"], _setting(r)) for r in ok}
    paired = [p for p in piles if all((p, m, s) in have for m in methods for s in runs.get(m, ()))]
    rows = []
    for m in methods:
        for group in ("clean", "with errors"):
            per_pile = []
            for p in paired:
                rs = [r for r in ok if r["pile"] == p and r["method"] == m and
                      ((_setting(r) == "clean") == (group == "clean"))]
                if rs:
                    per_pile.append([np.mean([r[k] for r in rs]) for k in METRICS])
            if not per_pile:
                continue
            a = np.asarray(per_pile)
            row = {"method": m, "setting": group, "n": len(a)}
            for j, k in enumerate(METRICS):
                row[k], row[f"{k}_lo"], row[f"{k}_hi"] = bootstrap_ci(a[:, j], n_resamples=n_resamples)
            rows.append(row)
    return {"piles": paired, "skipped": skipped, "rows": rows}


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
