"""ReorientBot's planners (authors' design, sections 3 "Inference", 4 and 5): the learned planner and the heuristic
baseline, with the native MuJoCo execution of the reorientation and of the final pick-and-place into the shelf.

Scene (:class:`ReorientScene`): the task's table, pile (``skills.reorientbot.tasks``), the shelf with its tiled copies
(``shelf.add_shelf_to_spec``, static) and the Panda with the task's suction tool and one suction weld per pile object,
stepped by ``skills.execution.Executor``.

Candidates (``skills.reorientbot.candidates``): the learned scorers' selection (design section 3 "Inference")
and the heuristic baseline's (design section 5), each a list of (pile grasp, reorientation pose) in planning order.

Reorientation plan (:func:`plan_reorient`, the design's ``plan_reorient``; batched IK over all candidates, then OMPL in
order): grasp IK (yaw free) and a 1 cm press, pre-grasp ``pregrasp`` back along the normal, the attached-object IK
at the reorientation pose (the design's ``place_tolerance`` 5 cm, the held object at most ``max_penetration`` 2 cm
into the table; for candidates whose place IK misses 1 mm with the cup yaw the grasp IK chose, the place IK is
solved with the yaw free and the grasp re-solved with the yaw it chose, kept where it is within 1 mm or the first
failed), lift ``lift`` (world z; where its IK fails, the
design's fallback: ``lift`` back along the cup axis and 2 cm up) and pre-place ``preplace_height`` above the place
reached (the place and post-grasp IKs are ``reorient_ik``'s, shared with the waypoint labels); RRT-Connect home ->
pre-grasp and post-grasp -> pre-place with the object (``rrt_timeout`` 1 s each), then the place configuration.
Execution (:func:`execute_reorient`): free motion at ``free_speed`` (2.175 rad/s), approach until suction engages,
lift, transport + place at ``transport_speed`` (1.2 rad/s), release, settle ``settle`` (2 s), retreat. A planned
motion whose start the arm did not reach (held back by contact by more than :data:`START_TOL`) ends the task as a
failure with that message (:class:`Blocked`), not as an error.
Pick-and-place (:func:`pick_and_place`, ``plan_place``): per goal grasp on the settled object: grasp / pre-grasp
(10 cm back) / post-grasp IK (the lift, or ``lift`` back along the cup axis as the design's ``plan_place`` does,
and 2 cm up: a horizontal cup beside the object at the reorientation spot often cannot lift it straight up) at
``place_yaws`` (6) cup yaws, the tip at the goal with the object and the straight insertion from pre-place as
``insertion_steps`` (5) IK'd poses along the line (joint steps <= ``max_insertion_step``), densely checked; RRT to pre-grasp and for the transport; wait 1 s, release, retreat along the insertion.

Tasks (:func:`run_task`): :func:`plan_task` (scene, candidates, reorientation plan; the planning time, with the wall
time of each stage of ``STAGES`` accumulated on ``ReorientScene.timing``), then the execution, the pick-and-place
and the success check.

Success (:func:`adds_auc`): nearest-neighbour distances between the class's surface points at the goal and at the
achieved pose (symmetric, ADD-S style); AUC over thresholds 0-10 cm in 50 steps > 0.9.

Where this differs from the design: the cup's 1 mm creep is a straight approach stopped when suction engages;
collision checks use MuJoCo contacts (``skills.planning``) rather than PyBullet's per-pair distances, with no
penetration allowance at the insertion (the shelf layout leaves 2 mm to the boards and 1 cm to the copies); at the
reorientation place the robot may touch nothing and the held object sink at most 2 cm into the table, where the
design lets the robot penetrate obstacles 2 cm and leaves the held object unchecked; the reorientation place also
tries the place-first cup yaw; the robot retreats to home before the pick-and-place.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import jax
import mujoco
import numpy as np
import scipy.spatial

from sim import robot as rb
from skills import kinematics as kin
from skills import planning as pl
from skills.execution import Executor
from skills.reorientbot import candidates as cand
from skills.reorientbot import grasps as gr
from skills.reorientbot import reorient_ik as rik
from skills.reorientbot import shelf
from skills.reorientbot import tasks as tk
from skills.suction import Suction

METHODS = ("learned", "heuristic")
# planning-time stages (s, accumulated on ReorientScene.timing): scene build + settle, heightmap, sampling (wrist
# depth, pile / goal grasps, candidate poses), scoring (scorers, selection), ik (IK and forward kinematics),
# collision (configuration checks), ompl (RRT-Connect + simplification); run_task adds "other" (the rest)
STAGES = ("scene", "heightmap", "sampling", "scoring", "ik", "collision", "ompl")


@dataclasses.dataclass(frozen=True)
class PlannerParams:
    """Planner settings (m, rad, s)."""

    n_pile_grasps: int = 32  # learned; the heuristic draws from 100
    n_goal_grasps: int = 32  # learned pose scoring; the pick-and-place tries up to 20
    top_per_grasp: int = 3
    max_plans: int = 96  # reorientation candidates planned at most
    rrt_timeout: float = 1.0
    simplify_time: float = 0.2
    pregrasp: float = 0.10
    press: float = 0.01
    lift: float = 0.2
    retreat_clearance: float = rik.RETREAT_CLEARANCE  # lift fallback: back ``lift`` along the cup axis, this up (m)
    preplace_height: float = 0.1
    place_tolerance: float = rik.PLACE_TOLERANCE  # m, reorientation place: tip position error accepted (design)
    max_penetration: float = rik.MAX_PENETRATION  # m, there: deepest held-object-table contact accepted (design)
    free_speed: float = 2.175  # the design runs 2.4 rad/s; the Franka limit of joints 1-4 caps it here
    transport_speed: float = 1.2
    approach_speed: float = 0.3
    settle: float = 2.0
    heuristic_spot: tuple[float, float] = (0.5, -0.5)
    heuristic_yaws: int = 16
    heuristic_grasps_per_pose: int = 3
    place_grasps: int = 20
    max_length: float = 4.5  # rad, pitcher transport paths longer than this are discarded (design)
    auc_threshold: float = 0.9
    ik_batch: int = 32
    insertion_steps: int = 5  # IK'd poses along the straight shelf insertion (design)
    max_insertion_step: float = 0.3  # rad, largest joint change between two of them
    place_yaws: int = 6  # cup yaws per goal grasp in the pick-and-place (design)
    pose_bucket: int = 4096  # learned: reorientation poses padded to a multiple of this (one pose-model compile each)
    max_poses: int | None = None  # learned: at most this many valid reorientation poses scored (random); None = all


# ---------------------------------------------------------------------------------------------------------- scene


class ReorientScene:
    """The live scene of one task (module doc): ``model``, ``data``, ``info``, ``robot``, ``suction``, ``exec``,
    ``kp`` (IK params), ``target_body``, ``layout`` (shelf), ``obj`` (target class)."""

    def __init__(self, task: tk.Task, oset, params: tk.TaskParams, seed: int = 0, settle: float = 1.0):
        spec, slots = tk.task_spec(task, oset, params, "nothing to plan")
        self.obj = oset.by_id(task.class_id)
        self.layout = shelf.shelf_layout(self.obj, task.face_name, key=jax.random.PRNGKey(int(task.seed)))
        shelf.add_shelf_to_spec(spec, self.layout, self.obj, ghost=False)
        rb.add_robot(spec, tool=params.tool)
        rb.add_suction_welds(spec, [f"obj_{s}" for s in range(len(task.pile_class_ids))])
        self.model, self.data, self.info = tk.load_task(spec, slots, task)
        mujoco.mj_forward(self.model, self.data)
        self.robot = rb.RobotIndex.from_model(self.model)
        self.suction = Suction(self.model, self.robot)
        self.exec = Executor(self.model, self.data, self.suction, np.random.default_rng(seed), clearance=0.0)
        self.kp = kin.make_params(params.tool, range_fraction=pl.PLANNING_RANGE_FRACTION)
        self.target_body = int(self.info.body_ids[task.target])
        self.target_adr = int(self.info.qpos_adr[task.target])
        self.task, self.params, self.oset = task, params, oset
        self.key = jax.random.PRNGKey(seed)
        self.exec.step(settle)  # the design's 1 s settle after loading
        self.init_pose = self.target_pose()  # the target's pose after it (sensed, planned from)
        self.timing = dict.fromkeys(STAGES, 0.0)  # s per planning stage (STAGES), accumulated by timed()

    @contextlib.contextmanager
    def timed(self, stage: str):
        """Adds the wall time of the ``with`` body to ``timing[stage]``."""
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timing[stage] += time.perf_counter() - t

    def next_key(self):
        self.key, k = jax.random.split(self.key)
        return k

    def target_pose(self) -> np.ndarray:
        return np.array(self.data.qpos[self.target_adr : self.target_adr + 7])

    def wrist_depth(self):
        return tk.wrist_depth(self.model, self.data, self.info, self.task, self.params)

    def ik(self, T, q_seed, free_axis: bool, batch: int) -> tuple[np.ndarray, np.ndarray]:
        with self.timed("ik"):
            r = kin.ik_keyed_batch(self.kp, T, self.next_key(), q_seed, batch_size=batch, free_axis=free_axis)
            return np.asarray(r.q, np.float64), np.asarray(r.success)

    def tip_of(self, q) -> np.ndarray:
        with self.timed("ik"):
            return np.asarray(kin.tip_pose(self.kp, np.asarray(q, np.float32)), np.float64)

    def checker(self) -> pl.CollisionChecker:
        self.exec.checker.sync(self.data)
        return self.exec.checker


def _up(T, h):
    T = np.array(T, np.float64)
    T[..., 2, 3] += h
    return T


def adds_auc(points: np.ndarray, pose_goal, pose_achieved, max_threshold: float = 0.1, steps: int = 50) -> float:
    """AUC (0-1) of the nearest-neighbour distances between ``points`` (N, 3, object frame) at the two poses (7,)
    over thresholds ``linspace(0, max_threshold, steps)`` (the design's success criterion)."""
    Tg, Ta = gr.pose_matrix(pose_goal), gr.pose_matrix(pose_achieved)
    a = points @ Tg[:3, :3].T + Tg[:3, 3]
    b = points @ Ta[:3, :3].T + Ta[:3, 3]
    d, _ = scipy.spatial.cKDTree(b).query(a)
    t = np.linspace(0.0, max_threshold, steps)
    return float(np.mean(d[None] <= t[:, None]))


def _reorient_configs(scene: ReorientScene, q_g, T_init, T_R, q_place_seed, p: PlannerParams) -> dict:
    """Press, pre-grasp, place (object at ``T_R`` (n, 4, 4)), lift and pre-place configurations (n, 7) for grasp
    configurations ``q_g`` (n, 7) of the object at ``T_init`` (4, 4), the cup yaw fixed by ``q_g``; "T_obj_tip"
    (n, 4, 4), "ok" (n,) bool: every IK succeeded, "exact" (n,) bool: the place IK within 1 mm."""
    B = p.ik_batch
    T_tip, q_press, q_pre, q_post, _, _, ok1 = _grasp_approach(scene, q_g, p)
    T_obj_tip = np.linalg.inv(T_init)[None] @ T_tip
    T_place = T_R @ T_obj_tip
    with scene.timed("ik"):
        q_pl, ok3, exact = rik.place(scene.kp, T_place, q_place_seed, scene.next_key(), p.place_tolerance, B)
    q_pp, ok5 = scene.ik(_up(scene.tip_of(q_pl), p.preplace_height), q_pl, False, B)
    return {"press": q_press, "pre": q_pre, "place": q_pl, "post": q_post, "preplace": q_pp, "T_obj_tip": T_obj_tip,
            "ok": ok1 & ok3 & ok5, "exact": exact}


def _grasp_approach(scene: ReorientScene, q_g, p: PlannerParams):
    """(T_tip (n, 4, 4), q_press, q_pre, q_post (n, 7), post_ok, retreat, ok (n,) bool) for grasp configurations
    ``q_g`` (n, 7): the tip pose, the ``press`` along the cup axis, the pre-grasp ``pregrasp`` back along it and the
    post-grasp of ``reorient_ik.post_grasp`` (shared with the waypoint labels; ``post_ok``: solved): the lift
    ``lift`` up (world z) or, where that IK fails, ``lift`` back along the cup axis and ``retreat_clearance`` up
    (``retreat`` True); ``ok``: all three solved."""
    B = p.ik_batch
    T_tip = scene.tip_of(q_g)
    T_press, T_pre = T_tip.copy(), T_tip.copy()
    T_press[:, :3, 3] += p.press * T_tip[:, :3, 2]
    T_pre[:, :3, 3] -= p.pregrasp * T_tip[:, :3, 2]
    q_press, ok1 = scene.ik(T_press, q_g, False, B)
    q_pre, ok2 = scene.ik(T_pre, q_g, False, B)
    with scene.timed("ik"):
        q_post, ok3, retreat = rik.post_grasp(scene.kp, T_tip, q_g, scene.next_key(), p.lift, p.retreat_clearance, B)
    return T_tip, q_press, q_pre, q_post, ok3, retreat, ok1 & ok2 & ok3


# ---------------------------------------------------------------------------------------------------- planning


def plan_reorient(scene: ReorientScene, points, normals, poses, p: PlannerParams) -> tuple[dict | None, dict]:
    """The first candidate (in the given order) with a full reorientation plan (module doc). Returns (plan or None,
    counts {"candidates", "solved": candidates with every IK solved, "place_first": of them, solved with the cup
    yaw chosen at the place (tried where the grasp's yaw gives no place within 1 mm), "ik": candidates passing
    the IK and collision checks, "rrt": RRT-Connect queries})."""
    n = len(points)
    counts = {"candidates": n, "solved": 0, "place_first": 0, "ik": 0, "rrt": 0}
    if n == 0:
        return None, counts
    B = p.ik_batch
    T_init = gr.pose_matrix(scene.init_pose)
    T_R = gr.pose_matrix(poses)
    T_g = gr.tip_poses(points, normals)
    # grasp first: the cup yaw that the free-axis grasp IK picks, then the place with that yaw
    q_g, ok = scene.ik(T_g, rb.Q_HOME, True, B)
    c = _reorient_configs(scene, q_g, T_init, T_R, q_g, p)
    ok = ok & c.pop("ok")
    bad = np.flatnonzero(~(ok & c.pop("exact")))  # a place within the tolerance only: place first may do better
    if len(bad):  # place first: the yaw that the free-axis place IK picks, then the grasp with that yaw
        T_pl0 = T_R[bad] @ np.linalg.inv(T_init)[None] @ T_g[bad]
        q_pl0, ok_pl0 = scene.ik(T_pl0, rb.Q_HOME, True, B)
        T_g2 = T_init[None] @ np.linalg.inv(T_R[bad]) @ scene.tip_of(q_pl0)
        q_g2, ok_g2 = scene.ik(T_g2, rb.Q_HOME, False, B)
        c2 = _reorient_configs(scene, q_g2, T_init, T_R[bad], q_pl0, p)
        ok2 = ok_pl0 & ok_g2 & c2.pop("ok")
        ok2 &= c2.pop("exact") | ~ok[bad]  # a place within the tolerance only is replaced by one within 1 mm
        take = bad[ok2]
        q_g[take] = q_g2[ok2]
        for k in c:
            c[k][take] = c2[k][ok2]
        ok[take] = True
        counts["place_first"] = int(ok2.sum())
    counts["solved"] = int(ok.sum())
    q_press, q_pre, q_pl, q_post, q_pp, T_obj_tip = (c[k] for k in ("press", "pre", "place", "post", "preplace", "T_obj_tip"))
    ck = scene.checker()
    contact = [(scene.robot.cup_body, scene.target_body)]
    table = [(scene.target_body, 0)]
    for s in np.flatnonzero(ok):
        att = pl.Attachment(scene.target_body, np.linalg.inv(T_obj_tip[s]))
        with scene.timed("collision"):
            valid = (ck.is_valid(q_g[s], None, contact) and ck.is_valid(q_pre[s]) and ck.is_valid(q_pl[s], att, table)
                     and rik.table_penetration(ck, q_pl[s], att) <= p.max_penetration
                     and ck.is_valid(q_post[s], att) and ck.is_valid(q_pp[s], att))
        if not valid:
            continue
        counts["ik"] += 1
        counts["rrt"] += 1
        with scene.timed("ompl"):
            r1 = pl.plan(ck, rb.Q_HOME, q_pre[s], timeout=p.rrt_timeout, simplify_time=p.simplify_time)
        if not r1.success:
            continue
        counts["rrt"] += 1
        with scene.timed("ompl"):
            r2 = pl.plan(ck, q_post[s], q_pp[s], att, timeout=p.rrt_timeout, simplify_time=p.simplify_time)
        if not r2.success:
            continue
        transport = np.concatenate([r2.path, q_pl[s][None]])
        length = float(np.sum(np.linalg.norm(np.diff(transport, axis=0), axis=1)))
        if scene.task.thesis_id == 11 and length > p.max_length:
            continue
        return {"index": int(s), "q_pregrasp": q_pre[s], "q_grasp": q_g[s], "q_press": q_press[s], "q_post": q_post[s],
                "q_preplace": q_pp[s], "q_place": q_pl[s], "free_path": r1.path, "transport": transport,
                "length": length, "reorient_pose": poses[s]}, counts
    return None, counts


START_TOL = 0.1  # rad, largest joint deviation from a planned motion's start at which it is still executed


class Blocked(RuntimeError):
    """The arm is not at the start of its next planned motion (contact held it back on the previous one, e.g. the
    held object dragging on the table): the task fails there, recorded with this message."""


LIMIT_SLACK = 0.02  # rad: the physics' soft joint limits let the arm overshoot a limit slightly; such waypoints are clipped


def _run(scene: ReorientScene, path, speed, stop=None) -> pl.ExecResult:
    path = np.asarray(path, np.float64)
    over = float(np.max(np.maximum(rb.JOINT_LOWER - path, path - rb.JOINT_UPPER)))
    if 0 < over <= LIMIT_SLACK:  # e.g. a motion from the current joints, pressed a few mrad past a limit
        path = np.clip(path, rb.JOINT_LOWER, rb.JOINT_UPPER)
    dev = float(np.max(np.abs(scene.exec.q() - path[0])))
    if dev > START_TOL:
        raise Blocked(f"arm blocked: {dev:.3f} rad from the start of the next motion (tolerance {START_TOL} rad)")
    return pl.execute(scene.model, scene.data, pl.time_parameterize(path, speed),
                      callbacks=scene.exec.callbacks, stop=stop, start_tol=START_TOL)


def _line(scene, q, speed, stop=None):
    return _run(scene, np.stack([scene.exec.q(), q]), speed, stop)


def _grasp(scene: ReorientScene, q_grasp, q_press, p: PlannerParams) -> bool:
    """Suction armed, straight approach to contact then the press, stopped when suction engages."""
    scene.suction.arm()
    held = lambda: scene.suction.attached >= 0  # noqa: E731
    _line(scene, q_grasp, p.approach_speed, stop=held)
    if not held():
        _line(scene, q_press, p.approach_speed, stop=held)
    if scene.suction.attached != scene.target_body:
        scene.suction.release(scene.data)
        return False
    return True


def execute_reorient(scene: ReorientScene, plan: dict, p: PlannerParams) -> dict:
    """Execute ``plan`` in the physics (module doc). Returns {"held", "execution_time" (s, transport only),
    "settled_pose" (7,)}."""
    _run(scene, plan["free_path"], p.free_speed)
    if not _grasp(scene, plan["q_grasp"], plan["q_press"], p):
        return {"held": False, "execution_time": 0.0, "settled_pose": scene.target_pose().tolist()}
    _line(scene, plan["q_post"], p.approach_speed)
    ex = _run(scene, plan["transport"], p.transport_speed)
    held = scene.suction.attached == scene.target_body
    scene.suction.release(scene.data)
    scene.exec.step(0.2)
    _line(scene, plan["q_preplace"], p.approach_speed)
    scene.exec.step(p.settle)
    return {"held": bool(held), "execution_time": float(ex.duration), "settled_pose": scene.target_pose().tolist()}


def _insertion_paths(scene: ReorientScene, T_goal_tip, q_goal, out, p: PlannerParams) -> tuple[np.ndarray, np.ndarray]:
    """Straight-line insertions (design: 5 interpolated poses): for tip poses ``T_goal_tip`` (n, 4, 4) at the goal
    with configurations ``q_goal`` (n, 7), the tip moved back by ``out`` (3,) m (goal -> pre-place) in
    ``insertion_steps`` equal steps, each IK'd (fixed orientation) from the previous step's configuration. Returns
    (paths (n, steps + 1, 7) from pre-place to goal, ok (n,): every IK succeeded and no step moved a joint by more
    than ``max_insertion_step`` rad, so the joint-space segments stay close to the Cartesian line)."""
    n, k = len(T_goal_tip), p.insertion_steps
    qs, ok = [np.asarray(q_goal, np.float64)], np.ones(n, bool)
    for i in range(1, k + 1):
        T = np.array(T_goal_tip, np.float64)
        T[:, :3, 3] += (i / k) * np.asarray(out, np.float64)
        q, o = scene.ik(T, qs[-1], False, p.ik_batch)
        ok &= o & (np.abs(q - qs[-1]).max(-1) <= p.max_insertion_step)
        qs.append(q)
    return np.stack(qs[::-1], 1), ok


def plan_place(scene: ReorientScene, p: PlannerParams, rng: np.random.Generator, q0=None,
               counts: dict | None = None) -> dict | None:
    """The design's ``plan_place`` for the target where it is now (module doc): the first goal grasp with grasp,
    press, pre-grasp, lift, pre-place and goal IKs, collision-free, a densely checked straight insertion and both
    RRT-Connect paths (from ``q0``, default the current joints). None when no goal grasp gives a plan. ``counts``
    (optional dict) receives how many goal grasps passed each stage: "grasps", "grasp_ik", "ik" (all IKs and the
    insertion line), "valid" (collision-free configurations), "insertion" (densely checked), "rrt" (both paths)."""
    counts = {} if counts is None else counts
    counts.update(grasps=0, grasp_ik=0, ik=0, valid=0, insertion=0, rrt=0)
    task = scene.task
    q0 = scene.exec.q() if q0 is None else np.asarray(q0, np.float64)
    gg = gr.goal_grasps(scene.obj, task.goal_pose, task.preplace_pose, rng,
                        dataclasses.replace(gr.GOAL_PARAMS, n_max=p.place_grasps))
    counts["grasps"] = len(gg)
    if len(gg) == 0:
        return None
    T_wo = gr.pose_matrix(scene.target_pose())
    Y = p.place_yaws  # the design's 6 cup yaws per goal grasp (grasp-major order): the free-axis IK's one yaw
    pw = np.repeat(gg.points @ T_wo[:3, :3].T + T_wo[:3, 3], Y, 0)  # often puts the wrist into the table
    nw = np.repeat(gg.normals @ T_wo[:3, :3].T, Y, 0)
    B = p.ik_batch
    yaw = np.tile(2 * np.pi * np.arange(Y) / Y, len(gg))
    q_g, ok = scene.ik(gr.tip_poses(pw, nw, yaw), q0, False, B)
    T_tip, q_press, q_pre, q_post, _, _, ok1 = _grasp_approach(scene, q_g, p)
    T_obj_tip = np.linalg.inv(T_wo)[None] @ T_tip
    q_goal, ok4 = scene.ik(gr.pose_matrix(task.goal_pose) @ T_obj_tip, q_g, False, B)
    insertion, ok5 = _insertion_paths(scene, gr.pose_matrix(task.goal_pose) @ T_obj_tip, q_goal,
                                      task.preplace_pose[:3] - task.goal_pose[:3], p)
    q_ins = insertion[:, 0]
    counts["grasp_ik"] = int(ok.sum())
    ok = ok & ok1 & ok4 & ok5
    counts["ik"] = int(ok.sum())
    ck = scene.checker()
    contact = [(scene.robot.cup_body, scene.target_body)]
    for s in np.flatnonzero(ok):
        att = pl.Attachment(scene.target_body, np.linalg.inv(T_obj_tip[s]))
        if not (ck.is_valid(q_g[s], None, contact) and ck.is_valid(q_pre[s]) and ck.is_valid(q_post[s], att)
                and ck.is_valid(q_ins[s], att)):
            continue
        counts["valid"] += 1
        if not ck.motion_valid(insertion[s], att, (), resolution=0.01)[0]:
            continue
        counts["insertion"] += 1
        r1 = pl.plan(ck, q0, q_pre[s], timeout=p.rrt_timeout, simplify_time=p.simplify_time)
        if not r1.success:
            continue
        r2 = pl.plan(ck, q_post[s], q_ins[s], att, timeout=p.rrt_timeout, simplify_time=p.simplify_time)
        if r2.success:
            counts["rrt"] += 1
            return {"free_path": r1.path, "q_grasp": q_g[s], "q_press": q_press[s], "q_post": q_post[s],
                    "transport": r2.path, "q_goal": q_goal[s], "q_preplace": q_ins[s], "insertion": insertion[s]}
    return None


def pick_and_place(scene: ReorientScene, p: PlannerParams, rng: np.random.Generator) -> dict:
    """Back home, then :func:`plan_place` and its execution (module doc). Returns {"planned", "held",
    "place_planning_time"}."""
    free = pl.plan(scene.checker(), scene.exec.q(), rb.Q_HOME, timeout=p.rrt_timeout)
    if free.success:
        _run(scene, free.path, p.free_speed)
    t0 = time.perf_counter()
    counts = {}
    plan = plan_place(scene, p, rng, counts=counts)
    out = {"planned": plan is not None, "held": False, "place_planning_time": time.perf_counter() - t0,
           "counts": counts}
    if plan is None:
        return out
    _run(scene, plan["free_path"], p.free_speed)
    if not _grasp(scene, plan["q_grasp"], plan["q_press"], p):
        return out
    _line(scene, plan["q_post"], p.approach_speed)
    _run(scene, plan["transport"], p.transport_speed)
    _run(scene, plan["insertion"], p.transport_speed)
    out["held"] = scene.suction.attached == scene.target_body
    scene.exec.step(1.0)
    scene.suction.release(scene.data)
    scene.exec.step(0.3)
    _run(scene, plan["insertion"][::-1], p.approach_speed)
    scene.exec.step(0.5)
    return out


# ---------------------------------------------------------------------------------------------------------- task


def plan_task(task: tk.Task, oset, tparams: tk.TaskParams, method: str, p: PlannerParams = PlannerParams(),
              pose_params=None, waypoint_params=None, seed: int = 0):
    """The planning half of :func:`run_task`: scene, candidates of ``method`` and :func:`plan_reorient`. Returns
    (scene, plan or None, record, rng); the record holds planning_time (s, reset until the reorientation plan),
    timing (s per stage of ``STAGES`` + "other": the rest of planning_time) and counts."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    if method == "learned" and (pose_params is None or waypoint_params is None):
        raise ValueError("the learned planner needs the pose and waypoint scorers' parameters")
    rng = np.random.default_rng([task.seed, seed])
    t0 = time.perf_counter()
    scene = ReorientScene(task, oset, tparams, seed=int(task.seed))
    scene.timing["scene"] = time.perf_counter() - t0
    if method == "learned":
        from skills.reorientbot import train as T

        with scene.timed("heightmap"):
            hm = T.scene_heightmaps(task.pile_class_ids[None], task.pile_poses[None], oset, table_z=tparams.table_z,
                                    chunk=1)[0]
        P, N, R, info = cand.learned_candidates(scene, pose_params, waypoint_params, hm, p, rng)
    else:
        P, N, R, info = cand.heuristic_candidates(scene, p, rng)
    plan, counts = plan_reorient(scene, P, N, R, p)
    planning_time = time.perf_counter() - t0
    timing = {**scene.timing, "other": planning_time - sum(scene.timing.values())}
    rec = {"seed": int(task.seed), "method": method, "tool": tparams.tool, "class_id": int(task.class_id),
           "thesis_id": int(task.thesis_id), "face": task.face_name, "planning_time": planning_time,
           "timing": timing, "counts": {**info, **counts}, "success_reorient": False, "success_place": False, "success": False,
           "execution_time": None, "trajectory_length": None, "auc": None}
    return scene, plan, rec, rng


def run_task(task: tk.Task, oset, tparams: tk.TaskParams, method: str, p: PlannerParams = PlannerParams(),
             pose_params=None, waypoint_params=None, seed: int = 0, recorder=None) -> dict:
    """Plan (:func:`plan_task`) and execute one task with ``method`` ("learned" needs both scorers' parameters).
    Returns the per-task record: success_reorient, success_place (given reorientation), success, auc, planning_time
    (s, reset until the reorientation plan), timing (s per planning stage), execution_time (s simulated,
    transport), trajectory_length (rad, transport), counts. ``recorder`` (e.g. ``sim.video.FrameRecorder``): a
    physics callback ``f(model, data)`` called once at the planned-from state and then at every physics step of
    the execution."""
    scene, plan, rec, rng = plan_task(task, oset, tparams, method, p, pose_params, waypoint_params, seed)
    if recorder is not None:
        recorder(scene.model, scene.data)
        scene.exec.callbacks.append(recorder)
    if plan is None:
        rec["message"] = "no reorientation plan"
        return rec
    try:
        ex = execute_reorient(scene, plan, p)
    except Blocked as e:
        rec.update(trajectory_length=plan["length"], reorient_pose=np.asarray(plan["reorient_pose"]).tolist(),
                   message=f"reorientation: {e}")
        return rec
    rec.update(success_reorient=bool(ex["held"]), execution_time=ex["execution_time"], trajectory_length=plan["length"],
               reorient_pose=np.asarray(plan["reorient_pose"]).tolist(), settled_pose=ex["settled_pose"])
    if not ex["held"]:
        rec["message"] = "reorientation grasp or transport failed"
        return rec
    try:
        pp = pick_and_place(scene, p, rng)
    except Blocked as e:  # the object is judged where it ended
        pp = {"planned": True, "held": False, "message": f"placement: {e}"}
    auc = adds_auc(np.asarray(scene.obj.surface_points, np.float64), task.goal_pose, scene.target_pose())
    rec.update(place=pp, auc=auc, final_pose=scene.target_pose().tolist(), success_place=bool(auc > p.auc_threshold))
    rec["success"] = rec["success_reorient"] and rec["success_place"]
    return rec
