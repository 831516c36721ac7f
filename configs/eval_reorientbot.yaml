# python -m experiments.eval_reorientbot key=value ...   (see experiments/eval_reorientbot.py)
out: out/eval_reorientbot   # tasks_{tool}.json, {tool}/{method}/{seed:06d}.json (resumable), summary.json, tables.md
piles: out/safepicking_piles  # gen_safepicking_piles folder; tasks come from its unseen piles
pile_ids: []                # pile ids to draw from; [] = the folder's test range (ids >= 9000), else all of it
objects: primitives         # object set of the piles: primitives | ycb
objects_dir: null           # ycb models folder; null = the default
tools: [i, l]               # suction tools: i (straight) | l (L-shaped)
methods: [learned, heuristic]  # learned (scorers + OMPL) | heuristic (the design's baseline)
scorers_i: out/train_reorientbot  # train_reorientbot run folder (pose_params.npz, waypoint_params.npz) of tool i; null = untrained scorers
scorers_l: out/train_reorientbot_l  # the same for tool l
n_tasks: 100                # tasks per tool (the design's protocol: >= 100)
first_seed: 0               # task seeds scanned from here (seed -> pile, target, face as in skills.reorientbot.tasks)
max_seeds: 2000             # seeds scanned at most per tool while collecting n_tasks
faces: [front, right, left] # shelf goal faces
max_plans: 96               # reorientation candidates planned at most (learned: 32 grasps x top 3)
rrt_timeout: 1.0            # s per RRT-Connect query (the design's)
gif_tasks: 5                # first tasks per tool rendered as GIFs (gifs/{tool}_{seed}.gif, methods side by side); 0 = none
gif_size: [240, 180]        # width, height in px of each method's tile
gif_frames: 16              # frames per GIF, evenly spread over the executed run
workers: 1                  # task processes (a tool's task, all its methods, per unit): 1 = in this process; N > 1 = N spawned; 0 = every CPU core (at most 16)
n_resamples: 2000           # bootstrap resamples of the 95 % intervals (per method, and the paired differences)
bootstrap_seed: 0           # seed of those resamples
compile_cache: null         # JAX persistent compilation cache folder; null = off
