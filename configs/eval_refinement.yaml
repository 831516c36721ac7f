# python -m experiments.eval_refinement key=value ...   (see experiments/eval_refinement.py)
# CPU default is tiny (the default gen_dataset output). GPU (H100) full size, e.g.:
#   dataset=data/dataset_ycb split=all scenes=20 out=out/eval_refinement_h100
dataset: data/dataset_primitives  # folder written by experiments.gen_dataset
objects: null                     # object set: primitives | ycb; null = the dataset's (its manifest meta)
objects_dir: null                 # with objects set: folder of its meshes (null = the set's default)
split: all                        # train | val | all
scenes: 2                         # evaluate the first N scenes of the split (0 = all)
frames: 15                        # views fused per scene (the first N of each scene)
out: out/eval_refinement          # manifest.json (resumable), results.json, table.md, png/
n_png: 2                          # before/after contact sheets for the first N scenes
seed: 0
progress: true
methods: [none, icp, icc, icc+icp]
visibility_bins: [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
# pose noise "typical of a network"
noise_rot_deg: 15.0               # std of the rotation angle (random axis)
noise_trans: 0.015                # m, std per axis
# fusion (mf.fusion)
dim: 32
max_objects: 40                   # fusion slots; tracking opens a slot when a mask matches no rendered grid (IoU < 0.4): 16 overflowed at 6-10 objects x 15 views
bg_dim: 64
bg_extent: 1.0                    # m, side of the background grid
free_space: raymarch              # raymarch | projective
ray_samples: 64
ray_stride: 1
ray_window: 160                   # rays per grid = ray_window^2 over its image footprint (0 = every pixel)
render_stride: 4
# icc (mf.icc)
icc_points: 1000
icc_iters: 30
icc_lr_quat: 0.01
icc_lr_trans: 0.001
icc_pad: 4                        # objects padded to a multiple of this (fewer recompiles)
# icp (mf.icp)
icp_model_points: 1000
icp_scene_points: 2000
icp_voxel: 0.005                  # m, downsampling of the fused depth points
icp_pixel_stride: 2
icp_iters: 50
icp_max_corr_dist: 0.02
# metrics
eval_points: 1000
