# python -m experiments.show_dataset dataset=DIR ...   (look at a generated dataset)
dataset: data/dataset_primitives # dataset folder (from experiments.gen_dataset)
out: null                       # output folder (null = <dataset>/show)
frames: [0, 1, 2]               # frame indices (sorted manifest keys, all splits) for the contact sheet
scene: 0                        # scene id exported as GLB (objects at their poses + camera frustums + one frame's points)
frustum_depth: 0.08             # m, drawn size of the camera frustums in the GLB
cloud_points: 20000             # points of the back-projected depth of the scene's first frame in the GLB (0 = none)
sheet_width: 320                # px of each tile of the contact sheet
# loader benchmark (0 batches = skip): prints a table and writes <out>/loader_bench.json
bench_batches: 0
bench_batch_size: 16
bench_threads: [1, 4]
bench_step_s: 0.05              # simulated training step per batch (consumer busy time)
crop_size: 256
n_points: 1000
min_visible_pixels: 50
