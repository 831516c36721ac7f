# python -m experiments.bench_mjx_levers key=value ...   (defaults: tiny CPU run)
# GPU (H100): classes=[] objects_per_pile=10 batch=1024 native_piles=256 quality_piles=256 levers=all out=out/bench_mjx_levers_h100
objects: primitives        # primitives | ycb
objects_dir: null
cache_dir: null
classes: [2, 3, 7]         # class ids forming the set ([] = whole set); piles use objects_per_pile distinct ones
objects_per_pile: 2
composition: per_pile      # per_pile (one slot per class, unused parked) | per_batch (model of one class combination)
batch: 2                   # piles per MJX call
native_piles: 2            # piles of the second batch timed on native MuJoCo (0: skip)
quality_piles: 2           # piles of the second batch in the native quality reference
nthread: 0                 # native threads, 0 = all cores
second_run: true           # time a second MJX batch (checks no recompilation); false: one run minus compile time
seed: 0
timestep: 0.004            # base SceneOptions.timestep (s)
chunk_steps: 50
drop_steps: 150            # max steps with the bin (GPU: 400-1000)
settle_steps: 350          # max steps after removing the bin
max_retries: 0
collision: hulls           # hulls | convex
bin_half_size: [0.15, 0.15]
levers: [base]             # names in experiments/bench_mjx_levers.py LEVERS, or [all]
xla_flags: ""
compile_cache: null        # folder for JAX's persistent compilation cache (null = off)
out: out/bench_mjx_levers
