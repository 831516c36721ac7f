"""ReorientBot tasks for label generation: a pile, a target in it, a shelf goal face, and the MuJoCo scene around them.

A *seed* defines one task (authors' design, section 1): ``RandomState(seed)`` draws the pile among the available
pile ids, the target among its objects of a ReorientBot target class (thesis ids 2, 3, 5, 11, 12, 15, through the
SafePicking class map of ``skills.safepicking.piles``: the same pile set as SafePicking) with top-down visibility
> ``visibility_min`` (0.95), and the goal face among ``faces``. The pile (pile frame, settled on z = 0) is moved to
``pile_offset`` (0.5, 0, 0.025): on the table, in front of the robot. The goal and pre-place poses come from
``skills.reorientbot.shelf.shelf_layout`` (the goal slot drawn from ``PRNGKey(seed)``).

:class:`TaskScene` compiles the MuJoCo scene of a task: the floor, a static table box whose top is ``table_z``
(0.025 m, group 2 so it is ray-cast but not drawn with the robot), the pile objects (``sim.scene`` slots, the target
is slot ``task.target``) and the Panda with the task's suction tool at ``Q_HOME``; it owns a
``skills.planning.CollisionChecker`` and ray-casts the wrist depth image (camera at ``camera_eye`` looking down,
fovy 54 deg, 320 x 240, as the design's wrist camera; the arm itself is left out of the image).

Where this differs from the design: a seed whose pile has no eligible target gives an empty task (status
``no_target``, counted) instead of drawing another pile, and the wrist camera is placed directly (the design IKs
the arm to put it there; the image is the same without the arm).
"""

from __future__ import annotations

import dataclasses

import jax
import mujoco
import numpy as np

from sim import cameras
from sim import robot as rb
from sim import scene as sim_scene
from skills import planning as pl
from skills.reorientbot import grasps as gr
from skills.reorientbot import shelf
from skills.safepicking import piles as sp

TARGET_THESIS_IDS = (2, 3, 5, 11, 12, 15)  # ReorientBot targets (YCB-Video ids); 16 (wood block) is a distractor
STATUS = ("ok", "no_target", "no_goal_grasp", "no_pile_grasp", "no_reorient_pose")  # task status codes (index)


@dataclasses.dataclass(frozen=True)
class TaskParams:
    """Task and scene settings (m, rad)."""

    tool: str = "i"
    faces: tuple[str, ...] = ("front", "right", "left")
    objects: str = "primitives"  # object set name (selects the SafePicking class map)
    visibility_min: float = 0.95
    table_z: float = 0.025
    pile_offset: tuple[float, float, float] = (0.5, 0.0, 0.025)
    camera_eye: tuple[float, float, float] = (0.5, 0.0, 0.7)
    camera_fovy: float = 54.0
    camera_size: tuple[int, int] = (320, 240)  # width, height

    def __post_init__(self):
        rb.get_tool(self.tool)  # ValueError naming the valid tools
        if not self.faces:
            raise ValueError("faces must name at least one shelf goal face; valid faces: " + ", ".join(shelf.FACES))
        for f in self.faces:
            if f not in shelf.FACES:
                raise ValueError(f"unknown shelf goal face {f!r}; valid faces: {', '.join(shelf.FACES)}")
        if self.objects not in sp.CLASS_MAP:
            raise ValueError(f"objects={self.objects!r}: ReorientBot piles use the SafePicking sets {sorted(sp.CLASS_MAP)}")


@dataclasses.dataclass(frozen=True)
class Task:
    """One labelling task (numpy float64, world frame). status: index into ``STATUS``; the other fields are filled
    when status is 0 (else pile fields may be set and the rest zero). pile_class_ids (N,) object-class ids;
    pile_poses (N, 7); target: index in the pile; class_id: the target's object class; thesis_id: its ReorientBot
    class (YCB-Video id, for the scorers' one-hot); face: index into ``shelf.FACES`` order; init_pose, goal_pose,
    preplace_pose (7,)."""

    seed: int
    status: int
    pile_id: int = -1
    pile_class_ids: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int32))
    pile_poses: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 7)))
    target: int = -1
    class_id: int = 0
    thesis_id: int = 0
    face: int = -1
    goal_pose: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(7))
    preplace_pose: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(7))

    @property
    def init_pose(self) -> np.ndarray:
        return self.pile_poses[self.target] if self.target >= 0 else np.zeros(7)

    @property
    def face_name(self) -> str:
        return list(shelf.FACES)[self.face] if self.face >= 0 else ""


