"""Measuring settled piles (host, no backend): region, penetration, top-down visibility, results, RGB renders.

Visibility of an object = its visible pixels / its pixels when rendered alone (``mujoco.Renderer`` segmentation
from camera ``top``, the other pile objects parked; 1 + N renders per pile). Renders use a second model with the
visual meshes and the same qpos layout (``PileGenerator.render_model``), posed by ``mj_kinematics`` +
``mj_camlight`` only. Each function takes the :class:`sim.piles.PileGenerator` of the piles.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np

from sim import scene as scn
from sim.piles.sampling import PileSpec

# Segmentation renders label pixels with an mjtObj; compare against a plain int: numpy compares an array with the
# pybind enum object element by element in Python
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)


def _pose_for_render(m: mujoco.MjModel, d: mujoco.MjData) -> None:
    """Geom, camera and light poses of d.qpos / d.mocap_pos: all that ``Renderer.update_scene`` reads. Unlike
    ``mj_forward`` it skips collision detection and the constraint solver (which a pile's contacts make costly)."""
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)


@dataclasses.dataclass(frozen=True)
class PileResult:
    """Settled piles (host numpy). B piles, N objects each.

    class_ids (B, N) int32; quat (B, N, 4) wxyz; pos (B, N, 3) m: world pose ``T_world_obj``.
    visibility (B, N) float32 in [0, 1] (NaN if not rendered); inside (B, N) bool; stable (B,) bool: settled and
    at rest (the at-rest check passed: simulated ``rest_seconds`` further, every object moved less than
    ``rest_translation`` and turned less than ``rest_rotation_deg``; with ``rest_seconds=0``: below the speed
    threshold). replaced (B,) int32 objects re-sampled; retries (B,) int32; steps (B,) int32 physics steps simulated
    for the pile (all attempts, at-rest checks included); max_speed (B,) m/s at the end; max_penetration (B,) m
    (>= 0, deepest contact involving a pile object at the end); height (B, N) m: z of each object's centre.
    rest_checks (B,) int32 at-rest checks run (all attempts); rest_translation (B,) m and rest_rotation (B,) deg
    float32: largest object motion in the pile's last check (NaN: none ran).
    """

    index: np.ndarray
    class_ids: np.ndarray
    quat: np.ndarray
    pos: np.ndarray
    visibility: np.ndarray
    inside: np.ndarray
    stable: np.ndarray
    replaced: np.ndarray
    retries: np.ndarray
    steps: np.ndarray
    max_speed: np.ndarray
    max_penetration: np.ndarray
    height: np.ndarray
    rest_checks: np.ndarray
    rest_translation: np.ndarray
    rest_rotation: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @staticmethod
    def concat(results: Sequence["PileResult"]) -> "PileResult":
        """One result of the piles of ``results`` in order."""
        if not results:
            raise ValueError("PileResult.concat needs at least one result")
        return PileResult(**{f.name: np.concatenate([getattr(r, f.name) for r in results]) for f in dataclasses.fields(PileResult)})


def penetration(gen, qpos: np.ndarray, class_ids: np.ndarray) -> np.ndarray:
    """(B,) deepest penetration (m, >= 0) of contacts touching a pile object, bin removed."""
    m = gen.physics
    d = mujoco.MjData(m)
    out = np.zeros(len(qpos))
    for b in range(len(qpos)):
        d.qpos[:] = qpos[b]
        d.qvel[:] = 0
        d.mocap_pos[gen.info.bin_mocap_id] = scn.BIN_AWAY
        mujoco.mj_forward(m, d)
        slots = set(gen._slots(class_ids[b]).tolist())
        deepest = 0.0
        for c in d.contact[: d.ncon]:
            s1, s2 = gen.info.geom_slot[c.geom1], gen.info.geom_slot[c.geom2]
            if s1 in slots or s2 in slots:
                deepest = max(deepest, -float(c.dist))
        out[b] = deepest
    return out


