"""ReorientBot's shelf goal: a three-compartment shelf whose top compartment holds tightly packed identical
copies of the target class, with one front-row slot left free as the goal.

Public API
----------
* :class:`ShelfParams` -- dimensions and placement (SI units).
* :func:`canonical_quaternion` ``(class_id, vertices) -> (4,)`` wxyz: the class's upright orientation.
* :func:`shelf_layout` ``(obj, face, params, key) -> ShelfLayout``: pure geometry (boards, copies, goal, pre-place).
* :func:`add_shelf_to_spec` ``(spec, layout, obj, ...) -> dict``: adds the boards, copies and a goal ghost to a
  ``mujoco.MjSpec`` (e.g. one from ``sim.scene.scene_spec``).
* ``FACES``: the goal faces, ``{"front": 0, "right": +pi/2, "left": -pi/2}`` (rad about world z).

Geometry (authors' design, ``_utils.init_place_scene``)
-------------------------------------------------------
The shelf is built in a *shelf frame* with its opening toward +x, then moved by ``T_world_shelf`` = rotation
``params.yaw`` (-90 deg) about z and translation ``params.position`` ((0, 0.7, 0.025) m, table height), so the opening
faces world -y. Compartment ``i`` (0 = bottom) is the box ``|x| <= depth/2``, ``|y| <= width/2``,
``z in [board + i (board + height), board + height + i (board + height)]`` with ``depth, width, height =
0.25, 0.6, 0.3`` m; each compartment has five boards of thickness ``board`` = 1 cm *centred* on its faces: bottom, top,
the two sides and the back (no front). The top compartment is the placement region.

Orientation of the copies: ``q_shelf = Rz(face) * q_canonical`` (face about the shelf's vertical axis applied in the
shelf frame), world ``q = q_world_shelf * q_shelf``. Canonical orientations (the design's table, in the YCB-Video
class ids): cracker (2) yaw 0, sugar (3) yaw 5 deg, mustard (5) yaw -65 deg, pitcher (11) yaw 47 deg, bleach (12)
yaw 90 deg, drill (15) roll-pitch-yaw (0, 90, 90) deg. The table assumes the YCB model frames: a standing object
has z up, the drill lies on its side with its barrel along x, chuck toward -x, handle toward -y, so the table's
drill stands on the back of its barrel, chuck up, handle toward the opening. ``sim.objects`` keeps the YCB frames
for both the ``ycb`` and the ``primitives`` set, except that the primitive drill's chuck points to +x: it is turned
180 deg about its y axis first (detected from its vertices, :func:`canonical_quaternion`).

Tiling: the object's axis-aligned bounding box (AABB, from its collision-hull vertices, in the shelf frame at that
orientation) is put in the back (-x) right (-y) corner of the region, copies follow at a pitch of the AABB extent +
``gap`` (1 cm): along +x (toward the opening) within a row, rows along +y, while the AABB stays in the region. The
copies of the front-most column (largest x index) are the candidate goals: one is chosen uniformly with ``key``;
every copy after it (in row-major order) is dropped, and the chosen one is removed: its pose is the goal. So the goal
sits in the front row, with copies behind it and on one side. Pre-place = goal shifted ``preplace_distance`` (0.3 m)
out of the opening (world -y).

Where this differs from the design (on purpose)
-----------------------------------------------
* First slot: placed analytically (AABB ``clearance`` = 2 mm from the back and side board faces, resting
  ``clearance`` above the bottom board) instead of the design's 50 x 50 x 5 grid search for the first collision-free
  pose; the grid search lands on the same corner up to its step (5 mm in x, 12 mm in y, 7.5 mm in z).
* "Inside the region" means inside the free space between the board faces shrunk by ``clearance`` (the design tests
  against the compartment box through the board centre planes, so a copy could touch the far side board). Every copy
  and the goal are therefore collision-free by construction (the hull lies in its AABB).
* Classes outside the design's table (substitutes such as 002, 010, 025, 061, and the distractor 016, which the
  design leaves at identity): :func:`canonical_quaternion` keeps the object z axis up (the YCB frame's standing
  pose, so a mug stands on its base, not on the side its handle makes longest) and turns the object about z so that
  the shorter horizontal AABB axis points toward the opening (x), the larger side face looking out.
* ``face="back"`` (180 deg, unused in the design's tasks) is not offered.
* The goal ghost is a visual-only copy of the collision hulls scaled by 0.99 about the object origin (the design uses
  the 0.99-scaled visual mesh).

Poses are ``(7,)`` = position (m, world) + quaternion (w, x, y, z).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import mujoco
import numpy as np

from mf import geometry as geo
from sim import scene as sim_scene

FACES: dict[str, float] = {"front": 0.0, "right": math.pi / 2, "left": -math.pi / 2}
CANONICAL_RPY: dict[int, tuple[float, float, float]] = {  # YCB-Video class id -> roll, pitch, yaw (rad)
    2: (0.0, 0.0, 0.0),
    3: (0.0, 0.0, math.radians(5.0)),
    5: (0.0, 0.0, math.radians(-65.0)),
    11: (0.0, 0.0, math.radians(47.0)),
    12: (0.0, 0.0, math.radians(90.0)),
    15: (0.0, math.radians(90.0), math.radians(90.0)),
}
DRILL_ID = 15
DRILL_SLAB = 0.1  # fraction of the drill's x extent compared at each end to find its chuck
BOARD_NAMES = ("bottom", "top", "side_neg", "side_pos", "back")


@dataclasses.dataclass(frozen=True)
class ShelfParams:
    """Shelf dimensions and placement (m, rad). Compartment sizes are the inner box through the board centres."""

    depth: float = 0.25  # x extent of a compartment
    width: float = 0.6  # y extent
    height: float = 0.3  # z extent
    board: float = 0.01  # board thickness
    n_compartments: int = 3
    place_compartment: int = -1  # index of the placement compartment (-1: the top one)
    clearance: float = 0.002  # gap between the first copy's AABB and the board faces
    gap: float = 0.01  # tiling pitch = AABB extent + gap
    preplace_distance: float = 0.3  # pre-place = goal moved this far out of the opening
    position: tuple[float, float, float] = (0.0, 0.7, 0.025)  # shelf-frame origin in the world
    yaw: float = -math.pi / 2  # rotation of the shelf frame about world z

    def __post_init__(self):
        for name in ("depth", "width", "height", "board", "preplace_distance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ShelfParams.{name} must be > 0 m, got {getattr(self, name)}")
        if self.clearance < 0 or self.gap < 0:
            raise ValueError(f"ShelfParams.clearance and gap must be >= 0 m, got {self.clearance}, {self.gap}")
        if self.n_compartments < 1 or not -self.n_compartments <= self.place_compartment < self.n_compartments:
            raise ValueError(
                f"ShelfParams: need n_compartments >= 1 and place_compartment in [-n, n), got "
                f"{self.n_compartments}, {self.place_compartment}"
            )
        if len(self.position) != 3:
            raise ValueError(f"ShelfParams.position must be 3 numbers (m), got {self.position}")

    @property
    def T_world_shelf(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = self.position
        return T

    def compartment_z(self, i: int) -> tuple[float, float]:
        """(bottom, top) z (m, shelf frame) of compartment ``i`` through its board centres."""
        z0 = self.board + i * (self.board + self.height)
        return z0, z0 + self.height


@dataclasses.dataclass(frozen=True)
class ShelfLayout:
    """Result of :func:`shelf_layout` (numpy, float64, world frame unless named *_shelf).

    T_world_shelf (4, 4); board_T (K, 4, 4) board box poses, board_half (K, 3) half extents (K = 5 per compartment,
    named ``board_names``); region_T (4, 4) and region_half (3,): the placement compartment's box (through the board
    centres); free_lo_shelf / free_hi_shelf (3,): its free space between the board faces minus the clearance, shelf
    frame; copy_poses (C, 7) the tiled copies left in the shelf; goal_pose (7,); preplace_pose (7,);
    quat_shelf (4,) the copies' orientation in the shelf frame; face; class_id; grid (n_x, n_y): slots per row and
    rows that fit; goal_slot (ix, iy) of the goal; candidates: how many front-column slots the goal was drawn from.
    """

    T_world_shelf: np.ndarray
    board_T: np.ndarray
    board_half: np.ndarray
    board_names: tuple
    region_T: np.ndarray
    region_half: np.ndarray
    free_lo_shelf: np.ndarray
    free_hi_shelf: np.ndarray
    copy_poses: np.ndarray
    goal_pose: np.ndarray
    preplace_pose: np.ndarray
    quat_shelf: np.ndarray
    face: str
    class_id: int
    grid: tuple
    goal_slot: tuple
    candidates: int


def object_vertices(obj) -> np.ndarray:
    """(V, 3) float64 collision-hull vertices of an ``ObjectClass`` (object frame, m)."""
    return np.concatenate([np.asarray(h, np.float64) for h in obj.hulls], 0)


def _quat_of_mat(R: np.ndarray) -> np.ndarray:
    return np.asarray(geo.mat_to_quat(np.asarray(R, np.float32)), np.float64)


def _mat_of_quat(q: np.ndarray) -> np.ndarray:
    return np.asarray(geo.quat_to_mat(np.asarray(q, np.float32)), np.float64)


def _drill_chuck_plus_x(v: np.ndarray) -> bool:
    """Whether a drill's chuck (the barrel end with the smaller y-z cross-section) lies toward object +x: the end
    slabs (``DRILL_SLAB`` of the x extent) of the vertices (V, 3) are compared by their y-z bounding-box area."""
    x = v[:, 0]
    w = DRILL_SLAB * np.ptp(x)

    def area(sel):
        s = v[sel]
        return float(np.ptp(s[:, 1]) * np.ptp(s[:, 2])) if len(s) else 0.0

    return area(x >= x.max() - w) < area(x <= x.min() + w)


def canonical_quaternion(class_id: int, vertices: np.ndarray | None = None) -> np.ndarray:
    """Upright orientation (4,) wxyz of a class, in the shelf frame before the face rotation (module doc).

    The design's table (``CANONICAL_RPY``) for the ReorientBot targets, in YCB model frames; for the drill,
    ``vertices`` (V, 3) (object frame) tell where its chuck is: a model with the chuck toward +x instead of the YCB
    frame's -x (the ``primitives`` stand-in) is first turned 180 deg about its y axis, so the chuck ends up and the
    handle toward the opening either way. Any other class needs ``vertices``: object z up (the YCB frame of a
    standing object) and the shorter horizontal AABB axis toward the opening (x)."""
    cid = int(class_id)
    v = None
    if vertices is not None:
        v = np.asarray(vertices, np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
            raise ValueError(f"vertices must be (V >= 4, 3), got {v.shape}")
    if cid in CANONICAL_RPY:
        R = np.asarray(geo.euler_to_mat(np.asarray(CANONICAL_RPY[cid], np.float32)), np.float64)
        if cid == DRILL_ID and v is not None and _drill_chuck_plus_x(v):
            R = R @ np.diag([-1.0, 1.0, -1.0])  # 180 deg about object y: chuck -> -x as in the YCB frame
        return _quat_of_mat(R)
    if v is None:
        raise ValueError(
            f"class {class_id} has no canonical orientation in the design's table (ids {sorted(CANONICAL_RPY)}); "
            "pass its vertices to derive one (object z up, yaw from its bounding box)"
        )
    ext = np.ptp(v[:, :2], axis=0)
    if ext[0] <= ext[1]:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # 90 deg about z: object y -> -x


def _board_boxes(p: ShelfParams) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Board centres (K, 3) and half extents (K, 3) in the shelf frame, and their names."""
    X, Y, Z, T = p.depth, p.width, p.height, p.board
    centres, halves, names = [], [], []
    for i in range(p.n_compartments):
        z0, z1 = p.compartment_z(i)
        zc = (z0 + z1) / 2
        parts = (
            ((0, 0, z0), (X, Y, T)),
            ((0, 0, z1), (X, Y, T)),
            ((0, -Y / 2, zc), (X, T, Z)),
            ((0, Y / 2, zc), (X, T, Z)),
            ((-X / 2, 0, zc), (T, Y, Z)),
        )
        for name, (c, e) in zip(BOARD_NAMES, parts):
            centres.append(c)
            halves.append(np.asarray(e, np.float64) / 2)
            names.append(f"c{i}_{name}")
    return np.asarray(centres, np.float64), np.asarray(halves), tuple(names)