def make_task(seed: int, piles: dict, oset, params: TaskParams) -> Task:
    """The task of ``seed`` (module doc) from ``piles`` ({pile id: ``skills.safepicking.piles.Pile``}) of object
    set ``oset``. Never raises for a pile without an eligible target: the task's status says so."""
    if not piles:
        raise ValueError("no piles to draw tasks from: generate a pile set first (experiments.gen_safepicking_piles)")
    rng = np.random.RandomState(int(seed))
    ids = sorted(piles)
    pid = int(ids[rng.choice(len(ids))])
    pile = piles[pid]
    cls = np.asarray(pile.class_ids, np.int32)
    thesis = sp.thesis_ids(cls, params.objects)
    poses = np.concatenate([np.asarray(pile.pos, np.float64) + np.asarray(params.pile_offset),
                            np.asarray(pile.quat, np.float64)], 1)
    cand = np.flatnonzero(np.isin(thesis, TARGET_THESIS_IDS) & (np.asarray(pile.visibility) > params.visibility_min))
    base = dict(seed=int(seed), pile_id=pid, pile_class_ids=cls, pile_poses=poses)
    if len(cand) == 0:
        return Task(status=STATUS.index("no_target"), **base)
    t = int(cand[rng.choice(len(cand))])
    face_name = params.faces[rng.choice(len(params.faces))]
    obj = oset.by_id(int(cls[t]))
    lay = shelf.shelf_layout(obj, face_name, key=jax.random.PRNGKey(int(seed)))
    return Task(status=0, target=t, class_id=int(cls[t]), thesis_id=int(thesis[t]), face=list(shelf.FACES).index(face_name),
                goal_pose=lay.goal_pose, preplace_pose=lay.preplace_pose, **base)


def add_table(spec: mujoco.MjSpec, table_z: float) -> None:
    """Adds the static table box (world body, group 2: ray-cast, not drawn with the robot) whose top is ``table_z``
    (m), 0.9 x 1.6 m centred at (0.6, -0.1): under the pile and the reorientation region, clear of the robot base."""
    g = spec.worldbody.add_geom()
    g.name, g.type = "table", mujoco.mjtGeom.mjGEOM_BOX
    g.size = [0.45, 0.8, table_z / 2]
    g.pos = [0.6, -0.1, table_z / 2]
    g.rgba, g.group = [0.7, 0.6, 0.5, 1.0], 2


def task_spec(task: Task, oset, params: TaskParams, what: str):
    """(spec, slots) of the task's pile (visual meshes) on the table; ``what`` names the caller in the error for a
    task with nothing to build (status != ok)."""
    if task.status != 0:
        raise ValueError(f"task of seed {task.seed} has status {STATUS[task.status]!r}: {what}")
    spec, slots = sim_scene.scene_spec([oset.by_id(int(c)) for c in task.pile_class_ids], visual=True)
    add_table(spec, params.table_z)
    return spec, slots


def load_task(spec, slots, task: Task):
    """Compile ``spec`` and put the pile at the task's poses and the arm at Q_HOME: (model, data, info)."""
    model, info = sim_scene.compile_scene(spec, slots)
    data = mujoco.MjData(model)
    P = task.pile_poses
    sim_scene.set_object_poses(model, data, info, P[:, 3:], P[:, :3])
    rb.set_initial_arm_qpos(model, data, rb.Q_HOME)
    return model, data, info


def wrist_depth(model, data, info, task: Task, params: TaskParams):
    """(depth (H, W) m, target mask (H, W) bool, K, T_world_cam): the scene seen by the wrist camera (ray-cast
    against the objects' visual meshes and the table, the arm left out)."""
    K, T = wrist_camera(params)
    W, H = params.camera_size
    depth, gid = gr.raycast_depth(model, data, K, T, W, H, groups=(1, 2))
    mask = (gid >= 0) & (info.geom_slot[np.maximum(gid, 0)] == task.target)
    return depth, mask, K, T


def wrist_camera(params: TaskParams) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), T_world_cam (4, 4)) of the wrist camera looking straight down from ``camera_eye``."""
    W, H = params.camera_size
    eye = np.asarray(params.camera_eye, np.float64)
    K = cameras.intrinsics_from_fovy(params.camera_fovy, W, H)
    return K, cameras.look_at(eye, eye - [0.0, 0.0, 1.0], up=(1.0, 0.0, 0.0))


class TaskScene:
    """The compiled scene of a task (module doc): ``model``, ``data`` (arm at Q_HOME), ``info`` (object slots),
    ``robot`` (RobotIndex), ``checker`` (CollisionChecker on a copy), ``target_body``."""

    def __init__(self, task: Task, oset, params: TaskParams):
        spec, slots = task_spec(task, oset, params, "nothing to build")
        rb.add_robot(spec, tool=params.tool)
        self.model, self.data, self.info = load_task(spec, slots, task)
        self.robot = rb.RobotIndex.from_model(self.model)
        self.target_body = int(self.info.body_ids[task.target])
        self.target_adr = int(self.info.qpos_adr[task.target])
        self.checker = pl.CollisionChecker(self.model, self.data)
        self.task, self.params = task, params

    def set_target_pose(self, pose7) -> None:
        """Move the target (in the checker's copy) to ``pose7`` (7,), e.g. its settled reorientation pose."""
        d = self.checker.data
        d.qpos[self.target_adr : self.target_adr + 7] = np.asarray(pose7, np.float64)
        mujoco.mj_kinematics(self.checker.model, d)

    def wrist_depth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:func:`wrist_depth` of this scene (the pile seen by the wrist camera)."""
        return wrist_depth(self.model, self.data, self.info, self.task, self.params)

    def collision_free(self, q, attached: pl.Attachment | None = None, allowed=()) -> bool:
        return self.checker.is_valid(np.asarray(q, np.float64), attached, allowed)
