"""Training labels of ReorientBot's two scorers (authors' design, section 3 "Data generation").

Each seed is one task (``skills.reorientbot.tasks``: pile, target, goal face); each task gives up to
``samples`` (100) samples of each kind. Samples share these fields (arrays over samples, world frame, float32
unless named): ``seed``, ``pile_id``, ``target`` (index in the pile), ``class_id`` (object class), ``thesis_id``
(ReorientBot class for the one-hot), ``face`` (index into ``shelf.FACES``), ``init_pose`` (7) the target's pile
pose, ``reorient_pose`` (7) the candidate reorientation pose (scorer input), ``grasp`` (6) the scorer's grasp input
(``scorers.grasp_input``: grasp point and the point 1 m along the tool z = inward normal, object frame),
``grasp_point`` / ``grasp_normal`` (3) object frame (outward normal).

Reorientation poses: the design's candidates (``reorient_poses.reorient_poses``: 10 x 8 cells x 512 orientations,
resting on the table, cube pre-check against the other pile objects), ``samples`` of the valid ones drawn without
replacement.

Pose labels (:func:`pose_labels`; the pose model: will a goal grasp be executable after the object settles?):
the target is dropped at each sampled pose (released ``release_gap`` above the table) and settled with the batched
drops of ``sim.drops`` (one call for every sample of every task given; MJX on a GPU, native MuJoCo on CPUs), at
most ``drop_time`` (2 s, the design's 480 steps at 240 Hz). A goal-side grasp (``grasps.goal_grasps``: the object
at its shelf goal seen from the pre-place camera, 32 per task, one drawn per sample) is moved with the settled
object; label 1 iff the drop settled, the pre-grasp IK (tip ``pregrasp`` = 10 cm back along the normal, yaw free)
and the ``approach_steps`` (5) approach IKs (2 cm steps to contact, orientation of the pre-grasp, each seeded by the
previous one and within ``max_joint_step`` rad of it) all succeed (JAX batched ``kinematics.ik_fixed_batch``), and
every one of those six configurations is collision-free in the native MuJoCo checker (robot, settled target, pile,
table; the cup may touch the target at contact). Extra fields: ``label``, ``settled``, ``ik_ok``,
``collision_free``, ``settled_pose`` (7), ``q`` (1 + steps, 7) the IK solutions.

Waypoint labels (:func:`waypoint_labels`, one task; run in worker processes by the caller): a pile grasp
(``grasps.pile_grasps`` on the wrist depth image, 100 per task, one drawn per sample) goes through the design's
``plan_reorient`` steps: ``graspable`` = collision-checked grasp IK (yaw free; cup-target contact allowed);
``placable`` = the IK of the tip holding the object at the reorient pose (the planner's, ``reorient_ik.place``:
within the design's ``place_tolerance`` 5 cm), collision-free with the attached object (object-table contact
allowed, at most ``max_penetration`` 2 cm deep); ``reorientable`` = both lift IKs (the post-grasp of the planner,
``reorient_ik.post_grasp``: ``lift`` 20 cm up or, where that has no IK, 20 cm back along the cup axis and
``retreat_clearance`` 2 cm up; pre-place ``preplace_height`` 10 cm above the place reached; both collision-free with
the object) and an OMPL RRT-Connect path between them within ``rrt_timeout`` (1 s) found (``skills.planning.plan``,
densely re-checked); ``length`` (rad) = joint-space length of that path plus the final segment to the place
configuration (NaN unless reorientable). The three flags are cumulative as in the design's sequential planner.
Extra fields: ``q_grasp``, ``q_place``, ``q_post`` (7), ``post_ok`` (post-grasp IK solved) and ``retreat`` (solved
by the fallback) of the grasp configuration, graspable or not, and the transport paths ragged as ``transport``
(P, 7) with ``path_offset`` (n + 1,).

Where this differs from the design: the design's pose labels check 10 sampled mesh vertices per pose; here each
sample pairs the pose with one goal-side grasp of the virtual camera (the scorer's inference input), and IK is the
project's damped least squares with random restarts (1 mm / 1 deg; the place 5 cm / 1 deg) instead of
scikit-robot's; collision checks use MuJoCo contacts with zero clearance instead of PyBullet's per-pair distance
thresholds (contacts the design tolerates are allowed by body pair: cup-target at contact, held object-table at
the place pose, there at most 2 cm deep where the design lets the robot, not the held object, come 2 cm close).
Grasp IKs leave the yaw about the cup axis free instead of trying 8 random yaws. ``reorientable`` covers the
design's transport segment (post-grasp to pre-place, then the place configuration); its free motion to the
pre-grasp and the retreat are not planned (the arm starts from home in an open workspace).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from sim import drops as sdrops
from sim import robot as rb
from skills import kinematics as kin
from skills import planning as pl
from skills.reorientbot import grasps as gr
from skills.reorientbot import reorient_ik as rik
from skills.reorientbot import reorient_poses as rp
from skills.reorientbot import shelf
from skills.reorientbot import tasks as tk

COMMON = ("seed", "pile_id", "target", "class_id", "thesis_id", "face", "init_pose", "reorient_pose", "grasp",
          "grasp_point", "grasp_normal")


@dataclasses.dataclass(frozen=True)
class LabelParams:
    """Label generation settings (m, rad, s)."""

    samples: int = 100  # samples per seed and kind
    release_gap: float = 0.001  # drop release height above the resting pose
    drop_time: float = 2.0  # longest settle time
    pregrasp: float = 0.10  # pre-grasp distance along the normal
    approach_steps: int = 5  # straight approach in equal steps from pre-grasp to contact
    max_joint_step: float = 0.5  # largest joint change between consecutive approach configurations
    lift: float = 0.2  # post-grasp lift (world z; fallback: back along the cup axis, reorient_ik.post_grasp)
    retreat_clearance: float = rik.RETREAT_CLEARANCE  # the fallback's rise after backing out (m)
    preplace_height: float = 0.1  # pre-place above the place reached (world z)
    place_tolerance: float = rik.PLACE_TOLERANCE  # tip position error accepted at the place (design)
    max_penetration: float = rik.MAX_PENETRATION  # deepest held-object-table contact accepted there (design)
    rrt_timeout: float = 1.0
    simplify_time: float = 0.5
    ik_batch: int = 64  # targets per compiled IK call
    devices: int = 0  # MJX drops: local devices the drop batch is split over (0: all; sim.drops.drop devices=)

    def __post_init__(self):
        if self.devices < 0:
            raise ValueError(f"devices must be >= 0 (0: every local device), got {self.devices}")
        if self.samples < 1 or self.approach_steps < 1 or self.ik_batch < 1:
            raise ValueError(f"samples, approach_steps and ik_batch must be >= 1, got {self.samples}, "
                             f"{self.approach_steps}, {self.ik_batch}")
        if not (self.drop_time > 0 and self.rrt_timeout > 0 and self.pregrasp > 0):
            raise ValueError("drop_time, rrt_timeout and pregrasp must be > 0")


def reorient_candidates(task: tk.Task, oset, tparams: tk.TaskParams, n: int, rng: np.random.Generator) -> np.ndarray:
    """(<= n, 7) float64 reorientation poses of the task's target drawn from the valid candidates (module doc)."""
    obj = oset.by_id(task.class_id)
    verts = shelf.object_vertices(obj)
    others = [i for i in range(len(task.pile_class_ids)) if i != task.target]
    Ts, hs = [], []
    for i in others:
        v = shelf.object_vertices(oset.by_id(int(task.pile_class_ids[i])))
        T, h = rp.object_boxes(v.astype(np.float32), task.pile_poses[i : i + 1].astype(np.float32))
        Ts.append(np.asarray(T)), hs.append(np.asarray(h))
    grid = rp.ReorientGridParams(table_z=tparams.table_z, margin=rp.rest_margin(task.thesis_id))
    poses, valid = rp.reorient_poses(verts.astype(np.float32), shelf.canonical_quaternion(obj.class_id, verts), grid,
                                     None, np.concatenate(Ts) if Ts else None, np.concatenate(hs) if hs else None)
    idx = np.flatnonzero(np.asarray(valid))
    idx = idx[rng.permutation(len(idx))[:n]]
    out = np.asarray(poses, np.float64)[idx]
    out[:, 3:] /= np.linalg.norm(out[:, 3:], axis=1, keepdims=True)
    return out


