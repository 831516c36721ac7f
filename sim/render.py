"""Headless RGB / depth / instance-segmentation rendering of a MuJoCo scene from a pinhole camera.

One :class:`Renderer` owns one OpenGL context (EGL or OSMesa, picked by ``MUJOCO_GL``; default ``egl``) and
is reused for every frame of a worker, so the per-frame cost is two rasterisation passes:

1. colour pass -> ``rgb`` (H, W, 3) uint8 and the depth buffer -> ``depth`` (H, W) float32, metres along
   the optical axis (camera-frame z), NaN where no geometry is hit;
2. segmentation pass (MuJoCo ``mjRND_SEGMENT``) -> ``geom_id`` (H, W) int32 MjModel geom id, -1 for
   background.

The camera is given as OpenCV intrinsics ``K`` (3, 3) and pose ``T_world_cam`` (4, 4) (see
``sim.cameras``): the OpenGL frustum is built from K exactly (any fx, fy, cx, cy), so back-projecting the
depth through K lands on the rendered surfaces (tested). Only geoms in ``geom_groups`` are drawn (visual
geoms; scenes put collision hulls in group 3).

Depth is read from MuJoCo's reversed-z float depth buffer and linearised with the frustum's near/far
planes (the formula of ``mujoco.Renderer``), so it is metric up to float32 rounding. Multisampling is off
for our context: with MSAA the resolved depth is one sample's, 1/8 and 3/8 px off the pixel centre (mm errors
on slanted surfaces), and segmentation colours blend at edges. Floor reflections, sky box, fog and haze are
off, so colour and depth show only real surfaces.

:class:`ObjectSceneRenderer` renders piles of an object set with one model (one slot per class) and one GL
context for any number of piles, and produces dataset frames (MoreFusion layout) including per-frame
visibility = visible pixels / pixels of the object rendered alone from the same camera
(:meth:`Renderer.alone_pixel_counts`: one segmentation pass per visible object, reading back only the
object's projected bounding box).

Set ``MUJOCO_GL`` (``egl`` or ``osmesa``) before anything imports ``mujoco``; this module sets ``egl`` as a
default only if it is imported first.
"""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from sim import cameras  # noqa: E402

_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)


@dataclasses.dataclass(frozen=True)
class RenderOutput:
    """One rendered view. Fields not requested are None."""

    rgb: np.ndarray | None  # (H, W, 3) uint8
    depth: np.ndarray | None  # (H, W) float32 metres (camera z), NaN = nothing hit
    geom_id: np.ndarray | None  # (H, W) int32 MjModel geom id, -1 = background


def geom_instance_map(model: mujoco.MjModel, body_prefix: str = "obj_", groups=(0, 1, 2)) -> np.ndarray:
    """Instance id per geom (ngeom,) int32: geoms (in ``groups``) of body ``f"{body_prefix}{k}"`` -> k + 1.

    Every other geom (floor, bin, robot, collision-only groups) maps to 0 (background).
    """
    out = np.zeros(model.ngeom, np.int32)
    groups = set(int(g) for g in groups)
    for g in range(model.ngeom):
        body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g])) or ""
        if body.startswith(body_prefix) and int(model.geom_group[g]) in groups:
            suffix = body[len(body_prefix):]
            if suffix.isdigit():
                out[g] = int(suffix) + 1
    return out


def label_from_geoms(geom_id: np.ndarray, geom_to_label: np.ndarray) -> np.ndarray:
    """Map a geom-id image (H, W) int32 (-1 = background) through ``geom_to_label`` (ngeom,) -> (H, W) int32."""
    geom_id = np.asarray(geom_id)
    geom_to_label = np.asarray(geom_to_label)
    if geom_id.ndim != 2:
        raise ValueError(f"geom_id must be (H, W), got shape {geom_id.shape}")
    if geom_to_label.ndim != 1:
        raise ValueError(f"geom_to_label must be (ngeom,), got shape {geom_to_label.shape}")
    if geom_id.size and geom_id.max() >= len(geom_to_label):
        raise ValueError(f"geom id {geom_id.max()} out of range for a map of {len(geom_to_label)} geoms")
    lut = np.concatenate([np.zeros(1, np.int32), geom_to_label.astype(np.int32)])
    return lut[geom_id + 1]


