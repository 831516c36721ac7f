# python -m experiments.bench_safepicking key=value ...   (see experiments/bench_safepicking.py)
# Tiny CPU defaults. GPU host (the issue's comparison): piles.folder=<pile set> env.episodes=1024 env.max_steps=5
#   learner.batch_size=128 learner.replay_capacity=50000 learner.steps=50 eval.piles=4 eval.table_piles=600
out: out/bench_safepicking  # summary.json (rows + hardware) and table.md
tasks: [env, learner, eval] # env (transitions/s native vs batched) | learner (DQN updates/s) | eval (table timing)
piles:
  folder: null              # gen_safepicking_piles output folder; null = generate `generate` piles in out/piles
  ids: []                   # pile ids; [] = the folder's test range 9000-9999 (else all of it)
  generate: 3               # piles generated when folder is null
  objects_per_pile: 2       # objects per generated pile
  objects: primitives       # primitives | ycb
env:
  episodes: 4               # episodes, the same for every env (episode e: pile ids[e % n], key fold_in(seed, e))
  max_steps: 2              # motions per episode, flag at the last (design: 5)
  workers: 0                # native env processes; 0 = every core of the host
  seed: 0                   # reset keys and the episodes' motions
  timeout_s: 1800           # s, give up on native workers that have not reported by then
batched:
  module: skills.safepicking.batched_env  # imported lazily; a module that does not import gives "not available"
  impl: warp                # BatchedPickingEnv implementation: warp (MuJoCo Warp) | jax (MJX-JAX)
  batch: 0                  # rows per batch; 0 = every episode at once
learner:
  variants: [fusion_net, openloop_pose_net, conv_net]  # Q networks timed
  batch_size: 8             # learner batch (design: 128)
  replay_capacity: 64       # random transitions in the prioritized buffer (design: 50,000)
  warmup: 1                 # untimed learner steps (compilation)
  steps: 2                  # timed learner steps
  online: [taken]           # online forward: taken (the learner's: the taken motion only) | all (486 motions, gathered)
eval:
  methods: [naive, heuristic, rrt_connect, fusion_net, openloop_pose_net, conv_net]  # variants: fresh parameters
  piles: 1                  # piles timed per (method, setting)
  table_piles: 600          # piles of the full table (design: 600) for the projection
compile_cache: null         # JAX persistent compilation cache folder; null = off
