# python -m experiments.bench_geo key=value ...   (defaults: tiny CPU run)
# GPU (H100): icp_batch=[1,16,64,256] icp_points=2048 adds_batch=[64,256] adds_points=2048 rot_batch=1000000 depth_hw=[480,640] repeats=5 out=out/bench_geo_h100
icp_batch: [1, 4]          # objects per batched ICP call (sweep)
icp_points: 256            # model points M = scene points S per object (padded, all valid)
icp_iters: 100             # fixed iteration count for timing (tol=0: no early stop)
adds_batch: [4]            # objects per batched ADD-S call
adds_points: 256           # model points per object
rot_batch: 10000           # rotations for mat_to_quat / quat_to_mat / mat_to_euler
depth_hw: [120, 160]       # depth image size for depth_to_points + organized_normals
repeats: 3                 # timed calls after the compile call (min is reported)
seed: 0
out: out/bench_geo
