# python -m experiments.gen_piles key=value ...   (see experiments/gen_piles.py)
out: out/piles            # output folder: piles_{k:05d}.npz shards + manifest.json + contact_sheet.png
n: 64                     # total number of piles (pile i is seeded by (seed, i): extend n to add more)
objects: primitives       # object set: primitives | ycb
objects_dir: null         # folder of the set's models (ycb: <dir>/<class>/textured_simple.obj); null = default
cache_dir: null           # hull cache folder; null = sim.objects default
classes: []               # restrict to these class names or ids (empty = the whole set)
backend: auto             # auto (measured faster here: mjx on MuJoCo Warp with a GPU + warp-lang, else mujoco) |
                          # mujoco (native, all CPU cores) | mjx (jit + vmap, GPU)
mjx_collision: auto       # mjx: auto (warp if warp-lang imports, else grouped) | grouped | mjx | warp
mjx_devices: 0            # mjx (MJX-JAX collision grouped / mjx): local devices the batch is split over (0: all of this
                          # process's; Warp runs on one: one process per GPU with python -m sim.distributed launch)
warp_contacts: 0          # warp: contacts per world in Warp's buffers (0: 12 per object slot, parked ones included); an overflow raises
seed: 0
objects_per_pile: 5
composition: per_pile     # per_pile: any classes per pile (model with one slot per class, unused parked)
                          # per_batch: one class combination per shard (model with only those: faster MJX)
batch: 0                  # piles per shard = per backend call; 0: by backend (Warp: 6144 per_pile, the job streams as a whole; 49152 per_batch; MJX-JAX 1024, native 32) or the resumed job's
slots: 0                  # stream each shard through this many simulated worlds (same piles; MJX: no frozen worlds);
                          # 0: by backend (Warp on a GPU 6144, else batch mode) | -1: batch mode
workers: 0                # processes that sample and measure piles (penetration, visibility renders) beside the simulation;
                          # 0: all CPU cores (at most 16) for jobs of over 256 piles, else in-process | 1: in-process
compile_cache: null       # folder for JAX's persistent compilation cache (null = off; skips MJX recompiles across runs)
nthread: 0                # mujoco backend threads; 0 = all CPU cores
render: true              # compute top-down visibility
contact_sheet: 16         # piles shown in contact_sheet.png (0 = none)
sheet_tile: 192           # px per contact-sheet tile
distributed:              # the job over several processes (GPUs / hosts); sim.distributed; shard k goes to process k % P
  enabled: false          # start jax.distributed (one process per GPU: python -m sim.distributed launch N --one-gpu-each -- python -m experiments.gen_piles ...)
  coordinator: null       # HOST:PORT of process 0 (null: $JAX_COORDINATOR_ADDRESS)
  num_processes: 0        # processes of the job (0: $JAX_NUM_PROCESSES, else 1); > 1 with enabled=false: split without the runtime
  process_id: -1          # this process (-1: $JAX_PROCESS_ID, else 0)
  timeout_s: 86400.0      # s process 0 waits for the others before merging the manifest parts
collision: hulls          # hulls (all convex parts) | convex (one hull per object; cheaper in MJX)
bin_half_size: [0.15, 0.15] # m, inner half extents of the temporary bin
bin_height: 0.3           # m
region_margin: 0.05       # m beyond the bin footprint still counted as inside
chunk_steps: 50           # physics steps between settle checks
drop_steps: 1000          # max steps with the bin
settle_steps: 1500        # max steps after removing the bin
speed_threshold: 0.01     # m/s: below this a pile's at-rest check starts
rest_seconds: 1.0         # s: at-rest check, simulated further once below speed_threshold (0: no check, stable = slow once)
rest_translation: 0.002   # m: a stable pile's objects move less than this over rest_seconds
rest_rotation_deg: 2.0    # deg: ... and turn less than this
max_retries: 5            # re-samplings of objects that end outside the region
timestep: 0.004           # s
cone: pyramidal           # friction cone: pyramidal | elliptic
render_size: 128          # px, visibility renders
