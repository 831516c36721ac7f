# python -m experiments.bench_posenet key=value ...   (pose network speed: train step, inference, frame -> poses)
# Defaults: tiny CPU smoke run. GPU (H100) full size: see the module docstring.
out: out/bench_posenet
objects: primitives
objects_dir: null
variants: [morefusion, morefusion-occ, densefusion]
model:
  image_size: 64
  grid_size: 16
  width_mult: 0.125
  trunk_blocks: [1, 1, 1, 1]
  compute_dtype: float32
params_dir: null                 # exported params (<variant>.json) to time instead of random init (same speed)
batch_size: 4                    # training batch
n_points: 128
n_model_points: 200
train_steps: 3                   # timed steps after the compile step
augment: true
infer_objects: 10                # objects of one frame, one forward
infer_reps: 5
e2e:
  enabled: true                  # frame -> samples -> single-view fusion -> network -> ICP / ICC
  dataset: null                  # gen_dataset folder; null = generate 1 scene into <out>/dataset
  width: 640
  height: 480
  frames: 2
  reps: 2
  icp_iters: 30
  icc_iters: 30
seed: 0
compile_cache: null                # folder for JAX's persistent compilation cache (reruns on a warm machine skip compiles)
