# Pose network on one GPU device call (<= 10 min): the full 1200 x 15 primitives dataset (timed, issue "Rendering and
# dataset"), train instance cache, three variants trained concurrently (one process each, sharing the GPU), then the
# evaluation. A rerun on the same warm machine reuses the dataset / cache and resumes each variant's checkpoint.
#   TRAIN_MIN (default 3.5; auto = the rest of LIMIT less EVAL_RESERVE s) minutes of training per variant, EVAL_FRAMES (default 150) val frames, FRAMES (3000),
#   REFINE_SCENES (default 0) val scenes of the full-size refinement experiment run in the background, NO_EVAL=1
#   to stop after training (the evaluation then gets the next warm call). INIT=DIR starts each variant from exported
#   parameters (<variant>.json + parts, e.g. the ones carried back from an earlier machine) instead of random init
#   (a fresh optimizer; a checkpoint of this machine's run still takes precedence on a rerun).
# Timings of each part: experiments/README.md (gen_dataset, train_posenet). On a 10-minute call, give the
# evaluation its own warm call (same machine: dataset and params stay in /tmp).
[ -n "$NO_SETUP" ] || source tools/gpu/setup.sh
R=${R:-/tmp/pn}; DS=${DS:-/tmp/ds_prim}; mkdir -p $R; T0=$(date +%s)
# FRAMES defaults to the previous call's value on this machine: another value would rebuild the cache (~200 s)
TRAIN_MIN=${TRAIN_MIN:-3.5}; EVAL_FRAMES=${EVAL_FRAMES:-150}; FRAMES=${FRAMES:-$(cat $R/frames 2>/dev/null || echo 3000)}
echo $FRAMES > $R/frames
M=${MODEL:-"model.image_size=128 model.grid_size=32 model.width_mult=0.5 model.trunk_blocks=[2,2,2,2] model.compute_dtype=bfloat16"}
D="data.n_points=500 data.n_model_points=300 data.max_frames=$FRAMES data.threads=4 data.max_objects=16"
pack() { tar czf $OUT/$1.tgz -C $R $(cd $R && ls -d $2 2>/dev/null) 2>/dev/null; }
if [ ! -f $DS/generate_summary.json ]; then
  S=$(date +%s); timeout ${GEN_S:-300} python3 -m experiments.gen_dataset out=$DS scenes=${SCENES:-1200} frames=15 workers=${WORKERS:-16} \
    progress=false > $R/dataset.log 2>&1; echo "dataset rc=$? wall=$(( $(date +%s) - S ))s"; tail -22 $R/dataset.log
  cp $DS/generate_summary.json $R/ 2>/dev/null; du -sh $DS | tee -a $R/dataset.log; pack dataset "dataset.log generate_summary.json"
fi
[ -f $DS/generate_summary.json ] || { echo "no dataset"; exit 1; }
# optional, in the background while the networks train: the full-size refinement experiment (issue "MoreFusion core")
# on the first REFINE_SCENES val scenes (resumable per scene: a rerun continues), packed at the end of the call
if [ "${REFINE_SCENES:-0}" -gt 0 ]; then
  RL=$(( ${LIMIT:-585} - ($(date +%s) - T0) - 25 ))
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.12 timeout $RL python3 -m experiments.eval_refinement dataset=$DS split=val \
    scenes=$REFINE_SCENES frames=15 out=$R/refine n_png=3 progress=false >> $R/refine.log 2>&1 &
  RPID=$!
fi
# train instance cache once (max_steps=0 trains nothing), shared by the three variant runs
S=$(date +%s); python3 -m experiments.train_posenet out=$R/cache_run data.cache_threads=${CACHE_THREADS:-12} dataset=$DS gen.enabled=false $M $D \
  train.max_steps=0 eval.enabled=false export.enabled=false progress=false compile_cache=/tmp/jc > $R/cache.log 2>&1
echo "cache rc=$? $(( $(date +%s) - S ))s"; grep "\[data\]" $R/cache.log; tail -3 $R/cache.log
if [ "$TRAIN_MIN" = auto ]; then  # what is left of LIMIT, less EVAL_RESERVE s (default 40) for packing / evaluation
  TRAIN_MIN=$(awk "BEGIN{printf \"%.2f\", (${LIMIT:-585} - $(date +%s) + $T0 - ${EVAL_RESERVE:-40}) / 60}"); fi
