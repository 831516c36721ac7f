"""Suction pick-and-place in a MuJoCo workcell: suction switch, grasp candidates, pick / place skills,
blocker detection, containers.

* ``Suction``: per-step callback. While armed, the first contact of the cup geom with a graspable body whose
  normal is within ``max_angle`` (20 deg) of the cup axis turns that body's weld equality on, at the current
  relative pose (so nothing jumps); ``release`` turns it off.
* ``Workcell``: one native-MuJoCo scene (objects from ``sim.scene`` + robot from ``sim.robot`` + open box
  containers), with the planner's ``CollisionChecker`` and batched JAX IK (``skills.kinematics``). Its
  ``pick`` / ``place_in`` / ``go_home`` plan collision-free motions with OMPL (``skills.planning``) and execute
  them on the position servos; every step is logged.
* ``blocking_objects``: objects resting on the target (contacts, higher centre) or above it in top view.

The object poses used for grasp selection come from the simulator state (ground truth, standing in for
the map's object poses). Units: m, rad, s; poses 4x4 ``T_world_x``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import trimesh

from sim import robot as rb
from sim import scene as scn
from skills import kinematics as kin
from skills import planning as pl

# --- suction ------------------------------------------------------------------------------------------------


def _body_pose(data: mujoco.MjData, b: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.xmat[b].reshape(3, 3)
    T[:3, 3] = data.xpos[b]
    return T


class Suction:
    """Suction cup switch for one robot in one model (see module doc). Call it after every physics step."""

    def __init__(self, model: mujoco.MjModel, robot: rb.RobotIndex, max_angle: float = rb.SUCTION_MAX_ANGLE):
        if not robot.welds:
            raise ValueError("model has no suction welds; add them with sim.robot.add_suction_welds")
        self.model = model
        self.robot = robot
        self.max_angle = float(max_angle)
        self.armed = False
        self.attached = -1  # body id, -1 = none
        self._geom_body = model.geom_bodyid.copy()

    def arm(self) -> None:
        self.armed = True

    def release(self, data: mujoco.MjData) -> None:
        """Switch suction off (weld inactive) and disarm."""
        if self.attached >= 0:
            data.eq_active[self.robot.welds[self.attached]] = 0
        self.attached = -1
        self.armed = False

    def contact_angle(self, data: mujoco.MjData) -> dict[int, float]:
        """{graspable body id: smallest angle (rad) between a cup contact normal and the cup axis}."""
        z = data.site_xmat[self.robot.tip_site].reshape(3, 3)[:, 2]
        out: dict[int, float] = {}
        cup = self.robot.cup_geom
        for i in range(data.ncon):
            c = data.contact[i]
            if c.geom1 == cup:
                other, n = c.geom2, np.asarray(c.frame[:3])  # normal points from geom1 (cup) into the object
            elif c.geom2 == cup:
                other, n = c.geom1, -np.asarray(c.frame[:3])
            else:
                continue
            b = int(self._geom_body[other])
            if b not in self.robot.welds or c.dist > 1e-3:
                continue
            ang = float(np.arccos(np.clip(np.dot(n, z), -1.0, 1.0)))
            out[b] = min(out.get(b, np.pi), ang)
        return out

    def attach(self, data: mujoco.MjData, body: int) -> None:
        """Turn the weld to ``body`` on at the current cup-object relative pose."""
        e = self.robot.welds[body]
        T_w_cup = _body_pose(data, self.robot.cup_body)
        T_w_obj = _body_pose(data, body)
        T_cup_obj = np.linalg.inv(T_w_cup) @ T_w_obj
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, T_cup_obj[:3, :3].reshape(-1))
        # weld eq_data: anchor (3, body2 frame), relpose pos (3), relpose quat (4), torquescale
        self.model.eq_data[e, 0:3] = 0.0
        self.model.eq_data[e, 3:6] = T_cup_obj[:3, 3]
        self.model.eq_data[e, 6:10] = q
        self.model.eq_data[e, 10] = 1.0
        data.eq_active[e] = 1
        self.attached = body

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        if not self.armed or self.attached >= 0:
            return
        angles = self.contact_angle(data)
        ok = {b: a for b, a in angles.items() if a <= self.max_angle}
        if ok:
            self.attach(data, min(ok, key=ok.get))

    def attachment(self, data: mujoco.MjData) -> pl.Attachment | None:
        """The held object as a planning Attachment (pose in the cup frame), or None."""
        if self.attached < 0:
            return None
        T = np.linalg.inv(_body_pose(data, self.robot.cup_body)) @ _body_pose(data, self.attached)
        return pl.Attachment(self.attached, T)


# --- containers -------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Container:
    """Open box on the floor: inner half extents (hx, hy) m, wall height m, centre (x, y) m (world)."""

    name: str
    center: tuple[float, float]
    half_size: tuple[float, float] = (0.12, 0.12)
    height: float = 0.08
    thickness: float = 0.01
    rgba: tuple[float, float, float, float] = (0.35, 0.5, 0.7, 1.0)

    def contains(self, p) -> bool:
        """Whether world point p (3,) lies inside the box (inner footprint, below the wall top)."""
        p = np.asarray(p)
        d = np.abs(p[:2] - np.asarray(self.center))
        return bool(np.all(d <= np.asarray(self.half_size)) and -0.01 <= p[2] <= self.height + 0.05)


def add_container(spec: mujoco.MjSpec, c: Container) -> None:
    """Add an open box (floor plate + 4 walls, static) to the spec's world body."""
    b = spec.worldbody.add_body(name=c.name, pos=[c.center[0], c.center[1], 0.0])
    hx, hy, t, h = c.half_size[0], c.half_size[1], c.thickness, c.height
    parts = {
        "floor": ([0, 0, t / 2], [hx + t, hy + t, t / 2]),
        "xp": ([hx + t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
        "xn": ([-hx - t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
        "yp": ([0, hy + t / 2, h / 2], [hx, t / 2, h / 2]),
        "yn": ([0, -hy - t / 2, h / 2], [hx, t / 2, h / 2]),
    }
    for k, (pos, size) in parts.items():
        b.add_geom(name=f"{c.name}_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, rgba=list(c.rgba))


# --- blockers ---------------------------------------------------------------------------------------------------


def blocking_objects(model, data, info: scn.SceneInfo, object_set, target: int, active: Sequence[int],
                     xy_radius: float = 0.015) -> list[int]:
    """Slots (highest first) resting on slot ``target`` (a contact with it and a higher centre) or above it in
    top view (of the surface-point pairs within ``xy_radius`` m in xy, more have the other object above the
    target than below it)."""
    mujoco.mj_forward(model, data)
    tb = int(info.body_ids[target])
    gb = model.geom_bodyid
    body_slot = {int(b): s for s, b in enumerate(info.body_ids)}
    cen = {s: data.xipos[info.body_ids[s]].copy() for s in active}
    out = set()
    for i in range(data.ncon):
        c = data.contact[i]
        b1, b2 = int(gb[c.geom1]), int(gb[c.geom2])
        if tb in (b1, b2):
            o = b2 if b1 == tb else b1
            s = body_slot.get(o)
            if s is not None and s in active and s != target and cen[s][2] > cen[target][2]:
                out.add(s)

    def pts(s, n_max: int = 256):
        cls = object_set.by_id(int(info.slot_class_ids[s]))
        T = _body_pose(data, int(info.body_ids[s]))
        sp = cls.surface_points[:: max(1, len(cls.surface_points) // n_max)]
        return sp @ T[:3, :3].T + T[:3, 3]

    pt = pts(target)
    for s in active:
        if s == target or s in out:
            continue
        ps = pts(s)
        d = np.linalg.norm(ps[:, None, :2] - pt[None, :, :2], axis=-1)
        close = d < xy_radius
        above = np.sum(close & (ps[:, None, 2] > pt[None, :, 2] + 0.005))
        below = np.sum(close & (ps[:, None, 2] < pt[None, :, 2] - 0.005))
        if above > below:  # mostly over the target (an object the target rests on is not a blocker)
            out.add(s)
    return sorted(out, key=lambda s: -cen[s][2])


# --- workcell ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SkillConfig:
    """Settings of the pick/place skills (SI units)."""

    n_candidates: int = 32  # grasp candidates evaluated per pick (IK batch size)
    pregrasp_dist: float = 0.08  # m along the surface normal
    press_depth: float = 0.01  # m the approach target goes past the surface
    lift_height: float = 0.15  # m straight up after grasping
    min_normal_z: float = 0.5  # cos of the max tilt of grasp normals from vertical
    clearance: float = 0.005  # m, planning clearance
    plan_timeout: float = 5.0  # s per RRT-Connect query
    speed: float = 1.2  # rad/s
    approach_speed: float = 0.3  # rad/s for approach / lift / retreat
    place_drop: float = 0.03  # m between the held object's bottom and the container floor at release


class Workcell:
    """Robot + objects + containers in one native MuJoCo model (see module doc).

    classes: ObjectClass per object slot; poses: (quat (S, 4) wxyz, pos (S, 3) m) world poses;
    containers: Containers to add. ``callbacks`` are called after every physics step (video, ...).
    """

    def __init__(self, classes, quat, pos, containers: Sequence[Container], object_set, tool: str = "i",
                 cfg: SkillConfig = SkillConfig(), seed: int = 0, options: scn.SceneOptions | None = None):
        self.cfg = cfg
        self.object_set = object_set
        self.containers = {c.name: c for c in containers}
        options = options or scn.SceneOptions(timestep=0.002, offscreen=(640, 480))
        spec, slot_ids = scn.scene_spec(classes, options=options)
        rb.add_robot(spec, tool=tool)
        for c in containers:
            add_container(spec, c)
        rb.add_suction_welds(spec, [f"obj_{s}" for s in range(len(classes))])
        self.model, self.info = scn.compile_scene(spec, slot_ids)
        self.data = mujoco.MjData(self.model)
        scn.set_object_poses(self.model, self.data, self.info, quat, pos)
        rb.set_initial_arm_qpos(self.model, self.data, rb.Q_HOME)
        self.robot = rb.RobotIndex.from_model(self.model)
        self.suction = Suction(self.model, self.robot)
        self.checker = pl.CollisionChecker(self.model, self.data, clearance=cfg.clearance)
        # short straight moves near objects (approach, lift, lower) are checked for penetration only
        self.checker_tight = pl.CollisionChecker(self.model, self.data, clearance=0.0)
        self.kin = kin.make_params(tool, range_fraction=0.955)
        self.key = jax.random.PRNGKey(seed)
        self.rng = np.random.default_rng(seed)
        self.callbacks: list[Callable] = [self.suction]
        self.log: list[dict] = []
        self.place_count = {c.name: 0 for c in containers}

    # -- helpers
    def _next_key(self):
        self.key, k = jax.random.split(self.key)
        return k

    def q(self) -> np.ndarray:
        return self.robot.arm_q(self.data)

    def step(self, seconds: float) -> None:
        """Hold the current servo targets for ``seconds`` of physics."""
        for _ in range(int(np.ceil(seconds / self.model.opt.timestep))):
            mujoco.mj_step(self.model, self.data)
            for cb in self.callbacks:
                cb(self.model, self.data)

    def ik_batch(self, T: np.ndarray, q_seed: np.ndarray, free_axis: bool) -> kin.IKResult:
        """IK for T (n, 4, 4) padded to the fixed batch size (one compile), seeds q_seed (7,) or (n, 7)."""
        n = len(T)
        B = self.cfg.n_candidates
        q_seed = np.broadcast_to(q_seed, (n, 7))
        if n > B:  # chunks of the fixed batch size (same compiled program)
            parts = [self.ik_batch(T[i : i + B], q_seed[i : i + B], free_axis) for i in range(0, n, B)]
            return jax.tree_util.tree_map(lambda *x: np.concatenate(x, 0), *parts)
        Tp = np.concatenate([T, np.repeat(T[-1:], B - n, 0)], 0).astype(np.float32)
        qs = np.broadcast_to(q_seed, (n, 7))
        qs = np.concatenate([qs, np.repeat(qs[-1:], B - n, 0)], 0).astype(np.float32)
        r = kin.ik(self.kin, jnp.asarray(Tp), self._next_key(), q_init=jnp.asarray(qs), free_axis=free_axis)
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], r)

    def _record(self, kind: str, **kw) -> dict:
        e = {"step": len(self.log), "kind": kind, "t_sim": float(self.data.time), **kw}
        self.log.append(e)
        return e

    def move(self, q_goal: np.ndarray, attached: pl.Attachment | None = None, label: str = "move") -> bool:
        """Plan (RRT-Connect) from the current joints to q_goal and execute; logged. Returns success.
        ``attached`` defaults to the object currently held by suction."""
        if attached is None:
            attached = self.suction.attachment(self.data)
        self.checker.sync(self.data)
        # pairs within the clearance but not penetrating (> -2 mm) at the start (e.g. the held object right after
        # the lift) are allowed for this query, so the planner can leave; real penetrations still fail
        allowed = []
        start_cols = self.checker.collisions(self.q(), attached)
        if start_cols and all(c.dist > -0.002 for c in start_cols):
            allowed = sorted({(c.body1, c.body2) for c in start_cols})
        res = pl.plan(self.checker, self.q(), q_goal, attached=attached, allowed=allowed, timeout=self.cfg.plan_timeout,
                      seed=int(self.rng.integers(1, 2**31 - 1)))
        entry = self._record(label, planned=res.success, planning_time=res.planning_time, message=res.message,
                             waypoints=int(len(res.path)))
        if not res.success:
            return False
        ex = pl.execute(self.model, self.data, pl.time_parameterize(res.path, self.cfg.speed), callbacks=self.callbacks)
        entry.update(duration=ex.duration, tracking_error=ex.max_tracking_error, moved_objects=self._moved(ex))
        return True

    def _moved(self, ex: pl.ExecResult, tol: float = 0.01) -> dict:
        held = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, self.suction.attached) if self.suction.attached >= 0 else None
        return {k: round(v[0], 4) for k, v in ex.object_motion.items() if v[0] > tol and k != held}

    def linear(self, q_goal: np.ndarray, label: str, stop=None, check: bool = True, allowed=(), attached=None) -> pl.ExecResult | None:
        """Straight joint-space motion (short approach / lift moves), densely checked unless check=False."""
        path = np.stack([self.q(), q_goal])
        if check:
            self.checker_tight.sync(self.data)
            ok, _ = self.checker_tight.motion_valid(path, attached, allowed, resolution=0.01)
            if not ok:
                self._record(label, planned=False, message="straight motion in collision")
                return None
        ex = pl.execute(self.model, self.data, pl.time_parameterize(path, self.cfg.approach_speed),
                        callbacks=self.callbacks, stop=stop)
        self._record(label, planned=True, duration=ex.duration, stopped=ex.stopped, moved_objects=self._moved(ex))
        return ex

    # -- grasping
    def grasp_candidates(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """Up to n_candidates (points (K, 3), normals (K, 3)) on slot's surface, world frame, best first."""
        cls = self.object_set.by_id(int(self.info.slot_class_ids[slot]))
        mesh: trimesh.Trimesh = cls.visual_mesh
        pts, fid = trimesh.sample.sample_surface(mesh, 1000, seed=int(self.rng.integers(2**31 - 1)))
        nrm = mesh.face_normals[fid]
        T = _body_pose(self.data, int(self.info.body_ids[slot]))
        pw = pts @ T[:3, :3].T + T[:3, 3]
        nw = nrm @ T[:3, :3].T
        com = self.data.xipos[self.info.body_ids[slot]]
        keep = nw[:, 2] >= self.cfg.min_normal_z
        if not np.any(keep):
            return np.zeros((0, 3)), np.zeros((0, 3))
        pw, nw = pw[keep], nw[keep]
        # approach from the robot's side: penalise normals tilting away from the base
        away = (pw[:, :2] - self.data.xpos[self.robot.base_body][:2])
        away /= np.linalg.norm(away, axis=1, keepdims=True) + 1e-9
        tilt_away = np.sum(nw[:, :2] * away, axis=1)
        score = (nw[:, 2] - 4.0 * np.linalg.norm(pw[:, :2] - com[:2], axis=1) + 2.0 * (pw[:, 2] - pw[:, 2].max())
                 - 0.5 * np.maximum(tilt_away, 0.0))
        # greedy diverse selection: skip candidates within 2 cm and 15 deg of an already chosen one
        chosen: list[int] = []
        for i in np.argsort(-score):
            if all(np.linalg.norm(pw[i] - pw[j]) > 0.02 or np.dot(nw[i], nw[j]) < np.cos(np.deg2rad(15)) for j in chosen):
                chosen.append(int(i))
            if len(chosen) == self.cfg.n_candidates:
                break
        order = np.array(chosen, dtype=int)
        return pw[order], nw[order]

    def _world_points(self, slot: int, n_max: int = 256) -> np.ndarray:
        cls = self.object_set.by_id(int(self.info.slot_class_ids[slot]))
        T = _body_pose(self.data, int(self.info.body_ids[slot]))
        sp = cls.surface_points[:: max(1, len(cls.surface_points) // n_max)]
        return sp @ T[:3, :3].T + T[:3, 3]

    def lift_height(self, slot: int) -> float:
        """Lift (m) so the held object's bottom clears the tops of the objects within 0.3 m (xy) by 3 cm
        (at least ``cfg.lift_height``, at most 0.35 m)."""
        bottom = float(self._world_points(slot)[:, 2].min())
        here = self.data.xipos[self.info.body_ids[slot]][:2]
        tops = [float(self._world_points(s)[:, 2].max()) for s in range(self.info.n_slots) if s != slot
                and np.linalg.norm(self.data.xipos[self.info.body_ids[s]][:2] - here) < 0.3]
        need = (max(tops) + 0.03 - bottom) if tops else 0.0
        return float(np.clip(need, self.cfg.lift_height, 0.35))

    @staticmethod
    def tip_target(p: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Tip pose (4, 4) at point p (3,) with the cup axis along -n (into the surface)."""
        z = -n / np.linalg.norm(n)
        a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
        x = np.cross(a, z)
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
        T[:3, 3] = p
        return T

    def pick(self, slot: int) -> bool:
        """Pick object ``slot`` with suction: choose a reachable, collision-free grasp, plan to its pre-grasp,
        approach until suction engages, lift. Returns whether the object is held after the lift."""
        if self.suction.attached >= 0:
            raise ValueError("pick needs an empty cup (place or release the held object first)")
        t0 = time.perf_counter()
        body = int(self.info.body_ids[slot])
        pts, nrm = self.grasp_candidates(slot)
        if len(pts) == 0:
            self._record("pick", slot=slot, success=False, message="no upward-facing surface to grasp")
            return False
        c = self.cfg
        T_pre = np.stack([self.tip_target(p + c.pregrasp_dist * n, n) for p, n in zip(pts, nrm)])
        r_pre = self.ik_batch(T_pre, self.q(), free_axis=True)
        T_g = np.stack([self.tip_target(p - c.press_depth * n, n) for p, n in zip(pts, nrm)])
        r_g = self.ik_batch(T_g, r_pre.q, free_axis=True)
        self.checker.sync(self.data)
        self.checker_tight.sync(self.data)
        tool_pairs = [(int(self.robot.cup_body), body), (int(self.robot.body_ids[-2]), body)]
        tried = 0
        for k in range(len(pts)):
            if not (r_pre.success[k] and r_g.success[k]):
                continue
            if np.max(np.abs(r_g.q[k] - r_pre.q[k])) > 0.6:  # approach must be a short joint move
                continue
            if not self.checker.is_valid(r_pre.q[k]):
                continue
            if not self.checker_tight.motion_valid(np.stack([r_pre.q[k], r_g.q[k]]), None, tool_pairs, 0.01)[0]:
                continue
            tried += 1
            if not self.move(r_pre.q[k], label=f"to_pregrasp[{slot}]"):
                if tried >= 3:
                    break
                continue
            self.suction.arm()
            ex = self.linear(r_g.q[k], f"approach[{slot}]", stop=lambda: self.suction.attached >= 0, check=False)
            if self.suction.attached != body:
                self.suction.release(self.data)
                self.linear(r_pre.q[k], f"retreat[{slot}]", check=False)
                self._record("grasp", slot=slot, success=False, message="suction did not engage")
                continue
            # lift straight up keeping the tool orientation
            T_now = self.robot.T_world_tip(self.data)
            T_up = T_now.copy()
            T_up[2, 3] += self.lift_height(slot)
            r_up = self.ik_batch(T_up[None], self.q(), free_axis=True)  # seeded: stays near the current wrist angle
            if not r_up.success[0]:
                self._record("lift", slot=slot, planned=False, message="lift pose unreachable")
                return False
            # lift: densely checked, except pairs already touching at the grasp (the held object on its support)
            att = self.suction.attachment(self.data)
            self.checker_tight.sync(self.data)
            touching = [(c_.body1, c_.body2) for c_ in self.checker_tight.collisions(self.q(), att)]
            if self.linear(r_up.q[0], f"lift[{slot}]", allowed=touching, attached=att) is None:
                self.linear(r_up.q[0], f"lift_unchecked[{slot}]", check=False)
            held = self.suction.attached == body
            self._record("pick", slot=slot, success=held, candidate=k, time=time.perf_counter() - t0)
            return held
        self._record("pick", slot=slot, success=False, message=f"no feasible grasp ({tried} tried)",
                     time=time.perf_counter() - t0)
        return False

    def place_in(self, container: str) -> bool:
        """Carry the held object over ``container`` (collision-free plan with the object attached) to a pre-place
        pose 0.12 m above a release pose, lower it straight down, release, retreat up. Release spots: a 3x3 grid
        over the container floor (most free spots first) at 4 heights (the higher ones drop the object onto
        what is already there). Returns whether the object ended inside
        the container; if no spot is reachable and collision-free the object stays held and False is returned."""
        if self.suction.attached < 0:
            raise ValueError("place_in needs a held object (pick first)")
        if container not in self.containers:
            raise ValueError(f"unknown container {container!r}; valid: {sorted(self.containers)}")
        cont = self.containers[container]
        body = self.suction.attached
        att = self.suction.attachment(self.data)
        slot = int(np.flatnonzero(self.info.body_ids == body)[0])
        cls = self.object_set.by_id(int(self.info.slot_class_ids[slot]))
        pts_cup = cls.surface_points @ att.T_cup_obj[:3, :3].T + att.T_cup_obj[:3, 3]
        # tool pointing down: object bottom z = tip z - max(p_cup z); footprint radius about the cup axis
        tip_z0 = cont.thickness + self.cfg.place_drop + float(pts_cup[:, 2].max())
        radius = float(np.max(np.linalg.norm(pts_cup[:, :2], axis=1)))
        hx, hy = (max(0.0, h - radius - 0.01) for h in cont.half_size)
        spots = np.unique(np.round(np.array([(cont.center[0] + dx, cont.center[1] + dy)
                                             for dx in (-hx, 0.0, hx) for dy in (-hy, 0.0, hy)]), 4), axis=0)
        others = [self.data.xipos[b][:2] for b in self.info.body_ids if b != body and cont.contains(self.data.xipos[b])]
        if others:
            free = np.min(np.linalg.norm(spots[:, None] - np.array(others)[None], axis=-1), axis=1)
            spots = spots[np.argsort(-free)]
        # release poses (tool down) at 2 heights per spot, each with a pre-place pose 0.12 m above it: plan to the
        # pre-place pose (open space above the container), then descend straight down (densely checked)
        T_place, T_pre = [], []
        for dz in (0.0, 0.06, 0.12, 0.2):  # higher releases drop onto objects already in the container
            for x, y in spots:
                Tt = np.eye(4)
                Tt[:3, :3] = np.diag([1.0, -1.0, -1.0])
                Tt[:3, 3] = (x, y, tip_z0 + dz)
                T_place.append(Tt)
                Tu = Tt.copy()
                Tu[2, 3] += 0.12
                T_pre.append(Tu)
        r_pre = self.ik_batch(np.stack(T_pre), self.q(), free_axis=True)
        r_pl = self.ik_batch(np.stack(T_place), r_pre.q, free_axis=True)
        self.checker.sync(self.data)
        self.checker_tight.sync(self.data)
        done, tried = False, 0
        for j in range(len(T_place)):
            if not (r_pre.success[j] and r_pl.success[j]) or np.max(np.abs(r_pl.q[j] - r_pre.q[j])) > 0.6:
                continue
            if not self.checker.is_valid(r_pre.q[j], att):
                continue
            if not self.checker_tight.motion_valid(np.stack([r_pre.q[j], r_pl.q[j]]), att, (), 0.01)[0]:
                continue
            tried += 1
            if self.move(r_pre.q[j], attached=att, label=f"transport[{slot}]"):
                if self.linear(r_pl.q[j], f"lower[{slot}]", attached=att) is not None:
                    done = True
                    break
            if tried >= 3:
                break
        if not done:
            self._record("place", slot=slot, container=container, success=False,
                         message=f"no reachable collision-free place pose ({tried} planned)")
            return False
        self.suction.release(self.data)
        self.step(0.4)
        T_up = self.robot.T_world_tip(self.data)
        T_up[2, 3] += 0.12
        r_up = self.ik_batch(T_up[None], self.q(), free_axis=True)  # seeded: stays near the current wrist angle
        if r_up.success[0]:
            self.linear(r_up.q[0], f"retreat[{slot}]", check=False)
        self.step(0.3)
        inside = cont.contains(self.data.xipos[body])
        self.place_count[container] += 1
        self._record("place", slot=slot, container=container, success=inside)
        return inside

    def release_here(self) -> None:
        """Give up on placing: release the held object where it is (logged) and let it settle."""
        if self.suction.attached >= 0:
            slot = int(np.flatnonzero(self.info.body_ids == self.suction.attached)[0])
            self.suction.release(self.data)
            self.step(0.5)
            self._record("release_here", slot=slot)

    def go_home(self) -> bool:
        return self.move(rb.Q_HOME, label="home")

