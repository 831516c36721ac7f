"""Manipulation skills on the Panda with suction tools.

Modules (imported lazily):
  kinematics  -- batched forward kinematics, damped-least-squares IK with restarts, batched collision checks (JAX)
  planning    -- OMPL RRT-Connect in joint space with MuJoCo validity checking, simplification, time parameterisation
  grasping    -- suction grasp candidates: surface sampling, scoring (GraspConfig weights), ranking, tip poses
  suction     -- suction cup switch (attach on contact within the cone angle, release)
  containers  -- open box containers and release poses over them
  execution   -- physics stepping, planned / straight motions on the servos, event log
  pick_place  -- targeted pick-and-place from a pile: remove blocking objects, then pick and place the target
  reorientbot -- ReorientBot (subpackage): shelf goal, candidate reorientation poses, learned pose / waypoint scorers
"""

import importlib

_MODULES = ("kinematics", "planning", "grasping", "suction", "containers", "execution", "pick_place", "reorientbot")
__all__ = list(_MODULES)


def __getattr__(name):
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'skills' has no attribute {name!r}")
