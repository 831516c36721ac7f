"""Targeted suction pick-and-place in a MuJoCo workcell: the task layer (which object, which grasp, where to
place it, what to retry).

* ``Workcell``: one native-MuJoCo scene (objects from ``sim.scene`` + robot from ``sim.robot`` + open box
  containers, ``skills.containers``) with its suction switch (``skills.suction``), its motion executor
  (``skills.execution``: stepping, planned / straight motions, event ``log``) and batched JAX IK
  (``skills.kinematics.ik_fixed_batch``). ``pick`` ranks grasps (``skills.grasping``, weights in
  ``SkillConfig.grasp``), tries the reachable, collision-free ones, approaches until suction engages and lifts;
  ``place_in`` carries the held object to a release pose over a container and lets go; ``release_here`` /
  ``go_home``.
* ``blocking_objects``: objects resting on the target (contacts, higher centre) or above it in top view.

The object poses used for grasp selection come from the simulator state (ground truth, standing in for
the map's object poses). Units: m, rad, s; poses 4x4 ``T_world_x``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import jax
import mujoco
import numpy as np

from sim import robot as rb
from sim import scene as scn
from skills import grasping as gr
from skills import kinematics as kin
from skills.containers import Container, add_container, release_poses
from skills.execution import Executor
from skills.planning import body_pose
from skills.suction import Suction

__all__ = ["Container", "SkillConfig", "Workcell", "blocking_objects", "surface_points_world"]


def surface_points_world(data: mujoco.MjData, info: scn.SceneInfo, object_set, slot: int,
                         n_max: int = 256) -> np.ndarray:
    """(<= n_max, 3) of slot's precomputed surface points (every k-th), in the world frame at its current pose."""
    cls = object_set.by_id(int(info.slot_class_ids[slot]))
    sp = cls.surface_points[:: max(1, len(cls.surface_points) // n_max)]
    return gr.transform(body_pose(data, int(info.body_ids[slot])), sp)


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

    def pts(s):
        return surface_points_world(data, info, object_set, s)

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
    clearance: float = 0.005  # m, planning clearance
    plan_timeout: float = 5.0  # s per RRT-Connect query
    speed: float = 1.2  # rad/s
    approach_speed: float = 0.3  # rad/s for approach / lift / retreat
    place_drop: float = 0.03  # m between the held object's bottom and the container floor at release
    grasp: gr.GraspConfig = dataclasses.field(default_factory=gr.GraspConfig)  # grasp score weights and filters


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
        self.kin = kin.make_params(tool, range_fraction=0.955)
        self.key = jax.random.PRNGKey(seed)
        self.rng = np.random.default_rng(seed)  # grasp sampling and plan seeds (one stream)
        self.exec = Executor(self.model, self.data, self.suction, self.rng, clearance=cfg.clearance,
                             plan_timeout=cfg.plan_timeout, speed=cfg.speed, approach_speed=cfg.approach_speed)
        self.checker, self.checker_tight = self.exec.checker, self.exec.checker_tight
        self.callbacks = self.exec.callbacks  # suction switch, contact monitor, then anything appended (video, ...)
        self.log = self.exec.log
        self.place_count = {c.name: 0 for c in containers}

    # -- state, stepping and IK
    def q(self) -> np.ndarray:
        return self.exec.q()

    def step(self, seconds: float) -> None:
        """Hold the current servo targets for ``seconds`` of physics."""
        self.exec.step(seconds)

    def _next_key(self):
        self.key, k = jax.random.split(self.key)
        return k

    def ik_batch(self, T: np.ndarray, q_seed: np.ndarray, free_axis: bool) -> kin.IKResult:
        """IK for T (n, 4, 4) in fixed batches of ``cfg.n_candidates`` (one compile), seeds q_seed (7,) or (n, 7)."""
        keys = [self._next_key() for _ in range(kin.n_chunks(len(T), self.cfg.n_candidates))]
        return kin.ik_fixed_batch(self.kin, T, np.stack(keys), q_seed, batch_size=self.cfg.n_candidates,
                                  free_axis=free_axis)

    # -- grasping
    def grasp_candidates(self, slot: int) -> gr.Grasps:
        """Up to n_candidates ranked suction grasps (world frame, best first) on slot's surface."""
        cls = self.object_set.by_id(int(self.info.slot_class_ids[slot]))
        p, n = gr.sample_surface(cls.visual_mesh, self.cfg.grasp.n_samples, seed=int(self.rng.integers(2**31 - 1)))
        body = int(self.info.body_ids[slot])
        pw, nw = gr.transform(body_pose(self.data, body), p, n)
        return gr.rank_grasps(pw, nw, self.data.xipos[body], self.data.xpos[self.robot.base_body][:2],
                              self.cfg.n_candidates, self.cfg.grasp)

    def lift_height(self, slot: int) -> float:
        """Lift (m) so the held object's bottom clears the tops of the objects within 0.3 m (xy) by 3 cm
        (at least ``cfg.lift_height``, at most 0.35 m)."""
        pts = lambda s: surface_points_world(self.data, self.info, self.object_set, s)
        bottom = float(pts(slot)[:, 2].min())
        here = self.data.xipos[self.info.body_ids[slot]][:2]
        tops = [float(pts(s)[:, 2].max()) for s in range(self.info.n_slots) if s != slot
                and np.linalg.norm(self.data.xipos[self.info.body_ids[s]][:2] - here) < 0.3]
        need = (max(tops) + 0.03 - bottom) if tops else 0.0
        return float(np.clip(need, self.cfg.lift_height, 0.35))

    def pick(self, slot: int) -> bool:
        """Pick object ``slot`` with suction: choose a reachable, collision-free grasp, plan to its pre-grasp,
        approach until suction engages, lift. Returns whether the object is held after the lift."""
        if self.suction.attached >= 0:
            raise ValueError("pick needs an empty cup (place or release the held object first)")
        t0 = time.perf_counter()
        body = int(self.info.body_ids[slot])
        g = self.grasp_candidates(slot)
        pts, nrm = g.points, g.normals
        if len(pts) == 0:
            self.exec.record("pick", slot=slot, success=False, message="no upward-facing surface to grasp")
            return False
        c = self.cfg
        T_pre = gr.tip_targets(pts + c.pregrasp_dist * nrm, nrm)
        r_pre = self.ik_batch(T_pre, self.q(), free_axis=True)
        T_g = gr.tip_targets(pts - c.press_depth * nrm, nrm)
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
            if not self.exec.move(r_pre.q[k], label=f"to_pregrasp[{slot}]"):
                if tried >= 3:
                    break
                continue
            self.suction.arm()
            self.exec.linear(r_g.q[k], f"approach[{slot}]", stop=lambda: self.suction.attached >= 0, check=False)
            if self.suction.attached != body:
                self.suction.release(self.data)
                self.exec.linear(r_pre.q[k], f"retreat[{slot}]", check=False)
                self.exec.record("grasp", slot=slot, success=False, message="suction did not engage")
                continue
            # lift straight up keeping the tool orientation
            T_now = self.robot.T_world_tip(self.data)
            T_up = T_now.copy()
            T_up[2, 3] += self.lift_height(slot)
            r_up = self.ik_batch(T_up[None], self.q(), free_axis=True)  # seeded: stays near the current wrist angle
            if not r_up.success[0]:
                self.exec.record("lift", slot=slot, planned=False, message="lift pose unreachable")
                return False
            # lift: densely checked, except pairs already touching at the grasp (the held object on its support)
            att = self.suction.attachment(self.data)
            self.checker_tight.sync(self.data)
            touching = [(c_.body1, c_.body2) for c_ in self.checker_tight.collisions(self.q(), att)]
            if self.exec.linear(r_up.q[0], f"lift[{slot}]", allowed=touching, attached=att) is None:
                self.exec.linear(r_up.q[0], f"lift_unchecked[{slot}]", check=False)
            held = self.suction.attached == body
            self.exec.record("pick", slot=slot, success=held, candidate=k, time=time.perf_counter() - t0)
            return held
        self.exec.record("pick", slot=slot, success=False, message=f"no feasible grasp ({tried} tried)",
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
        pts_cup = gr.transform(att.T_cup_obj, cls.surface_points)
        others = [self.data.xipos[b][:2] for b in self.info.body_ids if b != body and cont.contains(self.data.xipos[b])]
        # plan to a pre-place pose (open space above the container), then descend straight down (densely checked)
        T_place, T_pre = release_poses(cont, pts_cup, others, self.cfg.place_drop)
        r_pre = self.ik_batch(T_pre, self.q(), free_axis=True)
        r_pl = self.ik_batch(T_place, r_pre.q, free_axis=True)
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
            if self.exec.move(r_pre.q[j], attached=att, label=f"transport[{slot}]"):
                if self.exec.linear(r_pl.q[j], f"lower[{slot}]", attached=att) is not None:
                    done = True
                    break
            if tried >= 3:
                break
        if not done:
            self.exec.record("place", slot=slot, container=container, success=False,
                             message=f"no reachable collision-free place pose ({tried} planned)")
            return False
        self.suction.release(self.data)
        self.step(0.4)
        T_up = self.robot.T_world_tip(self.data)
        T_up[2, 3] += 0.12
        r_up = self.ik_batch(T_up[None], self.q(), free_axis=True)  # seeded: stays near the current wrist angle
        if r_up.success[0]:
            self.exec.linear(r_up.q[0], f"retreat[{slot}]", check=False)
        self.step(0.3)
        inside = cont.contains(self.data.xipos[body])
        self.place_count[container] += 1
        self.exec.record("place", slot=slot, container=container, success=inside)
        return inside

    def release_here(self) -> None:
        """Give up on placing: release the held object where it is (logged) and let it settle."""
        if self.suction.attached >= 0:
            slot = int(np.flatnonzero(self.info.body_ids == self.suction.attached)[0])
            self.suction.release(self.data)
            self.step(0.5)
            self.exec.record("release_here", slot=slot)

    def go_home(self) -> bool:
        return self.exec.move(rb.Q_HOME, label="home")

