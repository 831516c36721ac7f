"""Motion execution on one live MuJoCo model: physics stepping, planned and straight joint motions, event log.

``Executor`` owns the stepping of a native MuJoCo ``MjData`` (every physics step calls ``callbacks``: the
suction switch, the ``ContactMonitor``, then e.g. a video recorder), two ``skills.planning.CollisionChecker`` copies of the scene (one
with the planning clearance, one with zero clearance for short straight moves near objects) and the event log:

* ``step(seconds)``: hold the current servo targets;
* ``move(q_goal)``: plan with OMPL RRT-Connect, time-parameterise at ``speed`` and execute;
* ``linear(q_goal)``: a straight joint-space move at ``approach_speed``, densely checked unless ``check=False``,
  optionally stopped early by a condition (e.g. suction engaged);
* ``record(kind, ...)``: append an entry ``{"step", "kind", "t_sim", ...}`` to ``log``. Every motion records its
  planning result, duration, tracking error, the free objects it moved (other than the held one) and, from
  ``ContactMonitor``, the deepest penetration the physics saw per body pair that involves the robot or the held
  object (``penetrations``: {"body1|body2": depth m}, pairs deeper than 1 mm; the held object against the
  tool holding it excepted). This is what the physics did, independent of what the planner's checks allowed.

Task logic (which grasp, where to place, retries) lives in ``skills.pick_place``. Units: rad, rad/s, s, m.
"""

from __future__ import annotations

from typing import Callable

import mujoco
import numpy as np

from skills import planning as pl
from skills.suction import Suction


class ContactMonitor:
    """Per-step callback: deepest penetration (m, > 0) per body pair since ``reset``, for contacts of a robot body
    or the held body (the held body against the cup / flange excepted), deeper than ``min_depth`` m."""

    def __init__(self, model: mujoco.MjModel, suction: Suction, min_depth: float = 1e-3):
        self.model, self.suction, self.min_depth = model, suction, float(min_depth)
        self._geom_body = model.geom_bodyid.copy()
        self._is_robot = np.zeros(model.nbody, bool)
        self._is_robot[suction.robot.body_ids] = True
        self._tool = np.zeros(model.nbody, bool)
        self._tool[suction.robot.body_ids[-2:]] = True  # flange, cup
        self.deepest: dict[tuple[int, int], float] = {}

    def reset(self) -> None:
        self.deepest = {}

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        n = data.ncon
        if n == 0:
            return
        dist = data.contact.dist[:n]
        deep = dist < -self.min_depth
        if not deep.any():
            return
        b = self._geom_body[data.contact.geom[:n][deep]]
        h = self.suction.attached
        held = b == h
        held_on_tool = (held[:, 0] & self._tool[b[:, 1]]) | (held[:, 1] & self._tool[b[:, 0]])
        keep = (self._is_robot[b].any(1) | held.any(1)) & ~held_on_tool
        for (b1, b2), d in zip(b[keep], -dist[deep][keep]):
            key = (int(min(b1, b2)), int(max(b1, b2)))
            if d > self.deepest.get(key, 0.0):
                self.deepest[key] = float(d)

    def summary(self) -> dict[str, float]:
        """{"body1|body2": depth m (0.1 mm)} of the pairs seen since ``reset``, deepest first."""
        name = lambda b: mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, b) or str(b)
        return {f"{name(a)}|{name(b)}": round(d, 4) for (a, b), d in sorted(self.deepest.items(), key=lambda x: -x[1])}


