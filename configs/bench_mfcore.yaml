# python -m experiments.bench_mfcore key=value ...   (see experiments/bench_mfcore.py)
# CPU default is tiny. GPU (H100) full size:
#   n_objects=10 width=640 height=480 n_points=1000 icc_batch=[1,8] repeats=20 out=out/bench_mfcore_h100
out: out/bench_mfcore          # folder: bench_mfcore.json + table.md
workloads: [fuse, icc]
objects: primitives            # object set for the ICC point sets: primitives | ycb
objects_dir: null
n_objects: 3                   # objects per scene (fusion grids and ICC objects)
max_objects: 16                # fusion slots (K)
dim: 32                        # voxels per side
# fusion
width: 160
height: 120
bg_dim: 64
fuse_variants: [raymarch, raymarch_full, projective]
ray_samples: 64
ray_stride: 1
ray_window: 160                # raymarch: rays per grid = ray_window^2 over its image footprint
render_stride: 4
# icc
n_points: 300                  # solid + surface points per object
icc_iters: 30
icc_batch: [1]                 # also time refine_batch over this many scenes (values > 1)
repeats: 3
