# python -m experiments.gen_dataset key=value ...   (multi-view cluttered dataset, MoreFusion frame layout)
out: data/dataset_primitives      # output folder: manifest.json, splits.json, piles.npz, {scene:08d}/{frame:08d}.npz
scenes: 2                         # number of piles (scenes); full dataset: 1200
frames: 15                        # camera frames per scene (trajectory)
top_down: false                   # also write one fixed top-down frame per scene (frame index = frames)
objects: primitives               # object set: primitives | ycb
objects_dir: null                 # folder of the set's meshes (ycb: .../models); null = the set's default
objects_per_pile: [3, 8]          # MIN,MAX distinct objects per pile (uniform per scene)
seed: 0
scene_range: null                # START,STOP: render only these scene ids (piles.npz still has all; shards / val only)
workers: 1                        # render processes (1 = in this process; GPU host: number of cores)
val_ratio: 0.16666666666666666    # val scenes / all scenes (MoreFusion: 200 of 1200), last scene ids are val
# camera
width: 640
height: 480
fovy_deg: 45.0                    # vertical field of view
distance: 1.0                     # m from the look-at target
elevation_deg: [45.0, 90.0]
n_keyframes: 3                    # look-at key views interpolated over the frames
max_azimuth_step_deg: 60.0        # azimuth change between key views
znear: 0.01                       # m
zfar: 10.0                        # m, depth beyond is NaN
shadows: true
# output
visibility: true                  # per-frame visibility (visible / rendered-alone pixels); false -> NaN
compress_level: 1                 # zlib level of the npz (0 = stored, 1 fast ... 9 small)
manifest_flush_s: 10.0            # seconds between manifest rewrites (resume granularity)
# piles (sim.piles)
pile_backend: mujoco              # mujoco | mjx (on MuJoCo Warp when warp-lang imports, else MJX-JAX) | auto (sim.backends.resolve)
pile_threads: 0                   # threads of the mujoco backend (0 = all cores)
pile_collision: hulls             # hulls | convex
progress: true
distributed:                      # the job over several processes (GPUs / hosts); sim.distributed; scene s goes to process s % P
  enabled: false                  # start jax.distributed (python -m sim.distributed launch N -- python -m experiments.gen_dataset ...)
  coordinator: null               # HOST:PORT of process 0 (null: $JAX_COORDINATOR_ADDRESS)
  num_processes: 0                # processes of the job (0: $JAX_NUM_PROCESSES, else 1); > 1 with enabled=false: split without the runtime
  process_id: -1                  # this process (-1: $JAX_PROCESS_ID, else 0)
  timeout_s: 86400.0              # s a process waits for the others (piles.npz, merging the manifest parts)
