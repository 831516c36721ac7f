"""MuJoCo scene builder: floor, lights, cameras, object bodies and an optional removable open bin.

One function for everybody: :func:`build_scene` returns ``(mujoco.MjModel, SceneInfo)``;
:func:`scene_spec` returns the uncompiled ``mujoco.MjSpec`` (plus the info that does not need compiling)
for callers that want to add things (a robot, extra cameras) before compiling with :func:`compile_scene`.

Layout of the model
-------------------
* World frame: z up, floor plane at z = 0 (geom ``floor``, group 0, collides with everything).
* Object *slots*: slot ``s`` is body ``obj_{s}`` with one free joint ``obj_{s}_joint``; its body frame is
  the object's own (CAD/mesh) frame, so ``qpos[qpos_adr[s]:+7] = (pos, quat wxyz)`` is the object's world
  pose ``T_world_obj``. Several slots may hold the same class.

  - collision geoms ``obj_{s}_hull_{k}``: one convex mesh per ``ObjectClass.hulls[k]`` (MuJoCo takes the
    convex hull of the given vertices), group 3, invisible (alpha 0), contype = conaffinity = 1.
    ``collision="convex"`` instead uses ONE convex hull of all hull vertices per object (fewer meshes:
    much cheaper to compile and step in MJX, coarser for concave objects).
  - visual geom ``obj_{s}_visual`` (when ``visual=True``): the visual mesh, contype = conaffinity = 0,
    group 1, with the class texture (material ``cls{id}_mat``) when it has one, else the class rgba.
  - mass: ``ObjectClass.mass``; inertia: uniform density over the union of the hulls (computed with
    trimesh, parallel-axis combined; overlap of hulls counted twice, a small error), set explicitly on
    the body so the (possibly non-watertight) visual mesh never enters the inertia.
* Bin (``bin=BinSpec(...)``): mocap body ``bin`` with four box walls standing on the floor around an
  open square footprint (no bin floor: the ground is its floor). Remove it by moving its mocap pose
  away (``data.mocap_pos[info.bin_mocap_id] = BIN_AWAY``); mocap bodies are static, so walls never touch
  the floor, and far away they touch nothing.
* Cameras: ``top`` looks straight down at the bin centre from ``top_camera_height`` (used for pile
  visibility and contact sheets). Lights: one directional light from above plus a head light.
* Renderer size: ``visual.global.offwidth/offheight`` = ``SceneOptions.offscreen`` so
  ``mujoco.Renderer`` can render up to that size.

Solver settings (``SceneOptions``) chosen for robust piles of small rigid objects that run on both
native MuJoCo and MJX: timestep 4 ms, implicitfast integrator, Newton solver, pyramidal cones (cheaper
than elliptic in MJX, similar piles), impratio 1, condim 3 with friction (0.8, 0.005, 1e-4). They are
options, not constants.

Everything is in SI units (metres, kg, seconds); quaternions are (w, x, y, z).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np
import trimesh

BIN_AWAY = np.array([0.0, 0.0, 100.0])  # mocap position of a removed bin (m, world)
_ENUM_PREFIX = {"integrator": "INT", "solver": "SOL", "cone": "CONE"}


@dataclasses.dataclass(frozen=True)
class BinSpec:
    """Open square bin: walls around ``|x| <= half_size[0]``, ``|y| <= half_size[1]`` (inner faces), on the floor."""

    half_size: tuple[float, float] = (0.2, 0.2)  # inner half extents (m)
    height: float = 0.3  # wall height (m)
    thickness: float = 0.02  # wall thickness (m)
    center: tuple[float, float] = (0.0, 0.0)  # footprint centre in world xy (m)

    def __post_init__(self):
        if len(self.half_size) != 2 or min(self.half_size) <= 0:
            raise ValueError(f"BinSpec.half_size must be two positive numbers (m), got {self.half_size}")
        if self.height <= 0 or self.thickness <= 0:
            raise ValueError(f"BinSpec.height and thickness must be > 0 (m), got {self.height}, {self.thickness}")


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    """Physics / rendering options of a scene (SI units)."""

    timestep: float = 0.004  # s
    integrator: str = "implicitfast"  # euler | implicit | implicitfast | rk4
    solver: str = "newton"  # newton | cg | pgs
    cone: str = "pyramidal"  # pyramidal | elliptic
    iterations: int = 20
    ls_iterations: int = 10
    impratio: float = 1.0
    tolerance: float = 1e-8
    noslip_iterations: int = 0  # noslip solver passes after the main solver (0: off); stops soft-contact creep
    friction: tuple[float, float, float] = (0.8, 0.005, 1e-4)  # sliding, torsional, rolling
    condim: int = 3
    joint_damping: float = 0.0  # N s / m (and N m s / rad) on each free joint
    floor_size: float = 0.0  # half size of the floor plane (m); 0 = infinite
    offscreen: tuple[int, int] = (1280, 1024)  # max Renderer width, height (px)
    top_camera_height: float = 1.2  # m above the bin centre
    top_camera_fovy: float = 30.0  # degrees
    max_contact_points: int = -1  # MJX only: custom numeric (<0: not set)
    max_geom_pairs: int = -1  # MJX only: custom numeric (<0: not set)

    def __post_init__(self):
        if not self.timestep > 0:
            raise ValueError(f"SceneOptions.timestep must be > 0 s, got {self.timestep}")
        for name, enum, val in (
            ("integrator", mujoco.mjtIntegrator, self.integrator),
            ("solver", mujoco.mjtSolver, self.solver),
            ("cone", mujoco.mjtCone, self.cone),
        ):
            key = f"mj{_ENUM_PREFIX[name]}_{val.upper()}"
            if key not in enum.__members__:
                valid = [k.split("_", 1)[1].lower() for k in enum.__members__]
                raise ValueError(f"SceneOptions.{name}={val!r} unknown; valid: {valid}")
        if self.noslip_iterations < 0:
            raise ValueError(f"SceneOptions.noslip_iterations must be >= 0 (0: off), got {self.noslip_iterations}")
        if self.condim not in (1, 3, 4, 6):
            raise ValueError(f"SceneOptions.condim must be 1, 3, 4 or 6, got {self.condim}")


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Index maps of a compiled scene (all numpy, host side).

    slot_class_ids (S,) int32: class id in each object slot.
    body_ids (S,) int32: MuJoCo body id of slot ``s`` (body ``obj_{s}``).
    qpos_adr (S,) int32: start of the slot's 7 free-joint qpos (pos m, quat wxyz).
    dof_adr (S,) int32: start of its 6 dofs (linear m/s world frame, angular rad/s body frame).
    geom_slot (ngeom,) int32: slot of each geom (visual and collision), -1 for non-object geoms.
    geom_is_collision (ngeom,) bool: object collision (hull) geoms.
    bin_mocap_id: mocap index of the bin body (-1 if no bin); bin_body_id likewise.
    floor_geom_id: id of the floor plane geom.
    top_camera_id: id of camera ``top``.
    bin: the BinSpec or None.
    """

    slot_class_ids: np.ndarray
    body_ids: np.ndarray
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    geom_slot: np.ndarray
    geom_is_collision: np.ndarray
    bin_mocap_id: int
    bin_body_id: int
    floor_geom_id: int
    top_camera_id: int
    bin: BinSpec | None

    @property
    def n_slots(self) -> int:
        return int(len(self.slot_class_ids))