def _common(task: tk.Task, reorient: np.ndarray, gp_obj: np.ndarray, gn_obj: np.ndarray) -> dict:
    n = len(reorient)
    z = -gn_obj  # tool z: inward normal
    f = lambda v, dt=np.int32: np.full(n, v, dt)  # noqa: E731
    return {
        "seed": f(task.seed, np.int64), "pile_id": f(task.pile_id), "target": f(task.target), "class_id": f(task.class_id),
        "thesis_id": f(task.thesis_id), "face": f(task.face),
        "init_pose": np.broadcast_to(task.init_pose, (n, 7)).astype(np.float32),
        "reorient_pose": reorient.astype(np.float32), "grasp": np.concatenate([gp_obj, gp_obj + z], 1).astype(np.float32),
        "grasp_point": gp_obj.astype(np.float32), "grasp_normal": gn_obj.astype(np.float32),
    }


def _ik(kp, T, q_init, key, batch: int, free_axis: bool) -> kin.IKResult:
    return kin.ik_keyed_batch(kp, T, key, q_init, batch_size=batch, free_axis=free_axis)


def _translate(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    T = np.array(T, np.float64)
    T[..., :3, 3] += d
    return T


def approach_ik(kp, T_contact: np.ndarray, normals: np.ndarray, key, params: LabelParams) -> tuple[np.ndarray, np.ndarray]:
    """Pre-grasp (free yaw) + straight approach IK for contact tip poses (B, 4, 4) with outward normals (B, 3).

    Returns (q (B, 1 + steps, 7), ok (B,) bool: every IK succeeded and consecutive configurations are within
    ``max_joint_step``). The approach keeps the pre-grasp's solved tip orientation."""
    S = params.approach_steps
    k0, *ks = jax.random.split(key, S + 1)
    T_pre = _translate(T_contact, params.pregrasp * normals)
    r = _ik(kp, T_pre, rb.Q_HOME, k0, params.ik_batch, free_axis=True)
    qs, ok = [np.asarray(r.q, np.float64)], np.asarray(r.success).copy()
    R = np.asarray(kin.tip_pose(kp, np.asarray(r.q, np.float32)), np.float64)[:, :3, :3]
    for s in range(1, S + 1):
        T = _translate(T_contact, params.pregrasp * (1 - s / S) * normals)
        T[:, :3, :3] = R
        r = _ik(kp, T, qs[-1], ks[s - 1], params.ik_batch, free_axis=False)
        q = np.asarray(r.q, np.float64)
        ok &= np.asarray(r.success) & (np.max(np.abs(q - qs[-1]), 1) <= params.max_joint_step)
        qs.append(q)
    return np.stack(qs, 1), ok


def _drop_scene(oset, tparams: tk.TaskParams, params: LabelParams, backend: str):
    cfg = sdrops.DropConfig(table_z=tparams.table_z, max_time=params.drop_time)
    want_mjx = backend == "mjx" or (backend == "auto" and jax.default_backend() == "gpu")
    return sdrops.make_drop_scene(oset.classes, cfg, mjx_backend=want_mjx)


def pose_labels(tasks, oset, tparams: tk.TaskParams, params: LabelParams, key, backend: str = "auto",
                drop_scene=None, pad_to: int | None = None) -> tuple[dict, np.ndarray]:
    """Pose labels of every task in ``tasks`` (module doc), the drops of all of them batched in one call.

    Returns (samples: dict of arrays over all samples, status (T,) per task: ``tasks.STATUS`` index; a task with
    nonzero status adds no sample). ``drop_scene``: a ``sim.drops`` scene of ``oset`` (built if None); ``pad_to``:
    MJX pads the drop batch to this size (one compile for every shard; ignored by native MuJoCo)."""
    kp = kin.make_params(tparams.tool, range_fraction=pl.PLANNING_RANGE_FRACTION)
    status = np.array([t.status for t in tasks], np.int32)
    per = []  # (task, reorient poses, goal grasp points / normals in the object frame)
    for i, t in enumerate(tasks):
        if t.status:
            continue
        rng = np.random.default_rng([t.seed, 1])
        g = gr.goal_grasps(oset.by_id(t.class_id), t.goal_pose, t.preplace_pose, rng)
        if len(g) == 0:
            status[i] = tk.STATUS.index("no_goal_grasp")
            continue
        poses = reorient_candidates(t, oset, tparams, params.samples, rng)
        if len(poses) == 0:
            status[i] = tk.STATUS.index("no_reorient_pose")
            continue
        j = rng.integers(0, len(g), len(poses))
        per.append((t, poses, g.points[j], g.normals[j]))
    if not per:
        return {}, status
    scene = drop_scene or _drop_scene(oset, tparams, params, backend)
    reo = np.concatenate([p[1] for p in per])
    cid = np.concatenate([np.full(len(p[1]), p[0].class_id) for p in per])
    low = sdrops.min_vertex_height(scene, scene.class_index(cid), reo[:, 3:], reo[:, :3])
    rel = reo[:, :3] + np.stack([np.zeros_like(low), np.zeros_like(low), tparams.table_z - low + params.release_gap], 1)
    res = sdrops.drop(scene, cid, reo[:, 3:], rel, backend=backend, devices=params.devices,
                      pad_to=None if pad_to is None else max(int(pad_to), len(cid)))
    settled_pose = np.concatenate([res.pos, res.quat], 1)
    ok_drop = np.asarray(res.settled) & np.isfinite(settled_pose).all(1)
    # goal grasp on the settled object -> contact tip poses
    gp = np.concatenate([p[2] for p in per])
    gn = np.concatenate([p[3] for p in per])
    Tw = gr.pose_matrix(np.where(ok_drop[:, None], settled_pose, reo))
    pw = np.einsum("bij,bj->bi", Tw[:, :3, :3], gp) + Tw[:, :3, 3]
    nw = np.einsum("bij,bj->bi", Tw[:, :3, :3], gn)
    q, ik_ok = approach_ik(kp, gr.tip_poses(pw, nw), nw, key, params)
    free = np.zeros(len(reo), bool)
    out, a = [], 0
    for t, poses, p_o, n_o in per:
        b = a + len(poses)
        scene_t = tk.TaskScene(t, oset, tparams)
        for s in range(a, b):
            if not (ok_drop[s] and ik_ok[s]):
                continue
            scene_t.set_target_pose(settled_pose[s])
            contact = [(scene_t.robot.cup_body, scene_t.target_body)]
            free[s] = all(scene_t.collision_free(q[s, k], allowed=contact if k == q.shape[1] - 1 else ())
                          for k in range(q.shape[1]))
        d = _common(t, poses, p_o, n_o)
        d.update(label=(ok_drop[a:b] & ik_ok[a:b] & free[a:b]).astype(np.uint8), settled=ok_drop[a:b],
                 ik_ok=ik_ok[a:b], collision_free=free[a:b], settled_pose=settled_pose[a:b].astype(np.float32),
                 q=q[a:b].astype(np.float32))
        out.append(d)
        a = b
    return concat(out), status


def concat(parts: list[dict]) -> dict:
    """Concatenate sample dicts (ragged ``transport`` / ``path_offset`` re-based)."""
    parts = [p for p in parts if p]
    if not parts:
        return {}
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k not in ("transport", "path_offset")}
    if "transport" in parts[0]:
        out["transport"] = np.concatenate([p["transport"] for p in parts])
        off, base = [np.zeros(1, np.int64)], 0
        for p in parts:
            off.append(p["path_offset"][1:] + base)
            base += int(p["path_offset"][-1])
        out["path_offset"] = np.concatenate(off)
    return out


