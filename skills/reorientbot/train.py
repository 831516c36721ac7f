"""Training of ReorientBot's two scorers (authors' design, section 3 "Training and checkpoints") from a label folder.

Data (:func:`load_split`): the shards of ``experiments.gen_reorient_labels`` (``read_labels``), split by seed: train
seeds ``[0, 4000)``, validation ``[4000, 5000)`` by default. Each sample's heightmap is its task's pile scene
(:func:`scene_heightmaps`: vertical rays against the objects' collision hulls, ``skills.safepicking.heightmap``, 128 x
128 cells of 4 mm centred on the pile, absolute world z with the table top ``table_z`` as the floor; the target at its
initial pose is part of the scene). Inputs as ``skills.reorientbot.scorers``: class one-hot, init pose, grasp (6),
reorient pose (7). Targets: pose model ``label``; waypoint model (``graspable``, ``placable``, ``reorientable``) and
``length`` (rad, NaN -> 0 where not reorientable; the loss uses positives only).

Training (:func:`train`): Adam (``mf.learning``), ``batch`` samples drawn with replacement per step from
``np.random.default_rng([seed, step])`` (a resumed run draws the same batches), validation every ``val_every`` steps
(loss, accuracy, precision, recall, F1 of "probability > 0.5"; waypoint model: of "all three > 0.5"), the
parameters of the best validation F1 kept (design; equal F1s, e.g. 0 early on, by the lower validation loss:
:func:`better`) in ``{kind}_params.npz``. Outputs in ``out``: ``checkpoints/
{kind}/`` (orbax; meta = tool + model kind: another tool's or kind's checkpoint is refused), ``{kind}_metrics.jsonl``
(train loss every ``log_every`` steps, validation records), ``{kind}_curve.png``.

Where this differs from the design: steps instead of 200 epochs (the design's epoch count is a key away:
``steps = 200 * n_train / batch``); samples drawn with replacement.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from mf import learning
from skills.reorientbot import scorers as sc

KINDS = ("pose", "waypoint")
TOOLS = ("i", "l")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One scorer's training run (steps, samples, s)."""

    kind: str = "pose"
    tool: str = "i"
    batch: int = 256
    steps: int = 1000
    lr: float = 1e-3
    val_every: int = 100
    val_max: int = 20000  # validation samples at most (the first ones of the val split)
    ckpt_every: int = 100
    log_every: int = 10
    seed: int = 0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown scorer kind {self.kind!r}; valid: {', '.join(KINDS)}")
        check_tool(self.tool)
        if min(self.batch, self.steps, self.val_every, self.ckpt_every, self.log_every, self.val_max) < 1:
            raise ValueError("batch, steps, val_every, ckpt_every, log_every and val_max must be >= 1")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


def check_tool(tool: str) -> str:
    if tool not in TOOLS:
        raise ValueError(f"unknown suction tool {tool!r}; valid tools: i (straight) | l (L-shaped)")
    return tool


def model_of(kind: str):
    return sc.PoseModel() if kind == "pose" else sc.WaypointModel()


def meta_of(kind: str, tool: str) -> dict:
    """Checkpoint / parameter-file meta of a scorer: identity = tool, plus the model kind and parameter count."""
    return {"tool": tool, "model": kind, "in_dim": sc.IN_DIM}


def check_meta(found: dict, kind: str, tool: str, where: str) -> None:
    """One-paragraph ValueError unless ``found`` (a scorer meta) is of ``kind`` and ``tool``."""
    ft, fk = found.get("tool"), found.get("model")
    if ft != tool or fk != kind:
        raise ValueError(f"{where} holds the {fk!r} scorer of tool {ft!r}, but the {kind!r} scorer of tool {tool!r} "
                         f"was requested: use another output folder or parameter file, or set tool={ft} to match it")


def load_scorer_params(path, kind: str, tool: str):
    """Parameters of ``{kind}_params.npz`` at ``path``, checked to be of ``kind`` and ``tool``."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no scorer parameter file at {str(path)!r}: train one with python -m "
                                f"experiments.train_reorientbot tool={tool} models=[{kind}] ...")
    with np.load(path) as z:
        found = json.loads(bytes(z["_meta"]).decode())
    check_meta(found, kind, tool, str(path))
    template = sc.init_params(model_of(kind), jax.random.PRNGKey(0))
    return learning.load_params_npz(path, template, None)


# ----------------------------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------------------------


def label_manifest_meta(folder) -> dict:
    """The ``meta`` of a label folder's manifest (the ``gen_reorient_labels`` config: tool, objects, ...)."""
    from sim import io as sio

    files = sio.manifest_files(pathlib.Path(folder)) if pathlib.Path(folder).is_dir() else []
    for f in files:
        return json.loads(pathlib.Path(f).read_text()).get("meta", {})
    return {}


