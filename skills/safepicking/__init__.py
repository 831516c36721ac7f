"""SafePicking (Wada, James, Davison, ICRA 2022; thesis ch. 4): learning to extract a target from a pile safely.

Modules (imported lazily):
  actions      -- the 486 world-frame tip motions x terminate flag (Q layout (..., 486, 2)) and their application
  observation  -- observation pytree, object encoding, pose-noise and misdetection model, ee history
  heightmap    -- the top-down max-height grid and target mask, from points (camera) or from convex hulls (rays)
  qnet         -- FusionNet ("Pose+Raw"), PoseNet ("Pose-only") and ConvNet ("Raw-only") Q networks (flax linen)
  replay       -- prioritized replay buffer as a functional pytree
  dqn          -- 1-step DQN: Huber TD loss with PER weights, Adam, Polyak target, epsilon-greedy over valid motions

Native MuJoCo environment:
  piles        -- the pile set (8 objects, 7 classes drawn with replacement), folder loader, train / test ids
  motion       -- movej with per-physics-step object trajectories; extraction metrics
  env          -- PickingEnv: reset (target, wrist capture, heightmap, suction grasp) / step (IK, movej, reward)
  baselines    -- naive, heuristic and RRT-Connect extraction on the same episodes

Batched MJX environment (training on a GPU):
  batched_env     -- BatchedPickingEnv: B episodes on MuJoCo Warp / MJX-JAX, native resets, pure-JAX step
  batched_actors  -- BatchedActors: the training loop's actor interface on the batched env

Training and evaluation (scripts: experiments/train_safepicking.py, experiments/eval_safepicking.py):
  train        -- DQN training loop: actor rounds, replay, learner; checkpoint + exact resume; training curve
  evaluate     -- paired evaluation protocol of every method, bootstrap intervals, side-by-side GIFs
"""

import importlib

_MODULES = ("actions", "observation", "heightmap", "qnet", "replay", "dqn", "piles", "motion", "env", "baselines",
            "batched_env", "batched_actors", "train", "evaluate")
__all__ = list(_MODULES)


def __getattr__(name):
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'skills.safepicking' has no attribute {name!r}")
