"""ReorientBot's candidate reorientation poses on the table (authors' design, ``get_reorient_poses``), batched JAX.

Candidates: a 10 x 8 grid of positions over x in [0.25, 0.75] m, y in [-0.55, -0.25] m (world, end points included:
5.6 x 4.3 cm spacing) times 512 orientations = 40,960 poses. Orientation ``j`` is ``q_j = q_euler_j * q_canonical``:
the 8^3 Euler triples with every angle in {-pi + k pi/4, k = 0..7}, composed intrinsically x-y-z (``R = Rx(a) Ry(b)
Rz(c)``, the design's 'rxyz') and applied in the world frame on top of the class's canonical orientation
(``skills.reorientbot.shelf.canonical_quaternion``). The Euler grid is redundant (e.g. (a, b, c) and (a + pi, pi - b,
c + pi) are one rotation), as in the design; ``orientations="uniform"`` instead draws 512 rotations uniform on SO(3)
from ``key`` (kept fixed by the key; the design's default is the Euler grid and ignores the key).

Height: each pose is lowered until its lowest collision-hull vertex touches the table: ``z = table_z + margin -
min_v (R v)_z`` (exact for the convex hulls, where the design lowers the mesh by AABB and then closest-point distance;
margin 0, the pitcher (class 11) +3 cm: :func:`rest_margin`). The xy grid point is the object frame's origin.

Cube pre-check (the design's): a cell is kept only if an upright box of side ``s`` = the target's largest AABB
extent (object frame, from its hull vertices) and ``cube_height`` (0.5 m) tall, standing on the table at the cell,
touches none of the other pile objects. Here the other objects are given as oriented boxes (``object_boxes``: their
object-frame hull AABBs at their poses) and the test is the separating-axis test between oriented boxes
(``obb_overlap``); the design tests the box against the objects' meshes in PyBullet, which rejects fewer cells.

Public API (poses are (..., 7) = position m + quaternion w, x, y, z, world frame):
* :class:`ReorientGridParams`; :func:`grid_xy` -> (C, 2); :func:`euler_grid_quaternions` -> (n^3, 4);
* :func:`orientations` ``(canonical_quat (4,), params, key) -> (M, 4)``;
* :func:`rest_heights` ``(vertices (V, 3), quats (M, 4), table_z, margin) -> (M,)``;
* :func:`obb_overlap`, :func:`object_boxes`, :func:`cube_precheck`;
* :func:`reorient_poses` ``(vertices, canonical_quat, params, key, obstacle_T, obstacle_half) -> (poses (C*M, 7),
  valid (C*M,))``, pose index ``= cell * M + orientation``, cell ``= ix * ny + iy``. Jit with ``params`` static.
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp

from mf import geometry as geo

REST_MARGIN = {11: 0.03}  # class id -> extra height (m) when lowering onto the table (pitcher, as the design)


def rest_margin(class_id: int) -> float:
    """Height margin (m) added when a class is lowered onto the table (0 except the pitcher: 3 cm)."""
    return REST_MARGIN.get(int(class_id), 0.0)


@dataclasses.dataclass(frozen=True)
class ReorientGridParams:
    """Candidate grid (m, world). Hashable: pass it as a static argument under jit."""

    x_range: tuple[float, float] = (0.25, 0.75)
    y_range: tuple[float, float] = (-0.55, -0.25)
    nx: int = 10
    ny: int = 8
    table_z: float = 0.025
    margin: float = 0.0  # extra height above the table (see rest_margin)
    cube_height: float = 0.5  # height of the pre-check box
    angles_per_axis: int = 8  # Euler grid: angles -pi + 2 pi k / n, n^3 orientations
    orientations: str = "euler"  # "euler" (the design) | "uniform" (n_uniform draws from the key)
    n_uniform: int = 512

    def __post_init__(self):
        for name in ("x_range", "y_range"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"ReorientGridParams.{name} must be (low, high) with low <= high, got {(lo, hi)}")
        if self.nx < 1 or self.ny < 1 or self.angles_per_axis < 1 or self.n_uniform < 1:
            raise ValueError("ReorientGridParams.nx, ny, angles_per_axis and n_uniform must be >= 1")
        if self.orientations not in ("euler", "uniform"):
            raise ValueError(f"ReorientGridParams.orientations must be 'euler' or 'uniform', got {self.orientations!r}")
        if not self.cube_height > 0:
            raise ValueError(f"ReorientGridParams.cube_height must be > 0 m, got {self.cube_height}")

    @property
    def n_cells(self) -> int:
        return self.nx * self.ny

    @property
    def n_orientations(self) -> int:
        return self.angles_per_axis**3 if self.orientations == "euler" else self.n_uniform


def grid_xy(params: ReorientGridParams) -> jax.Array:
    """(nx * ny, 2) cell positions (m), cell ``ix * ny + iy``; ``linspace`` including both ends."""
    x = jnp.linspace(params.x_range[0], params.x_range[1], params.nx)
    y = jnp.linspace(params.y_range[0], params.y_range[1], params.ny)
    return jnp.stack(jnp.meshgrid(x, y, indexing="ij"), -1).reshape(-1, 2)


def euler_grid_quaternions(n: int = 8) -> jax.Array:
    """(n^3, 4) wxyz of ``Rx(a) Ry(b) Rz(c)`` for a, b, c in {-pi + 2 pi k / n}; index ``(ia * n + ib) * n + ic``."""
    a = -jnp.pi + 2 * jnp.pi * jnp.arange(n) / n
    ia, ib, ic = (g.reshape(-1) for g in jnp.meshgrid(a, a, a, indexing="ij"))
    R = geo.rot_x(ia) @ geo.rot_y(ib) @ geo.rot_z(ic)
    return geo.mat_to_quat(R)


def orientations(canonical_quat: jax.Array, params: ReorientGridParams, key: jax.Array | None = None) -> jax.Array:
    """(M, 4) candidate orientations ``q_j * canonical_quat`` (world-frame composition)."""
    chex.assert_shape(canonical_quat, (4,))
    if params.orientations == "euler":
        qe = euler_grid_quaternions(params.angles_per_axis)
    else:
        if key is None:
            raise ValueError("ReorientGridParams.orientations='uniform' needs a PRNG key")
        qe = geo.random_quat(key, (params.n_uniform,))
    return geo.quat_normalize(geo.quat_mul(qe, jnp.asarray(canonical_quat, qe.dtype)[None]))


def rest_heights(vertices: jax.Array, quats: jax.Array, table_z: float, margin: float = 0.0) -> jax.Array:
    """(M,) object-origin heights (m) at which ``vertices`` (V, 3) rotated by ``quats`` (M, 4) touch ``table_z``."""
    chex.assert_rank(vertices, 2)
    chex.assert_axis_dimension(vertices, 1, 3)
    R = geo.quat_to_mat(quats)  # (M, 3, 3)
    z = jnp.einsum("mj,vj->mv", R[:, 2, :], vertices)
    return table_z + margin - jnp.min(z, axis=1)


def obb_overlap(T_a: jax.Array, half_a: jax.Array, T_b: jax.Array, half_b: jax.Array, eps: float = 1e-6) -> jax.Array:
    """Whether oriented boxes touch or overlap (separating-axis test, 15 axes; closed boxes). Broadcasts.

    T_*: (..., 4, 4) box poses (centre + axes), half_*: (..., 3) half extents (m). Returns (...,) bool. ``eps`` is added
    to the rotation terms so near-parallel edge axes cannot report a false separation."""
    Ra, Rb = T_a[..., :3, :3], T_b[..., :3, :3]
    R = jnp.swapaxes(Ra, -1, -2) @ Rb  # B's axes in A's frame
    t = jnp.einsum("...ji,...j->...i", Ra, T_b[..., :3, 3] - T_a[..., :3, 3])  # B's centre in A's frame
    absR = jnp.abs(R) + eps
    a, b = half_a, half_b
    # A's axes
    sep = jnp.any(jnp.abs(t) > a + jnp.einsum("...ij,...j->...i", absR, b), axis=-1)
    # B's axes
    tb = jnp.einsum("...ji,...j->...i", R, t)
    sep |= jnp.any(jnp.abs(tb) > jnp.einsum("...ji,...j->...i", absR, a) + b, axis=-1)
    # cross products A_i x B_j
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            ra = a[..., i1] * absR[..., i2, j] + a[..., i2] * absR[..., i1, j]
            rb = b[..., j1] * absR[..., i, j2] + b[..., j2] * absR[..., i, j1]
            d = jnp.abs(t[..., i2] * R[..., i1, j] - t[..., i1] * R[..., i2, j])
            sep |= d > ra + rb
    return ~sep


def object_boxes(vertices: jax.Array, poses: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Oriented boxes of objects: their object-frame AABB of ``vertices`` (V, 3) at ``poses`` (B, 7).

    Returns (T (B, 4, 4), half (B, 3)). For objects of several classes, call it per class and concatenate."""
    chex.assert_axis_dimension(poses, -1, 7)
    lo, hi = jnp.min(vertices, 0), jnp.max(vertices, 0)
    T = geo.se3_from_quat_pos(poses[:, 3:], poses[:, :3])
    centre = geo.se3_apply(T, ((lo + hi) / 2)[None])
    T = T.at[:, :3, 3].set(centre)
    return T, jnp.broadcast_to((hi - lo) / 2, (poses.shape[0], 3))


