"""IK of the reorientation's waypoints that the planner (``planner.plan_reorient``, ``planner.plan_place``) and the
waypoint labels (``labels.waypoint_labels``) share, so that the labels the waypoint model learns from follow the
motion the planner executes (authors' design, section 4 "Reorient plan").

* :func:`post_grasp`: the post-grasp (lift) configuration for grasp configurations: the tip ``lift`` straight up
  (world z) or, where that IK fails (e.g. a horizontal cup low beside the object), the design's fallback: ``lift``
  back along the cup axis, here also ``clearance`` up so that the held object leaves the table, only where the tip
  does not end lower than it started (a cup tilted up would push the object into the table).
* :func:`place`: the configuration holding the object at its reorientation pose, accepted as the design's
  ``plan_reorient`` does within ``tol`` (5 cm) of the tip position and the default 1 deg of orientation: the IK's
  best restart (a 1 mm solution where there is one, flagged ``exact``; the planner prefers those). The
  reorientation pose is an intermediate: where the place lands up to 5 cm off it, the object settles there and the
  pick-and-place plans from the settled pose; the final shelf placement keeps the 1 mm IK.
* :func:`table_penetration`: how deep the held object sinks into the table (world body) at a configuration; the
  callers accept a place with at most ``MAX_PENETRATION`` (the design's 2 cm), so a place that lands low does not
  push the object far into the table (every other contact of the held object, the shelf's included, stays
  forbidden).

Units: m, rad. Poses are (n, 4, 4) world-frame tip poses, configurations (n, 7).
"""

from __future__ import annotations

import jax
import numpy as np

from skills import kinematics as kin
from skills import planning as pl

RETREAT_CLEARANCE = 0.02  # m, the post-grasp fallback's rise after backing out along the cup axis
PLACE_TOLERANCE = 0.05  # m, tip position error accepted at the reorientation place (design)
PLACE_ROT_TOLERANCE = float(np.deg2rad(1.0))  # rad, orientation error accepted there (the IK's default)
MAX_PENETRATION = 0.02  # m, deepest held-object-table contact accepted at the reorientation place (design)


def retreat_allowed(T_tip: np.ndarray, lift: float, clearance: float = RETREAT_CLEARANCE) -> np.ndarray:
    """(n,) bool: backing ``lift`` out along the cup axis (tip z) of ``T_tip`` (n, 4, 4) and rising ``clearance``
    does not end lower than the tip started."""
    return clearance - lift * np.asarray(T_tip)[:, 2, 2] >= 0.0


def post_grasp(kp: kin.KinParams, T_tip: np.ndarray, q_grasp: np.ndarray, key: jax.Array, lift: float,
               clearance: float = RETREAT_CLEARANCE, batch: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Post-grasp configurations (module doc) for grasp configurations ``q_grasp`` (n, 7) with tip poses ``T_tip``
    (n, 4, 4): each IK seeded by the grasp configuration, orientation fixed, ``batch`` targets per compiled call,
    PRNG ``key`` for the restarts.

    Returns (q (n, 7) float64, ok (n,) bool: an IK succeeded, retreat (n,) bool: ok by the fallback along the cup)."""
    T_tip = np.asarray(T_tip, np.float64)
    q_grasp = np.asarray(q_grasp, np.float64)
    k_up, k_back = jax.random.split(key)
    T_up = T_tip.copy()
    T_up[:, 2, 3] += lift
    r = kin.ik_keyed_batch(kp, T_up, k_up, q_grasp, batch_size=batch)
    q, ok = np.array(r.q, np.float64), np.array(r.success, bool)
    retreat = np.zeros(len(q), bool)
    back = np.flatnonzero(~ok & retreat_allowed(T_tip, lift, clearance))
    if len(back):
        T_back = T_tip[back].copy()
        T_back[:, :3, 3] += np.array([0.0, 0.0, clearance]) - lift * T_tip[back, :3, 2]
        rb_ = kin.ik_keyed_batch(kp, T_back, k_back, q_grasp[back], batch_size=batch)
        good = np.asarray(rb_.success, bool)
        q[back[good]] = np.asarray(rb_.q, np.float64)[good]
        ok[back[good]] = retreat[back[good]] = True
    return q, ok, retreat


def place(kp: kin.KinParams, T_place: np.ndarray, q_seed: np.ndarray, key: jax.Array, tol: float = PLACE_TOLERANCE,
          batch: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Place configurations (module doc) for tip poses ``T_place`` (n, 4, 4) holding the object at its
    reorientation pose, seeded by ``q_seed`` (7,) or (n, 7), orientation fixed.

    Returns (q (n, 7) float64, ok (n,) bool: tip within ``tol`` m and ``PLACE_ROT_TOLERANCE`` of the target,
    exact (n,) bool: within the IK's own 1 mm / 1 deg)."""
    r = kin.ik_keyed_batch(kp, np.asarray(T_place, np.float64), key, q_seed, batch_size=batch)
    pe, re = np.asarray(r.pos_err, np.float64), np.asarray(r.rot_err, np.float64)
    exact = np.asarray(r.success, bool)
    return np.asarray(r.q, np.float64), exact | ((pe <= tol) & (re <= PLACE_ROT_TOLERANCE)), exact


def table_penetration(checker: pl.CollisionChecker, q: np.ndarray, attached: pl.Attachment) -> float:
    """Depth (m, >= 0) of the deepest contact between the held object ``attached`` and the world body (the
    table) with the arm at ``q`` (7,)."""
    d = [-c.dist for c in checker.collisions(q, attached)
         if {c.body1, c.body2} == {attached.body, 0} and c.dist < 0]
    return max(d, default=0.0)
