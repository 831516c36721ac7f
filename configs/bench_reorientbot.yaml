# python -m experiments.bench_reorientbot key=value ...   (see experiments/bench_reorientbot.py)
# Tiny CPU defaults. GPU host (the issue's targets): piles.folder=<pile set> scoring.poses=40960
#   scoring.waypoint_poses=1000 scoring.repeats=50 planning.tasks=10 planning.max_plans=96 planning.max_poses=0
#   planning.rrt_timeout=1.0 labels.backends=[mujoco,mjx,warp] labels.seeds=16 labels.samples_per_seed=100
#   labels.rrt_timeout=1.0 labels.workers=0 labels.ik_batch=64
out: out/bench_reorientbot  # summary.json (rows + hardware) and table.md
tasks: [scoring, planning, labels]  # scoring (scorer calls) | planning (s per task) | labels (labels/s)
tool: i                     # suction tool of the tasks and labels: i (straight) | l (L-shaped)
piles:
  folder: null              # gen_safepicking_piles output folder; null = generate `generate` piles in out/piles
  ids: []                   # pile ids; [] = the folder's test range 9000-9999 (else all of it)
  generate: 4               # piles generated when folder is null
  objects_per_pile: 8       # objects per generated pile (the design's 8)
  objects: primitives       # primitives | ycb
scoring:
  poses: 512                # reorientation poses per pose-model call (the design's full set: 40,960 = 10 x 8 x 512)
  grasps: 32                # goal grasps per pose (the design's 32)
  chunk: 4096               # poses per MLP chunk (scorers.score_reorient_poses chunk=)
  waypoint_grasps: 32       # pile grasps per waypoint-model call (the design's 32)
  waypoint_poses: 64        # selected poses per waypoint-model call (the design's at most 1000)
  waypoint_chunk: 256       # poses per MLP chunk (scorers.score_waypoints chunk=)
  repeats: 3                # timed calls after one untimed (compiling) call; the median and 90th percentile
  target_ms: 10.0           # ms, the issue's target for the full pose-model call (40,960 x 32 on one H100)
planning:
  methods: [learned, heuristic]  # planners timed (planner.plan_task; learned with the scorers of planning.scorers)
  tasks: 1                  # tasks timed per method (after one untimed warm-up task: compilation)
  first_seed: 0             # task seeds scanned from here (only seeds with an eligible target are used)
  max_seeds: 50             # seeds scanned at most for planning.tasks + 1 and labels.seeds tasks
  max_plans: 4              # reorientation candidates planned at most (the design's 96)
  max_poses: 1024           # learned: valid reorientation poses scored at most (random subset); 0 = all (the design)
  rrt_timeout: 0.25         # s per RRT-Connect query (the design's 1.0)
  scorers: null             # learned planner's scorers: a train_reorientbot folder (pose_params.npz + waypoint_params.npz of `tool`); null = untrained (same work, few plans)
labels:
  kinds: [pose, waypoint]   # label kinds timed (skills.reorientbot.labels pose_labels / waypoint_labels)
  backends: [mujoco]        # pose-label drop backends: mujoco (native, every core) | mjx (MJX-JAX) | warp (MJX Warp)
  seeds: 2                  # tasks labelled per kind and backend (timed, after an untimed warm-up)
  samples_per_seed: 4       # samples per task (the design's 100)
  workers: 1                # waypoint-label processes, one task at a time each; 0 = every core; 1 = in-process
  ik_batch: 32              # IK targets per compiled call (gen_reorient_labels default: 64)
  drop_time: 2.0            # s, longest settle time of a reorientation drop (the design's)
  rrt_timeout: 0.25         # s per RRT-Connect transport query (the design's 1.0)
  timeout_s: 3600           # s, give up on waypoint workers that have not reported by then
compile_cache: null         # JAX persistent compilation cache folder; null = off