def hull_mass_properties(hulls: Sequence[np.ndarray], mass: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass (3,) and inertia tensor (3, 3) about it (kg m^2), object frame, for ``mass`` kg
    spread uniformly over the union of convex hulls (each (V, 3) vertices, m)."""
    if not mass > 0 or not np.isfinite(mass):
        raise ValueError(f"object mass must be a positive finite number (kg), got {mass}")
    if len(hulls) == 0:
        raise ValueError("object has no collision hulls")
    vols, coms, inertias = [], [], []
    for k, v in enumerate(hulls):
        v = np.asarray(v, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
            raise ValueError(f"hull {k} must be (V>=4, 3) vertices, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"hull {k} has non-finite vertices")
        h = trimesh.convex.convex_hull(v)
        vols.append(float(h.volume))
        coms.append(np.asarray(h.center_mass))
        inertias.append(np.asarray(h.moment_inertia))  # density 1, about its own COM
    vols = np.asarray(vols)
    if vols.sum() <= 1e-12:
        raise ValueError(f"collision hulls have (near) zero total volume {vols.sum():.3g} m^3")
    density = mass / vols.sum()
    com = (vols[:, None] * np.stack(coms)).sum(0) / vols.sum()
    inertia = np.zeros((3, 3))
    for vol, c, inn in zip(vols, coms, inertias):
        d = c - com
        inertia += density * inn + density * vol * (d @ d * np.eye(3) - np.outer(d, d))
    return com, inertia


def _class_meshes(spec: mujoco.MjSpec, cls, collision: str, visual: bool) -> dict:
    """Add meshes/texture/material for one class once; return their names."""
    cid = int(cls.class_id)
    names = {"hulls": [], "visual": None, "material": None}
    hulls = [np.asarray(h, dtype=np.float64) for h in cls.hulls]
    if collision == "convex":
        hulls = [np.concatenate(hulls, 0)]
    for k, v in enumerate(hulls):
        me = spec.add_mesh()
        me.name = f"cls{cid}_hull{k}"
        me.uservert = v.reshape(-1).tolist()
        me.maxhullvert = 32 if collision == "convex" else -1
        me.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        names["hulls"].append(me.name)
    if visual:
        vm = cls.visual_mesh
        me = spec.add_mesh()
        me.name = f"cls{cid}_visual"
        me.uservert = np.asarray(vm.vertices, dtype=np.float64).reshape(-1).tolist()
        me.userface = np.asarray(vm.faces, dtype=np.int32).reshape(-1).tolist()
        me.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
        uv = getattr(vm.visual, "uv", None)
        tex = getattr(cls, "texture", None)
        if tex is not None and uv is not None and len(uv) == len(vm.vertices):
            tex = np.ascontiguousarray(np.asarray(tex, dtype=np.uint8)[..., :3])
            if tex.ndim != 3:
                raise ValueError(f"class {cls.name}: texture must be (H, W, 3) uint8, got {tex.shape}")
            uv = np.asarray(uv, dtype=np.float64).copy()
            uv[:, 1] = 1.0 - uv[:, 1]  # OBJ/trimesh v points up; MuJoCo texture rows go down
            me.usertexcoord = uv.reshape(-1).tolist()
            t = spec.add_texture()
            t.name = f"cls{cid}_tex"
            t.type = mujoco.mjtTexture.mjTEXTURE_2D
            t.width, t.height, t.nchannel = tex.shape[1], tex.shape[0], 3
            t.data = tex.tobytes()
            mat = spec.add_material()
            mat.name = f"cls{cid}_mat"
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = t.name
            mat.rgba = [1.0, 1.0, 1.0, 1.0]
            names["material"] = mat.name
        names["visual"] = me.name
    return names


def scene_spec(
    classes: Sequence,
    *,
    bin: BinSpec | None = None,
    options: SceneOptions = SceneOptions(),
    visual: bool = True,
    collision: str = "hulls",
) -> tuple[mujoco.MjSpec, np.ndarray]:
    """Uncompiled scene. ``classes``: one ``ObjectClass`` per slot (repeats allowed).

    Returns (spec, slot_class_ids (S,) int32). Compile with :func:`compile_scene`.
    """
    if collision not in ("hulls", "convex"):
        raise ValueError(f"collision must be 'hulls' or 'convex', got {collision!r}")
    if not isinstance(options, SceneOptions):
        raise ValueError(f"options must be a SceneOptions, got {type(options).__name__}")
    spec = mujoco.MjSpec()
    spec.modelname = "scene"
    o = spec.option
    o.timestep = options.timestep
    o.integrator = mujoco.mjtIntegrator.__members__[f"mjINT_{options.integrator.upper()}"]
    o.solver = mujoco.mjtSolver.__members__[f"mjSOL_{options.solver.upper()}"]
    o.cone = mujoco.mjtCone.__members__[f"mjCONE_{options.cone.upper()}"]
    o.iterations = options.iterations
    o.ls_iterations = options.ls_iterations
    o.impratio = options.impratio
    o.tolerance = options.tolerance
    o.noslip_iterations = options.noslip_iterations
    spec.visual.global_.offwidth = int(options.offscreen[0])
    spec.visual.global_.offheight = int(options.offscreen[1])
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    spec.stat.extent = 1.0
    spec.stat.center = [0.0, 0.0, 0.1]
    for name, value in (("max_contact_points", options.max_contact_points), ("max_geom_pairs", options.max_geom_pairs)):
        if value >= 0:
            n = spec.add_numeric()
            n.name = name
            n.data = [float(value)]

    wb = spec.worldbody
    floor = wb.add_geom()
    floor.name = "floor"
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [options.floor_size, options.floor_size, 0.05]
    floor.rgba = [0.55, 0.55, 0.5, 1.0]
    floor.friction = list(options.friction)
    floor.condim = options.condim
    floor.group = 0
    light = wb.add_light()
    light.name = "sun"
    light.pos = [0.3, -0.3, 2.5]
    light.dir = [-0.1, 0.1, -1.0]
    light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    light.diffuse = [0.6, 0.6, 0.6]
    light.castshadow = False

    center = np.zeros(2) if bin is None else np.asarray(bin.center, dtype=np.float64)
    cam = wb.add_camera()
    cam.name = "top"
    cam.pos = [center[0], center[1], options.top_camera_height]
    cam.quat = [1.0, 0.0, 0.0, 0.0]  # looks along -z, image up = +y
    cam.fovy = options.top_camera_fovy

    if bin is not None:
        b = wb.add_body()
        b.name = "bin"
        b.mocap = True
        b.pos = [center[0], center[1], 0.0]
        hx, hy = bin.half_size
        t, h = bin.thickness, bin.height
        walls = {  # name: (pos, half sizes)
            "bin_wall_xp": ([hx + t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
            "bin_wall_xn": ([-hx - t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
            "bin_wall_yp": ([0, hy + t / 2, h / 2], [hx, t / 2, h / 2]),
            "bin_wall_yn": ([0, -hy - t / 2, h / 2], [hx, t / 2, h / 2]),
        }
        for name, (pos, size) in walls.items():
            g = b.add_geom()
            g.name = name
            g.type = mujoco.mjtGeom.mjGEOM_BOX
            g.pos = pos
            g.size = size
            g.rgba = [0.6, 0.45, 0.3, 0.6]
            g.friction = list(options.friction)
            g.condim = options.condim
            g.group = 0

    class_meshes: dict[int, dict] = {}
    slot_ids = []
    for s, cls in enumerate(classes):
        cid = int(cls.class_id)
        slot_ids.append(cid)
        if cid not in class_meshes:
            class_meshes[cid] = _class_meshes(spec, cls, collision, visual)
        names = class_meshes[cid]
        com, inertia = hull_mass_properties(cls.hulls, float(cls.mass))
        body = wb.add_body()
        body.name = f"obj_{s}"
        body.pos = [2.0 + s, 2.0, 0.5]  # placeholder; callers set qpos
        body.explicitinertial = True
        body.mass = float(cls.mass)
        body.ipos = com.tolist()
        body.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
        j = body.add_freejoint()
        j.name = f"obj_{s}_joint"
        j.damping = [options.joint_damping] * 3
        add_object_geoms(body, f"obj_{s}", names, cls, options)
    return spec, np.asarray(slot_ids, dtype=np.int32)


def add_object_geoms(body, prefix: str, names: dict, cls, options: SceneOptions) -> None:
    """Adds an object's geoms to ``body``: collision hulls ``{prefix}_hull_{k}`` (group 3, invisible, contype =
    conaffinity = 1, massless: set the body's inertia explicitly) and, when ``names["visual"]``, the visual mesh
    ``{prefix}_visual`` (group 1, no collisions). ``names``: the mesh / material names of the class in the spec."""
    for k, mesh_name in enumerate(names["hulls"]):
        g = body.add_geom()
        g.name = f"{prefix}_hull_{k}"
        g.type = mujoco.mjtGeom.mjGEOM_MESH
        g.meshname = mesh_name
        g.group = 3
        g.rgba = [0.5, 0.5, 0.5, 0.0]
        g.contype = 1
        g.conaffinity = 1
        g.condim = options.condim
        g.friction = list(options.friction)
        g.density = 0.0
        g.mass = 0.0
    if names["visual"] is not None:
        g = body.add_geom()
        g.name = f"{prefix}_visual"
        g.type = mujoco.mjtGeom.mjGEOM_MESH
        g.meshname = names["visual"]
        g.group = 1
        g.contype = 0
        g.conaffinity = 0
        g.density = 0.0
        g.mass = 0.0
        if names["material"] is not None:
            g.material = names["material"]
        else:
            g.rgba = [float(c) for c in cls.rgba]


def compile_scene(
    spec: mujoco.MjSpec, slot_class_ids: np.ndarray, bin: BinSpec | None = None
) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compile a spec from :func:`scene_spec` (possibly extended) and build its SceneInfo.

    ``bin``: the BinSpec passed to :func:`scene_spec` (recorded in the info)."""
    try:
        model = spec.compile()
    except Exception as e:  # mujoco raises ValueError with the compiler message
        raise ValueError(f"MuJoCo could not compile the scene: {e}") from e
    S = len(slot_class_ids)
    body_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"obj_{s}") for s in range(S)], np.int32)
    jnt = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"obj_{s}_joint") for s in range(S)], np.int32)
    geom_slot = np.full(model.ngeom, -1, np.int32)
    slot_of_body = {int(b): s for s, b in enumerate(body_ids)}
    for g in range(model.ngeom):
        geom_slot[g] = slot_of_body.get(int(model.geom_bodyid[g]), -1)
    geom_is_collision = (geom_slot >= 0) & (model.geom_contype > 0)
    bin_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "bin")
    bin_mocap = int(model.body_mocapid[bin_body]) if bin_body >= 0 else -1
    info = SceneInfo(
        slot_class_ids=np.asarray(slot_class_ids, np.int32),
        body_ids=body_ids,
        qpos_adr=model.jnt_qposadr[jnt].astype(np.int32) if S else np.zeros(0, np.int32),
        dof_adr=model.jnt_dofadr[jnt].astype(np.int32) if S else np.zeros(0, np.int32),
        geom_slot=geom_slot,
        geom_is_collision=geom_is_collision,
        bin_mocap_id=bin_mocap,
        bin_body_id=int(bin_body),
        floor_geom_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor"),
        top_camera_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top"),
        bin=bin,
    )
    return model, info


