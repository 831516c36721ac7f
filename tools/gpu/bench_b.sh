# GPU device call B: the full 1200 x 15 primitives dataset (timed), then geometry benchmarks.
source tools/gpu/setup.sh
R=/tmp/res; mkdir -p $R
step() { name=$1; t=$2; shift 2; echo "=== $name ($(date +%T))"; timeout $t "$@" > $R/$name.log 2>&1; echo "rc=$?"; tail -30 $R/$name.log; tar czf $OUT/$name.tgz -C $R $(ls $R | grep "^$name") 2>/dev/null; }
step dataset 250 python3 -m experiments.gen_dataset out=/tmp/ds_prim scenes=1200 frames=15 workers=16 progress=false
cp /tmp/ds_prim/generate_summary.json /tmp/ds_prim/splits.json /tmp/ds_prim/manifest.json $R/ 2>/dev/null; tar czf $OUT/dataset_meta.tgz -C $R generate_summary.json splits.json 2>/dev/null
python3 -c "import json; m=json.load(open('/tmp/ds_prim/manifest.json')); print('manifest keys', list(m)[:5], {k: len(v) for k, v in m.items() if hasattr(v, '__len__')})"
step geo 35 python3 -m experiments.bench_geo icp_batch=[1,16,64] icp_points=2048 adds_batch=[64,256] adds_points=2048 rot_batch=1000000 depth_hw=[480,640] repeats=5 out=$R/geo