def path_length(path: np.ndarray) -> float:
    """Joint-space length (rad) of a piecewise-linear path (N, 7): sum of the segments' Euclidean norms."""
    path = np.asarray(path, np.float64)
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) if len(path) > 1 else 0.0


def waypoint_labels(task: tk.Task, oset, tparams: tk.TaskParams, params: LabelParams, key) -> tuple[dict, int]:
    """Waypoint labels of one task (module doc). Returns (samples, status)."""
    if task.status:
        return {}, task.status
    kp = kin.make_params(tparams.tool, range_fraction=pl.PLANNING_RANGE_FRACTION)
    rng = np.random.default_rng([task.seed, 2])
    scene = tk.TaskScene(task, oset, tparams)
    depth, mask, K, T_wc = scene.wrist_depth()
    g = gr.pile_grasps(depth, mask, K, T_wc, rng, class_id=task.thesis_id)
    if len(g) == 0:
        return {}, tk.STATUS.index("no_pile_grasp")
    poses = reorient_candidates(task, oset, tparams, params.samples, rng)
    if len(poses) == 0:
        return {}, tk.STATUS.index("no_reorient_pose")
    n = len(poses)
    j = rng.integers(0, len(g), n)
    T_wo0 = gr.pose_matrix(task.init_pose)
    Tinv = np.linalg.inv(T_wo0)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    B = params.ik_batch
    # grasp
    r = _ik(kp, gr.tip_poses(g.points[j], g.normals[j]), rb.Q_HOME, k1, B, free_axis=True)
    q_grasp, graspable = np.asarray(r.q, np.float64), np.asarray(r.success).copy()
    contact = [(scene.robot.cup_body, scene.target_body)]
    for s in np.flatnonzero(graspable):
        graspable[s] = scene.collision_free(q_grasp[s], allowed=contact)
    T_tip = np.asarray(kin.tip_pose(kp, q_grasp.astype(np.float32)), np.float64)
    T_obj_tip = Tinv[None] @ T_tip
    # place: the tip holding the object at the reorientation pose
    T_place = gr.pose_matrix(poses) @ T_obj_tip
    q_place, ok_place, _ = rik.place(kp, T_place, q_grasp, k2, params.place_tolerance, B)
    placable = graspable & ok_place
    T_placed = np.asarray(kin.tip_pose(kp, q_place.astype(np.float32)), np.float64)  # the place reached
    q_post, ok_post, retreat = rik.post_grasp(kp, T_tip, q_grasp, k3, params.lift, params.retreat_clearance, B)
    r_pre = _ik(kp, _translate(T_placed, np.array([0.0, 0.0, params.preplace_height])), q_place, k4, B, False)
    q_pre = np.asarray(r_pre.q, np.float64)
    lifts_ok = ok_post & np.asarray(r_pre.success)
    reorientable = np.zeros(n, bool)
    length = np.full(n, np.nan)
    plan_time = np.zeros(n)
    paths = []
    table = [(scene.target_body, 0)]  # the held object may rest on the table (world body) at the place pose
    for s in range(n):
        path = np.zeros((0, 7))
        if placable[s]:
            att = pl.Attachment(scene.target_body, np.linalg.inv(T_obj_tip[s]))
            placable[s] = (scene.collision_free(q_place[s], att, table)
                           and rik.table_penetration(scene.checker, q_place[s], att) <= params.max_penetration)
            if placable[s] and lifts_ok[s] and scene.collision_free(q_post[s], att) and scene.collision_free(q_pre[s], att):
                res = pl.plan(scene.checker, q_post[s], q_pre[s], att, timeout=params.rrt_timeout,
                              simplify_time=params.simplify_time)
                plan_time[s] = res.planning_time
                if res.success:
                    reorientable[s] = True
                    path = np.concatenate([res.path, q_place[s][None]])
                    length[s] = path_length(path)
        paths.append(path)
    gp_o = g.points[j] @ Tinv[:3, :3].T + Tinv[:3, 3]
    gn_o = g.normals[j] @ Tinv[:3, :3].T
    d = _common(task, poses, gp_o, gn_o)
    d.update(graspable=graspable.astype(np.uint8), placable=placable.astype(np.uint8),
             reorientable=reorientable.astype(np.uint8), length=length.astype(np.float32),
             planning_time=plan_time.astype(np.float32), q_grasp=q_grasp.astype(np.float32),
             q_place=q_place.astype(np.float32), q_post=q_post.astype(np.float32),
             post_ok=ok_post.astype(np.uint8), retreat=retreat.astype(np.uint8),
             transport=np.concatenate(paths).astype(np.float32),
             path_offset=np.concatenate([[0], np.cumsum([len(p) for p in paths])]).astype(np.int64))
    return d, 0
