# python -m experiments.train_reorientbot key=value ...   (see experiments/train_reorientbot.py)
# The design's run: batch=256 lr=0.001, 200 epochs (steps = 200 * train samples / 256), best validation F1 kept.
out: out/train_reorientbot  # run folder: checkpoints/{model}/ (orbax), {model}_metrics.jsonl, {model}_params.npz, {model}_curve.png, summary.json
labels: out/reorient_labels # label folder of experiments.gen_reorient_labels (made for the same tool)
tool: i                     # suction tool of the labels and scorers: i (straight) | l (L-shaped)
models: [pose, waypoint]    # scorers to train: pose (reorient-pose model) | waypoint (waypoint model)
objects_dir: null           # ycb models folder for the heightmaps; null = the label job's
train_seeds: [0, 4000]      # label seeds [first, last + 1) of the training split (design)
val_seeds: [4000, 5000]     # label seeds [first, last + 1) of the validation split (design)
batch: 256                  # samples per step (design)
steps: 2000                 # optimizer steps per model
lr: 0.001                   # Adam learning rate (design)
val_every: 200              # steps between validations (the best-F1 parameters are exported)
val_max: 20000              # validation samples at most
ckpt_every: 200             # steps between checkpoints (resume point)
log_every: 10               # steps between train-loss lines
seed: 0                     # initialisation and batch draws (batch of step s: rng [seed, s])
progress: true              # print each validation
compile_cache: null         # JAX persistent compilation cache folder; null = off
