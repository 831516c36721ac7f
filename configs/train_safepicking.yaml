# python -m experiments.train_safepicking key=value ...   (see experiments/train_safepicking.py)
# Tiny CPU defaults; the design's run: piles.folder=<10,000 piles> actors=5 n_transitions=700000
#   dqn.batch_size=128 dqn.replay_capacity=50000 dqn.warmup_transitions=1000 dqn.max_episode_steps=5 keep=10
out: out/train_safepicking  # run folder: checkpoints/ (orbax), metrics.jsonl, params.npz, curve.png, summary.json
variant: fusion_net         # fusion_net (pose + heightmap) | openloop_pose_net (pose only) | conv_net (heightmap only)
noise: false                # noise training: per episode noise scale 1 + 4u and miss threshold 0.2 + 0.8u, u ~ U(0, 1)
n_transitions: 8            # stop once this many env transitions were collected (whole rounds)
max_rounds: 0               # stop after this many rounds (one episode per actor each); 0 = no limit
max_minutes: 0              # stop after the round that passes this many minutes of this call (checkpointed; rerun
                            # the same command to go on); 0 = no limit
actors: 2                   # episodes per round: native PickingEnv instances, or the rows of the batched env
actor_backend: native       # native (PickingEnv, MuJoCo C, one episode after the other) | batched (BatchedPickingEnv on MJX, all at once; for a GPU)
actor_impl: warp            # MJX implementation of the batched actors: warp (MuJoCo Warp, also runs on a CPU) | jax (MJX-JAX)
seed: 0                     # episode e depends only on (seed, e)
ckpt_every: 1               # rounds between checkpoints (learner + replay buffer + counters together)
keep: 10                    # checkpoints kept
devices: 0                  # local devices of the data-parallel learner step (N: the first N, dqn.batch_size divisible
                            # by N; 0: the most of this process's devices that divide the batch)
progress: true              # progress bar on stderr
piles:
  folder: null              # gen_safepicking_piles output folder; null = generate `generate` piles in out/piles
  ids: []                   # pile ids episodes draw from; [] = every pile of the folder below 9000 (the train range)
  generate: 4               # piles generated when folder is null
  objects_per_pile: 2       # objects per generated pile
  objects: primitives       # object set of generated piles: primitives | ycb
dqn:
  gamma: 0.9                # discount
  learning_rate: 0.001      # Adam
  tau: 0.005                # Polyak target update every gradient step
  huber_delta: 1.0          # smooth-L1 beta
  batch_size: 4             # learner batch (design: 128)
  replay_capacity: 64       # prioritized replay capacity (design: 50,000)
  replay_ratio: 16.0        # (batch x updates) / new transitions
  warmup_transitions: 4     # transitions before the first update (design: 1,000)
  priority_eps: 1.0e-12     # priority = sqrt(huber + eps)
  epsilon_start: 1.0        # epsilon-greedy start
  epsilon_end: 0.01         # epsilon-greedy end
  epsilon_decay_iterations: 5000  # learner iterations of the linear epsilon decay
  explore_terminate_prob: 0.2     # P(terminate) of an exploratory action
  max_episode_steps: 2      # motions per episode (flag forced at the last; design: 5)
  max_iterations: 100000    # learner iterations at most
  mask_target: false        # TD max over IK-valid next motions only (design: over all)
compile_cache: null         # JAX persistent compilation cache folder; null = off
