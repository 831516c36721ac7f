# python -m experiments.gen_safepicking_piles key=value ...   (see experiments/gen_safepicking_piles.py)
out: out/safepicking_piles  # output folder: piles_{k:05d}.npz shards + manifest.json (the gen_piles layout)
n: 10000                    # piles 0..n-1 (0-8999 train, 9000-9999 test); pile i depends only on (seed, i)
objects: primitives         # primitives (default) | ycb (../shared/ycb/models, substitutes: skills/safepicking/piles.py)
objects_dir: null           # ycb models folder; null = the default
first: 0                    # first pile id made (piles first..n-1; e.g. first=9000 n=10000: the test range alone)
seed: 0
batch: 32                   # piles per shard
objects_per_pile: 8         # classes drawn with replacement from the 7 SafePicking classes
bin_half_size: [0.2, 0.2]   # m, inner half extents of the temporary bin (0.4 x 0.4 m)
bin_height: 0.25            # m
speed_threshold: 0.01       # m/s, a pile is settled below this
nthread: 0                  # native MuJoCo threads; 0 = all CPU cores
backend: mujoco             # mujoco (native, all CPU cores) | mjx (jit + vmap, GPU) | auto (the measured faster one here)
mjx_collision: auto         # mjx: auto (warp if warp-lang imports, else grouped) | grouped | mjx | warp
