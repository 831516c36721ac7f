# python -m experiments.eval_posenet key=value ...   (pose network evaluation on the val split)
out: out/posenet                 # training run folder: reads <out>/params/<variant>.json, writes <out>/eval/
params_dir: null                 # null = <out>/params
dataset: data/posenet_dataset
split: val
objects: primitives
objects_dir: null
variants: [morefusion, morefusion-occ, densefusion]
levels: [none, single_target, single_bg, fused_target, fused_bg]   # occupancy inputs of morefusion (Table 3.3)
main_level: single_bg            # occupancy input of the variant comparison (Table 3.2) and of refinement
refine: [none, icp, icc, icc+icp]
refine_variant: morefusion
n_boot: 1000                     # paired bootstrap replicates of the variant / occupancy differences (frames resampled)
vis_threshold: 0.3               # "heavily occluded" subset: visibility < this
n_points: 128                    # must match training (data.n_points)
min_visible_pixels: 50
max_objects: 16                   # fusion slots of the occupancy grids (slots are ground-truth instance ids: >= objects per pile)
max_frames: 0                    # 0 = all frames of the split
threads: 8                       # threads building the instances (scenes in parallel; same rows for any value)
n_model_points: 500              # model points of the ADD / ADD-S metrics
batch_size: 16
compute_dtype: null               # null = as trained; float32 on a CPU (bfloat16 convolutions are emulated there, slow)
seed: 0
icp:
  max_iters: 50
  max_corr_dist: 0.02
  n_scene_points: 512
  n_model_points: 512
icc:
  n_iters: 30
  n_points: 600                  # object points (solid + surface) per class
  max_inside: 256
  max_surface: 128
  frames_per_batch: 16           # frames refined together (vmap); one compiled shape for all chunks
overlays: 4                      # frames with predicted-model overlays (PNG)
progress: true
compile_cache: null                # folder for JAX's persistent compilation cache (reruns on a warm machine skip compiles)
