# One call on a rented GPU machine: label generation, mapping, kinematics and dataset benchmarks.
# LIMIT (s, default 575) is split over the steps in priority order. Each step has its own timeout and packs its
# results into $OUT/<step>.tgz as soon as it ends, so a call cut off midway still returns the finished steps.
source tools/gpu/setup.sh
B=${LIMIT:-575}; R=/tmp/res; mkdir -p $R; T0=$(date +%s)
if [ $B -lt 400 ]; then P=(45 42 25 15 12); else P=(26 23 17 9 8); fi  # shares (%) when the dataset fits or not
left() { echo $(( B - ($(date +%s) - T0) )); }
step() { name=$1; t=$2; shift 2; l=$(left); [ $t -gt $l ] && t=$l; [ $t -lt 15 ] && { echo "skip $name"; return; }
  echo "=== $name (${t}s, $(date +%T))"; timeout $t "$@" > $R/$name.log 2>&1; echo "rc=$?"; tail -25 $R/$name.log
  tar czf $OUT/$name.tgz -C $R $(ls $R | grep "^$name") 2>/dev/null; }
step piles $(( B * P[0] / 100 )) python3 -m experiments.bench_piles batches=[2048] classes=[] objects_per_pile=8 composition=per_batch time_budget_s=$(( B * P[1] / 100 )) compile_cache=/tmp/jc out=$R/piles/bench_piles.json
step drops $(( B * P[2] / 100 )) python3 -m experiments.bench_drops batch=65536 native_drops=8192 quality_drops=2048 levers=[base,stop99] batch_sweep=[262144] compile_cache=/tmp/jc out=$R/drops
step mfcore $(( B * P[3] / 100 )) python3 -m experiments.bench_mfcore n_objects=10 width=640 height=480 n_points=1000 icc_batch=[1,8] repeats=20 out=$R/mfcore
step robot $(( B * P[4] / 100 )) python3 -m experiments.bench_robot ik_batch=[1024,4096] plan_scenes=2 plan_queries=8 out=$R/robot
t=$(left); echo "dataset time ${t}s"; [ $t -lt 20 ] && exit 0
S=$(date +%s); timeout $t python3 -m experiments.gen_dataset out=/tmp/ds_prim scenes=1200 frames=15 workers=16 progress=false > $R/dataset.log 2>&1; echo "rc=$? wall=$(( $(date +%s) - S ))s"
tail -25 $R/dataset.log; cp /tmp/ds_prim/generate_summary.json $R/ 2>/dev/null
python3 -c "import json; m=json.load(open('/tmp/ds_prim/manifest.json')); print('manifest keys', list(m), {k: len(v) for k, v in m.items() if hasattr(v, '__len__')})" | tee -a $R/dataset.log
tar czf $OUT/dataset.tgz -C $R dataset.log $(ls $R | grep generate_summary) 2>/dev/null
