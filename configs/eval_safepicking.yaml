# python -m experiments.eval_safepicking key=value ...   (see experiments/eval_safepicking.py)
# The design's run: piles.folder=<10,000 piles> piles.ids=[] (the test range 9000-9999) max_steps=5
#   methods=[naive,heuristic,rrt_connect,fusion_net:RUN1,openloop_pose_net:RUN2,conv_net:RUN3]
out: out/eval_safepicking   # episodes/ (JSON per episode + manifest; resumable), tables.md, summary.json, gifs/
methods: [idle, naive, heuristic, rrt_connect]  # baselines (idle: no motion, the background; random: a random valid motion each step, the control); learned: VARIANT:PATH (train_safepicking run or params.npz)
with_errors: true           # also noise scale 0.3 with miss thresholds 0.2, 0.3, 0.4, 0.5 (learned, rrt_connect)
max_steps: 2                # motions per learned episode (as trained; design: 5)
n_resamples: 2000           # bootstrap resamples of the 95 % intervals
table_piles: 0              # tables over the first this many paired piles by id (the design's: 600 valid in every setting); 0 = all
gif_episodes: 1             # GIFs (every method side by side, clean) of the first this many piles that reset
gif_size: [160, 120]        # px (W, H) per method tile
gif_frames: 8               # frames per GIF
workers: 1                  # pile processes (a pile, all its episodes, per task): 1 = in this process; N > 1 = N spawned; 0 = every CPU core (at most 16)
piles:
  folder: null              # gen_safepicking_piles output folder; null = generate `generate` piles in out/piles
  ids: []                   # test pile ids; [] = every pile of the folder in 9000-9999 (else all of the folder)
  generate: 3               # piles generated when folder is null
  objects_per_pile: 2       # objects per generated pile
  objects: primitives       # primitives | ycb
compile_cache: null         # JAX persistent compilation cache folder; null = off
