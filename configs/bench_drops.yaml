# python -m experiments.bench_drops key=value ...   (defaults: tiny CPU run)
# GPU (H100): batch=65536 native_drops=8192 quality_drops=2048 levers=all out=out/bench_drops_h100
object_set: primitives     # primitives | ycb
objects_dir: null          # ycb: folder of <class>/textured_simple.obj (null: sim.objects default)
cache_dir: null            # hull cache (null: $CLUTTERBOT_CACHE/hulls or ~/.cache/clutterbot/hulls)
classes: []                # class ids to use; [] = every class of the set (mixed uniformly in each batch)
batch: 64                  # MJX drops per call (the timed batch)
batch_sweep: []            # extra batch sizes for the base settings, e.g. [4096,16384,65536,131072]
repeats: 1                 # timed MJX calls per lever (min is reported)
stream_factor: 4           # lever "stream": batch x stream_factor drops through batch refilled environments
native_drops: 64           # drops timed on the native backend with the same settings (0: skip)
native_threads: 0          # 0 = all cores
quality_drops: 64          # first N drops compared to the high-accuracy native reference
clearance: [0.02, 0.10]    # release height of the lowest vertex above the table (m), uniform
seed: 0
drift_limit: 1.0           # m: max xy travel of a drop (rolling cans travel far in 2 s)
levers: [base]             # names in experiments/bench_drops.py LEVERS, or [all]
layout_drops: 64           # layout_* micro-benchmark: drops and fixed steps
layout_steps: 50
xla_flags: ""              # set XLA_FLAGS before jax starts (e.g. "--xla_gpu_autotune_level=0")
compile_cache: ""          # folder for JAX's persistent compilation cache ("" = off)
out: out/bench_drops
drop:                      # base sim.drops.DropConfig (the defaults of the drop function)
  timestep: 0.005
  max_time: 2.0
  chunk_steps: 20
  lin_tol: 0.01
  ang_tol: 0.1
  settle_test: displacement  # displacement (net pose change / chunk time) | speed (max |v|,|w| over a chunk)
  solver: newton
  iterations: 4
  ls_iterations: 2                # the H100 quality check passed at 2 (was 4)
  cone: pyramidal
  integrator: euler
  jacobian: dense
  condim: 3
  collision: union         # union (one convex hull of all parts: exact on a plane) | hulls (padded parts)
  union_max_vertices: 0    # 0: no cap
  friction: [0.8, 0.005, 0.0001]
  max_contact_points: -1
  disable: [equality, frictionloss, limit, actuation, spring, damper]
  table_z: 0.0
  stop_fraction: 1.0       # stop a batch once this fraction is settled
  impl: jax
reference:                 # native high-accuracy reference for the quality checks (overrides of drop)
  timestep: 0.002
  iterations: 50
  ls_iterations: 50
