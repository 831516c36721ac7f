# python -m experiments.gen_reorient_labels key=value ...   (see experiments/gen_reorient_labels.py)
out: out/reorient_labels  # output folder: {kind}_{k:05d}.npz shards + manifest.json
piles: out/safepicking_piles  # folder of pile shards (experiments.gen_safepicking_piles); tasks draw from its train piles (ids < 9000)
objects: primitives       # object set of the piles: primitives | ycb (substitutes: skills/safepicking/piles.py)
objects_dir: null         # ycb models folder; null = the default
tool: i                   # suction tool: i (straight) | l (L-shaped)
kinds: [pose, waypoint]   # labels to make: pose (pose model: drops + IK) | waypoint (waypoint model: IK + RRT-Connect)
seeds: [0, 5000]          # seeds [first, last + 1): one task each; the design trains on 0-3999 and validates on 4000-4999
samples_per_seed: 100     # samples per seed and kind (the design's cap)
faces: [front, right, left]  # shelf goal faces a task draws from
backend: auto             # drops: auto (MJX on a GPU, else native MuJoCo) | mujoco | mjx
mjx_devices: 0            # mjx drops: local devices each shard's drop batch is split over (0: all of this process)
seeds_per_shard: 16       # seeds per output shard (the unit of resuming; pose drops of a shard run as one batch)
workers: 0                # waypoint-label processes; 0: all CPU cores (at most 16) | 1: in-process
ik_batch: 64              # IK targets per compiled call
rrt_timeout: 1.0          # s, RRT-Connect time limit per transport query (the design's)
simplify_time: 0.5        # s, OMPL path simplification per found path
drop_time: 2.0            # s, longest settle time of a reorientation drop (the design's 480 steps at 240 Hz)
compile_cache: null       # folder for JAX's persistent compilation cache (null = off)
distributed:              # the job over several processes (sim.distributed); shard k goes to process k % P
  enabled: false          # start jax.distributed (python -m sim.distributed launch N -- python -m experiments.gen_reorient_labels ...)
  coordinator: null       # HOST:PORT of process 0 (null: $JAX_COORDINATOR_ADDRESS)
  num_processes: 0        # processes of the job (0: $JAX_NUM_PROCESSES, else 1); > 1 with enabled=false: split without the runtime
  process_id: -1          # this process (-1: $JAX_PROCESS_ID, else 0)
  timeout_s: 86400.0      # s process 0 waits for the others before merging the manifest parts
