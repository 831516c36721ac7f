"""Evaluate SafePicking methods: ``python -m experiments.eval_safepicking methods=[naive,heuristic,rrt_connect,
fusion_net:RUN] piles.folder=DIR ...`` (configs/eval_safepicking.yaml).

Every method on the same test episodes (``skills.safepicking.evaluate``: same pile, target and grasp), without
and with pose errors (noise 0.3, miss 0.2-0.5); piles with no valid target are skipped and counted. Output in
``out``: ``episodes/`` (one JSON per episode, resumable: rerunning skips finished ones), ``tables.md`` (methods
table and observation-ablation table: mean [95 % bootstrap interval] of translation (m) and max_speed (m/s); the
thesis orderings, each a paired bootstrap interval of the per-pile difference with a verdict; the skipped piles
by reason, e.g. PileNotAtRest; ``table_piles`` > 0: the tables over the first this many paired piles by id, as the
design's, which takes the first 600 scene ids valid in every configuration), ``idle`` (in the default methods) gives the background,
``summary.json`` and ``gifs/pile_<id>.gif`` (the methods side by side; of the first ``gif_episodes`` piles in
id order that reset, whatever ``workers``).

``workers``: 1 runs the piles one after another in this process; N > 1 in N spawned processes (0: one per CPU
core, at most 16), a pile (all its episodes) per task (``skills.safepicking.evaluate.run_piles``). Each worker
builds its own env and policies; only this process writes the episodes and the manifest, so a kill loses at most
the piles in flight, and the records equal the serial run's.
"""

from __future__ import annotations

import contextlib
import json
import pathlib
import time
from collections import Counter

from experiments import harness


def main(argv=None) -> dict:
    """``python -m experiments.eval_safepicking key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("eval_safepicking", run, argv, resumable=True)


def _table(rows, methods) -> str:
    from skills.safepicking import evaluate as ev

    out = [{"method": r["method"], "setting": r["setting"], "n": r["n"],
            **{f"{k}": f"{harness.fmt(r[k])} [{harness.fmt(r[k + '_lo'])}, {harness.fmt(r[k + '_hi'])}]"
               for k in ev.METRICS}} for r in rows if r["method"] in methods]
    return harness.table(out, ["method", "setting", "n", "translation", "max_speed"]) if out else "(no episodes)"


def _orderings_table(rows) -> str:
    out = [{"claim": r["claim"], "setting": r["kind"], "metric": r["metric"], "n": r["n"],
            "difference": f"{harness.fmt(r['difference'])} [{harness.fmt(r['lo'])}, {harness.fmt(r['hi'])}]",
            "verdict": r["verdict"]} for r in rows]
    return harness.table(out, ["claim", "setting", "metric", "n", "difference", "verdict"]) if out else "(none)"


def run(cfg) -> dict:
    from experiments.train_safepicking import load_or_generate_piles
    from sim import io as sio
    from skills.safepicking import evaluate as ev

    if cfg.max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {cfg.max_steps}")
    methods = ev.parse_methods(cfg.methods)
    ev.n_workers(cfg.workers, 1)  # bad values fail before any work
    ev.paired_piles([], [], cfg.table_piles)
    t0 = time.perf_counter()
    piles, ids = load_or_generate_piles(cfg.piles, cfg.out, train_range=False)
    out = pathlib.Path(cfg.out)
    shards = sio.ShardedOutput(out / "episodes", {"methods": list(cfg.methods), "piles": cfg.piles.to_dict(),
                                                  "with_errors": cfg.with_errors, "max_steps": cfg.max_steps})
    setup = ev.EvalSetup(tuple(cfg.methods), cfg.piles.objects, cfg.max_steps, cfg.with_errors, tuple(cfg.gif_size),
                         cfg.gif_frames, cfg.compile_cache)
    gif_dir = out / "gifs"
    need = cfg.gif_episodes - len(list(gif_dir.glob("pile_*.gif")))
    results = ev.run_piles(setup, piles, ids, shards.done, need,
                           [p for p in ids if not (gif_dir / f"pile_{p:05d}.gif").exists()], cfg.workers)
    with contextlib.closing(results), sio.progress(total=len(ids), desc="eval", unit="pile") as bar:
        for r in results:  # in completion order; only this process writes episodes and the manifest
            for key, rec in r.records.items():
                harness.write_json(out / "episodes" / f"{key}.json", rec)
            if r.records:
                shards.add_many({key: {"skipped": rec["skipped"]} for key, rec in r.records.items()})
            if r.frames is not None:
                ev.side_by_side_gif(r.frames, gif_dir / f"pile_{r.pile:05d}.gif")
            bar.update(int(r.first))
    records = [json.loads((out / "episodes" / f"{k}.json").read_text()) for k in sorted(shards.done)]
    names = [m.name for m in methods]
    summ = ev.summarize(records, names, cfg.n_resamples, cfg.table_piles)
    orders = ev.orderings(records, methods, cfg.n_resamples, cfg.table_piles)
    n_paired = len(ev.paired_piles(records, names))
    selection = ""
    if cfg.table_piles:
        selection = (f" (the first {cfg.table_piles} by id of {n_paired})" if n_paired >= cfg.table_piles
                     else f" (fewer than table_piles={cfg.table_piles}: evaluate more test piles)")
    learned = [m.name for m in methods if m.kind == "learned"]
    text = ("## Methods (lower is better; mean [95 % bootstrap interval] over paired piles)\n\n"
            + _table(summ["rows"], names)
            + "\n\n## Observation ablation (learned policies)\n\n" + _table(summ["rows"], learned)
            + "\n\n## Thesis orderings (paired per-pile difference worse - better, 95 % bootstrap interval)\n\n"
            + _orderings_table(orders)
            + f"\n\npaired piles: {len(summ['piles'])}{selection}; skipped piles (reset failed): {len(summ['skipped'])}"
            + (f" ({', '.join(f'{k}: {v}' for k, v in sorted(Counter(summ['skipped'].values()).items()))})"
               if summ["skipped"] else "") + "\n")
    sio.atomic_write_bytes(out / "tables.md", text.encode())
    result = {**summ, "paired_all": n_paired, "orderings": orders, "episodes": len(records), "seconds": time.perf_counter() - t0, "config": cfg.to_dict(),
              "gifs": sorted(str(p) for p in (out / "gifs").glob("*.gif"))}
    harness.write_json(out / "summary.json", result)
    print(text)
    return result


if __name__ == "__main__":
    main()
