"""SafePicking environment batched on MJX (MuJoCo Warp or MJX-JAX): B episodes stepped at once, for the DQN actors
on a GPU. Same meaning as the native reference :class:`skills.safepicking.env.PickingEnv` (module doc there).

API (Playground-like: a pytree state, a pure jit-able step)::

    benv = BatchedPickingEnv(object_set, "primitives", batch=B, copies=piles)   # impl "warp" (default) | "jax"
    state = benv.reset(piles, keys)               # B native resets on the host, loaded into the batch
    state = benv.load(native_states)              # or: native env.State records (None: an idle row)
    state, reward, done, info = benv.step(state, motion_index, terminate)       # (B,) ints / bools
    state, reward, done, info = benv.step_motion(state, motions, terminate)     # any motions (B, 6)
    valid = benv.valid_motions(state)             # (B, 486) bool, IK from the current q with one seed
    benv.step_fn / benv.valid_fn                  # the pure functions (state, ...) -> ..., to jit or vmap yourself

Model: ONE MuJoCo model for every row of the batch (MJX needs fixed shapes). It holds ``copies[c]`` object slots of
each class c of the 7-class set (:func:`slot_copies`: the most of that class any pile needs), the robot with the
suction tool and one inactive weld per slot (``sim.robot.add_suction_welds``), with the native env's scene options
(``EnvConfig.scene_options``: timestep 4 ms, the noslip passes, physics-only geoms; MuJoCo Warp runs the noslip
solver, MJX-JAX has none and leaves it out). A pile row's objects take the first free slots of their classes; unused slots are
parked on the floor 3 m away (never near the robot or the pile; left out of every metric).

Reset: the native env's reset (host: target choice, helper + wrist renders, heightmap, grasp sampling, suction
approach in native MuJoCo) gives the start state; :meth:`BatchedPickingEnv.load` copies its qpos / qvel / servo
targets into the row's slots, switches on the weld of the target slot with the native weld's relative pose
(``eq_data``, per row: a batched model field) and takes its observation and PRNG key as is.

Step (pure JAX, :meth:`step_fn`): tip pose by forward kinematics (``skills.kinematics.tip_pose``, equal to the tip
site), goal ``actions.apply_action``, IK with one seed from the current q (``kinematics.ik``, n_restarts=1, 96 %
ranges), as native. IK failure: reward -1, done, no motion. Else movej: every physics step advances the joint
reference by 1.2 rad/s x dt along unit(q_goal - ref) (the servos track it), until the reference arrived and every
joint is within 0.01 rad, or the timeout (4 s) -- ``motion.movej`` in a ``lax.while_loop`` over all rows, finished
rows frozen with ``where``. Terminate (or the last step): up to 10 lifts of +5 cm world z (orientation held, IK
failures skipped, stop once the tip is above 0.5 m) and homing, 6 s each, as ``PickingEnv.lift_and_home``; all
segments run in one ``fori_loop``, so the physics step is traced once. Per physics step the world positions of the
pile's objects (free-joint qpos) give |dp| per object: summed into the path length, |dp| / dt maxed into the peak
speed. reward = -(path length of the non-target objects in this step) + 1 on terminate. ``info`` (B,...) arrays:
``ik_success``, ``reached``, ``terminated``, ``extracted`` (target z > 0.2 m), ``home_reached``,
``path_length`` (B, 8) m of this step, ``physics_steps``, and ``translation`` / ``max_speed`` = the episode metrics of
``motion.extraction_metrics`` (summed over non-target objects: path length m, per-object peak speed m/s), final where
``done``. Rows already done are frozen (reward 0, state unchanged). The observation: current true object poses and
the tip pushed on the ee history (``observation.update_observation``); heightmap and mask are static per episode, as
in the native env and the design, so the loop needs no rendering.

State (:class:`BatchState`, a pytree): MJX Data of the B worlds, per-row weld ``eq_data``, slot of each pile row,
target row, step count, done, episode accumulators (path, peak speed per pile row), observation, PRNG keys.

Differences from native (all from the physics engine, none in the protocol):
* physics: MuJoCo Warp (or MJX-JAX) in float32 instead of MuJoCo C in float64; Warp's convex collision (GJK/EPA,
  its own contact selection, fixed contact buffers sized by ``sim.backends.WarpOptions``; an overflow raises) differs
  from MuJoCo's, so object motions after contact differ; IK success is a threshold on float32 poses of slightly
  different q, so a motion at the very edge of the 1 mm / 1 deg tolerance can flip (the agreement test measures it);
* the model has parked extra slots (needed for one model shape); they are far from everything and not measured;
* reset: the loaded rows start at time 0 (native keeps the reset's time; nothing depends on it);
* the suction is only the weld (engaged at reset, never released), as native during steps; native's contact monitor
  (``info["penetrations"]``) and the per-step trajectory array are not produced (the path and peak speed are
  accumulated instead); ``penetrations`` stay the native env's (evaluation runs on it).
Differences from the authors: the native env's (PyBullet -> MuJoCo, module doc of ``skills.safepicking.env``), and
the authors' training actors are 5 PyBullet processes, here one batch of B rows on one accelerator.
Units: m, rad, s; quaternions (w, x, y, z).
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mf import geometry as geo
from sim import backends
from sim import robot as rb
from sim import scene as scn
from sim.backends.mjx_jax import select_rows
from skills import kinematics as kin
from skills.safepicking import actions as act
from skills.safepicking import env as E
from skills.safepicking import heightmap as hmap
from skills.safepicking import observation as ob

__all__ = ["IMPLS", "BatchState", "BatchedPickingEnv", "slot_copies"]

IMPLS = ("warp", "jax")
PARK_XY = (3.0, 3.0)  # m, first parked slot; slot s at +0.5 s m in x
EXTRACTED_Z = 0.2  # m, target z that counts as extracted (as native)
_TOL = 0.01  # rad, movej arrival tolerance (motion.movej default)


def slot_copies(object_set, piles_or_n) -> dict[int, int]:
    """{class id: slots of that class in the batched model}: the most of each class that any of the ``piles``
    (an iterable of ``piles.Pile``) holds, or ``n`` of every class for an int (any pile of up to n objects fits)."""
    ids = [int(c) for c in object_set.ids]
    if isinstance(piles_or_n, (int, np.integer)):
        if piles_or_n < 1:
            raise ValueError(f"copies must be >= 1 slot per class, got {piles_or_n}")
        return {c: int(piles_or_n) for c in ids}
    need = {c: 0 for c in ids}
    for p in piles_or_n:
        for c, k in collections.Counter(int(x) for x in p.class_ids).items():
            if c not in need:
                raise ValueError(f"pile {p.index} has class {c}, not in the object set {ids}")
            need[c] = max(need[c], k)
    if not any(need.values()):
        raise ValueError("slot_copies: no piles given (pass piles or an int number of slots per class)")
    return need


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BatchState:
    """B episodes. data: MJX Data (B worlds); eq_data (B, neq, 11): per-row weld data; slots (B, 8) int32 model slot
    of each pile row (0 where absent); present (B, 8) bool; target (B,) int32 pile row of the grasped object; step (B,)
    int32 motions done; done (B,) bool (idle rows are done); path (B, 8) m and peak_speed (B, 8) m/s over the episode
    per pile row (target included); obs: batched ``observation.Observation``; key (B, 2) uint32 PRNG keys."""

    data: Any
    eq_data: jax.Array
    slots: jax.Array
    present: jax.Array
    target: jax.Array
    step: jax.Array
    done: jax.Array
    path: jax.Array
    peak_speed: jax.Array
    obs: ob.Observation
    key: jax.Array

    @property
    def batch(self) -> int:
        return int(self.done.shape[0])


class BatchedPickingEnv:
    """Batched SafePicking environment (module doc). ``object_set`` / ``set_name`` / ``cfg``: as ``PickingEnv``;
    ``batch``: rows B; ``copies``: slots per class (:func:`slot_copies` of the piles, or an int); ``impl``: "warp"
    (MuJoCo Warp, the one for piles; also on a CPU) | "jax" (MJX-JAX); ``options``: ``sim.backends`` options of that
    implementation (Warp contact buffers, XLA compiler options); ``native``: the ``PickingEnv`` used for resets
    (default: a new one)."""

    def __init__(self, object_set, set_name: str = "primitives", batch: int = 1, copies=8,
                 cfg: E.EnvConfig = E.EnvConfig(), impl: str = "warp", options=None, native: E.PickingEnv | None = None):
        if impl not in IMPLS:
            raise ValueError(f"batched env impl={impl!r} unknown; valid: {', '.join(IMPLS)} (warp: MuJoCo Warp, runs "
                             "on a CPU too; jax: MJX-JAX)")
        if batch < 1:
            raise ValueError(f"batch must be >= 1 episode, got {batch}")
        if impl == "warp":
            from sim.backends import warp as bw

            bw.require_warp("the batched SafePicking env with impl=warp")
        self.object_set, self.set_name, self.cfg, self.batch, self.impl = object_set, set_name, cfg, int(batch), impl
        self.copies = copies if isinstance(copies, dict) else slot_copies(object_set, copies)
        self.native = native or E.PickingEnv(object_set, set_name, cfg)
        self.kin = kin.make_params("i", range_fraction=cfg.range_fraction)
        self._build_model()
        self._put(options)
        self.step_fn = self._step
        self.valid_fn = self._valid
        self._step_jit = jax.jit(self._step)
        self._valid_jit = jax.jit(self._valid)

    # -- model -------------------------------------------------------------------------------------------
    def _build_model(self) -> None:
        ids = [int(c) for c in self.object_set.ids]
        slot_class = [c for c in ids for _ in range(self.copies.get(c, 0))]
        if not slot_class:
            raise ValueError("the batched model needs at least one object slot (copies are all 0)")
        self.class_first = {}
        for s, c in enumerate(slot_class):
            self.class_first.setdefault(c, s)
        classes = [self.object_set.by_id(c) for c in slot_class]
        spec, slot_ids = scn.scene_spec(classes, options=self.cfg.scene_options(), visual=False)
        rb.add_robot(spec, tool="i")
        rb.add_suction_welds(spec, [f"obj_{s}" for s in range(len(classes))])
        self.model, self.info = scn.compile_scene(spec, slot_ids)
        self.robot = rb.RobotIndex.from_model(self.model)
        self.slot_class = np.asarray(slot_class, np.int32)
        S = len(slot_class)
        self.slot_weld = np.asarray([self.robot.welds[int(b)] for b in self.info.body_ids], np.int32)
        verts = hmap.collision_hull_vertices([self.object_set.by_id(c) for c in ids])
        min_z = {c: min(float(v[:, 2].min()) for v in vs) for c, vs in zip(ids, verts)}
        park = np.zeros((S, 7))
        park[:, 0] = PARK_XY[0] + 0.5 * np.arange(S)
        park[:, 1] = PARK_XY[1]
        park[:, 2] = [-min_z[c] + 1e-3 for c in slot_class]
        park[:, 3] = 1.0
        self.park_qpos = park
        self._obj_adr = jnp.asarray(self.info.qpos_adr[:, None] + np.arange(3), jnp.int32)  # (S, 3)
        self._obj_qadr = jnp.asarray(self.info.qpos_adr[:, None] + np.arange(7), jnp.int32)  # (S, 7)
        self._arm_adr = jnp.asarray(self.robot.qpos_adr, jnp.int32)
        self._act = jnp.asarray(self.robot.actuator_ids, jnp.int32)
        self._target_body = jnp.asarray(self.info.body_ids, jnp.int32)

    def _put(self, options) -> None:
        from mujoco import mjx

        B, m = self.batch, self.model
        if self.impl == "warp":
            from sim.backends import warp as bw

            o = options or backends.WarpOptions()
            self.contacts = o.contacts_per_world(bw.n_free_bodies(m))
            self.mx = bw.put_warp_model(m, o.graph_mode)
            self._d0, self._batched = bw.make_warp_data(m, B, self.contacts, o.rows_per_contact)
        else:
            self.mx = mjx.put_model(m)
            d0 = mjx.make_data(self.mx)
            self._d0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), d0)
            self._batched = jax.tree.map(lambda x: True, d0)
        self._eq0 = np.asarray(m.eq_data, np.float32)
        self._forward = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))

    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    # -- reset (host) ------------------------------------------------------------------------------------
    def slots_of(self, class_ids) -> np.ndarray:
        """(N,) model slot of each object of a pile with these classes (k-th object of class c: c's k-th slot)."""
        seen: dict[int, int] = {}
        out = []
        for c in (int(x) for x in class_ids):
            k = seen.get(c, 0)
            if k >= self.copies.get(c, 0):
                raise ValueError(f"a pile with {k + 1} objects of class {c} does not fit the batched model "
                                 f"({self.copies.get(c, 0)} slots of that class); build it with copies=slot_copies(oset, "
                                 "piles) of all the piles it will see, or a larger int")
            seen[c] = k + 1
            out.append(self.class_first[c] + k)
        return np.asarray(out, np.int32)

    def reset(self, piles: Sequence, keys) -> BatchState:
        """Native resets of ``piles`` (B ``piles.Pile``) with ``keys`` (B PRNG keys), loaded into the batch; a
        ``env.ResetError`` of any pile propagates (callers that skip piles use :meth:`load`)."""
        if len(piles) != self.batch or len(keys) != self.batch:
            raise ValueError(f"reset takes {self.batch} piles and keys (the batch), got {len(piles)} and {len(keys)}")
        return self.load([self.native.reset(p, k)[0] for p, k in zip(piles, keys)])

    def load(self, states: Sequence[E.State | None]) -> BatchState:
        """Batch state of B native ``env.State`` records (start states of ``PickingEnv.reset``, or any later state of
        it); None rows are idle (done, parked objects, a copy of a loaded row's observation)."""
        if len(states) != self.batch:
            raise ValueError(f"load takes {self.batch} states (one per row, None = idle), got {len(states)}")
        if all(s is None for s in states):
            raise ValueError("load: every row is None; at least one episode must have reset")
        m, B, K = self.model, self.batch, ob.N_OBJECTS
        qpos = np.tile(m.qpos0, (B, 1))
        qvel = np.zeros((B, m.nv))
        warm = np.zeros((B, m.nv))
        ctrl = np.zeros((B, m.nu))
        eq = np.broadcast_to(self._eq0, (B,) + self._eq0.shape).copy()
        eq_active = np.zeros((B, m.neq), bool)
        slots, present = np.zeros((B, K), np.int32), np.zeros((B, K), bool)
        target, step, done = np.zeros(B, np.int32), np.zeros(B, np.int32), np.ones(B, bool)
        path, peak = np.zeros((B, K), np.float32), np.zeros((B, K), np.float32)
        first = next(s for s in states if s is not None)
        obs_rows, keys = [], []
        for b, s in enumerate(states):
            for a in range(len(self.info.qpos_adr)):
                qpos[b, self.info.qpos_adr[a]:self.info.qpos_adr[a] + 7] = self.park_qpos[a]
            qpos[b, self.robot.qpos_adr] = E.Q_HOME
            ctrl[b, self.robot.actuator_ids] = E.Q_HOME
            if s is None:
                obs_rows.append(first.obs)
                keys.append(np.asarray(first.key))
                continue
            nat = self.native
            nat.restore(s)
            N = len(s.class_ids)
            sl = self.slots_of(s.class_ids)
            qpos[b, self.robot.qpos_adr] = nat.data.qpos[nat.robot.qpos_adr]
            qvel[b, self.robot.dof_adr] = nat.data.qvel[nat.robot.dof_adr]
            warm[b, self.robot.dof_adr] = nat.data.qacc_warmstart[nat.robot.dof_adr]
            ctrl[b, self.robot.actuator_ids] = nat.data.ctrl[nat.robot.actuator_ids]
            for i in range(N):
                a, na = self.info.qpos_adr[sl[i]], nat.info.qpos_adr[i]
                qpos[b, a:a + 7] = nat.data.qpos[na:na + 7]
                dv, ndv = self.info.dof_adr[sl[i]], nat.info.dof_adr[i]
                qvel[b, dv:dv + 6] = nat.data.qvel[ndv:ndv + 6]
                warm[b, dv:dv + 6] = nat.data.qacc_warmstart[ndv:ndv + 6]
            w = self.slot_weld[sl[s.target]]
            eq[b, w] = s.weld
            eq_active[b, w] = True
            slots[b, :N], present[b, :N] = sl, True
            target[b], step[b], done[b] = s.target, s.step, s.done
            path[b, :N], peak[b, :N] = s.path, s.peak_speed
            obs_rows.append(s.obs)
            keys.append(np.asarray(s.key))
        d = self._d0
        f = lambda x, like: jnp.asarray(x, like.dtype)  # noqa: E731
        d = d.replace(qpos=f(qpos, d.qpos), qvel=f(qvel, d.qvel), ctrl=f(ctrl, d.ctrl),
                      eq_active=f(eq_active, d.eq_active), qacc_warmstart=f(warm, d.qacc_warmstart))
        d = self._forward(self.mx, d)  # as native restore (mj_forward): the first step starts from its kinematics
        obs = jax.tree.map(lambda *x: jnp.asarray(np.stack([np.asarray(v) for v in x])), *obs_rows)  # strong dtypes
        return BatchState(data=d, eq_data=jnp.asarray(eq), slots=jnp.asarray(slots), present=jnp.asarray(present),
                          target=jnp.asarray(target), step=jnp.asarray(step), done=jnp.asarray(done),
                          path=jnp.asarray(path), peak_speed=jnp.asarray(peak), obs=obs,
                          key=jnp.asarray(np.stack(keys)).astype(jnp.uint32))

    # -- pure functions ----------------------------------------------------------------------------------
    def _arm_q(self, d) -> jax.Array:
        return d.qpos[:, self._arm_adr]

    def _positions(self, d, slots) -> jax.Array:
        """(B, 8, 3) world positions of the pile rows' objects (slot body origins, from qpos)."""
        p = d.qpos[:, self._obj_adr]  # (B, S, 3)
        return jnp.take_along_axis(p, slots[:, :, None], axis=1)

    def _movej(self, carry, eq, q_goal, active, n_max, slots):
        """movej of the ``active`` rows to ``q_goal`` (B, 7) within ``n_max`` (B,) physics steps (module doc), welds
        ``eq`` (B, neq, 11); carry = (d, path (B, 8), peak (B, 8), steps (B,)); returns (carry, reached (B,))."""
        from mujoco import mjx

        mx, inc, dt = self.mx, self.cfg.joint_speed * self.dt, self.dt
        d, path, peak, nsteps = carry

        def body(c):
            d, ref, n, moving, reached, path, peak = c
            diff = q_goal - ref
            dist = jnp.linalg.norm(diff, axis=-1, keepdims=True)
            arrive = dist <= inc
            ref = jnp.where(arrive, q_goal, ref + inc * diff / jnp.maximum(dist, 1e-12))
            d_in = d.replace(ctrl=d.ctrl.at[:, self._act].set(ref.astype(d.ctrl.dtype)))
            p0 = self._positions(d, slots)
            d_new = jax.vmap(lambda e, dd: mjx.step(mx.replace(eq_data=e), dd))(eq, d_in)
            d = select_rows(moving, d_new, d, self._batched)
            dp = jnp.linalg.norm(self._positions(d, slots) - p0, axis=-1)  # 0 on frozen rows
            path = path + dp
            peak = jnp.maximum(peak, dp / dt)
            n = n + moving
            now = moving & arrive[:, 0] & (jnp.max(jnp.abs(self._arm_q(d) - q_goal), -1) < _TOL)
            reached = reached | now
            moving = moving & ~now & (n < n_max)
            return d, ref, n, moving, reached, path, peak

        ref0 = self._arm_q(d).astype(jnp.float32)
        B = q_goal.shape[0]
        c0 = (d, ref0, jnp.zeros(B, jnp.int32), active, jnp.zeros(B, bool), path, peak)
        d, _, n, _, reached, path, peak = jax.lax.while_loop(lambda c: jnp.any(c[3]), body, c0)
        return (d, path, peak, nsteps + n), reached

    def _step(self, state: BatchState, motions: jax.Array, terminate: jax.Array):
        """Pure step (module doc): state, motions (B, 6) (dx, dy, dz m, roll, pitch, yaw rad, world frame at the tip),
        terminate (B,) -> (state, reward (B,), done (B,), info)."""
        cfg, B = self.cfg, state.batch
        live = ~state.done
        motions = jnp.asarray(motions, jnp.float32)
        term = (jnp.asarray(terminate).astype(bool) | (state.step + 1 >= cfg.max_steps)) & live
        keys = jax.vmap(lambda k: jax.random.split(k))(state.key)
        k_ik, k_next = keys[:, 0], keys[:, 1]
        d = state.data
        q0 = self._arm_q(d).astype(jnp.float32)
        T0 = kin.tip_pose(self.kin, q0)
        r = kin.ik(self.kin, act.apply_action(T0, motions), k_ik[0], q0, n_restarts=1)
        ok = r.success & live
        n_step = int(np.ceil(cfg.step_timeout / self.dt))
        n_lift = int(np.ceil(cfg.lift_timeout / self.dt))
        q_home = jnp.asarray(E.Q_HOME, jnp.float32)
        n_seg = cfg.lift_max + 2
        zeros = jnp.zeros((B, ob.N_OBJECTS), jnp.float32)

        def segment(k, c):
            carry, lifting, reached0, home = c
            q = self._arm_q(carry[0]).astype(jnp.float32)
            T = kin.tip_pose(self.kin, q)
            lifting = lifting & ~((k >= 1) & (T[:, 2, 3] > cfg.lift_until))
            rl = kin.ik(self.kin, T.at[:, 2, 3].add(cfg.lift_dz), k_ik[0], q, n_restarts=1)
            is_lift = (k >= 1) & (k <= cfg.lift_max)
            goal = jnp.where(k == 0, r.q, jnp.where(is_lift, rl.q, q_home[None]))
            active = jnp.where(k == 0, ok, jnp.where(is_lift, lifting & rl.success, ok & term))
            n_max = jnp.where(k == 0, n_step, n_lift) * jnp.ones(B, jnp.int32)
            carry, reached = self._movej(carry, state.eq_data, goal, active, n_max, state.slots)
            reached0 = jnp.where(k == 0, reached, reached0)
            home = jnp.where(k == n_seg - 1, reached, home)
            return carry, lifting, reached0, home

        c0 = ((d, zeros, zeros, jnp.zeros(B, jnp.int32)), ok & term, jnp.zeros(B, bool), jnp.zeros(B, bool))
        (d, dpath, dpeak, nsteps), _, reached, home = jax.lax.fori_loop(0, n_seg, segment, c0)
        keep = state.present & (jnp.arange(ob.N_OBJECTS)[None] != state.target[:, None])
        reward = jnp.where(ok, -jnp.sum(jnp.where(keep, dpath, 0.0), -1) + term.astype(jnp.float32), -1.0)
        reward = jnp.where(live, reward, 0.0)
        done = state.done | (live & (~ok | term))
        path = state.path + dpath
        peak = jnp.maximum(state.peak_speed, dpeak)
        q = self._arm_q(d).astype(jnp.float32)
        T = kin.tip_pose(self.kin, q)
        pos = self._positions(d, state.slots)
        quat = jnp.take_along_axis(d.qpos[:, self._obj_qadr], state.slots[:, :, None], axis=1)[..., 3:]
        obs = ob.update_observation(state.obs, pos, quat, T[:, :3, 3], geo.mat_to_quat(T[:, :3, :3]))
        obs = select_rows(live, obs, state.obs)
        tz = jnp.take_along_axis(pos[..., 2], state.target[:, None], axis=1)[:, 0]
        info = {"ik_success": r.success, "reached": reached & ok, "terminated": term & ok,
                "extracted": term & ok & (tz > EXTRACTED_Z), "home_reached": home & term & ok, "path_length": dpath,
                "physics_steps": nsteps, "translation": jnp.sum(jnp.where(keep, path, 0.0), -1),
                "max_speed": jnp.sum(jnp.where(keep, peak, 0.0), -1)}
        new = dataclasses.replace(state, data=d, step=state.step + live, done=done, path=path, peak_speed=peak,
                                  obs=obs, key=jnp.where(live[:, None], k_next, state.key))
        return new, reward, done, info

    def _valid(self, state: BatchState) -> jax.Array:
        """(B, 486) bool: motions whose IK (one seed, the current q) succeeds."""
        q = self._arm_q(state.data).astype(jnp.float32)
        T = act.apply_motion_index(kin.tip_pose(self.kin, q)[:, None], jnp.arange(act.N_MOTIONS)[None])
        r = kin.ik(self.kin, T, state.key[0], jnp.broadcast_to(q[:, None], T.shape[:2] + (7,)), n_restarts=1)
        return r.success

    # -- host wrappers -----------------------------------------------------------------------------------
    def step_motion(self, state: BatchState, motions, terminate, jit: bool = True):
        """:meth:`step_fn` on motions (B, 6), jitted unless ``jit=False``; checks Warp's contact buffers."""
        motions = np.asarray(motions, np.float32)
        if motions.shape != (self.batch, 6) or not np.all(np.isfinite(motions)):
            raise ValueError(f"motions must be a finite ({self.batch}, 6) array (dx, dy, dz, roll, pitch, yaw), "
                             f"got shape {motions.shape}")
        term = np.broadcast_to(np.asarray(terminate).astype(bool), (self.batch,))
        out = (self._step_jit if jit else self._step)(state, jnp.asarray(motions), jnp.asarray(term))
        self._check(out[0])
        return out

    def step(self, state: BatchState, motion_index, terminate, jit: bool = True):
        """One motion per row: ``motion_index`` (B,) rows of ``actions.MOTIONS``, ``terminate`` (B,)."""
        a = np.broadcast_to(np.asarray(motion_index), (self.batch,))
        if not np.issubdtype(a.dtype, np.integer) or np.any((a < 0) | (a >= act.N_MOTIONS)):
            raise ValueError(f"motion_index must be {self.batch} ints in [0, {act.N_MOTIONS}), got {a}")
        return self.step_motion(state, act.MOTIONS[a], terminate, jit)

    def valid_motions(self, state: BatchState) -> np.ndarray:
        return np.asarray(self._valid_jit(state))

    def _check(self, state: BatchState) -> None:
        if self.impl == "warp":
            from sim.backends import warp as bw

            bw.check_buffer_overflows(state.data._impl.overflow, "episodes",
                                      f"WarpOptions(contacts=...) (now {self.contacts} contacts per world)")

    def close(self) -> None:
        self.native.close()

