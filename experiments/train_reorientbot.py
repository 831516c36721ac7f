"""Train ReorientBot's scorers: ``python -m experiments.train_reorientbot labels=DIR tool=i|l models=[pose,waypoint]
batch=256 steps=2000 lr=0.001 ...`` (configs/train_reorientbot.yaml).

Reads the label folder of ``experiments.gen_reorient_labels`` (its manifest names the tool and object set: a folder
made for another tool is refused), splits it by seed (train ``[0, 4000)``, validation ``[4000, 5000)``) and trains each
model of ``models`` (``skills.reorientbot.train``). Output in ``out``: ``checkpoints/{model}/`` (orbax; meta = tool +
model: a run folder of the other tool is refused), ``{model}_metrics.jsonl`` (train loss, validation loss /
accuracy / precision / recall / F1), ``{model}_params.npz`` (best validation F1; for ``eval_reorientbot``),
``{model}_curve.png``, ``summary.json``. Rerunning the same command after a kill resumes from the last checkpoint.
"""

from __future__ import annotations

import time

from experiments import harness


def main(argv=None) -> dict:
    """``python -m experiments.train_reorientbot key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("train_reorientbot", run, argv, resumable=True)


def _range(name, v) -> tuple[int, int]:
    if len(v) != 2 or not 0 <= v[0] < v[1]:
        raise ValueError(f"{name} must be [first, last + 1) with 0 <= first < last + 1, got {list(v)}")
    return int(v[0]), int(v[1])


def run(cfg) -> dict:
    from experiments import gen_reorient_labels as gen
    from sim import io as sio
    from skills.reorientbot import train as T
    from skills.safepicking import piles as sp

    T.check_tool(cfg.tool)
    bad = [m for m in cfg.models if m not in T.KINDS]
    if bad or not cfg.models:
        raise ValueError(f"models must name scorers from {', '.join(T.KINDS)}, got {list(cfg.models)}")
    tr_seeds, va_seeds = _range("train_seeds", cfg.train_seeds), _range("val_seeds", cfg.val_seeds)
    t0 = time.perf_counter()
    meta = T.label_manifest_meta(cfg.labels)
    if meta and meta.get("tool") != cfg.tool:
        raise ValueError(f"label folder {cfg.labels!r} holds labels of tool {meta.get('tool')!r}, not of tool "
                         f"{cfg.tool!r}: set tool={meta.get('tool')} or point labels= at a folder made with tool={cfg.tool}")
    oset = sp.object_set(meta.get("objects", "primitives"), cfg.objects_dir or meta.get("objects_dir"))
    summary = {"config": cfg.to_dict(), "models": {}}
    for kind in cfg.models:
        labels = gen.read_labels(cfg.labels, kind)  # FileNotFoundError (one paragraph) for an empty folder
        tr = T.load_split(labels, kind, tr_seeds, oset)
        va = T.load_split(labels, kind, va_seeds, oset, limit=cfg.val_max)
        if len(tr) == 0:
            raise ValueError(f"the {kind} labels in {cfg.labels!r} have no sample with a seed in train_seeds="
                             f"{list(tr_seeds)} (their seeds: {int(labels['seed'].min()) if len(labels['seed']) else '-'}"
                             f"..{int(labels['seed'].max()) if len(labels['seed']) else '-'}): set train_seeds")
        tcfg = T.TrainConfig(kind=kind, tool=cfg.tool, batch=cfg.batch, steps=cfg.steps, lr=cfg.lr,
                             val_every=cfg.val_every, val_max=cfg.val_max, ckpt_every=cfg.ckpt_every,
                             log_every=cfg.log_every, seed=cfg.seed)
        s = T.train(tcfg, tr, va, cfg.out, progress=cfg.progress)
        summary["models"][kind] = s
        print(f"{kind} ({cfg.tool}): {s['steps']} steps on {s['n_train']} samples (val {s['n_val']}), "
              f"best val F1 {s['best_f1']:.3f} at step {s['best_step']} -> {s['params']}", flush=True)
    summary["seconds"] = time.perf_counter() - t0
    sio.atomic_write_json(f"{cfg.out}/summary.json", summary)
    return summary


if __name__ == "__main__":
    main()
