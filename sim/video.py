"""Short GIFs of simulated runs: record ``qpos`` during physics, render a few frames, tile methods side by side.

* :class:`FrameRecorder` -- a physics callback (``f(model, data)``, as ``skills.execution.Executor.callbacks`` and
  ``skills.safepicking.env.PickingEnv.extra_callbacks`` call it) keeping ``qpos`` every ``every`` steps and the
  model it saw;
* :func:`render_frames` -- RGB frames (H, W, 3) uint8 of recorded snapshots from one fixed pinhole camera
  (``sim.render.Renderer``; an existing renderer of the same model is reused, else one is made and closed);
* :func:`side_by_side_gif` -- one looping GIF with each method's frames as a labelled tile (shorter lists hold their
  last frame), written atomically.

Used by the SafePicking and ReorientBot evaluations (``skills.safepicking.evaluate``, ``experiments.eval_reorientbot``).
"""

from __future__ import annotations

import io
from typing import Sequence

import numpy as np


class FrameRecorder:
    """Physics callback keeping ``qpos`` every ``every`` steps (the first call included) in ``qpos``; ``model`` is
    the MjModel of the last call (None before any)."""

    def __init__(self, every: int):
        self.every, self.n, self.qpos, self.model = max(1, int(every)), 0, [], None

    def __call__(self, model, data):
        if self.n % self.every == 0:
            self.qpos.append(data.qpos.copy())
        self.model = model
        self.n += 1


def render_frames(model, qpos_list: Sequence[np.ndarray], K, T_world_cam, size=(160, 120), n_frames: int = 12,
                  renderer=None) -> list[np.ndarray]:
    """``n_frames`` RGB frames (H, W, 3) uint8, ``size`` = (W, H), of ``qpos`` snapshots of ``model`` evenly picked
    from ``qpos_list`` (first and last included), seen from intrinsics ``K`` (3, 3) at ``T_world_cam`` (4, 4).
    ``renderer``: a ``sim.render.Renderer`` of ``model`` to use (its image is resized to ``size``); None: one of
    ``size`` is made for these frames and closed. Empty list for no snapshots."""
    import cv2
    import mujoco

    from sim import render as srender

    if not len(qpos_list):
        return []
    own = renderer is None
    r = srender.Renderer(model, *size, shadows=False) if own else renderer
    try:
        d = mujoco.MjData(model)
        pick = np.linspace(0, len(qpos_list) - 1, min(int(n_frames), len(qpos_list))).round().astype(int)
        frames = []
        for i in pick:
            d.qpos[:] = qpos_list[i]
            mujoco.mj_forward(model, d)
            out = r.render(d, K, T_world_cam, rgb=True, depth=False, segmentation=False, allow_empty=True)
            rgb = np.asarray(out.rgb)
            if rgb.shape[1::-1] != tuple(size):
                rgb = cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA)
            frames.append(rgb)
        return frames
    finally:
        if own:
            r.close()


def side_by_side_gif(frames_by_method: dict[str, list], path, fps: float = 4.0) -> None:
    """One GIF at ``path`` with the methods' frame lists side by side, each tile labelled with its method name
    (shorter lists hold their last frame); every list needs at least one frame of the same height."""
    import cv2
    import imageio.v2 as imageio

    from sim import io as sio

    empty = [k for k, f in frames_by_method.items() if not len(f)]
    if not frames_by_method or empty:
        raise ValueError(f"side_by_side_gif needs at least one frame per method; none for {empty or 'any method'}")
    n = max(len(f) for f in frames_by_method.values())
    tiles = []
    for name, fr in frames_by_method.items():
        fr = [fr[min(i, len(fr) - 1)].copy() for i in range(n)]
        for f in fr:
            cv2.putText(f, name, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(fr)
    frames = [np.concatenate([t[i] for t in tiles], axis=1) for i in range(n)]
    buf = io.BytesIO()
    imageio.mimsave(buf, frames, format="GIF", duration=1.0 / fps, loop=0)
    sio.atomic_write_bytes(path, buf.getvalue())