echo "training ${TRAIN_MIN} min per variant"
awk "BEGIN{exit !($TRAIN_MIN < 1.5)}" && { echo "less than 1.5 min left for training: skip it"; TRAIN_MIN=0; }
TP=""
for v in morefusion morefusion-occ densefusion; do
  [ "$TRAIN_MIN" = 0 ] && continue
  mkdir -p $R/run_$v; ln -sfn $R/cache_run/cache $R/run_$v/cache
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.26 python3 -m experiments.train_posenet out=$R/run_$v dataset=$DS gen.enabled=false \
    variants=[$v] $M $D train.batch_size=${BATCH:-32} train.lr=0.0003 train.max_steps=1000000 train.max_minutes=$TRAIN_MIN \
    train.log_every=10 train.ckpt_minutes=1 eval.enabled=false export.pack=false progress=false compile_cache=/tmp/jc \
    ${INIT:+train.init_params=$INIT} > $R/train_$v.log 2>&1 &
  TP="$TP $!"
done
[ -n "$TP" ] && wait $TP; echo "train done $(( $(date +%s) - T0 ))s"
mkdir -p $R/all/params; for v in morefusion morefusion-occ densefusion; do tail -4 $R/train_$v.log
  cp $R/run_$v/params/* $R/all/params/; cp $R/run_$v/train_summary.md $R/summary_$v.md; cp $R/run_$v/$v/metrics.jsonl $R/metrics_$v.jsonl; done
pack train "train_*.log summary_*.md metrics_*.jsonl cache.log"
tar cf - -C $R/all params | split -b 15m - $OUT/params.tar.part
pack_refine() { [ -n "$RPID" ] && { wait $RPID; echo "refine rc=$?"; tail -30 $R/refine.log; pack refine "refine.log refine"; }; }
L=$(( ${LIMIT:-585} - ($(date +%s) - T0) )); L=$(( L > 200 ? L - 50 : L - 20 )); echo "eval time ${L}s"
[ -n "$NO_EVAL" ] && L=0
[ $L -lt 30 ] && { echo "no evaluation in this call (run eval_posenet on the carried-back params)"; pack_refine; exit 0; }
timeout $L python3 -m experiments.eval_posenet out=$R/all dataset=$DS max_frames=$EVAL_FRAMES n_points=500 \
  threads=12 progress=false compile_cache=/tmp/jc > $R/eval.log 2>&1; echo "eval rc=$?"; tail -40 $R/eval.log
cp -r $R/all/eval $R/eval_out 2>/dev/null; pack eval "eval.log eval_out"
pack_refine
# speed of the trained (reduced) network: train step alone on the GPU, 10-object inference (target < 20 ms), frame ->
# refined poses on a dataset frame (issue "pose network", Performance)
L=$(( ${LIMIT:-585} - ($(date +%s) - T0) - 10 )); echo "bench time ${L}s"
if [ $L -gt 60 ]; then timeout $L python3 -m experiments.bench_posenet out=$R/bench $M n_points=500 n_model_points=300 \
  batch_size=${BATCH:-32} train_steps=20 infer_reps=20 e2e.dataset=$DS e2e.reps=5 variants=[morefusion,densefusion] \
  params_dir=$R/all/params compile_cache=/tmp/jc > $R/bench.log 2>&1; echo "bench rc=$?"; tail -20 $R/bench.log
  pack bench "bench.log bench"; fi
L=$(( ${LIMIT:-585} - ($(date +%s) - T0) )); echo "mfcore time ${L}s"
if [ $L -gt 40 ]; then timeout $L python3 -m experiments.bench_mfcore n_objects=10 width=640 height=480 n_points=1000 \
  icc_batch=[1,8] repeats=20 out=$R/mfcore > $R/mfcore.log 2>&1; echo "mfcore rc=$?"; tail -20 $R/mfcore.log; pack mfcore "mfcore.log mfcore"; fi