def visibility(gen, qpos: np.ndarray, class_ids: np.ndarray, renderer: mujoco.Renderer | None = None) -> np.ndarray:
    """(B, N) visible / alone pixel ratio of each object seen by camera ``top`` (0 when fully hidden)."""
    m, info = gen.render_model
    size = gen.params.render_size
    own = renderer is None
    r = renderer or mujoco.Renderer(m, size, size)
    d = mujoco.MjData(m)
    out = np.zeros(class_ids.shape, np.float32)
    try:
        r.enable_segmentation_rendering()
        for b in range(len(qpos)):
            slots = gen._slots(class_ids[b])
            d.qpos[:] = qpos[b]
            d.mocap_pos[info.bin_mocap_id] = scn.BIN_AWAY
            _pose_for_render(m, d)
            r.update_scene(d, camera="top")
            seg = r.render()
            pix_slot = np.where(seg[..., 1] == _GEOM, info.geom_slot[np.clip(seg[..., 0], 0, m.ngeom - 1)], -1)
            for j, s in enumerate(slots):
                d.qpos[:] = qpos[b]
                for s2 in slots:
                    if s2 != s:
                        a = info.qpos_adr[s2]
                        d.qpos[a : a + 7] = gen.park_qpos[s2]
                _pose_for_render(m, d)
                r.update_scene(d, camera="top")
                seg1 = r.render()
                alone = np.sum((seg1[..., 1] == _GEOM) & (info.geom_slot[np.clip(seg1[..., 0], 0, m.ngeom - 1)] == s))
                vis = np.sum(pix_slot == s)
                out[b, j] = vis / alone if alone > 0 else 0.0
    finally:
        r.disable_segmentation_rendering()
        if own:
            r.close()
    return out


def measure(gen, spec: PileSpec, qpos: np.ndarray, diag: dict, render: bool = True) -> PileResult:
    """PileResult from the output of :meth:`simulate` (poses, region, penetration, visibility)."""
    quat, pos = gen.object_poses(qpos, spec.class_ids)
    ctr = gen.centers(quat, pos, spec.class_ids)
    vis = visibility(gen, qpos, spec.class_ids) if render else np.full(spec.class_ids.shape, np.nan, np.float32)
    return PileResult(
        index=spec.index.copy(),
        class_ids=spec.class_ids.astype(np.int32),
        quat=quat.astype(np.float32),
        pos=pos.astype(np.float32),
        visibility=vis.astype(np.float32),
        inside=gen.inside(ctr),
        stable=np.asarray(diag["at_rest"], bool).copy(),
        replaced=diag["replaced"],
        retries=diag["retries"],
        steps=diag["steps"].astype(np.int32),
        max_speed=diag["max_speed"].astype(np.float32),
        max_penetration=penetration(gen, qpos, spec.class_ids).astype(np.float32),
        height=ctr[..., 2].astype(np.float32),
        rest_checks=np.asarray(diag["rest_checks"], np.int32).copy(),
        rest_translation=np.asarray(diag["rest_translation"], np.float32),
        rest_rotation=np.asarray(diag["rest_rotation"], np.float32),
    )


def render_rgb(gen, result: PileResult, rows: Sequence[int], size: int = 256) -> np.ndarray:
    """(len(rows), size, size, 3) uint8 top-down RGB renders of settled piles (bin removed)."""
    m, info = gen.render_model
    d = mujoco.MjData(m)
    r = mujoco.Renderer(m, size, size)
    imgs = []
    try:
        for b in rows:
            d.qpos[:] = gen.full_qpos(result.class_ids[b : b + 1], result.quat[b : b + 1].astype(np.float64), result.pos[b : b + 1].astype(np.float64))[0]
            d.mocap_pos[info.bin_mocap_id] = scn.BIN_AWAY
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera="top")
            imgs.append(r.render().copy())
    finally:
        r.close()
    return np.stack(imgs) if imgs else np.zeros((0, size, size, 3), np.uint8)