def cube_precheck(
    cells_xy: jax.Array, side: jax.Array, table_z: float, height: float, box_T: jax.Array, box_half: jax.Array
) -> jax.Array:
    """(C,) True where the upright box (side x side x height m, on the table at the cell) touches no obstacle box.

    cells_xy (C, 2) m; box_T (B, 4, 4), box_half (B, 3): the other objects (B may be 0)."""
    chex.assert_axis_dimension(cells_xy, 1, 2)
    C = cells_xy.shape[0]
    if box_T.shape[0] == 0:
        return jnp.ones((C,), bool)
    T = jnp.broadcast_to(jnp.eye(4, dtype=cells_xy.dtype), (C, 4, 4))
    centre = jnp.concatenate([cells_xy, jnp.full((C, 1), table_z + height / 2, cells_xy.dtype)], 1)
    T = T.at[:, :3, 3].set(centre)
    half = jnp.stack([side / 2, side / 2, jnp.asarray(height / 2, jnp.result_type(side))])
    hit = obb_overlap(T[:, None], jnp.broadcast_to(half, (C, 1, 3)), box_T[None], box_half[None])  # (C, B)
    return ~jnp.any(hit, axis=1)


@functools.partial(jax.jit, static_argnames=("params",))
def reorient_poses(
    vertices: jax.Array,
    canonical_quat: jax.Array,
    params: ReorientGridParams,
    key: jax.Array | None = None,
    obstacle_T: jax.Array | None = None,
    obstacle_half: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Candidate reorientation poses of the target and their pre-check mask.

    vertices: (V, 3) the target's collision-hull vertices (object frame, m); canonical_quat: (4,) wxyz;
    obstacle_T / obstacle_half: (B, 4, 4) / (B, 3) boxes of the other pile objects (None: no obstacles).
    Returns poses (C * M, 7) and valid (C * M,) bool, C = nx * ny cells, M orientations (40,960 by default).
    """
    vertices = jnp.asarray(vertices, jnp.float32)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] < 1:
        raise ValueError(f"vertices must be (V, 3) hull vertices in the object frame (m), got shape {vertices.shape}")
    if jnp.shape(canonical_quat) != (4,):
        raise ValueError(f"canonical_quat must be (4,) w, x, y, z, got shape {jnp.shape(canonical_quat)}")
    if (obstacle_T is None) != (obstacle_half is None):
        raise ValueError("pass obstacle_T and obstacle_half together (or neither)")
    if obstacle_T is not None and (jnp.shape(obstacle_T)[1:] != (4, 4) or jnp.shape(obstacle_half) != (jnp.shape(obstacle_T)[0], 3)):
        raise ValueError(f"obstacles must be T (B, 4, 4) and half (B, 3), got {jnp.shape(obstacle_T)}, {jnp.shape(obstacle_half)}")
    q = orientations(jnp.asarray(canonical_quat, jnp.float32), params, key)  # (M, 4)
    z = rest_heights(vertices, q, params.table_z, params.margin)  # (M,)
    xy = grid_xy(params)  # (C, 2)
    C, M = xy.shape[0], q.shape[0]
    pos = jnp.concatenate([jnp.broadcast_to(xy[:, None], (C, M, 2)), jnp.broadcast_to(z[None, :, None], (C, M, 1))], -1)
    poses = jnp.concatenate([pos, jnp.broadcast_to(q[None], (C, M, 4))], -1).reshape(C * M, 7)
    if obstacle_T is None:
        obstacle_T, obstacle_half = jnp.zeros((0, 4, 4)), jnp.zeros((0, 3))
    side = jnp.max(jnp.max(vertices, 0) - jnp.min(vertices, 0))
    ok = cube_precheck(xy, side, params.table_z, params.cube_height, jnp.asarray(obstacle_T, jnp.float32),
                       jnp.asarray(obstacle_half, jnp.float32))
    return poses, jnp.repeat(ok, M)
