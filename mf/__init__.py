"""MoreFusion: object-level volumetric fusion and 6D pose estimation (pure JAX).

Modules (imported lazily):
  geometry       -- quaternions (w, x, y, z), Euler, axis-angle, SE(3), pinhole projection, organized clouds
  metrics        -- ADD, ADD-S, ADD(-S), AUC (YCB-Video VOCap), class-averaged tables
  voxel          -- average voxelization, trilinear interpolation, differentiable occupancy (inside / surface grids)
  fusion         -- per-object occupancy grids fused from depth + instance masks with log-odds; instance tracking
  icc            -- iterative collision check: joint pose refinement of all objects of a scene
  icp            -- batched point-to-point ICP
  cad_alignment  -- accept CAD models once pose hypotheses across views agree
  data           -- dataset frame reader, per-instance samples, prefetching loader
  posenet        -- the MoreFusion pose network (and DenseFusion-style baseline), loss
  instances      -- dataset glue of the pose network: instance arrays, occupancy grids, class tables
  learning       -- shared learning plumbing: optimizer, train state, checkpoints, parameter files, metrics log
  train          -- pose-network training: augmentation, loss, jit-compiled train step, parameter files
  pipeline       -- the MoreFusion pipeline: frames -> fused map -> network poses -> ICP / ICC refinement
"""

import importlib

_MODULES = ("geometry", "metrics", "voxel", "fusion", "icc", "icp", "cad_alignment", "data", "posenet", "instances",
            "learning", "train", "pipeline")
__all__ = list(_MODULES)


def __getattr__(name):
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'mf' has no attribute {name!r}")