def _pose7(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, 3], _quat_of_mat(T[:3, :3])])


def _check_face(face: str) -> float:
    if face not in FACES:
        raise ValueError(f"unknown shelf goal face {face!r}; valid faces: {', '.join(FACES)}")
    return FACES[face]


def shelf_layout(obj, face: str = "front", params: ShelfParams = ShelfParams(), key: jax.Array | None = None) -> ShelfLayout:
    """Shelf boards, tiled copies of ``obj``'s class, goal and pre-place poses (pure; see the module docstring).

    obj: an ``ObjectClass`` (uses ``class_id`` and ``hulls``). face: one of ``FACES``. key: jax PRNG key choosing the
    goal among the front-column slots (None: the last one, i.e. all front slots filled but one).
    """
    yaw_face = _check_face(face)
    if not isinstance(params, ShelfParams):
        raise ValueError(f"params must be a ShelfParams, got {type(params).__name__}")
    verts = object_vertices(obj)
    q_can = canonical_quaternion(obj.class_id, verts)
    c, s = math.cos(yaw_face), math.sin(yaw_face)
    R_face = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R_shelf = R_face @ _mat_of_quat(q_can)
    v = verts @ R_shelf.T  # object at the origin, shelf frame
    vlo, vhi = v.min(0), v.max(0)
    ext = vhi - vlo

    p = params
    k = p.place_compartment % p.n_compartments
    z0, z1 = p.compartment_z(k)
    T, cl = p.board, p.clearance
    free_lo = np.array([-p.depth / 2 + T / 2, -p.width / 2 + T / 2, z0 + T / 2]) + cl
    free_hi = np.array([p.depth / 2, p.width / 2 - T / 2, z1 - T / 2]) - np.array([0.0, cl, cl])
    room = free_hi - free_lo
    if np.any(ext > room):
        raise ValueError(
            f"class {obj.name!r} at face {face!r} does not fit the shelf compartment: its bounding box {np.round(ext, 3)} m "
            f"exceeds the free space {np.round(room, 3)} m (x depth, y width, z height); use larger ShelfParams"
        )
    pitch = ext + p.gap
    n_x = int(np.floor((room[0] - ext[0]) / pitch[0] + 1e-9)) + 1
    n_y = int(np.floor((room[1] - ext[1]) / pitch[1] + 1e-9)) + 1
    first = free_lo - vlo  # object origin of slot (0, 0): AABB min at free_lo
    slots = [(ix, iy) for iy in range(n_y) for ix in range(n_x)]  # row-major, x fastest (as the design)
    front = [j for j, (ix, _) in enumerate(slots) if ix == n_x - 1]
    pick = len(front) - 1 if key is None else int(jax.random.randint(key, (), 0, len(front)))
    stop = front[pick]

    T_ws = p.T_world_shelf
    q_ws = _quat_of_mat(T_ws[:3, :3])
    q_world = np.asarray(geo.quat_mul(q_ws.astype(np.float32), _quat_of_mat(R_shelf).astype(np.float32)), np.float64)
    q_world = q_world / np.linalg.norm(q_world)

    def world(ix, iy):
        pos = first + np.array([ix * pitch[0], iy * pitch[1], 0.0])
        return np.concatenate([T_ws[:3, :3] @ pos + T_ws[:3, 3], q_world])

    copies = np.stack([world(*slots[j]) for j in range(stop)]) if stop > 0 else np.zeros((0, 7))
    goal = world(*slots[stop])
    out_dir = T_ws[:3, :3] @ np.array([1.0, 0.0, 0.0])  # opening direction (world)
    preplace = goal.copy()
    preplace[:3] += p.preplace_distance * out_dir

    centres, halves, names = _board_boxes(p)
    board_T = np.tile(T_ws, (len(centres), 1, 1))
    board_T[:, :3, 3] = centres @ T_ws[:3, :3].T + T_ws[:3, 3]
    region_T = T_ws.copy()
    region_T[:3, 3] = T_ws[:3, :3] @ np.array([0.0, 0.0, (z0 + z1) / 2]) + T_ws[:3, 3]
    return ShelfLayout(
        T_world_shelf=T_ws,
        board_T=board_T,
        board_half=halves,
        board_names=names,
        region_T=region_T,
        region_half=np.array([p.depth, p.width, p.height]) / 2,
        free_lo_shelf=free_lo,
        free_hi_shelf=free_hi,
        copy_poses=copies,
        goal_pose=goal,
        preplace_pose=preplace,
        quat_shelf=_quat_of_mat(R_shelf),
        face=face,
        class_id=int(obj.class_id),
        grid=(n_x, n_y),
        goal_slot=slots[stop],
        candidates=len(front),
    )


