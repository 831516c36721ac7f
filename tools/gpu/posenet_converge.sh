# Pose network to convergence on both object sets (issue "Pose network trained to convergence inside one device
# budget"): four device calls of <= 10 min on one warm GPU machine (datasets, caches and checkpoints stay in /tmp):
#   STEP=1 bash tools/gpu/posenet_converge.sh   # ~7 min: primitives + YCB datasets, train / val instance caches
#   STEP=2 bash tools/gpu/posenet_converge.sh   # ~7 min: primitives, the three variants concurrently (val curves)
#   STEP=3 bash tools/gpu/posenet_converge.sh   # ~7 min: YCB, the same
#   STEP=4 bash tools/gpu/posenet_converge.sh   # ~4 min: evaluation of both sets with bootstrap statistics
# Carry (64 MiB a call, the tracked tree ~10 MB included): .whl (mujoco, mujoco-mjx, trimesh, manifold3d, rtree,
# pyopengl; ompl, glfw and websockets are not needed here) + .gl fill the first call, so the YCB set's
# .cache/ycb_small.tgz (tar czf .cache/ycb_small.tgz -C ../shared/ycb models, ~30 MB) and .cache/hulls.tgz
# (tar czf .cache/hulls.tgz -C ~/.cache clutterbot, ~17 MB) come in the second, on the warm machine (the wheels stay
# installed in /tmp/site). The primitives need no hull cache. As calls:
#   1 (.whl .gl):  SETS=p STEP=1 bash tools/gpu/posenet_converge.sh
#   2 (.cache/ycb_small.tgz .cache/hulls.tgz):  SETS=y STEP=1 CACHE_MEM=0.12 bash tools/gpu/posenet_converge.sh &
#        STEP=2 bash tools/gpu/posenet_converge.sh; wait
#   3: STEP=3 ...;  4: STEP=4 ...
# A step cut off can be rerun: generation, caches and training resume (train.max_minutes is per call, the cosine
# schedule runs over DECAY steps in total). Each call leaves <= 8 files (< 16 MiB) in $OUT, packed on exit.
# Sizes (env): SCENES_P / SCENES_Y (720 / 480) scenes of FPS (15) frames, FRAMES (3000) train and VAL_FRAMES (300)
# val frames of the caches, TRAIN_MIN (6) minutes per variant, VAL_EVERY (500) steps, PATIENCE (6) validations,
# DECAY_MF / DECAY_DF (6500 / 9500) cosine-decay steps of morefusion(-occ) / densefusion, EVAL_FRAMES (150),
# N_BOOT (1000), EVAL_ARGS (refine=[none,icp]: ICC did not fit a call before), BATCH (32), MODEL (network keys),
# W / H (640 / 480) image size, SETS ("p y") the sets STEP=1 makes, CACHE_MEM / TRAIN_MEM (0.4 / 0.28) GPU memory
# fractions of a cache / training process (STEP=1 of one set can run beside STEP=2 with CACHE_MEM=0.12), WORKERS (16) generation processes,
# YCB (YCB_DIR of setup.sh, else ../shared/ycb/models), R (/tmp/pnc) work folder, NO_SETUP=1 (CPU dry run).
[ -n "$NO_SETUP" ] || source tools/gpu/setup.sh
R=${R:-/tmp/pnc}; mkdir -p $R $OUT; T0=$(date +%s); STEP=${STEP:-1}; SETS=${SETS:-"p y"}
YCB=${YCB:-${YCB_DIR:-../shared/ycb/models}}
SCENES_P=${SCENES_P:-720}; SCENES_Y=${SCENES_Y:-480}; FPS=${FPS:-15}; FRAMES=${FRAMES:-3000}; VAL_FRAMES=${VAL_FRAMES:-300}
TRAIN_MIN=${TRAIN_MIN:-6}; VAL_EVERY=${VAL_EVERY:-500}; PATIENCE=${PATIENCE:-6}; BATCH=${BATCH:-32}
M=${MODEL:-"model.image_size=128 model.grid_size=32 model.width_mult=0.5 model.trunk_blocks=[2,2,2,2] model.compute_dtype=bfloat16"}
NP=${NP:-500}; NMP=${NMP:-300}
D="data.n_points=$NP data.n_model_points=$NMP data.max_frames=$FRAMES data.threads=4 data.max_objects=16 train.val_frames=$VAL_FRAMES"
OBJ_p="objects=primitives"; OBJ_y="objects=ycb objects_dir=$YCB"
pack() { tar czf $OUT/$1.tgz -C $R $(cd $R && ls -d $2 2>/dev/null) 2>/dev/null; }
echo "STEP=$STEP R=$R"
case $STEP in
1)
  trap 'pack step1 "gen_*.log cache_*.log summary_gen_*.json"' EXIT
  for s in $SETS; do
    [ -f $R/ds_$s/generate_summary.json ] && continue
    eval O=\$OBJ_$s; [ $s = p ] && N=$SCENES_P || N=$SCENES_Y
    S=$(date +%s); timeout ${GEN_S:-240} python3 -m experiments.gen_dataset out=$R/ds_$s scenes=$N frames=$FPS \
      workers=${WORKERS:-16} width=${W:-640} height=${H:-480} $O progress=false > $R/gen_$s.log 2>&1
    echo "dataset $s rc=$? $(( $(date +%s) - S )) s"; tail -4 $R/gen_$s.log
    cp $R/ds_$s/generate_summary.json $R/summary_gen_$s.json 2>/dev/null
  done
  # train + val instance caches of both sets concurrently (train.max_steps=0 trains nothing)
  P=""
  for s in $SETS; do
    eval O=\$OBJ_$s
    XLA_PYTHON_CLIENT_MEM_FRACTION=${CACHE_MEM:-0.4} python3 -m experiments.train_posenet out=$R/cache_$s dataset=$R/ds_$s $O \
      gen.enabled=false variants=[densefusion] $M $D data.cache_threads=${CACHE_THREADS:-8} train.max_steps=0 train.val_every=1 \
      eval.enabled=false export.enabled=false progress=false compile_cache=/tmp/jc > $R/cache_$s.log 2>&1 &
    P="$P $!"
  done
  wait $P; for s in $SETS; do echo "cache $s:"; grep "\[data\]" $R/cache_$s.log; tail -2 $R/cache_$s.log; done ;;