def build_scene(
    classes: Sequence,
    *,
    bin: BinSpec | None = None,
    options: SceneOptions = SceneOptions(),
    visual: bool = True,
    collision: str = "hulls",
) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compiled scene with one object slot per entry of ``classes`` (``ObjectClass``; repeats allowed).

    Returns (MjModel, SceneInfo). Object poses: set ``data.qpos[info.qpos_adr[s]:+7]`` (pos m, quat wxyz).
    ``visual=False`` leaves out visual meshes (physics-only model with the same qpos layout; used for MJX).
    """
    spec, slot_ids = scene_spec(classes, bin=bin, options=options, visual=visual, collision=collision)
    return compile_scene(spec, slot_ids, bin=bin)


def set_object_poses(model: mujoco.MjModel, data: mujoco.MjData, info: SceneInfo, quat: np.ndarray, pos: np.ndarray) -> None:
    """Write slot poses into ``data.qpos`` and zero their velocities.

    quat (S, 4) wxyz (normalised here), pos (S, 3) m, both world frame, one row per slot.
    """
    quat = np.asarray(quat, dtype=np.float64)
    pos = np.asarray(pos, dtype=np.float64)
    S = info.n_slots
    if quat.shape != (S, 4) or pos.shape != (S, 3):
        raise ValueError(f"expected quat (S={S}, 4) and pos (S={S}, 3), got {quat.shape} and {pos.shape}")
    if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(pos))):
        raise ValueError("object poses contain NaN/inf")
    n = np.linalg.norm(quat, axis=1, keepdims=True)
    if np.any(n < 1e-9):
        raise ValueError("object quaternion has zero norm")
    for s in range(S):
        a = info.qpos_adr[s]
        data.qpos[a : a + 3] = pos[s]
        data.qpos[a + 3 : a + 7] = quat[s] / n[s]
        d = info.dof_adr[s]
        data.qvel[d : d + 6] = 0.0