def _ensure_class_meshes(spec: mujoco.MjSpec, obj, visual: bool) -> dict:
    """Mesh names of ``obj``'s class in ``spec`` (added through ``sim.scene`` when the scene has none yet)."""
    cid = int(obj.class_id)
    if spec.mesh(f"cls{cid}_hull0") is None:
        return sim_scene._class_meshes(spec, obj, "hulls", visual)
    names = {"hulls": [], "visual": None, "material": None}
    while spec.mesh(f"cls{cid}_hull{len(names['hulls'])}") is not None:
        names["hulls"].append(f"cls{cid}_hull{len(names['hulls'])}")
    if visual and spec.mesh(f"cls{cid}_visual") is not None:
        names["visual"] = f"cls{cid}_visual"
        names["material"] = f"cls{cid}_mat" if spec.material(f"cls{cid}_mat") is not None else None
    return names


def add_shelf_to_spec(
    spec: mujoco.MjSpec,
    layout: ShelfLayout,
    obj,
    *,
    free_copies: bool = False,
    ghost: bool = True,
    visual: bool = True,
    options: sim_scene.SceneOptions = sim_scene.SceneOptions(),
    rgba: Sequence[float] = (0.8, 0.8, 0.8, 1.0),
) -> dict:
    """Adds the shelf of ``layout`` to ``spec`` (uncompiled; compile with ``sim.scene.compile_scene``).

    * body ``shelf`` (static, world) with box geoms ``shelf_<board name>`` (group 0, contype = conaffinity = 1);
    * one body ``shelf_copy_{i}`` per copy with the class's hull geoms ``shelf_copy_{i}_hull_{k}`` and visual mesh
      ``shelf_copy_{i}_visual`` (``visual``), as ``sim.scene.add_object_geoms`` adds them to the scene's objects; ``free_copies``: each gets a free joint
      ``shelf_copy_{i}_joint`` (qpos0 = its layout pose) and the class mass, else it is welded to the world;
    * ``ghost``: body ``shelf_goal`` at the goal with visual-only (contype = conaffinity = 0) hulls scaled by 0.99.

    Returns {"boards": [geom names], "copies": [body names], "ghost": body name | None}. Materials follow
    ``options.friction`` / ``condim``.
    """
    if obj.class_id != layout.class_id:
        raise ValueError(f"layout is for class {layout.class_id}, got object class {obj.class_id} ({obj.name})")
    if spec.body("shelf") is not None:
        raise ValueError("spec already has a body named 'shelf': add one shelf per scene")
    wb = spec.worldbody
    shelf = wb.add_body()
    shelf.name = "shelf"
    T = layout.T_world_shelf
    shelf.pos = T[:3, 3].tolist()
    shelf.quat = _quat_of_mat(T[:3, :3]).tolist()
    Tinv = np.linalg.inv(T)
    boards = []
    for name, Tb, h in zip(layout.board_names, layout.board_T, layout.board_half):
        g = shelf.add_geom()
        g.name = f"shelf_{name}"
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.pos = (Tinv @ Tb)[:3, 3].tolist()
        g.size = h.tolist()
        g.rgba = list(rgba)
        g.friction = list(options.friction)
        g.condim = options.condim
        g.group = 0
        boards.append(g.name)

    names = _ensure_class_meshes(spec, obj, visual)
    com, inertia = sim_scene.hull_mass_properties(obj.hulls, float(obj.mass))
    copies = []
    for i, pose in enumerate(layout.copy_poses):
        b = wb.add_body()
        b.name = f"shelf_copy_{i}"
        b.pos = pose[:3].tolist()
        b.quat = pose[3:].tolist()
        if free_copies:
            b.explicitinertial = True
            b.mass = float(obj.mass)
            b.ipos = com.tolist()
            b.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
            b.add_freejoint().name = f"shelf_copy_{i}_joint"
        sim_scene.add_object_geoms(b, b.name, names, obj, options)
        copies.append(b.name)

    ghost_name = None
    if ghost:
        b = wb.add_body()
        b.name = ghost_name = "shelf_goal"
        b.pos = layout.goal_pose[:3].tolist()
        b.quat = layout.goal_pose[3:].tolist()
        for k, h in enumerate(obj.hulls):
            me = spec.add_mesh()
            me.name = f"shelf_goal_hull{k}"
            me.uservert = (0.99 * np.asarray(h, np.float64)).reshape(-1).tolist()
            g = b.add_geom()
            g.name = f"shelf_goal_{k}"
            g.type = mujoco.mjtGeom.mjGEOM_MESH
            g.meshname = me.name
            g.group = 1
            g.contype = g.conaffinity = 0
            g.density = g.mass = 0.0
            g.rgba = [1.0, 1.0, 1.0, 0.5]
    return {"boards": boards, "copies": copies, "ghost": ghost_name}