2|3)
  [ $STEP = 2 ] && s=p || s=y; eval O=\$OBJ_$s
  [ -d $R/cache_$s/cache ] || { echo "no cache for $s: run STEP=1 first"; exit 1; }
  trap "pack train_$s \"train_${s}_*.log summary_${s}_*.md metrics_${s}_*.jsonl curves_${s}_*.png\"" EXIT
  TP=""
  for v in morefusion morefusion-occ densefusion; do
    [ $v = densefusion ] && DEC=${DECAY_DF:-9500} || DEC=${DECAY_MF:-6500}
    mkdir -p $R/run_${s}_$v; ln -sfn $R/cache_$s/cache $R/run_${s}_$v/cache
    XLA_PYTHON_CLIENT_MEM_FRACTION=${TRAIN_MEM:-0.28} python3 -m experiments.train_posenet out=$R/run_${s}_$v dataset=$R/ds_$s $O \
      gen.enabled=false variants=[$v] $M $D train.batch_size=$BATCH train.lr=${LR:-0.0003} train.max_steps=${MAX_STEPS:-1000000} \
      train.max_minutes=$TRAIN_MIN train.schedule=warmup_cosine train.warmup_steps=${WARMUP:-200} train.decay_steps=$DEC \
      train.val_every=$VAL_EVERY train.patience=$PATIENCE train.log_every=${LOG_EVERY:-10} train.ckpt_minutes=1 \
      eval.enabled=false export.pack=false progress=false compile_cache=/tmp/jc > $R/train_${s}_$v.log 2>&1 &
    TP="$TP $!"
  done
  # partial results every minute (a call cut off still brings back the curves so far)
  ( while sleep 60; do for v in morefusion morefusion-occ densefusion; do
      cp $R/run_${s}_$v/$v/metrics.jsonl $R/metrics_${s}_$v.jsonl 2>/dev/null; done
      pack train_$s "train_${s}_*.log metrics_${s}_*.jsonl"; done ) & BG=$!
  wait $TP; kill $BG 2>/dev/null
  echo "train $s done $(( $(date +%s) - T0 )) s"
  mkdir -p $R/params_$s
  for v in morefusion morefusion-occ densefusion; do tail -3 $R/train_${s}_$v.log
    cp $R/run_${s}_$v/params/* $R/params_$s/ 2>/dev/null; cp $R/run_${s}_$v/train_summary.md $R/summary_${s}_$v.md
    cp $R/run_${s}_$v/$v/metrics.jsonl $R/metrics_${s}_$v.jsonl; cp $R/run_${s}_$v/$v/curves.png $R/curves_${s}_$v.png
  done
  tar cf - -C $R params_$s | split -b 15m - $OUT/params_$s.tar.part ;;
4)
  trap 'pack eval "eval_*.log eval_p/eval eval_y/eval"' EXIT
  for s in p y; do
    eval O=\$OBJ_$s; mkdir -p $R/eval_$s
    L=$(( ${LIMIT:-585} - ($(date +%s) - T0) - 20 )); [ $s = p ] && L=$(( L / 2 ))
    [ -d $R/params_$s ] || { echo "no params for $s: run STEP=$([ $s = p ] && echo 2 || echo 3) first"; continue; }
    timeout $L python3 -m experiments.eval_posenet out=$R/eval_$s params_dir=$R/params_$s dataset=$R/ds_$s $O \
      max_frames=${EVAL_FRAMES:-150} n_points=$NP n_boot=${N_BOOT:-1000} threads=12 progress=false \
      ${EVAL_ARGS:-refine=[none,icp]} compile_cache=/tmp/jc > $R/eval_$s.log 2>&1; echo "eval $s rc=$?"; tail -30 $R/eval_$s.log
  done ;;
*) echo "STEP must be 1, 2, 3 or 4"; exit 2 ;;
esac
echo "step $STEP wall $(( $(date +%s) - T0 )) s"
