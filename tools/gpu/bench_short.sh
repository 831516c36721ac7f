# Short call on a rented GPU machine (LIMIT s, default 270): the fast-compiling benchmarks
# first (drops, ICC/fusion, IK), then the pile backends with whatever time remains.
source tools/gpu/setup.sh
B=${LIMIT:-270}; R=/tmp/res; mkdir -p $R; T0=$(date +%s)
left() { echo $(( B - ($(date +%s) - T0) )); }
step() { name=$1; t=$2; shift 2; l=$(left); [ $t -gt $l ] && t=$l; [ $t -lt 15 ] && { echo "skip $name"; return; }
  echo "=== $name (${t}s, $(date +%T))"; timeout $t "$@" > $R/$name.log 2>&1; echo "rc=$?"; tail -22 $R/$name.log
  tar czf $OUT/$name.tgz -C $R $(ls $R | grep "^$name") 2>/dev/null; }
step drops 55 python3 -m experiments.bench_drops batch=65536 native_drops=8192 quality_drops=2048 levers=[base] batch_sweep=[262144] out=$R/drops
step mfcore 35 python3 -m experiments.bench_mfcore n_objects=10 width=640 height=480 n_points=1000 icc_batch=[1,8] repeats=20 out=$R/mfcore
step robot 30 python3 -m experiments.bench_robot ik_batch=[4096] planning=false out=$R/robot
step piles 600 python3 -m experiments.bench_piles batches=[2048] classes=[] objects_per_pile=8 composition=per_batch time_budget_s=$(( $(left) - 10 )) out=$R/piles/bench_piles.json
