"""SafePicking environment in native MuJoCo (the reference implementation; design sections 0-1).

API (Playground-like, with an explicit state record)::

    env = PickingEnv(object_set)                 # skills.safepicking.piles.object_set("primitives")
    state, obs = env.reset(pile, key)            # pile: skills.safepicking.piles.Pile; key: jax PRNG key
    state, obs, reward, done, info = env.step(state, action_index, terminate)

``reset`` raises a :class:`ResetError` subclass that callers count and skip: :class:`NoValidTarget` (no object with
0.2 < visibility < 0.9), :class:`RobotInCollision` (the pile touches the robot at home), :class:`PileNotAtRest` (the
placed or grasped pile moves by itself: the at-rest checks below), :class:`GraspFailed` (no camera pose, no reachable
collision-free grasp among 10 tries, or suction did not engage).

Reset: target uniform among objects with 0.2 < visibility < 0.9; the pile is placed at its saved poses + (0.5, 0, 0)
(no settling); the at-rest check of pile generation (``sim.piles.rest.rest_motion``) runs in this model, robot at
home: ``rest_seconds`` (1 s) of physics from the placed pile, rejected if an object moved 2 mm or turned 2 deg, else
the physics goes back to the placed state (the same check runs again once the target is grasped, on the other
objects, so the episode starts from a pile at rest); a top camera at (0.5, 0, 0.7) (60 deg) gives the centroid of the target's visible points; IK puts the
wrist camera (on the tip at (0, -0.05, -0.1) in the tip frame, looking along tip z; 320 x 240, vertical fov 42 deg)
at (centroid x, y, 0.7) looking down (teleport; out of reach: yaw-free tip IK, which puts the camera within 5 cm
of that point, then 5 cm lower, down to 0.5 m); that one RGB-D-segmentation capture gives the point cloud for the
heightmap and the grasp candidates. Grasp: up to 10 random target pixels with normals (neighbours 2 px away,
pointing into the surface); tip at the surface point with tip z = inward normal, yaw free (IK); a candidate whose
arm hits the floor or a non-target object (``skills.planning.CollisionChecker``, 1 cm before contact) is rejected;
the first valid one is teleported to 1 cm before the surface and approached along tip z at 0.3 rad/s until the
suction (``skills.suction.Suction``) engages (weld at the current relative pose). The heightmap (128 x 128, 4 mm,
centred on the post-grasp tip xy, value = top z + 0.05 m, 0 = empty) and target mask come from the capture.

Step: motion ``MOTIONS[action_index]`` (world frame at the tip, ``skills.safepicking.actions``) solved by IK from the
current q with ONE seed (``kinematics.ik``, n_restarts=1, joint ranges 96 %); no solution -> reward -1, done. Else a
movej at 1.2 rad/s (``motion.movej``, 4 s timeout); reward = -(summed per-physics-step path length of the non-target
objects); terminate (or step 5) -> lift +0.05 m world z up to 10 times until the tip is above 0.5 m, go home
(6 s each), reward += 1; the lift and homing motion counts in that step's reward. ``info``: ``trajectory``
(T, N, 3) object positions per physics step of this call, ``path_length`` (N,) m, ``penetrations`` (deepest
robot / held-object contacts the physics saw, ``ContactMonitor``: no pair is exempted except the held object
against the tool holding it), ``ik_success``, ``reached``, ``terminated``, ``extracted`` and, when done,
``metrics`` = {translation (m), max_speed (m/s)} over the whole extraction (steps + lift + homing).

State (:class:`State`): pile id and object classes, target slot, physics snapshot (``mj_getState`` integration
state + the suction weld's relative pose), step count, done flag, episode accumulators, the observation and the
PRNG key. ``step`` restores the physics from the state, so a state can be stepped again (same result).

Differences from the authors (PyBullet): renders use the visual meshes (primitives: equal to their hulls; YCB:
the scans), not convex collision copies; robot pixels are dropped from the point cloud; the helper camera renders
at the wrist size 320 x 240 (its field of view is 60 deg vertically) instead of 128 x 128; grasp approach is a
straight joint move stopped by the suction instead of 1 mm steps; the at-rest checks at reset (the authors load
the saved poses unchecked); noslip solver passes (``piles.NOSLIP_ITERATIONS``, as the piles were generated:
MuJoCo's soft contacts otherwise let resting objects creep, a background in every method's metrics; the
``baselines.idle`` control measures what remains); timestep 4 ms (``EnvConfig.timestep``) with the
per-step joint increment scaled to 1.2 rad/s. The heightmap is ``skills.safepicking.heightmap.heightmap_from_points``
on the wrist capture's organised world points (NaN = missing / robot pixels) and slot labels.
Units: m, rad, s; quaternions (w, x, y, z).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim import cameras
from sim import render as srender
from sim import robot as rb
from sim import scene as scn
from sim.piles.rest import rest_motion
from skills import kinematics as kin
from skills import planning as pl
from skills.execution import ContactMonitor
from skills.safepicking import actions as act
from skills.safepicking import heightmap as hmap
from skills.safepicking import motion as mo
from skills.safepicking import observation as ob
from skills.safepicking import piles as sp
from skills.suction import Suction

Q_HOME = np.array([0.0, -np.pi / 4, 0.0, -np.pi / 2, 0.0, np.pi / 4, np.pi / 4])  # rad (design home)


class ResetError(RuntimeError):
    """A pile / target the episode cannot start from (count and skip)."""


class NoValidTarget(ResetError):
    """No object with visibility in the target range."""


class RobotInCollision(ResetError):
    """The pile touches the robot at home."""


class GraspFailed(ResetError):
    """No camera pose, no valid grasp candidate, or the suction did not engage."""


class PileNotAtRest(ResetError):
    """The pile moves by itself in the episode's model, placed at its saved poses or once the target is grasped
    (the reset's at-rest checks)."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Environment settings (SI units, design section 1)."""

    timestep: float = 0.004  # s, physics step (the scene default, as the piles were settled with)
    noslip_iterations: int = sp.NOSLIP_ITERATIONS  # noslip passes (sim.scene.SceneOptions), as the piles were made
    rest_seconds: float = sp.DEFAULT_PARAMS.rest_seconds  # s of the reset's at-rest check (0: none)
    rest_translation: float = sp.DEFAULT_PARAMS.rest_translation  # m, max object motion over rest_seconds
    rest_rotation_deg: float = sp.DEFAULT_PARAMS.rest_rotation_deg  # deg, max object rotation over rest_seconds
    joint_speed: float = 1.2  # rad/s (joint-space norm) of every movej
    step_timeout: float = 4.0  # s per motion step
    lift_timeout: float = 6.0  # s per lift waypoint and for homing
    max_steps: int = 5
    visibility_range: tuple[float, float] = (0.2, 0.9)
    grasp_tries: int = 10
    approach_speed: float = 0.3  # rad/s
    approach_back: float = 0.01  # m before the surface where the approach starts
    approach_depth: float = 0.02  # m past the surface the approach aims at
    lift_dz: float = 0.05  # m per lift waypoint
    lift_max: int = 10
    lift_until: float = 0.5  # m, tip z that ends the lift
    camera_height: float = 0.7  # m, wrist camera z at capture
    wrist_offset: tuple[float, float, float] = (0.0, -0.05, -0.1)  # m, camera in the tip frame
    wrist_size: tuple[int, int] = (320, 240)  # px (W, H)
    wrist_fovy: float = 42.0  # deg
    helper_eye: tuple[float, float, float] = (0.5, 0.0, 0.7)  # m
    helper_fovy: float = 60.0  # deg
    range_fraction: float = 0.96  # joint ranges used by IK
    noise_scale: float = 0.0  # pose noise of the *_init arrays (observation.detect)
    miss_threshold: float = 0.0
    model_cache: int = 2  # pile models kept (LRU by class tuple; each ~100 MB with its renderer): piles rarely repeat one

    def scene_options(self, **kw) -> scn.SceneOptions:
        """The physics options of the episode scene (timestep, noslip; ``kw``: more SceneOptions fields)."""
        return scn.SceneOptions(timestep=self.timestep, noslip_iterations=self.noslip_iterations, **kw)

    def __post_init__(self):
        lo, hi = self.visibility_range
        if not 0 <= lo < hi <= 1:
            raise ValueError(f"visibility_range must satisfy 0 <= lo < hi <= 1, got {self.visibility_range}")
        if self.model_cache < 1:
            raise ValueError(f"model_cache must be >= 1 (pile models kept), got {self.model_cache}")
        if self.rest_seconds < 0 or not (self.rest_translation > 0 and self.rest_rotation_deg > 0):
            raise ValueError(f"rest_seconds must be >= 0 s (0: no at-rest check), rest_translation > 0 m and "
                             f"rest_rotation_deg > 0 deg; got {self.rest_seconds}, {self.rest_translation}, "
                             f"{self.rest_rotation_deg}")
        if self.max_steps < 1 or self.grasp_tries < 1 or not self.timestep > 0:
            raise ValueError("max_steps and grasp_tries must be >= 1 and timestep > 0")


@dataclasses.dataclass(frozen=True)
class State:
    """Episode state (host numpy + the JAX observation). N = objects in the pile (<= 8).

    pile_index; class_ids (N,) object-class ids; target: slot of the grasped object; physics: ``mj_getState``
    integration vector; weld: (11,) eq_data of the target's suction weld; step: motions done; done;
    path: (N,) m and peak_speed: (N,) m/s accumulated over the episode (all objects, target included); obs; key."""

    pile_index: int
    class_ids: np.ndarray
    target: int
    physics: np.ndarray
    weld: np.ndarray
    step: int
    done: bool
    path: np.ndarray
    peak_speed: np.ndarray
    obs: ob.Observation
    key: jax.Array


# the wrist capture is always (H, W, 3): one compile of the pure-JAX heightmap (design layout, 128 x 128 x 4 mm)
_heightmap = jax.jit(hmap.heightmap_from_points, static_argnames=("cells", "cell", "z_window", "offset"))


def surface_normals(P: np.ndarray, eye: np.ndarray, k: int = 2) -> np.ndarray:
    """(H, W, 3) unit normals of an organised point cloud P (H, W, 3) (NaN = missing) from neighbours k px away,
    oriented into the surface (away from the camera at ``eye``); NaN where undefined."""
    n = np.full_like(P, np.nan)
    dx = P[k:-k, 2 * k:] - P[k:-k, : -2 * k]
    dy = P[2 * k:, k:-k] - P[: -2 * k, k:-k]
    c = np.cross(dx, dy)
    c /= np.linalg.norm(c, axis=-1, keepdims=True) + 1e-12
    view = P[k:-k, k:-k] - eye
    c *= np.where(np.sum(c * view, -1, keepdims=True) < 0, -1.0, 1.0)
    n[k:-k, k:-k] = c
    return n


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose third column is the unit vector z."""
    z = z / np.linalg.norm(z)
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, np.float64).reshape(-1))
    return q


def _rng(key: jax.Array) -> np.random.Generator:
    return np.random.default_rng(np.asarray(jax.random.key_data(key)).astype(np.uint32).tolist())


class PickingEnv:
    """Native-MuJoCo SafePicking environment (module doc). ``object_set``: the 7-class set of the piles
    (``piles.object_set``); ``set_name``: its kind ("primitives" | "ycb") for the thesis-class mapping."""

    def __init__(self, object_set, set_name: str = "primitives", cfg: EnvConfig = EnvConfig()):
        self.object_set, self.set_name, self.cfg = object_set, set_name, cfg
        self.kin = kin.make_params("i", range_fraction=cfg.range_fraction)
        self._models: dict[tuple, tuple] = {}
        self._cur = None
        self.extra_callbacks: tuple = ()  # more per-physics-step callbacks of movej (model, data), e.g. a recorder
        W, H = cfg.wrist_size
        self.K_wrist = cameras.intrinsics_from_fovy(cfg.wrist_fovy, W, H)
        self.K_helper = cameras.intrinsics_from_fovy(cfg.helper_fovy, W, H)
        self.T_tip_cam = np.eye(4)
        self.T_tip_cam[:3, 3] = cfg.wrist_offset

    # -- models ------------------------------------------------------------------------------------------
    def _load(self, class_ids: tuple) -> None:
        """Make the model of a pile with these classes (slot order) current: cached per class tuple, the
        ``cfg.model_cache`` most recently used kept (an evicted model's renderer is closed). Eight slots of seven
        classes give 7^8 tuples, so a pile set hardly ever repeats one: an unbounded cache grew by about 95 MB per
        pile (a 600-pile evaluation swapped a 24 GB machine)."""
        if class_ids in self._models:
            self._models[class_ids] = self._models.pop(class_ids)  # most recently used last
        else:
            while len(self._models) >= self.cfg.model_cache:
                self._models.pop(next(iter(self._models)))[-1].close()
            classes = [self.object_set.by_id(int(c)) for c in class_ids]
            spec, slot_ids = scn.scene_spec(classes, options=self.cfg.scene_options(offscreen=(640, 480)))
            rb.add_robot(spec, tool="i")
            rb.add_suction_welds(spec, [f"obj_{s}" for s in range(len(classes))])
            model, info = scn.compile_scene(spec, slot_ids)
            data = mujoco.MjData(model)
            robot = rb.RobotIndex.from_model(model)
            suction = Suction(model, robot)
            monitor = ContactMonitor(model, suction)
            renderer = srender.Renderer(model, *self.cfg.wrist_size, shadows=False)
            self._models[class_ids] = (model, info, data, robot, suction, monitor, renderer)
        (self.model, self.info, self.data, self.robot, self.suction, self.monitor, self.renderer) = self._models[class_ids]
        self._cur = class_ids

    def close(self) -> None:
        for m in self._models.values():
            m[-1].close()
        self._models = {}

    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    # -- state <-> physics -------------------------------------------------------------------------------
    _SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

    def _snapshot(self) -> np.ndarray:
        s = np.empty(mujoco.mj_stateSize(self.model, self._SPEC))
        mujoco.mj_getState(self.model, self.data, s, self._SPEC)
        return s

    def restore(self, state: State) -> None:
        """Load the state's pile model and physics (weld relative pose included) into the live MjData."""
        self._load(tuple(int(c) for c in state.class_ids))
        mujoco.mj_setState(self.model, self.data, state.physics, self._SPEC)
        body = int(self.info.body_ids[state.target])
        self.model.eq_data[self.robot.welds[body]] = state.weld
        self.suction.armed = False
        self.suction.attached = body if self.data.eq_active[self.robot.welds[body]] else -1
        mujoco.mj_forward(self.model, self.data)

    def _poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(8, 3) positions and (8, 4) quats of the slots (zero padded)."""
        N = self.info.n_slots
        pos, quat = np.zeros((ob.N_OBJECTS, 3)), np.tile([1.0, 0, 0, 0], (ob.N_OBJECTS, 1))
        for s in range(N):
            a = self.info.qpos_adr[s]
            pos[s], quat[s] = self.data.qpos[a : a + 3], self.data.qpos[a + 3 : a + 7]
        return pos, quat

    def _tip(self) -> tuple[np.ndarray, np.ndarray]:
        T = self.robot.T_world_tip(self.data)
        return T[:3, 3].copy(), _quat(T[:3, :3])

    def _set_q(self, q: np.ndarray) -> None:
        self.data.qpos[self.robot.qpos_adr] = q
        self.data.qvel[self.robot.dof_adr] = 0.0
        self.data.ctrl[self.robot.actuator_ids] = q
        mujoco.mj_forward(self.model, self.data)

    def _ik(self, T: np.ndarray, key, q_seed, n_restarts: int = 1, free_axis: bool = False) -> kin.IKResult:
        r = kin.ik(self.kin, jnp.asarray(T, jnp.float32), key, jnp.asarray(q_seed, jnp.float32),
                   n_restarts=n_restarts, free_axis=free_axis)
        return jax.tree_util.tree_map(np.asarray, r)

    def movej(self, q_goal, timeout: float, speed: float | None = None, stop=None) -> mo.MoveResult:
        """movej in the live physics with the suction switch and the contact monitor as callbacks."""
        return mo.movej(self.model, self.data, self.robot, np.asarray(q_goal, np.float64), self.info.qpos_adr,
                        speed=speed or self.cfg.joint_speed, timeout=timeout,
                        callbacks=(self.suction, self.monitor, *self.extra_callbacks), stop=stop)

    # -- reset -------------------------------------------------------------------------------------------
    def _capture(self, T_world_cam: np.ndarray, K) -> tuple[np.ndarray, np.ndarray]:
        """World points (H, W, 3) (NaN missing) and slot labels (H, W) (-1 floor, -2 robot / nothing)."""
        out = self.renderer.render(self.data, K, T_world_cam, rgb=False, depth=True, segmentation=True)
        Pc = srender.depth_to_points(out.depth, K)
        P = Pc @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        g = out.geom_id
        lab = np.where(g >= 0, self.info.geom_slot[np.clip(g, 0, None)], -2)
        lab = np.where(g == self.info.floor_geom_id, -1, lab)
        P[lab == -2] = np.nan
        return P, lab

    def _check_at_rest(self, pile: sp.Pile, when: str, skip: int = -1) -> None:
        """The at-rest check of ``sim.piles.rest`` in this model from the current state (``when``: for the message):
        simulate ``rest_seconds`` with the robot holding still; raise PileNotAtRest if an object (but slot ``skip``)
        moved ``rest_translation`` or turned ``rest_rotation_deg``, else put the physics back exactly as it was
        (the episode starts from that state: no settling)."""
        cfg = self.cfg
        if not cfg.rest_seconds:
            return
        m, d, N = self.model, self.data, len(pile.class_ids)
        spec = self._SPEC | mujoco.mjtState.mjSTATE_WARMSTART  # the solver's warm start too: undone exactly
        start = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, start, spec)
        p0, q0 = self._poses()
        mo.hold(m, d, self.robot, self.info.qpos_adr, cfg.rest_seconds)
        p1, q1 = self._poses()
        mujoco.mj_setState(m, d, start, spec)
        mujoco.mj_forward(m, d)
        keep = np.arange(N) != skip
        t, r, ok = rest_motion(q0[:N][keep], p0[:N][keep], q1[:N][keep], p1[:N][keep], cfg.rest_translation,
                               cfg.rest_rotation_deg)
        if not ok:
            raise PileNotAtRest(f"pile {pile.index}: not at rest {when} in the episode's model: over "
                                f"{cfg.rest_seconds:g} s an object moved {1e3 * t.max():.1f} mm / turned {r.max():.1f} "
                                f"deg (limits {1e3 * cfg.rest_translation:g} mm, {cfg.rest_rotation_deg:g} deg)")

    def reset(self, pile: sp.Pile, key: jax.Array) -> tuple[State, ob.Observation]:
        """Start an episode on ``pile`` (module doc); raises a ResetError subclass for unusable piles."""
        cfg = self.cfg
        N = len(pile.class_ids)
        if not 1 <= N <= ob.N_OBJECTS:
            raise ValueError(f"pile {pile.index} has {N} objects; the observation holds 1..{ob.N_OBJECTS}")
        k_target, k_cam, k_grasp, k_obs, k_next = jax.random.split(key, 5)
        vis = np.asarray(pile.visibility, np.float64)
        lo, hi = cfg.visibility_range
        cand = np.flatnonzero((vis > lo) & (vis < hi))
        if len(cand) == 0:
            raise NoValidTarget(f"pile {pile.index}: no object with {lo} < visibility < {hi} (visibility {np.round(vis, 3).tolist()})")
        rng = _rng(k_target)
        target = int(cand[rng.integers(len(cand))])
        self._load(tuple(int(c) for c in pile.class_ids))
        m, d, info, robot = self.model, self.data, self.info, self.robot
        mujoco.mj_resetData(m, d)
        for e in robot.welds.values():
            d.eq_active[e] = 0
        self.suction.release(d)
        scn.set_object_poses(m, d, info, np.asarray(pile.quat), np.asarray(pile.pos) + sp.PILE_OFFSET)
        self._set_q(Q_HOME)
        mujoco.mj_collision(m, d)
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if (np.isin(b1, robot.body_ids) or np.isin(b2, robot.body_ids)) and c.dist < 0:
                raise RobotInCollision(f"pile {pile.index}: the robot at home touches the pile")
        self._check_at_rest(pile, "at its saved poses")
        # helper camera: centroid of the target's visible points
        eye = np.asarray(cfg.helper_eye)
        T_help = cameras.look_at(eye, eye - [0, 0, 1.0], up=(1.0, 0, 0))
        P, lab = self._capture(T_help, self.K_helper)
        pts = P[lab == target]
        if len(pts) == 0:
            raise GraspFailed(f"pile {pile.index}: the target is not seen by the helper camera")
        centroid = np.nanmean(pts, 0)
        # wrist camera above the centroid, looking down (orientation of the home tip)
        R_down = robot.T_world_tip(d)[:3, :3]
        T_cam = np.eye(4)
        T_cam[:3, :3], T_cam[:3, 3] = R_down, [centroid[0], centroid[1], cfg.camera_height]
        r = None
        for z in np.arange(cfg.camera_height, cfg.camera_height - 0.2 - 1e-9, -0.05):  # lower if out of reach
            T_cam[2, 3] = z
            # full pose from the home seed; else the tip yaw-free with restarts (the camera then lies on a 5 cm
            # circle about the tip axis, near the centroid)
            for n_restarts, free in ((1, False), (16, True)):
                r = self._ik(T_cam @ np.linalg.inv(self.T_tip_cam), k_cam, Q_HOME, n_restarts=n_restarts, free_axis=free)
                if r.success:
                    break
            if r.success:
                break
        if not r.success:
            raise GraspFailed(f"pile {pile.index}: no IK solution for the wrist camera above {centroid.round(3)}")
        self._set_q(r.q)
        T_cam = robot.T_world_tip(d) @ self.T_tip_cam
        P, lab = self._capture(T_cam, self.K_wrist)
        normals = surface_normals(P, T_cam[:3, 3])
        # grasp candidates: random target pixels with a normal
        ok = (lab == target) & np.all(np.isfinite(normals), -1) & np.all(np.isfinite(P), -1)
        pix = np.argwhere(ok)
        if len(pix) == 0:
            raise GraspFailed(f"pile {pile.index}: no target pixel with a surface normal in the wrist capture")
        rng = _rng(k_grasp)
        pick = pix[rng.choice(len(pix), size=min(cfg.grasp_tries, len(pix)), replace=False)]
        checker = pl.CollisionChecker(m, d, clearance=0.0)
        target_body = int(info.body_ids[target])
        robot_bodies = [int(b) for b in robot.body_ids]
        keys = jax.random.split(k_grasp, len(pick))
        q_cam = r.q
        chosen = None
        for (v, u), kk in zip(pick, keys):
            p, n = P[v, u], normals[v, u]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = _frame_with_z(n), p - cfg.approach_back * n
            g = self._ik(T, kk, q_cam, n_restarts=16, free_axis=True)
            if not g.success:
                continue
            allowed = [(b, target_body) for b in robot_bodies]
            if checker.is_valid(g.q, None, allowed):
                chosen = (g.q, p, n)
                break
        if chosen is None:
            raise GraspFailed(f"pile {pile.index}: none of {len(pick)} grasp candidates is reachable and collision free")
        q_pre, p, n = chosen
        self._set_q(q_pre)
        Tg = robot.T_world_tip(d)
        Tg[:3, 3] = p + cfg.approach_depth * n
        g = self._ik(Tg, keys[0], q_pre, n_restarts=1)
        self.suction.arm()
        self.monitor.reset()
        self.movej(g.q, timeout=3.0, speed=cfg.approach_speed, stop=lambda: self.suction.attached >= 0)
        if self.suction.attached != target_body:
            raise GraspFailed(f"pile {pile.index}: suction did not engage on the target (attached body "
                              f"{self.suction.attached})")
        self.suction.armed = False
        self.data.ctrl[robot.actuator_ids] = robot.arm_q(d)  # hold here
        mujoco.mj_forward(m, d)
        self._check_at_rest(pile, "after the grasp", skip=target)
        tip_pos, tip_quat = self._tip()
        hm, mask = _heightmap(P, lab.astype(np.int32), target, tip_pos[:2], cells=ob.HEIGHTMAP_SIZE,
                              cell=ob.HEIGHTMAP_RESOLUTION)
        pos, quat = self._poses()
        present = np.arange(ob.N_OBJECTS) < N
        cls8 = np.full(ob.N_OBJECTS, ob.CLASS_IDS[0], np.int32)
        cls8[:N] = sp.thesis_ids(pile.class_ids, self.set_name)
        vis8 = np.zeros(ob.N_OBJECTS, np.float32)
        vis8[:N] = vis
        obs = ob.make_observation(k_obs, cls8, pos, quat, target, vis8, tip_pos, tip_quat, hm, mask,
                                  cfg.noise_scale, cfg.miss_threshold, present=present)
        state = State(int(pile.index), np.asarray(pile.class_ids, np.int32), target, self._snapshot(),
                      m.eq_data[robot.welds[target_body]].copy(), 0, False, np.zeros(N), np.zeros(N), obs, k_next)
        return state, obs

    # -- step --------------------------------------------------------------------------------------------
    def lift_and_home(self) -> tuple[list[mo.MoveResult], bool]:
        """Lift +lift_dz world z (orientation held, IK failures skipped) up to lift_max times until the tip is
        above lift_until, then go home. Returns (motions, home reached)."""
        cfg, moves = self.cfg, []
        key = jax.random.PRNGKey(0)
        for _ in range(cfg.lift_max):
            T = self.robot.T_world_tip(self.data)
            if T[2, 3] > cfg.lift_until:
                break
            T[2, 3] += cfg.lift_dz
            key, k = jax.random.split(key)
            r = self._ik(T, k, self.robot.arm_q(self.data))
            if r.success:
                moves.append(self.movej(r.q, cfg.lift_timeout))
        home = self.movej(Q_HOME, cfg.lift_timeout)
        moves.append(home)
        return moves, home.reached

    def step(self, state: State, action_index: int, terminate: bool | int = False):
        """One motion (module doc). Returns (state, obs, reward, done, info)."""
        if state.done:
            raise ValueError("step: the episode is done; call reset")
        a = int(action_index)
        if not 0 <= a < act.N_MOTIONS:
            raise ValueError(f"action_index must be in [0, {act.N_MOTIONS}), got {action_index}")
        state, obs, reward, done, info = self.step_motion(state, act.MOTIONS[a], terminate)
        info["action"] = a
        return state, obs, reward, done, info

    def step_motion(self, state: State, motion, terminate: bool | int = False):
        """:meth:`step` with any motion (6,) = (dx, dy, dz m, roll, pitch, yaw rad), world frame at the tip (the
        table rows are the agent's actions; other motions serve tests and scripted policies)."""
        if state.done:
            raise ValueError("step: the episode is done; call reset")
        motion = np.asarray(motion, np.float32)
        if motion.shape != (6,) or not np.all(np.isfinite(motion)):
            raise ValueError(f"motion must be a finite (6,) vector (dx, dy, dz, roll, pitch, yaw), got {motion}")
        cfg = self.cfg
        self.restore(state)
        self.monitor.reset()
        k_ik, k_next = jax.random.split(state.key)
        terminate = bool(terminate) or state.step + 1 >= cfg.max_steps
        T = self.robot.T_world_tip(self.data)
        T_goal = np.asarray(act.apply_action(jnp.asarray(T, jnp.float32), jnp.asarray(motion)), np.float64)
        r = self._ik(T_goal, k_ik, self.robot.arm_q(self.data))
        info = {"ik_success": bool(r.success), "terminated": False, "extracted": False, "tip_before": T,
                "reached": False, "commanded_tip": T_goal}
        if not r.success:
            traj = mo.object_positions(self.data, self.info.qpos_adr)[None]
            reward, done = -1.0, True
        else:
            mv = self.movej(r.q, cfg.step_timeout)
            moves = [mv]
            info["reached"] = mv.reached
            info["tip_after_motion"] = self.robot.T_world_tip(self.data)
            done = terminate
            if terminate:
                lift, home = self.lift_and_home()
                moves += lift
                info.update(terminated=True, home_reached=home,
                            extracted=bool(self.data.xpos[self.info.body_ids[state.target]][2] > 0.2))
            traj = mo.join([x.trajectory for x in moves])
            keep = np.arange(len(state.class_ids)) != state.target
            reward = -float(mo.path_lengths(traj)[keep].sum()) + (1.0 if terminate else 0.0)
        path = state.path + mo.path_lengths(traj)
        peak = np.maximum(state.peak_speed, mo.peak_speeds(traj, self.dt))
        info.update(trajectory=traj, path_length=mo.path_lengths(traj), penetrations=self.monitor.summary(),
                    dt=self.dt)
        if done:
            keep = np.arange(len(path)) != state.target
            info["metrics"] = {"translation": float(path[keep].sum()), "max_speed": float(peak[keep].sum())}
        pos, quat = self._poses()
        tip_pos, tip_quat = self._tip()
        obs = ob.update_observation(state.obs, pos, quat, tip_pos, tip_quat)
        new = dataclasses.replace(state, physics=self._snapshot(), step=state.step + 1, done=done, path=path,
                                  peak_speed=peak, obs=obs, key=k_next)
        return new, obs, float(reward), bool(done), info

    def valid_motions(self, state: State) -> np.ndarray:
        """(486,) bool: motions whose IK (one seed, the current q) succeeds (the agent's action filter)."""
        self.restore(state)
        T = self.robot.T_world_tip(self.data)
        Ts = np.asarray(act.apply_motion_index(jnp.asarray(T, jnp.float32)[None], jnp.arange(act.N_MOTIONS)))
        r = self._ik(Ts, state.key, np.broadcast_to(self.robot.arm_q(self.data), (act.N_MOTIONS, 7)))
        return np.asarray(r.success, bool)
