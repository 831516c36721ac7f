"""Piles truly at rest: the at-rest check of the settle phase (``PileParams.rest_*``).

Once a pile's max object speed is below ``speed_threshold`` (a speed bound seen once lets slowly tipping or creeping
piles through), its state is recorded and the pile simulated ``rest_seconds`` further from it at rest (zero
velocity, like a user loading the pile's poses); if every object then moved less than ``rest_translation`` and
turned less than ``rest_rotation_deg`` (:func:`rest_motion`), the pile is *settled* at the recorded state, else it
keeps settling and checks again. ``rest_seconds=0``: settled once below the speed threshold (no check). Used by
both drivers of :mod:`sim.piles.phases` through :class:`_RestCheck`.

Units: metres, seconds, degrees for the rotation tolerance; quaternions (w, x, y, z).
"""

from __future__ import annotations

import numpy as np


def rest_motion(quat0: np.ndarray, pos0: np.ndarray, quat1: np.ndarray, pos1: np.ndarray, max_translation: float,
                max_rotation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How far each object moved between two poses, and whether all of a pile's objects stayed put.

    quat0, quat1 (..., N, 4) wxyz (need not be unit); pos0, pos1 (..., N, 3) m: the object poses before and after.
    Returns translation (..., N) m of the object origin, rotation (..., N) deg: angle of the relative rotation
    (q and -q are the same rotation: 0 deg), and at_rest (...) bool: every object moved < ``max_translation`` m and
    turned < ``max_rotation_deg`` deg. The angle is 2 atan2(|v|, |w|) of q0* q1 = (w, v), exact near 0 where
    arccos(|q0 . q1|) loses float32 precision (scipy's Rotation takes 1-D batches of unit quaternions only)."""
    quat0, quat1, pos0, pos1 = (np.asarray(a, np.float64) for a in (quat0, quat1, pos0, pos1))
    if quat0.shape != quat1.shape or pos0.shape != pos1.shape or quat0.shape[-1:] != (4,) or pos0.shape != quat0.shape[:-1] + (3,):
        raise ValueError(f"rest_motion expects quat (..., N, 4) and pos (..., N, 3) before and after, got quat "
                         f"{quat0.shape} / {quat1.shape}, pos {pos0.shape} / {pos1.shape}")
    w0, v0, w1, v1 = quat0[..., :1], quat0[..., 1:], quat1[..., :1], quat1[..., 1:]
    w = np.sum(quat0 * quat1, -1)  # real part of q0* q1
    v = w0 * v1 - w1 * v0 - np.cross(v0, v1)  # its vector part
    rotation = np.degrees(2 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w)))
    translation = np.linalg.norm(pos1 - pos0, axis=-1)
    at_rest = np.all((translation < max_translation) & (rotation < max_rotation_deg), axis=-1)
    return translation, rotation, at_rest


class _RestCheck:
    """At-rest check of the settle phase (``PileParams.rest_*``) for ``n_worlds`` simulated worlds holding piles of a
    spec of ``n_piles``; ``mocap`` (nmocap, 3): the settle phase's mocap positions (bin away). ``gen``: the
    :class:`sim.piles.PileGenerator` of the piles.

    Once a world's pile is below ``speed_threshold`` (with steps left in its phase for a whole check), its state is
    recorded and the world restarted from it AT REST (zero velocity, like a user loading the pile's poses);
    ``rest_steps`` later the object poses are compared with :func:`rest_motion`. At rest: the pile is settled and its
    result is the recorded state, so the check is the experiment "load the result, simulate ``rest_seconds``". Else it
    keeps settling from where it is and checks again the next time the speed criterion holds. ``rest_seconds=0``:
    settled once below the speed threshold (no check, no restart). Per pile (the diagnostics): ``at_rest`` (B,) bool
    (its last attempt settled at rest), ``checks`` (B,) int32 (checks run, all attempts), ``translation`` (B,) m and
    ``rotation`` (B,) deg: largest object motion in the pile's last check (NaN: none ran)."""

    def __init__(self, gen, n_worlds: int, n_piles: int, mocap: np.ndarray):
        p = gen.params
        self.gen, self.mocap = gen, np.asarray(mocap)
        self.window = np.full(n_worlds, -1, np.int64)  # steps into the world's check, -1: none running
        self.qpos, self.qvel = np.zeros((n_worlds, gen.physics.nq)), np.zeros((n_worlds, gen.physics.nv))
        self.at_rest, self.checks = np.zeros(n_piles, bool), np.zeros(n_piles, np.int32)
        self.translation, self.rotation = np.full(n_piles, np.nan), np.full(n_piles, np.nan)
        self.steps, self.max_t, self.max_r, self.thr = p.rest_steps, p.rest_translation, p.rest_rotation_deg, p.speed_threshold

    def reset(self, worlds: np.ndarray, piles_: np.ndarray) -> None:
        """Worlds (re)start the settle phase of piles ``piles_`` (a new attempt): no check running, not at rest."""
        self.window[worlds], self.at_rest[piles_] = -1, False

    def update(self, worlds, piles_, qpos, qvel, speed, class_ids, steps_left) -> tuple[np.ndarray, tuple | None]:
        """After a chunk of the settle phase: worlds (K,) holding piles_ (K,), their qpos (K, nq), qvel (K, nv), max
        object speed (K,) m/s, class_ids (K, N) and steps left in their phase (K,). Returns settled (K,) bool (at rest
        now) and the ``set_state`` arguments (worlds, qpos, qvel, mocap) that start checks at rest, or None."""
        settled = np.zeros(len(worlds), bool)
        if not self.steps:  # no check: settled below the speed threshold, at this state
            settled = speed < self.thr
            w = worlds[settled]
            self.qpos[w], self.qvel[w] = qpos[settled], qvel[settled]
            self.at_rest[piles_[settled]] = True
            return settled, None
        running = self.window[worlds] >= 0
        self.window[worlds[running]] += self.gen.params.chunk_steps
        due = np.flatnonzero(self.window[worlds] >= self.steps)
        if due.size:
            w, pl, c = worlds[due], piles_[due], class_ids[due]
            t, r, ok = rest_motion(*self.gen.object_poses(self.qpos[w], c), *self.gen.object_poses(qpos[due], c),
                                   self.max_t, self.max_r)
            self.checks[pl] += 1
            self.translation[pl], self.rotation[pl] = t.max(-1), r.max(-1)
            settled[due], self.window[w] = ok, -1
            self.at_rest[pl[ok]] = True
        start = ~settled & (self.window[worlds] < 0) & (speed < self.thr) & (steps_left >= self.steps)
        if not start.any():
            return settled, None
        w = worlds[start]
        self.window[w], self.qpos[w], self.qvel[w] = 0, qpos[start], qvel[start]  # qvel: the speed diagnostic
        return settled, (w, qpos[start], np.zeros_like(qvel[start]), np.repeat(self.mocap[None], len(w), 0))

    def final(self, worlds, piles_, qpos, qvel) -> tuple[np.ndarray, np.ndarray]:
        """qpos (K, nq), qvel (K, nv) of piles_ in worlds (K,) whose phase ended: the recorded state where at rest."""
        rest = self.at_rest[piles_][:, None]
        return np.where(rest, self.qpos[worlds], qpos), np.where(rest, self.qvel[worlds], qvel)

    def diag(self) -> dict[str, np.ndarray]:
        """The check's per-pile diagnostics (arrays updated in place): at_rest, rest_checks, rest_translation,
        rest_rotation."""
        return {"at_rest": self.at_rest, "rest_checks": self.checks, "rest_translation": self.translation,
                "rest_rotation": self.rotation}
