"""Suction cup switch for a MuJoCo scene with ``sim.robot`` suction welds.

``Suction`` is a per-step callback. While armed, the first contact of the cup geom with a graspable body whose
normal is within ``max_angle`` (default ``sim.robot.SUCTION_MAX_ANGLE``, 20 deg) of the cup axis turns that
body's weld equality on, at the current relative pose (so nothing jumps); ``release`` turns it off.
``attachment`` gives the held object as a planning ``Attachment`` (pose in the cup frame).

Units: m, rad; poses 4x4 ``T_world_x`` (``body_pose``, from ``skills.planning``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim import robot as rb
from skills import planning as pl
from skills.planning import body_pose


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
        T_w_cup = body_pose(data, self.robot.cup_body)
        T_w_obj = body_pose(data, body)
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
        T = np.linalg.inv(body_pose(data, self.robot.cup_body)) @ body_pose(data, self.attached)
        return pl.Attachment(self.attached, T)
