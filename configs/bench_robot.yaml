# python -m experiments.bench_robot key=value ...   (see experiments/bench_robot.py)
out: out/bench_robot      # summary.json + table.md
tool: i                   # suction tool: i | l
seed: 0
kinematics: true          # FK / IK / JAX collision throughput on the default JAX device
ik_batch: [64]            # IK batch sizes (GPU: [1024,4096,16384])
n_restarts: 16            # IK restarts per target (skills.kinematics.ik default; ik_two_stage's second stage)
first_restarts: 4         # ik_two_stage: restarts of the first stage
n_iters: 30               # LM iterations per restart
repeats: 3                # timed runs after the compile
n_spheres: 64             # JAX collision scene: spheres (r = 2 cm)
n_boxes: 8                # and boxes
planning: true            # RRT-Connect in pile scenes (host CPU)
plan_scenes: 1            # settled piles (GPU host: 5)
plan_queries: 4           # queries per pile (GPU host: 20)
n_objects: 6              # objects per pile
plan_timeout: 5.0         # s per query
