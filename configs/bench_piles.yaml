# python -m experiments.bench_piles key=value ...   (see experiments/bench_piles.py)
# CPU default is tiny; GPU (H100):  batches=[256,1024,4096]
out: out/bench_piles.json   # JSON results (a table is printed too)
objects: primitives         # primitives | ycb
objects_dir: null
cache_dir: null
classes: [1, 2, 3, 4, 7, 8] # class subset (names or ids; [] = whole set)
objects_per_pile: 4
composition: per_pile       # per_pile (one slot per class, unused parked) | per_batch (only the pile's classes)
backends: [mujoco, mjx]
batches: [4]                # piles per batch; every backend runs the same scenes per batch size
seed: 0
compile_cache: null         # folder for JAX's persistent compilation cache (null = off; skips MJX recompiles across runs)
nthread: 0                  # mujoco threads; 0 = all CPU cores
native_piles: 0             # > 0: native settles only the first N piles of each batch (its per-pile rate; 0 = all)
time_budget_s: 420          # skip (and report) runs whose estimated time would exceed this total
xla_fast_compile: false     # XLA -O0 (about halves MJX compile time on CPU; slower programs)
height_tolerance: 0.01      # m, backends "agree" if their mean object heights differ by less
rest_baseline: false        # also run each backend without the at-rest check (rest_seconds=0) on the same piles: its cost
verify_piles: 64            # recompute the at-rest promise on the first N stable piles (plain mj_step; 0 = off)
verify_seconds: 1.0         # s simulated by that recomputation
# physics / pile settings (same meaning as in gen_piles.yaml)
collision: convex           # hulls | convex (one hull per object)
bin_half_size: [0.15, 0.15]
bin_height: 0.3
region_margin: 0.05
chunk_steps: 50
drop_steps: 1000
settle_steps: 1500
speed_threshold: 0.01     # m/s: below this a pile's at-rest check starts
rest_seconds: 1.0         # s: at-rest check, simulated further once below speed_threshold (0: no check, stable = slow once)
rest_translation: 0.002   # m: a stable pile's objects move less than this over rest_seconds
rest_rotation_deg: 2.0    # deg: ... and turn less than this
max_retries: 2
timestep: 0.004
cone: pyramidal           # friction cone: pyramidal | elliptic
render_size: 128
# solver / MJX settings (same physics on both backends; mjx_* only change how MJX computes it)
iterations: 20              # solver iterations (SceneOptions.iterations)
ls_iterations: 10           # line-search iterations
stop_fraction: 1.0          # a phase ends once this fraction of its piles is settled (1: wait for all)
mjx_slots: 0                # > 0: MJX streams each batch through this many worlds (finished piles refilled; 0 = batch mode)
mjx_collision: grouped      # grouped (pairs grouped by padded mesh shape: few collision functions) | mjx (MJX's driver) | warp (MuJoCo Warp, needs warp-lang)
warp_contacts: 0            # warp: contacts per world (naconmax = worlds x this; 0: 12 per object slot); an overflow raises
warp_graph_mode: default     # warp: default | warp | warp_staged | warp_staged_ex | none (CUDA graph capture: sim.piles.WARP_GRAPH_MODES)
mjx_donate: true            # MJX: donate the batch state to each chunk (buffers reused in place; Warp replays its graphs)
count_contacts: 0           # > 0: native records each pile's peak contacts / constraint rows every N steps (slow; sizes warp_contacts)
mjx_pad: bucket             # grouped: exact | ebucket (edge-count buckets) | bucket (vertex-count) | max (one shape)
max_contact_points: -1      # MJX: keep the N deepest contacts per condim (-1: all; native ignores it)
max_geom_pairs: -1          # MJX: bounding-sphere top-N pairs per collision group (-1: all; native ignores it)