def scene_heightmaps(pile_class_ids: np.ndarray, pile_poses: np.ndarray, oset, center_xy=(0.5, 0.0),
                     table_z: float = 0.025, chunk: int = 64) -> np.ndarray:
    """(T, 128, 128) float32 heightmaps (module doc) of T pile scenes: class ids (T, N) (-1: absent slot), world
    poses (T, N, 7)."""
    from skills.safepicking import heightmap as hm

    cls = np.asarray(pile_class_ids)
    table = hm.hull_table(list(oset.classes))
    ids = np.asarray(table.class_ids).tolist()
    rows = np.vectorize(lambda c: ids.index(int(c)) if c >= 0 else 0, otypes=[np.int32])(cls) if cls.size else cls
    planes = jnp.asarray(table.planes)
    center, tz = jnp.asarray(center_xy, jnp.float32), jnp.float32(table_z)
    f = lambda r, p, v: _heightmaps(planes, r, p, v, center, tz)  # noqa: E731
    out = []
    for a in range(0, len(cls), chunk):
        b = min(len(cls), a + chunk)
        r, p, v = rows[a:b], pile_poses[a:b].astype(np.float32), cls[a:b] >= 0
        pad = chunk - (b - a)
        if pad:
            r, p, v = (np.concatenate([x, np.repeat(x[:1], pad, 0)]) for x in (r, p, v))
        out.append(np.asarray(f(r, p, v))[: b - a])
    return np.concatenate(out) if out else np.zeros((0, 128, 128), np.float32)


@jax.jit
def _heightmaps(planes, rows, poses, valid, center_xy, table_z):
    """scene_heightmaps of one chunk, compiled once per shape (not per call): planes (C, ...) of the hull table,
    rows (T, N) class rows, poses (T, N, 7), valid (T, N) -> (T, 128, 128)."""
    from skills.safepicking import heightmap as hm

    def one(r, p, v):
        h, _ = hm.heightmap_from_hulls(planes[r], p, -1, center_xy, v, z_window=(0.0, 10.0), offset=0.0, floor=False)
        return jnp.maximum(h, table_z)

    return jax.vmap(one)(rows, poses, valid)


@dataclasses.dataclass(frozen=True)
class Split:
    """Samples of one split: ``hmaps`` (T, 128, 128) per task, ``task`` (n,) index into it, inputs and targets."""

    hmaps: np.ndarray
    task: np.ndarray
    onehot: np.ndarray
    init_pose: np.ndarray
    grasp: np.ndarray
    pose: np.ndarray
    labels: np.ndarray  # (n,) pose; (n, 3) waypoint
    length: np.ndarray  # (n,) rad (0 where not reorientable)

    def __len__(self):
        return len(self.task)

    def batch(self, idx) -> tuple:
        return (self.hmaps[self.task[idx]], self.onehot[idx], self.init_pose[idx], self.grasp[idx], self.pose[idx],
                self.labels[idx], self.length[idx])


def load_split(labels: dict, kind: str, seeds: tuple[int, int], oset, limit: int | None = None,
               table_z: float = 0.025) -> Split:
    """The samples of ``labels`` (``read_labels`` output) with seed in ``[seeds[0], seeds[1])``."""
    sel = np.flatnonzero((labels["seed"] >= seeds[0]) & (labels["seed"] < seeds[1]))
    if limit is not None:
        sel = sel[:limit]
    tseed = labels["task_seed"]
    order = {int(s): i for i, s in enumerate(tseed)}
    used = sorted({order[int(s)] for s in labels["seed"][sel]})
    remap = {t: i for i, t in enumerate(used)}
    task = np.array([remap[order[int(s)]] for s in labels["seed"][sel]], np.int32)
    hmaps = scene_heightmaps(labels["task_pile_class_ids"][used], labels["task_pile_poses"][used], oset,
                             table_z=table_z) if used else np.zeros((0, 128, 128), np.float32)
    if kind == "pose":
        y = labels["label"][sel].astype(np.float32)
        length = np.zeros(len(sel), np.float32)
    else:
        y = np.stack([labels[h][sel] for h in sc.WAYPOINT_HEADS], 1).astype(np.float32)
        length = np.nan_to_num(labels["length"][sel].astype(np.float32))
    return Split(hmaps=hmaps, task=task, onehot=sc.class_one_hot(labels["thesis_id"][sel]),
                 init_pose=labels["init_pose"][sel].astype(np.float32), grasp=labels["grasp"][sel].astype(np.float32),
                 pose=labels["reorient_pose"][sel].astype(np.float32), labels=y, length=length)


