# python -m experiments.bench_scaling key=value ...   (defaults: tiny CPU run on 8 fake CPU devices)
# GPU host: piles.per_device=6144 piles.backend=mjx piles.sharded_extra=[] train.batch_per_device=32 train.steps=50
#   posenet.image_size=256 posenet.width_mult=1.0 posenet.trunk_blocks=[2,2,2,2] out=out/bench_scaling_h100x8
out: out/bench_scaling      # summary.json + table.md
devices: [1, 2, 4, 8]       # device counts to run (those above jax.device_count() are left out)
tasks: [piles, piles_sharded, train_posenet, train_dqn]  # piles (a process per device) | piles_sharded (one process,
                            # MJX-JAX batch split over its devices) | train_posenet | train_dqn
xla_flags: "--xla_force_host_platform_device_count=8"  # XLA_FLAGS before JAX starts (CPU: fake devices; no effect on GPUs)
piles:                      # gen_piles (weak scaling): piles = one process per device; piles_sharded = one process
  per_device: 4             # piles per device
  batch: 2                  # piles per shard per device (piles: shards dealt round robin to the processes;
                            # piles_sharded: shards of devices x this, split over the devices)
  backend: mujoco           # gen_piles backend: auto | mujoco | mjx
  objects_per_pile: 2
  extra: [drop_steps=150, settle_steps=150, workers=1, nthread=1]  # more gen_piles key=value overrides (both tasks)
  sharded_extra: ["classes=[2]", objects_per_pile=1, collision=convex]  # piles_sharded only (CPU: a one-box set
                            # compiles in seconds; the primitives' 14 slots take minutes)
train:                      # data-parallel training steps (weak scaling)
  batch_per_device: 2       # samples per device per step (global batch = devices x this)
  warmup: 1                 # untimed steps first (compile)
  steps: 2                  # timed steps
posenet:                    # mf.posenet network of train_posenet (random inputs of the right shapes)
  variant: morefusion       # morefusion | morefusion-occ | densefusion
  classes: 2
  image_size: 32            # px crop (MoreFusion: 256)
  grid_size: 8              # occupancy voxels per side (MoreFusion: 32)
  width_mult: 0.125         # channel width multiplier (1.0: full network)
  trunk_blocks: [1, 1, 1, 1]  # ResNet basic blocks per stage (ResNet-18: 2,2,2,2)
  n_points: 16              # points per instance
dqn:                        # SafePicking learner of train_dqn (random observations)
  model: fusion_net         # Q network: fusion_net | openloop_pose_net | closedloop_pose_net | conv_net (skills.safepicking.qnet)