class Renderer:
    """Reusable headless renderer for one MjModel.

    Args:
      model: the MjModel (its ``vis.global_.offwidth/offheight`` are raised to the image size if smaller;
        that field only sizes the offscreen buffer).
      width, height: image size in pixels (default 640 x 480).
      geom_groups: geom groups that are drawn (default visual groups 0, 1, 2).
      znear, zfar: clipping planes in metres; depth beyond ``zfar`` reads as NaN.
      max_geom: capacity of the MjvScene.
      shadows: draw shadows in the colour pass (no effect on depth / segmentation).

    Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        width: int = 640,
        height: int = 480,
        *,
        geom_groups=(0, 1, 2),
        znear: float = 0.01,
        zfar: float = 10.0,
        max_geom: int = 10000,
        shadows: bool = True,
    ):
        if not isinstance(model, mujoco.MjModel):
            raise ValueError(f"model must be a mujoco.MjModel, got {type(model).__name__}")
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"image size must be positive, got {width} x {height}")
        if not (0 < znear < zfar):
            raise ValueError(f"need 0 < znear < zfar, got znear={znear}, zfar={zfar}")
        from mujoco.rendering.classic import gl_context

        self.model = model
        self.width, self.height = int(width), int(height)
        self.znear, self.zfar = float(znear), float(zfar)
        if model.vis.global_.offwidth < self.width:
            model.vis.global_.offwidth = self.width
        if model.vis.global_.offheight < self.height:
            model.vis.global_.offheight = self.height
        self._gl = None
        self._ctx = None
        self._gl = gl_context.GLContext(self.width, self.height)
        self._gl.make_current()
        # No multisampling: with MSAA the resolved depth is one sample's (off the pixel centre by 1/8 and 3/8
        # px, i.e. mm-level errors on slanted surfaces) and segmentation id colours get blended at edges.
        samples = int(model.vis.quality.offsamples)
        model.vis.quality.offsamples = 0
        try:
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        finally:
            model.vis.quality.offsamples = samples
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        for g in geom_groups:
            if not 0 <= int(g) < len(self._opt.geomgroup):
                raise ValueError(f"geom group {g} out of range 0..{len(self._opt.geomgroup) - 1}")
            self._opt.geomgroup[int(g)] = 1
        self._opt.sitegroup[:] = 0  # no sites
        self._cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(model, self._cam)
        self._shadows = bool(shadows)
        # no floor reflections (they would draw mirrored geometry), sky box, fog or haze: colour and depth
        # then show only the real surfaces
        for flag in ("mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG", "mjRND_HAZE"):
            self._scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        self._rgb_buf = np.empty((self.height, self.width, 3), np.uint8)
        self._seg_buf = np.empty((self.height, self.width, 3), np.uint8)
        self._depth_buf = np.empty((self.height, self.width), np.float32)

    # -- lifecycle -------------------------------------------------------------------------------------
    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass

    # -- camera ----------------------------------------------------------------------------------------
    def _set_camera(self, K: np.ndarray, T_world_cam: np.ndarray, window=None) -> None:
        """Scene camera = pinhole K at T_world_cam; ``window`` (y0, x0, y1, x1): frustum of that sub-image
        only (rendered into a viewport of its size at the framebuffer origin)."""
        pos, fwd, up = cameras.gl_camera_from_pose(T_world_cam)
        n, f = self.znear, self.zfar
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        W, H = self.width, self.height
        if window is not None:
            y0, x0, y1, x1 = window
            cx, cy, W, H = cx - x0, cy - y0, x1 - x0, y1 - y0
        # image-plane extent at the near plane; pixel (u, v) covers [u - 0.5, u + 0.5]
        left = -(cx + 0.5) / fx * n
        right = (W - 0.5 - cx) / fx * n
        top = (cy + 0.5) / fy * n  # OpenGL y up = image row 0
        bottom = -(H - 0.5 - cy) / fy * n
        for cam in (self._scene.camera[0], self._scene.camera[1]):
            cam.pos[:] = pos
            cam.forward[:] = fwd
            cam.up[:] = up
            cam.frustum_near = n
            cam.frustum_far = f
            cam.frustum_top = top
            cam.frustum_bottom = bottom
            cam.frustum_center = 0.5 * (left + right)
            cam.frustum_width = 0.5 * (right - left)
            cam.orthographic = 0
        self._scene.enabletransform = 0

    def _linear_depth(self, raw: np.ndarray) -> np.ndarray:
        """Reversed-z buffer value in [0, 1] (0 = far) -> metres; NaN where nothing was drawn."""
        zn, zf = np.float32(self.znear), np.float32(self.zfar)
        c = -(zf + zn) / (zf - zn)
        d = -(np.float32(2) * zf * zn) / (zf - zn)
        c = np.float32(-0.5) * c - np.float32(0.5)
        d = np.float32(-0.5) * d
        raw64 = raw.astype(np.float64)
        with np.errstate(divide="ignore"):
            z = (d / (raw64 + c)).astype(np.float32)
        z[raw <= 0.0] = np.nan
        z[z >= zf * (1 - 1e-6)] = np.nan
        return z

    def _update(self, data: mujoco.MjData) -> None:
        if self._ctx is None:
            raise RuntimeError("Renderer was closed")
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)

    def _seg_render(self) -> None:
        """Segmentation pass into ``self._seg_buf`` (bottom-up rows, colour = scene geom index + 1)."""
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._seg_buf, None, self._rect, self._ctx)
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0

    def _seg_pass(self) -> np.ndarray:
        self._seg_render()
        ng = self._scene.ngeom
        lut = np.full(ng + 2, -1, np.int32)
        geoms = self._scene.geoms
        for i in range(ng):
            g = geoms[i]
            if g.segid >= 0 and g.objtype == _GEOM:
                lut[g.segid + 1] = g.objid
        if ng + 1 < 256:  # ids fit in the red channel: skip the 24-bit decode
            segid = self._seg_buf[..., 0]
        else:
            seg = self._seg_buf.astype(np.int32)
            segid = np.minimum(seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16), ng + 1)
        return np.flipud(lut[segid])

    def _isolate(self, data, K, T, geom_sets, fn):
        """Call ``fn()`` once per geom set with every other scene geom moved behind the camera."""
        self._update(data)
        self._set_camera(K, T)
        geoms = self._scene.geoms
        ng = self._scene.ngeom
        objid = np.array([geoms[i].objid if geoms[i].objtype == _GEOM else -1 for i in range(ng)], np.int64)
        saved_pos = [geoms[i].pos.copy() for i in range(ng)]
        far = np.asarray(self._scene.camera[0].pos, np.float64) - 1e3 * np.asarray(self._scene.camera[0].forward)
        out = []
        try:
            for gset in geom_sets:
                keep = np.isin(objid, np.asarray(gset, np.int64))
                for i in range(ng):
                    geoms[i].pos[:] = saved_pos[i] if keep[i] else far  # behind the camera: clipped
                out.append(fn(gset))
        finally:
            for i in range(ng):
                geoms[i].pos[:] = saved_pos[i]
        return out

    # -- public ----------------------------------------------------------------------------------------
    def render(
        self,
        data: mujoco.MjData,
        K,
        T_world_cam,
        *,
        rgb: bool = True,
        depth: bool = True,
        segmentation: bool = True,
        allow_empty: bool = False,
    ) -> RenderOutput:
        """Render ``data`` (after ``mj_forward``/``mj_kinematics``) from camera ``K`` (3, 3), ``T_world_cam`` (4, 4).

        Raises ValueError on a bad K / pose, and when the camera sees nothing at all (depth all NaN) unless
        ``allow_empty``.
        """
        K = cameras.check_K(K)
        T = cameras.check_pose(T_world_cam)
        if not (rgb or depth or segmentation):
            raise ValueError("render: nothing requested (rgb, depth and segmentation all False)")
        self._update(data)
        self._set_camera(K, T)
        flags = self._scene.flags
        out_rgb = out_depth = out_geom = None
        if rgb or depth:
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self._shadows and rgb)
            mujoco.mjr_render(self._rect, self._scene, self._ctx)
            mujoco.mjr_readPixels(self._rgb_buf if rgb else None, self._depth_buf if depth else None, self._rect, self._ctx)
            if rgb:
                out_rgb = np.flipud(self._rgb_buf).copy()
            if depth:
                out_depth = self._linear_depth(np.flipud(self._depth_buf))
        if segmentation:
            out_geom = self._seg_pass()
        if not allow_empty:
            empty = np.all(np.isnan(out_depth)) if out_depth is not None else (
                np.all(out_geom < 0) if out_geom is not None else False)
            if empty:
                raise ValueError("camera sees nothing: no geometry inside the view frustum")
        return RenderOutput(rgb=out_rgb, depth=out_depth, geom_id=out_geom)

    def render_alone(self, data: mujoco.MjData, K, T_world_cam, geom_sets) -> list[np.ndarray]:
        """Silhouettes of geom subsets, each rendered with every other geom removed.

        ``geom_sets``: sequence of integer arrays of MjModel geom ids. Returns one (H, W) bool mask per set:
        pixels where a geom of the set would be seen if it were alone in the scene.
        """
        K = cameras.check_K(K)
        T = cameras.check_pose(T_world_cam)
        return self._isolate(data, K, T, geom_sets, lambda gset: np.isin(self._seg_pass(), np.asarray(gset, np.int64)))

    def alone_pixel_counts(self, data: mujoco.MjData, K, T_world_cam, geom_sets, boxes=None) -> np.ndarray:
        """(len(geom_sets),) int64: pixel count of each geom set rendered alone (= ``render_alone`` mask sums,
        without decoding the ids; used for visibility = visible pixels / alone pixels).

        ``boxes``: optional (len(geom_sets), 4) int image boxes (y0, x0, y1, x1), exclusive ends, known to
        contain each set's silhouette; only that window is rasterised and read back (its own frustum, same
        pixel grid; counts agree with the full image up to rasterisation rounding at silhouette edges).
        """
        K = cameras.check_K(K)
        T = cameras.check_pose(T_world_cam)
        if boxes is not None:
            boxes = np.asarray(boxes, np.int64)
            if boxes.shape != (len(geom_sets), 4):
                raise ValueError(f"boxes must be ({len(geom_sets)}, 4), got {boxes.shape}")
        it = iter(range(len(geom_sets)))

        def count(_):
            k = next(it)
            rect, buf = self._rect, self._seg_buf
            if boxes is not None:
                y0, x0, y1, x1 = (int(v) for v in boxes[k])
                y0, x0, y1, x1 = max(y0, 0), max(x0, 0), min(y1, self.height), min(x1, self.width)
                if y1 <= y0 or x1 <= x0:
                    return 0
                # render just this window: its own frustum into a viewport of its size
                self._set_camera(K, T, window=(y0, x0, y1, x1))
                rect = mujoco.MjrRect(0, 0, x1 - x0, y1 - y0)
                buf = np.empty((y1 - y0, x1 - x0, 3), np.uint8)
            flags = self._scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            mujoco.mjr_render(rect, self._scene, self._ctx)
            mujoco.mjr_readPixels(buf, None, rect, self._ctx)
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
            if self._scene.ngeom + 1 < 256:  # ids fit in the red channel
                return int(np.count_nonzero(buf[..., 0]))
            return int(np.count_nonzero(buf.reshape(-1, 3).max(axis=1)))

        return np.asarray(self._isolate(data, K, T, geom_sets, count), np.int64)


def projected_box(K, T_cam_obj, corners_obj, width: int, height: int, pad: int = 2):
    """Image box (y0, x0, y1, x1) containing the projection of an object whose bounding-box corners are
    ``corners_obj`` (8, 3) (object frame) at pose ``T_cam_obj`` (4, 4); the whole image if any corner is
    not in front of the camera."""
    corners_obj = np.asarray(corners_obj, np.float64)
    T_cam_obj = np.asarray(T_cam_obj, np.float64)
    if corners_obj.ndim != 2 or corners_obj.shape[1] != 3 or T_cam_obj.shape != (4, 4):
        raise ValueError(f"need corners (M, 3) and T_cam_obj (4, 4), got {corners_obj.shape} and {T_cam_obj.shape}")
    p = corners_obj @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    if np.any(p[:, 2] <= 1e-6):
        return (0, 0, height, width)
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    return (int(np.floor(v.min())) - pad, int(np.floor(u.min())) - pad, int(np.ceil(v.max())) + 1 + pad,
            int(np.ceil(u.max())) + 1 + pad)


def depth_to_points(depth: np.ndarray, K) -> np.ndarray:
    """Back-project depth (H, W) metres (NaN = missing) through K (3, 3) -> camera-frame points (H, W, 3), NaN
    where depth is NaN. numpy twin of ``mf.geometry.depth_to_points`` for host-side data code."""
    depth = np.asarray(depth)
    K = cameras.check_K(K)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W]
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=-1).astype(np.float32)


# ------------------------------------------------------------------------------------------------------
# object scenes: one model with one slot per class of an object set, re-posed for every pile
# ------------------------------------------------------------------------------------------------------

PARK_FAR = np.array([100.0, 100.0, 0.5])  # world position (m) of unused slots: far outside every view


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


class ObjectSceneRenderer:
    """Renders piles of one object set with ONE model and ONE GL context for any number of piles.

    The model (``sim.scene.build_scene(object_set.classes, bin=None)``) has one slot per class; a pile
    puts its objects (distinct classes) into their class's slot and parks the other slots at
    ``PARK_FAR``. So a worker builds the model/textures once and each frame costs only the render passes.

    Instance ids are 1..N in the order of the pile's objects (0 = background).
    """

    def __init__(self, object_set, width: int = 640, height: int = 480, *, znear: float = 0.01, zfar: float = 10.0,
                 shadows: bool = True):
        from sim import scene as scn

        if object_set is None or len(object_set.classes) == 0:
            raise ValueError("object set is empty")
        self.object_set = object_set
        self.model, self.info = scn.build_scene(object_set.classes, bin=None, visual=True)
        self.data = mujoco.MjData(self.model)
        self.slot_of_class = {int(c.class_id): s for s, c in enumerate(object_set.classes)}
        self.renderer = Renderer(self.model, width, height, znear=znear, zfar=zfar, shadows=shadows)
        self.width, self.height = self.renderer.width, self.renderer.height
        vis = (self.info.geom_slot >= 0) & ~self.info.geom_is_collision & (self.model.geom_group < 3)
        self._visual_geoms_of_slot = [np.nonzero(vis & (self.info.geom_slot == s))[0] for s in range(self.info.n_slots)]
        self._corners = {}  # class id -> (8, 3) visual-mesh bounding-box corners, object frame
        for c in object_set.classes:
            lo, hi = np.asarray(c.visual_mesh.bounds, np.float64)
            self._corners[int(c.class_id)] = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self.class_ids = np.zeros(0, np.int32)
        self.T_world_obj = np.zeros((0, 4, 4))
        self._geom_instance = np.zeros(self.model.ngeom, np.int32)

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def set_objects(self, class_ids, T_world_obj) -> None:
        """Pose a pile: class_ids (N,) int (distinct, in the set), T_world_obj (N, 4, 4) object-to-world."""
        class_ids = np.asarray(class_ids).astype(np.int64)
        T = np.asarray(T_world_obj, dtype=np.float64)
        N = len(class_ids)
        if class_ids.ndim != 1 or T.shape != (N, 4, 4):
            raise ValueError(f"need class_ids (N,) and T_world_obj (N, 4, 4), got {class_ids.shape} and {T.shape}")
        if len(set(class_ids.tolist())) != N:
            raise ValueError(f"a pile holds distinct classes, got class ids {class_ids.tolist()}")
        unknown = [int(c) for c in class_ids if int(c) not in self.slot_of_class]
        if unknown:
            raise ValueError(f"class ids {unknown} are not in object set {self.object_set.name!r} (ids {list(self.slot_of_class)})")
        for i in range(N):
            cameras.check_pose(T[i], f"T_world_obj[{i}]")
        d, info = self.data, self.info
        d.qpos[:] = 0
        d.qvel[:] = 0
        for s in range(info.n_slots):  # park everything
            a = info.qpos_adr[s]
            d.qpos[a : a + 3] = PARK_FAR + np.array([3.0 * s, 0.0, 0.0])
            d.qpos[a + 3 : a + 7] = [1, 0, 0, 0]
        gi = np.zeros(self.model.ngeom, np.int32)
        for i, (c, Ti) in enumerate(zip(class_ids, T)):
            s = self.slot_of_class[int(c)]
            a = info.qpos_adr[s]
            d.qpos[a : a + 3] = Ti[:3, 3]
            d.qpos[a + 3 : a + 7] = _mat_to_quat(Ti[:3, :3])
            gi[self._visual_geoms_of_slot[s]] = i + 1
        mujoco.mj_kinematics(self.model, d)
        self.class_ids = class_ids.astype(np.int32)
        self.T_world_obj = T.copy()
        self._geom_instance = gi

    def render_frame(self, K, T_world_cam, *, visibility: bool = True) -> dict[str, np.ndarray]:
        """One frame of the current pile in the MoreFusion layout (see ``mf.data.FRAME_SCHEMA``).

        rgb (H,W,3) uint8; depth (H,W) float32 m NaN; instance_label / class_label (H,W) int32 (0 = bg);
        intrinsic_matrix (3,3); T_cam2world (4,4) (OpenCV camera); Ts_cad2cam (N,4,4); instance_ids (N,)
        int32 = 1..N; class_ids (N,) int32; visibility (N,) float32 = visible pixels / pixels when the
        object is rendered alone from this camera (0 when fully hidden or out of view; NaN if
        ``visibility=False``).
        """
        K = cameras.check_K(K)
        T = cameras.check_pose(T_world_cam, "T_world_cam")
        out = self.renderer.render(self.data, K, T)
        inst = label_from_geoms(out.geom_id, self._geom_instance)
        N = len(self.class_ids)
        cls_lut = np.concatenate([[0], self.class_ids]).astype(np.int32)
        counts = np.bincount(inst.ravel(), minlength=N + 1)[1:]
        vis = np.full(N, np.nan, np.float32)
        if visibility:
            vis[:] = 0.0
            todo = [i for i in range(N) if counts[i] > 0]  # invisible objects have visibility 0 anyway
            if todo:
                sets = [self._visual_geoms_of_slot[self.slot_of_class[int(self.class_ids[i])]] for i in todo]
                T_cam_world = np.linalg.inv(T)
                boxes = [projected_box(K, T_cam_world @ self.T_world_obj[i], self._corners[int(self.class_ids[i])],
                                       self.width, self.height) for i in todo]
                alone = self.renderer.alone_pixel_counts(self.data, K, T, sets, boxes=boxes)
                for i, a in zip(todo, alone):
                    vis[i] = min(1.0, counts[i] / max(int(a), 1))
        T_cam_world = np.linalg.inv(T)
        return {
            "rgb": out.rgb,
            "depth": out.depth,
            "instance_label": inst,
            "class_label": cls_lut[inst],
            "intrinsic_matrix": K.astype(np.float64),
            "T_cam2world": T.astype(np.float64),
            "Ts_cad2cam": (T_cam_world[None] @ self.T_world_obj).astype(np.float64),
            "instance_ids": np.arange(1, N + 1, dtype=np.int32),
            "class_ids": self.class_ids.copy(),
            "visibility": vis,
        }