# ----------------------------------------------------------------------------------------------------------------
# steps (pure)
# ----------------------------------------------------------------------------------------------------------------


def loss_fn(kind: str, params, batch) -> tuple[jax.Array, dict]:
    """(loss, {"loss", "prob" (B,) of the positive decision}) of one batch (``Split.batch`` tuple)."""
    hmap, onehot, init_pose, grasp, pose, y, length = batch
    model = model_of(kind)
    if kind == "pose":
        logit = model.apply(params, hmap, onehot, init_pose, grasp, pose)
        loss = sc.pose_model_loss(logit, y)
        return loss, {"loss": loss, "prob": jax.nn.sigmoid(logit)}
    logits, pred_len = model.apply(params, hmap, onehot, init_pose, grasp, pose)
    loss, aux = sc.waypoint_model_loss(logits, pred_len, y, length)
    return loss, {"loss": loss, "prob": jnp.prod(jax.nn.sigmoid(logits), -1), **aux}


def make_step(kind: str, optimizer):
    @jax.jit
    def step(state: learning.TrainState, batch):
        (loss, aux), g = jax.value_and_grad(lambda p: loss_fn(kind, p, batch), has_aux=True)(state.params)
        upd, opt = optimizer.update(g, state.opt_state, state.params)
        return state.replace(step=state.step + 1, params=optax.apply_updates(state.params, upd), opt_state=opt), loss

    return step


def binary_metrics(prob: np.ndarray, truth: np.ndarray) -> dict:
    """Accuracy, precision, recall and F1 of ``prob > 0.5`` against boolean ``truth`` (0 where undefined)."""
    pred, truth = np.asarray(prob) > 0.5, np.asarray(truth, bool)
    tp = float(np.sum(pred & truth))
    prec = tp / max(float(pred.sum()), 1.0)
    rec = tp / max(float(truth.sum()), 1.0)
    f1 = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {"accuracy": float(np.mean(pred == truth)) if len(pred) else 0.0, "precision": prec, "recall": rec, "f1": f1}


def _per_sample(kind: str, params, batch) -> dict:
    """Per-sample BCE (mean over heads), smooth-L1 on positives (0 elsewhere), positive flag and decision prob."""
    hmap, onehot, init_pose, grasp, pose, y, length = batch
    model = model_of(kind)
    if kind == "pose":
        logit = model.apply(params, hmap, onehot, init_pose, grasp, pose)
        z = jnp.zeros_like(logit)
        return {"bce": optax.sigmoid_binary_cross_entropy(logit, y), "huber": z, "pos": z,
                "prob": jax.nn.sigmoid(logit)}
    logits, pred_len = model.apply(params, hmap, onehot, init_pose, grasp, pose)
    pos = jnp.all(y > 0.5, -1).astype(jnp.float32)
    return {"bce": jnp.mean(optax.sigmoid_binary_cross_entropy(logits, y), -1),
            "huber": optax.huber_loss(pred_len, length, delta=1.0) * pos, "pos": pos,
            "prob": jnp.prod(jax.nn.sigmoid(logits), -1)}


def evaluate(kind: str, params, split: Split, batch: int) -> dict:
    """Validation loss over all of ``split`` (the training loss's definition: mean BCE + smooth-L1 mean over the
    positives) and :func:`binary_metrics` of the decision probability."""
    f = jax.jit(lambda p, b: _per_sample(kind, p, b))
    parts = []
    for a in range(0, len(split), batch):
        idx = np.arange(a, min(len(split), a + batch))
        pad = np.concatenate([idx, np.full(batch - len(idx), idx[0])])  # one compiled shape
        parts.append({k: np.asarray(v)[: len(idx)] for k, v in f(params, split.batch(pad)).items()})
    r = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    loss = float(np.mean(r["bce"]) + np.sum(r["huber"]) / max(float(np.sum(r["pos"])), 1.0))
    truth = split.labels > 0.5 if kind == "pose" else np.all(split.labels > 0.5, 1)
    return {"val_loss": loss, **{f"val_{k}": v for k, v in binary_metrics(r["prob"], truth).items()}}


