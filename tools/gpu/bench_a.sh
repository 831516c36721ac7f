# GPU device call A: label-generation, mapping and kinematics benchmarks. Each step has its own timeout and
# packs its results into $OUT/<step>.tgz as soon as it ends, so a cut-off call still returns finished steps.
source tools/gpu/setup.sh
R=/tmp/res; mkdir -p $R
step() { name=$1; t=$2; shift 2; echo "=== $name ($(date +%T))"; timeout $t "$@" > $R/$name.log 2>&1; echo "rc=$?"; tail -30 $R/$name.log; tar czf $OUT/$name.tgz -C $R $(ls $R | grep "^$name") 2>/dev/null; }
step drops 150 python3 -m experiments.bench_drops batch=65536 native_drops=8192 quality_drops=2048 levers=[base,iters4_ls2,stop99] batch_sweep=[262144] compile_cache=/tmp/jc out=$R/drops
step piles 200 python3 -m experiments.bench_piles batches=[2048] classes=[] objects_per_pile=8 composition=per_batch compile_cache=/tmp/jc out=$R/piles/bench_piles.json
step mfcore 60 python3 -m experiments.bench_mfcore n_objects=10 width=640 height=480 n_points=1000 icc_batch=[1,8] repeats=20 out=$R/mfcore
step robot 60 python3 -m experiments.bench_robot ik_batch=[1024,4096] plan_scenes=2 plan_queries=8 out=$R/robot
step levers 90 python3 -m experiments.bench_mjx_levers classes=[1,2,3,4,6,7,8,9,16,21] objects_per_pile=10 batch=1024 native_piles=256 quality_piles=128 drop_steps=400 settle_steps=400 bin_half_size=[0.25,0.25] max_retries=1 second_run=false levers=[base,convex,iters10_ls8] out=$R/levers
