"""ReorientBot (Wada, James, Davison, ICRA 2022; thesis chapter 5): learned reorientation for targeted placement.

Modules (imported lazily):
  shelf           -- the procedural three-compartment shelf goal: tiled copies of the target, the goal and
                     pre-place poses, and adding it all to a MuJoCo ``MjSpec``
  reorient_poses  -- the 10 x 8 x 512 candidate reorientation poses on the table (batched JAX) with the cube
                     pre-check against the other pile objects
  scorers         -- the learned pose model and waypoint model (Flax): heightmap encoder + MLP, losses, batched scoring
  grasps          -- suction grasps: pile grasps from the wrist depth image (organised normals, edge removal), goal-side
                     grasps from a virtual camera at the pre-place pose (ray-cast)
  tasks           -- label-generation tasks: seed -> pile, visible target, goal face; the task's MuJoCo scene
  reorient_ik     -- the reorientation's waypoint IKs shared by the planner and the waypoint labels: post-grasp
                     (lift, or back along the cup), the place within the design's 5 cm, the held object's table
                     penetration
  labels          -- training labels of the two scorers: pose labels from batched drops + IK, waypoint labels from IK +
                     OMPL RRT-Connect, per seed (task), in worker processes
  train           -- training of the two scorers from a label folder: seed split, heightmaps, checkpoints, best-F1
                     parameter files
  candidates      -- which (pile grasp, reorientation pose) pairs are planned, in which order: the learned scorers'
                     selection and the heuristic baseline's
  planner         -- the reorientation plan (batched IK + RRT-Connect) of those candidates, native MuJoCo execution,
                     pick-and-place into the shelf, success
"""

import importlib

_MODULES = ("shelf", "reorient_poses", "scorers", "grasps", "tasks", "reorient_ik", "labels", "train", "candidates",
            "planner")
__all__ = list(_MODULES)


def __getattr__(name):
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'skills.reorientbot' has no attribute {name!r}")