# ----------------------------------------------------------------------------------------------------------------
# loop
# ----------------------------------------------------------------------------------------------------------------


def better(val: dict, best: dict) -> bool:
    """Whether validation ``val`` beats the best so far: a higher F1, or the same F1 (e.g. 0 while the model still
    calls every sample negative) with a lower validation loss."""
    return (val["val_f1"], -val["val_loss"]) > (best["best_f1"], -best.get("best_val_loss", float("inf")))


def train(cfg: TrainConfig, tr: Split, va: Split, out, progress: bool = False) -> dict:
    """Train one scorer (module doc); resumes from ``out/checkpoints/{kind}``. Returns a summary dict."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if len(tr) == 0:
        raise ValueError(f"no training samples for the {cfg.kind} scorer in the train seed range")
    model = model_of(cfg.kind)
    opt = learning.make_optimizer(learning.OptimConfig(lr=cfg.lr, grad_clip=0.0))
    params = sc.init_params(model, jax.random.PRNGKey(cfg.seed))
    state = learning.make_train_state(params, opt)
    meta = meta_of(cfg.kind, cfg.tool)
    ckpt_dir = out / "checkpoints" / cfg.kind
    ck = learning.Checkpointer(ckpt_dir, meta, max_to_keep=2, identity_key="tool")
    extra = {"best_f1": -1.0, "best_step": -1, "best_val_loss": float("inf")}
    try:
        step = ck.latest_step()
        if step is not None:
            found = ck.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]["model"]
            check_meta(found, cfg.kind, cfg.tool, f"checkpoint folder {ckpt_dir}")
        restored = ck.restore(state)
        if restored is not None:
            state, extra = restored[0], {**extra, **restored[1]}
        start = int(state.step)
        step_fn = make_step(cfg.kind, opt)
        params_path = out / f"{cfg.kind}_params.npz"
        t0 = time.perf_counter()
        last_val = {}
        learning.read_jsonl(out / f"{cfg.kind}_metrics.jsonl", start)  # steps past the checkpoint are repeated
        with learning.JsonlLogger(out / f"{cfg.kind}_metrics.jsonl") as log:
            for s in range(start, cfg.steps):
                idx = np.random.default_rng([cfg.seed, s]).integers(0, len(tr), cfg.batch)
                state, loss = step_fn(state, tr.batch(idx))
                n = s + 1
                if n % cfg.log_every == 0 or n == cfg.steps:
                    log.log(step=n, loss=float(loss))
                if len(va) and (n % cfg.val_every == 0 or n == cfg.steps):
                    last_val = evaluate(cfg.kind, state.params, va, cfg.batch)
                    log.log(step=n, **last_val)
                    if better(last_val, extra):
                        extra = {"best_f1": last_val["val_f1"], "best_step": n, "best_val_loss": last_val["val_loss"]}
                        learning.save_params_npz(params_path, state.params, {**meta, "step": n, **last_val})
                    if progress:
                        print(f"{cfg.kind} step {n}: loss {float(loss):.4f} val {last_val}", flush=True)
                if n % cfg.ckpt_every == 0 or n == cfg.steps:
                    ck.save(state, extra)
                    ck.wait()
        if not len(va) or not params_path.exists():  # no validation split: the last parameters  # resumed past the end before any validation wrote the file
            learning.save_params_npz(params_path, state.params, {**meta, "step": int(state.step)})
    finally:
        ck.close()
    plot_curve(out / f"{cfg.kind}_metrics.jsonl", out / f"{cfg.kind}_curve.png", f"{cfg.kind} ({cfg.tool})")
    return {"kind": cfg.kind, "tool": cfg.tool, "steps": int(state.step), "resumed_from": start,
            "seconds": time.perf_counter() - t0, "n_train": len(tr), "n_val": len(va), **extra, **last_val,
            "params": str(params_path)}


def plot_curve(metrics_path, png_path, title: str) -> None:
    """Train / val loss and val F1 against the step (``mf.monitor.plot_training``) from a metrics JSONL."""
    from mf import monitor

    recs = [json.loads(line) for line in pathlib.Path(metrics_path).read_text().splitlines() if line.strip()]
    tr = [(r["step"], r["loss"]) for r in recs if "loss" in r]
    va = [(r["step"], r["val_loss"], r["val_f1"]) for r in recs if "val_loss" in r]
    monitor.plot_training([a for a, _ in tr], [b for _, b in tr], [a for a, *_ in va], [b for _, b, _ in va],
                          [c for *_, c in va], str(png_path), title, metric="val F1")
