# python -m experiments.train_posenet key=value ...   (MoreFusion pose network: data -> train variants -> eval)
# Defaults are a tiny CPU run; see the module docstring for the GPU command.
out: out/posenet                 # run folder: <variant>/{ckpt,metrics.jsonl}, params/, cache/, eval/, train_summary.json
dataset: data/posenet_dataset    # experiments.gen_dataset output folder (generated first when gen.enabled)
objects: primitives              # object set: primitives | ycb
objects_dir: null
variants: [morefusion, morefusion-occ, densefusion]
seed: 0
progress: true
gen:                             # dataset generation (resumes; skipped when the dataset is complete)
  enabled: true
  scenes: 2
  frames: 3
  workers: 1
  width: 320
  height: 240
  objects_per_pile: [3, 5]
  args: []                       # more gen_dataset overrides, e.g. [pile_backend=mjx]
model:
  image_size: 64                 # crop side (thesis: 256)
  grid_size: 16                  # voxels per side (thesis: 32)
  width_mult: 0.125              # channel multiplier of trunk / decoder / 3-D convs / heads (thesis: 1.0)
  trunk_blocks: [1, 1, 1, 1]     # ResNet basic blocks per stage (ResNet-18: 2,2,2,2)
  compute_dtype: float32         # float32 | bfloat16 (activations; parameters stay float32)
data:
  n_points: 128                  # points per instance (thesis/DenseFusion: 1000)
  min_visible_pixels: 50
  n_model_points: 200            # model points of the ADD(-S) loss (DenseFusion: 500)
  occupancy: single_bg           # training occupancy input (see mf.instances.OCCUPANCY_LEVELS)
  max_frames: 0                  # 0 = all train frames
  threads: 4                     # loader threads
  cache_threads: 8               # threads building the instance cache (scenes in parallel; same rows for any value)
  max_objects: 16                # fusion slots (>= objects per pile)
train:
  batch_size: 4                  # thesis: 16
  lr: 1.0e-4
  grad_clip: 10.0
  warmup_steps: 0                # linear LR warm-up steps
  schedule: constant             # constant | warmup_cosine (optax.warmup_cosine_decay_schedule to 1 % of lr)
  decay_steps: 0                 # end of the cosine decay (0 = max_steps); set it to the steps a time budget allows
  max_steps: 20                  # per variant (per run: a rerun continues from the checkpoint up to this)
  max_minutes: 0.0               # wall-clock budget of all variants together, 0 = none (split evenly)
  adds_warmup_epochs: 1.0        # plain ADD for every class during this many epochs, then ADD-S for symmetric
  log_every: 1
  ckpt_minutes: 2.0              # checkpoint interval
  init_params: null              # folder with exported <variant>.json params to start from (e.g. carried back)
  val_every: 0                   # steps between validations (val loss, val ADD(-S) AUC -> metrics.jsonl); 0 = off
  val_frames: 0                  # val frames used for it (0 = all)
  patience: 0                    # stop after this many validations without val-AUC gain > min_delta; 0 = never
  min_delta: 0.002               # val-AUC gain that counts as an improvement for the plateau criterion
augment:
  enabled: true
  brightness: 0.2
  contrast: 0.2
  saturation: 0.2
  blur_prob: 0.3
  blur_sigma_max: 1.5
  point_noise: 0.003
  point_dropout: 0.1
  truncate_prob: 0.3
  truncate_max: 0.5
export:
  enabled: true                  # bf16 params of every variant into <out>/params/
  max_part_mib: 15.0
  pack: true                     # also <out>/carry/params.tar.partNN: all variants in as few files as possible
eval:
  enabled: true                  # run experiments.eval_posenet on the val split afterwards
  args: []                       # eval_posenet overrides, e.g. [refine=[none,icp]]
compile_cache: null                # folder for JAX's persistent compilation cache (reruns on a warm machine skip compiles)
distributed:                     # data-parallel training over the GPUs of several processes / hosts (sim.distributed)
  enabled: false                 # start jax.distributed: the global batch train.batch_size is split over every device of
                                 # the job (python -m sim.distributed launch N -- python -m experiments.train_posenet ...)
  coordinator: null              # HOST:PORT of process 0 (null: $JAX_COORDINATOR_ADDRESS)
  num_processes: 0               # processes of the job (0: $JAX_NUM_PROCESSES, else 1)
  process_id: -1                 # this process (-1: $JAX_PROCESS_ID, else 0)
  timeout_s: 86400.0             # s a process waits for the others (the instance cache is built by process 0)
