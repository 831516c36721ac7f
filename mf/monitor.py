"""Convergence monitoring of ``experiments.train_posenet``: validation during training, the plateau criterion,
a "how close to converged" number and the curves PNG.

* :func:`validate`: val loss (no augmentation) and val ADD(-S) AUC (pooled and class-averaged) of parameters on
  fixed val instance rows.
* :class:`Plateau`: early stopping when the val AUC has not improved by ``min_delta`` for ``patience``
  validations; :attr:`Plateau.reason` says why training stopped.
* :func:`convergence`: relative change of a metric over the last ``tail`` fraction of the steps.
* :func:`plot_training`: train loss, val loss and val AUC against the step (cv2 drawing, RGB PNG).
"""

from __future__ import annotations

import dataclasses

import cv2
import jax.numpy as jnp
import numpy as np

from mf import instances as inst
from mf import metrics
from mf import train as tr


def validate(params, model_cfg, arrays, model_points, batch_size: int, level: str) -> dict:
    """{"val_loss", "val_auc" (pooled ADD(-S) AUC, 0-10 cm), "val_auc_class" (class-averaged), "val_n"} on the
    first ``floor(N / batch_size) * batch_size`` rows of ``arrays`` (whole batches: one compiled shape)."""
    n = (len(arrays["rgb"]) // batch_size) * batch_size
    if n == 0:
        raise ValueError(f"{len(arrays['rgb'])} val instances < batch_size {batch_size}; use more val frames")
    losses, T = [], []
    mp = jnp.asarray(model_points)
    for s in range(0, n, batch_size):
        b = inst.batch_from_arrays(arrays, slice(s, s + batch_size), level)
        loss, _ = tr.eval_loss(params, model_cfg, b, mp)
        losses.append(float(loss))
        T.append(np.asarray(tr.predict(model_cfg, params, b)[0]))
    rows = {k: v[:n] for k, v in arrays.items()}
    e = metrics.instance_errors(np.concatenate(T), rows, np.asarray(model_points), model_cfg.symmetric)["add_or_adds"]
    cid = np.asarray(model_cfg.class_ids)[rows["class_index"]]
    return {"val_loss": float(np.mean(losses)), "val_auc": metrics.auc(e),
            "val_auc_class": metrics.class_averaged_auc(e, cid)[0], "val_n": int(n)}


@dataclasses.dataclass
class Plateau:
    """Early stopping on a metric to maximise: ``update(value)`` -> True when ``patience`` (> 0) updates in a row
    brought no improvement over the best value by more than ``min_delta``; ``patience`` 0 never stops."""

    patience: int
    min_delta: float = 0.0
    best: float = -np.inf
    since_best: int = 0
    reason: str | None = None

    def update(self, value: float, step: int) -> bool:
        if value > self.best + self.min_delta:
            self.best, self.since_best = value, 0
            return False
        self.since_best += 1
        if self.patience > 0 and self.since_best >= self.patience:
            self.reason = (f"plateau: val AUC {value:.4f} at step {step}, no gain > {self.min_delta} over the best "
                           f"{self.best:.4f} for {self.since_best} validations")
            return True
        return False


def convergence(steps, values, tail: float = 0.2) -> float | None:
    """Relative change ``(v_last - v_ref) / |v_last|`` of ``values`` between the record at the start of the last
    ``tail`` fraction of the step range (nearest at or before it) and the last record; None with < 2 records.
    Near 0: the metric has stopped moving (converged at this learning-rate schedule)."""
    s, v = np.asarray(steps, float), np.asarray(values, float)
    if len(s) < 2:
        return None
    ref_step = s[-1] - tail * (s[-1] - s[0])
    i = int(np.flatnonzero(s <= ref_step)[-1]) if np.any(s <= ref_step) else 0
    i = min(i, len(s) - 2)
    return float((v[-1] - v[i]) / max(abs(v[-1]), 1e-12))


def plot_training(train_steps, train_loss, val_steps, val_loss, val_auc, path, title: str = "",
                  metric: str = "val ADD(-S) AUC") -> None:
    """Two panels: losses (train, val; log scale) and a validation metric (``val_auc``, named ``metric``) against
    the step. RGB PNG at ``path``."""
    import imageio.v3 as iio

    W, H, L, T, Bm = 900, 330, 70, 35, 40
    panels = []
    for name, series, log in (("loss", [("train", train_steps, train_loss, (31, 119, 180)),
                                        ("val", val_steps, val_loss, (214, 39, 40))], True),
                              (metric, [("val", val_steps, val_auc, (44, 160, 44))], False)):
        img = np.full((H, W, 3), 255, np.uint8)
        x0, x1, y0, y1 = L, W - 20, H - Bm, T
        cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
        allx = np.concatenate([np.asarray(s[1], float) for s in series if len(s[1])] or [np.zeros(1)])
        ally = np.concatenate([np.asarray(s[2], float) for s in series if len(s[2])] or [np.ones(1)])
        ally = np.log10(np.maximum(ally, 1e-9)) if log else ally
        xa, xb = float(allx.min()), float(max(allx.max(), allx.min() + 1))
        ya, yb = float(ally.min()), float(ally.max())
        ya, yb = (ya - 0.05 * (yb - ya + 1e-9), yb + 0.05 * (yb - ya + 1e-9))
        for i in range(6):
            y = int(y0 + (y1 - y0) * i / 5)
            v = ya + (yb - ya) * i / 5
            cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
            cv2.putText(img, f"{10 ** v:.3g}" if log else f"{v:.3f}", (2, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 1)
            x = int(x0 + (x1 - x0) * i / 5)
            cv2.putText(img, f"{xa + (xb - xa) * i / 5:.0f}", (x - 10, y0 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 1)
        cv2.putText(img, f"{title} {name} vs step", (x0, T - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
        for k, (lab, xs, ys, col) in enumerate(series):
            if not len(xs):
                continue
            yv = np.log10(np.maximum(np.asarray(ys, float), 1e-9)) if log else np.asarray(ys, float)
            p = np.stack([x0 + (x1 - x0) * (np.asarray(xs, float) - xa) / (xb - xa),
                          y0 + (y1 - y0) * (yv - ya) / (yb - ya)], 1).round().astype(np.int32)
            cv2.polylines(img, [p], False, col, 2, cv2.LINE_AA)
            cv2.putText(img, lab, (x1 - 80, T + 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1)
        panels.append(img)
    iio.imwrite(path, np.concatenate(panels, 0))
