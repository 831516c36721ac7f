"""Batched Panda kinematics in pure JAX: forward kinematics, damped least-squares IK, capsule collision checks.

Conventions: joint vectors ``q[..., 7]`` in rad; poses are 4x4 homogeneous matrices, ``T_world_tip`` maps
tip-frame points to the world. The kinematic chain mirrors ``sim.robot`` (same DH table and capsules), so
``tip_pose`` equals MuJoCo's ``{prefix}tip`` site pose.

IK is a projected Levenberg-Marquardt (Sugihara 2011, singularity-robust damping ``E(q) + b``) on the 6-D
tip error (position m, rotation vector rad), joints clipped to their limits after every step, run from
``n_restarts`` starts in parallel (start 0 = ``q_init`` or the mid-range, the others uniform in the limits)
and vmapped over any batch of targets. ``free_axis=True`` leaves the rotation about the tool axis free
(only the tool z axis is constrained), as used for suction grasps.

Collision checking here is pure JAX: robot capsules (links + tool + cup) against scene spheres (e.g. point
clouds with a radius), oriented boxes (capsule-box distance by a golden-section search on the convex segment-box distance) and a floor
plane; self-collision is not included (use ``skills.planning`` for native MuJoCo checks incl. self-collision).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from mf import geometry as geo
from sim import robot as rb


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KinParams:
    """Kinematic model. dh: (8, 3) (a_{i-1} m, d_i m, alpha_{i-1} rad) rows, joints 1..7 + flange;
    lower/upper: (7,) rad; T_flange_tip: (4, 4); T_world_base: (4, 4);
    cap_link: (C,) int link index (0 base .. 7, 8 flange) of each capsule; cap_p0/cap_p1: (C, 3) endpoints in
    the link frame (m); cap_r: (C,) radius (m)."""

    dh: jax.Array
    lower: jax.Array
    upper: jax.Array
    T_flange_tip: jax.Array
    T_world_base: jax.Array
    cap_link: jax.Array
    cap_p0: jax.Array
    cap_p1: jax.Array
    cap_r: jax.Array


def make_params(tool: str | rb.SuctionTool = "i", T_world_base=None, range_fraction: float = 1.0) -> KinParams:
    """KinParams for the Panda with suction tool ``tool`` and base pose ``T_world_base`` (4, 4) (default I).
    ``range_fraction`` < 1 shrinks the joint limits about their centres (e.g. 0.96 = the planning bounds)."""
    tool = rb.get_tool(tool)
    if not 0 < range_fraction <= 1:
        raise ValueError(f"range_fraction must be in (0, 1], got {range_fraction}")
    mid, half = 0.5 * (rb.JOINT_LOWER + rb.JOINT_UPPER), 0.5 * (rb.JOINT_UPPER - rb.JOINT_LOWER)
    T_wb = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=float)
    if T_wb.shape != (4, 4) or not np.all(np.isfinite(T_wb)):
        raise ValueError(f"T_world_base must be a finite (4, 4) matrix, got shape {T_wb.shape}")
    links, p0s, p1s, rs = [], [], [], []
    for link, p0, p1, r in rb.LINK_CAPSULES:
        links.append(link), p0s.append(p0), p1s.append(p1), rs.append(r)
    for p0, p1, r in tool.capsules:
        links.append(8), p0s.append(p0), p1s.append(p1), rs.append(r)
    # tube + cup sphere, expressed in the flange frame
    tip = tool.T_flange_tip
    cup_c = tip[:3, 3] - tool.cup_radius * tip[:3, 2]
    links.append(8), p0s.append(tuple(tool.capsules[-1][1])), p1s.append(tuple(cup_c)), rs.append(tool.capsules[-1][2])
    links.append(8), p0s.append(tuple(cup_c)), p1s.append(tuple(cup_c)), rs.append(tool.cup_radius)
    f = lambda x: jnp.asarray(np.asarray(x), dtype=jnp.float32)
    return KinParams(
        dh=f(rb.PANDA_DH), lower=f(mid - range_fraction * half), upper=f(mid + range_fraction * half), T_flange_tip=f(tool.T_flange_tip),
        T_world_base=f(T_wb), cap_link=jnp.asarray(links, dtype=jnp.int32), cap_p0=f(p0s), cap_p1=f(p1s), cap_r=f(rs),
    )


def _check_q(q: jax.Array) -> jax.Array:
    q = jnp.asarray(q)
    if q.ndim < 1 or q.shape[-1] != rb.NUM_JOINTS:
        raise ValueError(f"q must have shape [..., 7], got {q.shape}")
    return q.astype(jnp.float32) if not jnp.issubdtype(q.dtype, jnp.floating) else q


def _check_T(T: jax.Array, name: str) -> jax.Array:
    T = jnp.asarray(T)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape [..., 4, 4], got {T.shape}")
    return T


def _mm(A: jax.Array, B: jax.Array) -> jax.Array:
    """Small matrix product ``A[..., n, k] @ B[..., k, m]`` as a fused multiply-sum (fast for tiny matrices
    on CPU, where XLA's batched dot is slow)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def _spd_solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """Solve ``A x = b`` for symmetric positive definite ``A[..., n, n]``, ``b[..., n]`` by Gauss-Jordan
    elimination without pivoting (valid for SPD A) in a ``fori_loop`` of elementwise ops: fast for tiny
    systems batched on CPU and GPU, and small to compile."""
    n = A.shape[-1]
    M = jnp.concatenate([A, b[..., None]], axis=-1)  # [..., n, n+1]
    rows = jnp.arange(n)

    def body(k, M):
        piv = jax.lax.dynamic_index_in_dim(M, k, axis=-2, keepdims=False)  # [..., n+1] row k
        pkk = jax.lax.dynamic_index_in_dim(piv, k, axis=-1, keepdims=False)
        col = jax.lax.dynamic_index_in_dim(M, k, axis=-1, keepdims=False)  # [..., n] column k
        piv = piv / pkk[..., None]
        f = jnp.where(rows == k, 0.0, col)
        M = M - f[..., :, None] * piv[..., None, :]
        return jnp.where((rows == k)[:, None], piv[..., None, :], M)

    M = jax.lax.fori_loop(0, n, body, M)
    return M[..., :, n]


def _dh_transform(a, d, alpha, theta):
    """RotX(alpha) TransX(a) RotZ(theta) TransZ(d) as [..., 4, 4] (broadcast over theta)."""
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    z, o = jnp.zeros_like(ct), jnp.ones_like(ct)
    ca, sa, a, d = (jnp.broadcast_to(x, ct.shape) for x in (ca, sa, a, d))
    rows = [
        [ct, -st, z, a],
        [st * ca, ct * ca, -sa, -sa * d],
        [st * sa, ct * sa, ca, ca * d],
        [z, z, z, o],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def link_poses(params: KinParams, q: jax.Array) -> jax.Array:
    """World poses ``T[..., 10, 4, 4]`` of link0 (base), link1..link7, flange and tool tip for ``q[..., 7]``."""
    q = _check_q(q)
    batch = q.shape[:-1]
    T = jnp.broadcast_to(params.T_world_base.astype(q.dtype), batch + (4, 4))
    out = [T]
    for i in range(8):
        theta = q[..., i] if i < 7 else jnp.zeros(batch, q.dtype)
        a, d, alpha = params.dh[i, 0], params.dh[i, 1], params.dh[i, 2]
        T = _mm(T, _dh_transform(a, d, alpha, theta))
        out.append(T)
    out.append(_mm(T, jnp.broadcast_to(params.T_flange_tip.astype(q.dtype), T.shape)))
    return jnp.stack(out, axis=-3)


def tip_pose(params: KinParams, q: jax.Array) -> jax.Array:
    """World pose ``T_world_tip[..., 4, 4]`` of the suction cup face for ``q[..., 7]``."""
    return link_poses(params, q)[..., -1, :, :]


def flange_pose(params: KinParams, q: jax.Array) -> jax.Array:
    """World pose ``T_world_flange[..., 4, 4]`` (panda_link8) for ``q[..., 7]``."""
    return link_poses(params, q)[..., -2, :, :]


def _jacobian_from_poses(Ts: jax.Array) -> jax.Array:
    """Geometric tip Jacobian [..., 6, 7] (rows: linear m/rad, angular rad/rad; world frame) from link poses."""
    z = Ts[..., 1:8, :3, 2]  # joint axes (world), [..., 7, 3]
    p = Ts[..., 1:8, :3, 3]
    p_tip = Ts[..., -1, :3, 3]
    Jv = jnp.cross(z, p_tip[..., None, :] - p)
    return jnp.concatenate([jnp.swapaxes(Jv, -1, -2), jnp.swapaxes(z, -1, -2)], axis=-2)


def jacobian(params: KinParams, q: jax.Array) -> jax.Array:
    """Geometric Jacobian ``J[..., 6, 7]`` of the tip (linear rows first) in the world frame at ``q[..., 7]``."""
    return _jacobian_from_poses(link_poses(params, q))


def _rotvec_error(R_cur: jax.Array, R_tgt: jax.Array) -> jax.Array:
    """Rotation vector (world) of R_tgt R_cur^T, [..., 3] (cheap log map: vee part + atan2 angle)."""
    Re = _mm(R_tgt, jnp.swapaxes(R_cur, -1, -2))
    v = 0.5 * jnp.stack([Re[..., 2, 1] - Re[..., 1, 2], Re[..., 0, 2] - Re[..., 2, 0], Re[..., 1, 0] - Re[..., 0, 1]], -1)
    s = jnp.linalg.norm(v, axis=-1)
    c = 0.5 * (Re[..., 0, 0] + Re[..., 1, 1] + Re[..., 2, 2] - 1.0)
    ang = jnp.arctan2(s, c)
    scale = jnp.where(s > 1e-7, ang / jnp.maximum(s, 1e-7), 1.0)
    return v * scale[..., None]


def _axis_error(z_cur: jax.Array, z_tgt: jax.Array) -> jax.Array:
    """Rotation vector [..., 3] turning unit axis z_cur onto z_tgt (minimal rotation)."""
    v = jnp.cross(z_cur, z_tgt)
    s = jnp.linalg.norm(v, axis=-1)
    c = jnp.sum(z_cur * z_tgt, -1)
    ang = jnp.arctan2(s, c)
    scale = jnp.where(s > 1e-7, ang / jnp.maximum(s, 1e-7), 1.0)
    return v * scale[..., None]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKResult:
    """q: [..., 7] rad (best solution, within limits); success: [...] bool (pos_err <= pos_tol and
    rot_err <= rot_tol); pos_err: [...] m; rot_err: [...] rad (angle of the tool axis only if free_axis)."""

    q: jax.Array
    success: jax.Array
    pos_err: jax.Array
    rot_err: jax.Array


def pose_errors(params: KinParams, q: jax.Array, T_target: jax.Array, free_axis: bool = False):
    """(pos_err [...] m, rot_err [...] rad) of the tip at ``q[..., 7]`` vs ``T_target[..., 4, 4]``."""
    T = tip_pose(params, q)
    T_target = _check_T(T_target, "T_target")
    pos_err = jnp.linalg.norm(T[..., :3, 3] - T_target[..., :3, 3], axis=-1)
    if free_axis:
        cosang = jnp.clip(jnp.sum(T[..., :3, 2] * T_target[..., :3, 2], -1), -1.0, 1.0)
        rot_err = jnp.arccos(cosang)
    else:
        rot_err = geo.rotation_angle(_mm(jnp.swapaxes(T[..., :3, :3], -1, -2), jnp.broadcast_to(T_target[..., :3, :3], T.shape[:-2] + (3, 3))))
    return pos_err, rot_err


def _lm_solve(params: KinParams, T_target, q0, n_iters: int, free_axis: bool, max_step: float, damping: float):
    """Projected LM from a single start q0 (7,) to a single target (4, 4); returns q (7,)."""
    lower, upper = params.lower, params.upper

    def body(_, q):
        Ts = link_poses(params, q)
        T = Ts[-1]
        J = _jacobian_from_poses(Ts)
        e_p = T_target[:3, 3] - T[:3, 3]
        if free_axis:
            z = T[:3, 2]
            e_w = _axis_error(z, T_target[:3, 2])
            Jw = J[3:] - z[:, None] * jnp.sum(z[:, None] * J[3:], 0)[None, :]
            J = jnp.concatenate([J[:3], Jw], 0)
        else:
            e_w = _rotvec_error(T[:3, :3], T_target[:3, :3])
        e = jnp.concatenate([e_p, e_w])
        lam = damping * 0.5 * jnp.sum(e * e) + 1e-4  # Sugihara's singularity-robust damping E(q) + b
        eye = jnp.eye(7, dtype=q.dtype)

        def step(Jm, em):
            dq = _spd_solve(_mm(Jm.T, Jm) + lam * eye, jnp.sum(Jm * em[:, None], 0))
            return dq * jnp.minimum(1.0, max_step / (jnp.max(jnp.abs(dq)) + 1e-12))

        dq = step(J, e)
        # active set: joints that would leave their range stop at the limit, the others re-solve for the rest
        hit = (q + dq > upper) | (q + dq < lower)
        dq_lim = jnp.where(hit, jnp.clip(q + dq, lower, upper) - q, 0.0)
        e2 = e - jnp.sum(J * dq_lim[None, :], 1)
        dq2 = jnp.where(hit, dq_lim, step(J * (~hit)[None, :], e2))
        return jnp.clip(q + dq2, lower, upper)

    return jax.lax.fori_loop(0, n_iters, body, q0)


@functools.partial(
    jax.jit, static_argnames=("n_restarts", "n_iters", "free_axis", "pos_tol", "rot_tol", "max_step")
)
def ik(
    params: KinParams,
    T_target: jax.Array,
    key: jax.Array,
    q_init: jax.Array | None = None,
    *,
    n_restarts: int = 16,
    n_iters: int = 30,
    free_axis: bool = False,
    pos_tol: float = 1e-3,
    rot_tol: float = float(np.deg2rad(1.0)),
    max_step: float = 0.4,
    damping: float = 0.01,
) -> IKResult:
    """Solve IK for targets ``T_target[..., 4, 4]`` (world frame tip poses).

    q_init: optional [..., 7] (or (7,)) seed used for restart 0 (others are random in the limits); among
    successful restarts the one closest to q_init (or to the mid-range) is returned, else the one with the
    smallest error. Unreachable targets give ``success=False`` with the best effort q, never an exception.
    pos_tol (m) / rot_tol (rad): success thresholds; max_step (rad): largest joint change per iteration;
    damping: scale of the error-dependent LM damping (lambda = damping * |e|^2 / 2 + 1e-4).
    """
    T_target = _check_T(T_target, "T_target")
    if n_restarts < 1 or n_iters < 1:
        raise ValueError(f"n_restarts and n_iters must be >= 1, got {n_restarts}, {n_iters}")
    batch = T_target.shape[:-2]
    dtype = jnp.float32 if T_target.dtype != jnp.float64 else jnp.float64
    T_flat = T_target.reshape((-1, 4, 4)).astype(dtype)
    B = T_flat.shape[0]
    mid = 0.5 * (params.lower + params.upper).astype(dtype)
    if q_init is None:
        q_seed = jnp.broadcast_to(mid, (B, 7))
    else:
        q_init = _check_q(q_init).astype(dtype)
        q_seed = jnp.broadcast_to(q_init, batch + (7,)).reshape((B, 7))
        q_seed = jnp.clip(q_seed, params.lower, params.upper)
    u = jax.random.uniform(key, (B, n_restarts - 1, 7), dtype=dtype)
    q_rand = params.lower + u * (params.upper - params.lower)
    starts = jnp.concatenate([q_seed[:, None], q_rand], axis=1)  # (B, R, 7)

    solve = functools.partial(_lm_solve, params, n_iters=n_iters, free_axis=free_axis, max_step=max_step, damping=damping)
    qs = jax.vmap(lambda T, s: jax.vmap(lambda q0: solve(T, q0))(s))(T_flat, starts)  # (B, R, 7)
    pe, re = pose_errors(params, qs, T_flat[:, None], free_axis=free_axis)
    ok = (pe <= pos_tol) & (re <= rot_tol)
    dist = jnp.sum((qs - q_seed[:, None]) ** 2, -1)
    score = jnp.where(ok, dist, 1e6 + pe / pos_tol + re / rot_tol)
    best = jnp.argmin(score, axis=1)
    take = lambda x: jnp.take_along_axis(x, best[:, None, *([None] * (x.ndim - 2))], axis=1)[:, 0]
    return IKResult(
        q=take(qs).reshape(batch + (7,)),
        success=take(ok).reshape(batch),
        pos_err=take(pe).reshape(batch),
        rot_err=take(re).reshape(batch),
    )


def ik_two_stage(
    params: KinParams,
    T_target: jax.Array,
    key: jax.Array,
    q_init: jax.Array | None = None,
    *,
    first_restarts: int = 4,
    second_restarts: int = 16,
    n_iters: int = 30,
    free_axis: bool = False,
    min_bucket: int = 64,
) -> IKResult:
    """IK with adaptive restarts (host-side driver, not jittable): every target of ``T_target[B, 4, 4]`` gets
    ``first_restarts``; only the failures are re-solved with ``second_restarts`` new random starts, batched
    in a power-of-two bucket (>= min_bucket, so few distinct compiles). Same result type as ``ik``; does
    about ``first + fail_rate * second`` restarts of work per target instead of ``second``."""
    T_target = _check_T(T_target, "T_target")
    if T_target.ndim != 3:
        raise ValueError(f"ik_two_stage takes a flat batch T_target[B, 4, 4], got {T_target.shape}")
    k1, k2 = jax.random.split(key)
    r = ik(params, T_target, k1, q_init, n_restarts=first_restarts, n_iters=n_iters, free_axis=free_axis)
    bad = np.flatnonzero(~np.asarray(r.success))
    if len(bad) == 0:
        return r
    n = max(min_bucket, 1 << int(np.ceil(np.log2(len(bad)))))
    idx = np.concatenate([bad, np.full(n - len(bad), bad[0])])
    q_seed = None if q_init is None else jnp.broadcast_to(jnp.asarray(q_init), (T_target.shape[0], 7))[idx]
    r2 = ik(params, T_target[idx], k2, q_seed, n_restarts=second_restarts, n_iters=n_iters, free_axis=free_axis)
    take = jnp.asarray(bad)
    sub = jax.tree_util.tree_map(lambda x: x[: len(bad)], r2)
    better = sub.success | (~r.success[take] & (sub.pos_err < r.pos_err[take]))
    merge = lambda a, b: a.at[take].set(jnp.where(better.reshape((-1,) + (1,) * (a.ndim - 1)), b, a[take]))
    return IKResult(q=merge(r.q, sub.q), success=merge(r.success, sub.success), pos_err=merge(r.pos_err, sub.pos_err),
                    rot_err=merge(r.rot_err, sub.rot_err))


def n_chunks(n: int, batch_size: int) -> int:
    """Number of fixed-size IK calls ``ik_fixed_batch`` makes for ``n`` targets (one PRNG key each)."""
    if n < 1 or batch_size < 1:
        raise ValueError(f"need n >= 1 targets and batch_size >= 1, got {n}, {batch_size}")
    return -(-n // batch_size)


def ik_fixed_batch(params: KinParams, T_target, keys, q_init, *, batch_size: int, free_axis: bool = False) -> IKResult:
    """IK (host-side driver, not jittable) for a flat batch ``T_target[n, 4, 4]`` in chunks of exactly
    ``batch_size`` targets (the last one padded by repeating its last target and seed), so every call reuses one
    compiled ``ik`` program whatever n is. keys: one PRNG key per chunk, [n_chunks(n, batch_size), 2] (a single
    key (2,) when n <= batch_size); q_init: seed (7,) or [n, 7] rad. Returns an IKResult of numpy arrays [n, ...]."""
    T = np.asarray(T_target)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"ik_fixed_batch takes a flat batch T_target[n, 4, 4], got {T.shape}")
    n, B = len(T), int(batch_size)
    k = n_chunks(n, B)
    keys = jnp.asarray(keys)
    keys = keys[None] if keys.ndim == 1 else keys
    if len(keys) != k:
        raise ValueError(f"{n} targets in chunks of {B} need {k} PRNG keys, got {len(keys)}")
    q_seed = np.broadcast_to(np.asarray(q_init), (n, 7))
    parts = []
    for c in range(k):
        Tc, qc = T[c * B : (c + 1) * B], q_seed[c * B : (c + 1) * B]
        m = len(Tc)
        Tp = np.concatenate([Tc, np.repeat(Tc[-1:], B - m, 0)], 0).astype(np.float32)
        qp = np.concatenate([qc, np.repeat(qc[-1:], B - m, 0)], 0).astype(np.float32)
        r = ik(params, jnp.asarray(Tp), keys[c], q_init=jnp.asarray(qp), free_axis=free_axis)
        parts.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:m], r))
    return parts[0] if k == 1 else jax.tree_util.tree_map(lambda *x: np.concatenate(x, 0), *parts)


def ik_keyed_batch(params: KinParams, T_target, key, q_init, *, batch_size: int, free_axis: bool = False) -> IKResult:
    """:func:`ik_fixed_batch` with its per-chunk keys split from one PRNG ``key``
    (``jax.random.split(key, n_chunks(n, batch_size))``)."""
    keys = jax.random.split(key, n_chunks(len(T_target), batch_size))
    return ik_fixed_batch(params, np.asarray(T_target, np.float32), keys, np.asarray(q_init, np.float32),
                          batch_size=batch_size, free_axis=free_axis)


# --- collision checking (JAX) ---------------------------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SceneGeometry:
    """Obstacles in the world frame. spheres: (S, 4) (x, y, z, radius) m; box_T: (B, 4, 4) box poses;
    box_half: (B, 3) half extents m; floor_z: () height of the floor plane (use -inf for none)."""

    spheres: jax.Array
    box_T: jax.Array
    box_half: jax.Array
    floor_z: jax.Array


def make_scene(spheres=None, boxes=None, floor_z: float | None = 0.0) -> SceneGeometry:
    """Build a SceneGeometry. spheres: (S, 4) or None; boxes: list of (T (4, 4), half (3,)) or None."""
    sph = np.zeros((0, 4), np.float32) if spheres is None else np.asarray(spheres, np.float32)
    if sph.ndim != 2 or sph.shape[1] != 4:
        raise ValueError(f"spheres must have shape (S, 4), got {sph.shape}")
    if not np.all(np.isfinite(sph)) or np.any(sph[:, 3] < 0):
        raise ValueError("spheres contain NaN/inf or negative radii")
    boxes = boxes or []
    bT = np.stack([np.asarray(T, np.float32) for T, _ in boxes]) if boxes else np.zeros((0, 4, 4), np.float32)
    bh = np.stack([np.asarray(h, np.float32) for _, h in boxes]) if boxes else np.zeros((0, 3), np.float32)
    if bT.shape[1:] != (4, 4) or bh.shape[1:] != (3,) or np.any(bh < 0):
        raise ValueError(f"boxes need T (4, 4) and half extents (3,) >= 0, got {bT.shape}, {bh.shape}")
    fz = -np.inf if floor_z is None else float(floor_z)
    return SceneGeometry(jnp.asarray(sph), jnp.asarray(bT), jnp.asarray(bh), jnp.asarray(fz, jnp.float32))


def robot_capsules(params: KinParams, q: jax.Array):
    """World capsules of the robot at ``q[..., 7]``: (p0 [..., C, 3], p1 [..., C, 3], r (C,)) in m."""
    Ts = link_poses(params, q)[..., :9, :, :]  # link0..7, flange
    Tc = jnp.take(Ts, params.cap_link, axis=-3)  # [..., C, 4, 4]
    p0 = jnp.einsum("...ij,...j->...i", Tc[..., :3, :3], params.cap_p0) + Tc[..., :3, 3]
    p1 = jnp.einsum("...ij,...j->...i", Tc[..., :3, :3], params.cap_p1) + Tc[..., :3, 3]
    return p0, p1, params.cap_r


def _seg_point_dist(p0, p1, x):
    d = p1 - p0
    t = jnp.clip(jnp.sum((x - p0) * d, -1) / jnp.maximum(jnp.sum(d * d, -1), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(x - (p0 + t[..., None] * d), axis=-1)


def _seg_box_dist(p0, p1, half, n_iter: int = 20):
    """Distance between segment p0-p1 and the axis-aligned box [-half, half] (box frame), [...].

    The distance from p(t) = p0 + t (p1 - p0) to a convex box is convex in t, so a golden-section search on
    t in [0, 1] finds the minimum (interval shrinks to 0.618^n_iter of the segment length)."""
    d = p1 - p0
    g = 0.5 * (np.sqrt(5.0) - 1.0)

    def dist(t):
        x = p0 + t[..., None] * d
        return jnp.linalg.norm(x - jnp.clip(x, -half, half), axis=-1)

    shape = jnp.broadcast_shapes(p0.shape[:-1], half.shape[:-1])
    a = jnp.zeros(shape, p0.dtype)
    b = jnp.ones(shape, p0.dtype)
    c, e = b - g * (b - a), a + g * (b - a)

    def body(_, st):
        a, b, c, e, fc, fe = st
        left = fc <= fe  # minimum in [a, e]
        a2, b2 = jnp.where(left, a, c), jnp.where(left, e, b)
        c2 = jnp.where(left, b2 - g * (b2 - a2), e)
        e2 = jnp.where(left, c, a2 + g * (b2 - a2))
        t_new = jnp.where(left, c2, e2)
        f_new = dist(t_new)
        fc2 = jnp.where(left, f_new, fe)
        fe2 = jnp.where(left, fc, f_new)
        return a2, b2, c2, e2, fc2, fe2

    a, b, c, e, fc, fe = jax.lax.fori_loop(0, n_iter, body, (a, b, c, e, dist(c), dist(e)))
    return jnp.minimum(jnp.minimum(fc, fe), jnp.minimum(dist(jnp.zeros_like(a)), dist(jnp.ones_like(a))))


def collision_distance(params: KinParams, q: jax.Array, scene: SceneGeometry) -> jax.Array:
    """Smallest signed clearance [...] (m) between robot capsules at ``q[..., 7]`` and the scene
    (negative = penetration). The base link (link 0) and link 1 are not tested against the floor."""
    q = _check_q(q)
    p0, p1, r = robot_capsules(params, q)
    big = jnp.asarray(1e3, p0.dtype)
    dmin = jnp.full(q.shape[:-1], big)
    if scene.spheres.shape[0] > 0:
        c, rs = scene.spheres[:, :3], scene.spheres[:, 3]
        ds = _seg_point_dist(p0[..., :, None, :], p1[..., :, None, :], c) - r[:, None] - rs
        dmin = jnp.minimum(dmin, jnp.min(ds, axis=(-1, -2)))
    if scene.box_T.shape[0] > 0:
        R, t = scene.box_T[:, :3, :3], scene.box_T[:, :3, 3]
        to_box = lambda p: jnp.einsum("bji,...cbj->...cbi", R, p[..., :, None, :] - t)
        db = _seg_box_dist(to_box(p0), to_box(p1), scene.box_half) - r[:, None]
        dmin = jnp.minimum(dmin, jnp.min(db, axis=(-1, -2)))
    low = jnp.minimum(p0[..., 2], p1[..., 2]) - r - scene.floor_z
    low = jnp.where(params.cap_link >= 2, low, big)
    return jnp.minimum(dmin, jnp.min(low, -1))


def in_collision(params: KinParams, q: jax.Array, scene: SceneGeometry, margin: float = 0.0) -> jax.Array:
    """Bool [...]: robot at ``q[..., 7]`` is closer than ``margin`` (m) to the scene (see collision_distance)."""
    return collision_distance(params, q, scene) < margin


def within_limits(params: KinParams, q: jax.Array, tol: float = 1e-6) -> jax.Array:
    """Bool [...]: every joint of ``q[..., 7]`` is within its limits (rad, tolerance tol)."""
    q = _check_q(q)
    return jnp.all((q >= params.lower - tol) & (q <= params.upper + tol), axis=-1)