class Executor:
    """Stepping, motions and log for one model/data pair (module doc).

    suction: the tool's switch (its robot index names the arm); rng: numpy Generator drawing the OMPL seed of
    each plan; clearance: m, planning clearance of ``move``; plan_timeout: s per RRT-Connect query; speed /
    approach_speed: rad/s of the fastest joint for ``move`` / ``linear``.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, suction: Suction, rng: np.random.Generator, *,
                 clearance: float = 0.005, plan_timeout: float = 5.0, speed: float = 1.2,
                 approach_speed: float = 0.3):
        self.model, self.data = model, data
        self.suction = suction
        self.robot = suction.robot
        self.rng = rng
        self.plan_timeout, self.speed, self.approach_speed = float(plan_timeout), float(speed), float(approach_speed)
        self.checker = pl.CollisionChecker(model, data, clearance=clearance)
        # short straight moves near objects (approach, lift, lower) are checked for penetration only
        self.checker_tight = pl.CollisionChecker(model, data, clearance=0.0)
        self.monitor = ContactMonitor(model, suction)
        self.callbacks: list[Callable[[mujoco.MjModel, mujoco.MjData], None]] = [suction, self.monitor]
        self.log: list[dict] = []

    def q(self) -> np.ndarray:
        """Current arm joints (7,) rad."""
        return self.robot.arm_q(self.data)

    def step(self, seconds: float) -> None:
        """Hold the current servo targets for ``seconds`` of physics."""
        for _ in range(int(np.ceil(seconds / self.model.opt.timestep))):
            mujoco.mj_step(self.model, self.data)
            for cb in self.callbacks:
                cb(self.model, self.data)

    def record(self, kind: str, **kw) -> dict:
        """Append ``{"step": index, "kind": kind, "t_sim": s, **kw}`` to the log and return it (callers may add
        keys later, e.g. the execution result of a planned motion)."""
        e = {"step": len(self.log), "kind": kind, "t_sim": float(self.data.time), **kw}
        self.log.append(e)
        return e

    def moved_objects(self, ex: pl.ExecResult, tol: float = 0.01) -> dict:
        """{body name: translation m} of the free bodies that ``ex`` moved by more than ``tol``, the held one
        excepted."""
        a = self.suction.attached
        held = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, a) if a >= 0 else None
        return {k: round(v[0], 4) for k, v in ex.object_motion.items() if v[0] > tol and k != held}

    def _run(self, path: np.ndarray, speed: float, stop=None) -> pl.ExecResult:
        self.monitor.reset()
        return pl.execute(self.model, self.data, pl.time_parameterize(path, speed), callbacks=self.callbacks, stop=stop)

    def move(self, q_goal: np.ndarray, attached: pl.Attachment | None = None, label: str = "move") -> bool:
        """Plan (RRT-Connect) from the current joints to q_goal (7,) and execute; logged. Returns success.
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
        res = pl.plan(self.checker, self.q(), q_goal, attached=attached, allowed=allowed, timeout=self.plan_timeout,
                      seed=int(self.rng.integers(1, 2**31 - 1)))
        entry = self.record(label, planned=res.success, planning_time=res.planning_time, message=res.message,
                            waypoints=int(len(res.path)))
        if not res.success:
            return False
        ex = self._run(res.path, self.speed)
        entry.update(duration=ex.duration, tracking_error=ex.max_tracking_error, moved_objects=self.moved_objects(ex),
                     penetrations=self.monitor.summary())
        return True

    def linear(self, q_goal: np.ndarray, label: str, stop: Callable[[], bool] | None = None, check: bool = True,
               allowed=(), attached: pl.Attachment | None = None) -> pl.ExecResult | None:
        """Straight joint-space motion to q_goal (7,) (short approach / lift moves), densely checked (0.01 rad,
        zero clearance, ``allowed`` body pairs ignored) unless check=False; logged. None if the check fails."""
        path = np.stack([self.q(), q_goal])
        if check:
            self.checker_tight.sync(self.data)
            ok, _ = self.checker_tight.motion_valid(path, attached, allowed, resolution=0.01)
            if not ok:
                self.record(label, planned=False, message="straight motion in collision")
                return None
        ex = self._run(path, self.approach_speed, stop=stop)
        self.record(label, planned=True, duration=ex.duration, stopped=ex.stopped, moved_objects=self.moved_objects(ex),
                    penetrations=self.monitor.summary())
        return ex
