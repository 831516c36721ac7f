"""MuJoCo / MJX worlds, object assets, rendering and label generation.

Modules (imported lazily, so ``import sim`` stays cheap):
  objects  -- object sets: ``load_object_set("primitives" | "ycb", objects_dir)`` -> ObjectSet of ObjectClass records
  hulls    -- coacd convex decomposition, cached by mesh hash; hull caps; point-in-hull tests
  scene    -- ``build_scene(classes, bin=...)`` -> (MjModel, SceneInfo): floor, removable bin, object slots
  backends -- one ``Sim`` interface over native MuJoCo, MJX-JAX and MuJoCo Warp: ``resolve``, ``make``
  piles    -- ``generate_piles(...)``: batched pile settling on any backend
  render   -- RGB / depth (m, NaN) / instance rendering from a pinhole camera (K, T_world_cam)
  cameras  -- intrinsics, look-at, 15-frame multi-view trajectories, top-down camera
  drops    -- batched reorientation drops (object released above a table -> settled pose) on MJX or MuJoCo
  robot    -- Panda arm with I/L suction tools, generated from Franka's kinematic parameters
  io       -- atomic writes and resumable sharded output
"""

import importlib

_MODULES = ("objects", "hulls", "scene", "backends", "piles", "render", "cameras", "drops", "robot", "io")
__all__ = list(_MODULES)


def __getattr__(name):
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
