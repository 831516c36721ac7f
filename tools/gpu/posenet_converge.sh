# Pose network to convergence on both object sets (issue "Pose network trained to convergence inside one device
# budget"): four device calls of <= 10 min on one warm GPU machine (datasets, caches and checkpoints stay in /tmp).
# One training process at a time: on the H100 three (or six) training processes side by side time-slice the GPU
# between CUDA contexts and got 1.3-1.9 steps/s each, against 34-40 steps/s for one process alone (2026-12-24,
# reduced network, batch 32), so the variants run one after another, each for its DECAY steps (the same steps for a
# variant on both sets, whatever else shares the machine), to its plateau, or for TRAIN_MIN minutes at most.
#   STEP=data  SETS="p"            datasets + train / val instance caches of the named sets
#   STEP=train JOBS="p:morefusion"  the named set:variant jobs, one after another (resumable)
#   STEP=eval                        evaluation of both sets with bootstrap statistics
# Carry (64 MiB a call, the tracked tree ~10 MB included): .whl (mujoco, mujoco-mjx, trimesh, manifold3d, rtree,
# pyopengl; ompl, glfw and websockets are not needed here) + .gl fill the first call, so the YCB set's
# .cache/ycb_small.tgz (tar czf .cache/ycb_small.tgz -C ../shared/ycb models, ~30 MB) and .cache/hulls.tgz
# (tar czf .cache/hulls.tgz -C ~/.cache clutterbot, ~16 MB) come in the second, on the warm machine (the wheels stay
# installed in /tmp/site). The primitives need no hull cache. Planned as calls (~27 min with the start):
#   1 (.whl .gl): export CALL_T0=$(date +%s); STEP=data SETS=p bash tools/gpu/posenet_converge.sh && STEP=train JOBS=p:morefusion bash tools/gpu/posenet_converge.sh
#   2 (.cache/ycb_small.tgz .cache/hulls.tgz): source tools/gpu/setup.sh; export NO_SETUP=1 CALL_T0=$(date +%s);
#        STEP=data SETS=y CACHE_THREADS=8 bash tools/gpu/posenet_converge.sh & STEP=train JOBS="p:morefusion-occ p:densefusion" bash tools/gpu/posenet_converge.sh; wait
#   3: STEP=train JOBS="y:morefusion y:morefusion-occ y:densefusion" bash tools/gpu/posenet_converge.sh
#   4: STEP=eval bash tools/gpu/posenet_converge.sh
# (the data step of one set runs beside training: mostly CPU work; setup.sh is sourced once, before both.)
# A step cut off can be rerun: generation, caches and training resume (train.max_minutes is per run, the cosine
# schedule runs over DECAY steps in total). Each call leaves <= 8 files (< 16 MiB) in $OUT, packed on exit.
# Sizes (env): SCENES_P / SCENES_Y (720 / 480) scenes of FPS (15) frames, FRAMES (3000) train and VAL_FRAMES (300)
# val frames of the caches, CACHE_THREADS (16), TRAIN_MIN (3.5) minutes per job at most (less where the call's jobs
# would not end within LIMIT (570) s), VAL_EVERY (500) steps, PATIENCE (4) validations, DECAY_MF / DECAY_DF
# (4800 / 5600) cosine-decay steps of morefusion(-occ) / densefusion and their steps (MAX_STEPS; one process alone
# ran 34 / 40 steps/s: ~2.4 min a job; a morefusion run alone reached its val-AUC plateau, 0.486, by ~5000 steps of
# a 6500-step schedule), EVAL_FRAMES_P / EVAL_FRAMES_Y (500 / 720:
# >= 3000 instances each, 6.2 / 4.2 instances a frame), N_BOOT (1000), EVAL_ARGS (refine=[none,icp]), BATCH (32),
# MODEL (network keys), W / H (640 / 480) image size, CACHE_MEM / TRAIN_MEM (0.3 / 0.6) GPU memory fractions,
# WORKERS (16) generation processes, YCB (YCB_DIR of setup.sh, else ../shared/ycb/models), R (/tmp/pnc) work
# folder, NO_SETUP=1 (setup.sh already sourced, or a CPU dry run), CALL_T0 (the call's start, for LIMIT, when a
# call runs several steps).
[ -n "$NO_SETUP" ] || source tools/gpu/setup.sh
R=${R:-/tmp/pnc}; mkdir -p $R $OUT; T0=${CALL_T0:-$(date +%s)}; STEP=${STEP:-data}; SETS=${SETS:-"p y"}
YCB=${YCB:-${YCB_DIR:-../shared/ycb/models}}
SCENES_P=${SCENES_P:-720}; SCENES_Y=${SCENES_Y:-480}; FPS=${FPS:-15}; FRAMES=${FRAMES:-3000}; VAL_FRAMES=${VAL_FRAMES:-300}
TRAIN_MIN=${TRAIN_MIN:-3.5}; VAL_EVERY=${VAL_EVERY:-500}; PATIENCE=${PATIENCE:-4}; BATCH=${BATCH:-32}
M=${MODEL:-"model.image_size=128 model.grid_size=32 model.width_mult=0.5 model.trunk_blocks=[2,2,2,2] model.compute_dtype=bfloat16"}
NP=${NP:-500}; NMP=${NMP:-300}
D="data.n_points=$NP data.n_model_points=$NMP data.max_frames=$FRAMES data.threads=4 data.max_objects=16 train.val_frames=$VAL_FRAMES"
OBJ_p="objects=primitives"; OBJ_y="objects=ycb objects_dir=$YCB"
pack() { tar czf $OUT/$1.tgz -C $R $(cd $R && ls -d $2 2>/dev/null) 2>/dev/null; }
echo "STEP=$STEP R=$R"
case $STEP in
data)
  trap 'pack data_$(echo $SETS | tr -d " ") "gen_*.log cache_*.log summary_gen_*.json"' EXIT
  for s in $SETS; do
    [ -f $R/ds_$s/generate_summary.json ] && continue
    eval O=\$OBJ_$s; [ $s = p ] && N=$SCENES_P || N=$SCENES_Y
    S=$(date +%s); timeout ${GEN_S:-240} python3 -m experiments.gen_dataset out=$R/ds_$s scenes=$N frames=$FPS \
      workers=${WORKERS:-16} width=${W:-640} height=${H:-480} $O progress=false > $R/gen_$s.log 2>&1
    echo "dataset $s rc=$? $(( $(date +%s) - S )) s"; tail -4 $R/gen_$s.log
    cp $R/ds_$s/generate_summary.json $R/summary_gen_$s.json 2>/dev/null
  done
  # train + val instance caches (train.max_steps=0 trains nothing), one set after another (CPU bound)
  for s in $SETS; do
    eval O=\$OBJ_$s; S=$(date +%s)
    XLA_PYTHON_CLIENT_MEM_FRACTION=${CACHE_MEM:-0.3} python3 -m experiments.train_posenet out=$R/cache_$s dataset=$R/ds_$s $O \
      gen.enabled=false variants=[densefusion] $M $D data.cache_threads=${CACHE_THREADS:-16} train.max_steps=0 train.val_every=1 \
      eval.enabled=false export.enabled=false progress=false compile_cache=/tmp/jc > $R/cache_$s.log 2>&1
    echo "cache $s rc=$? $(( $(date +%s) - S )) s:"; grep "\[data\]" $R/cache_$s.log; tail -2 $R/cache_$s.log
  done ;;
train)
  [ -n "$JOBS" ] || { echo "JOBS must name set:variant jobs, e.g. JOBS=\"p:morefusion p:densefusion\""; exit 2; }
  TAG=$(echo $JOBS | tr ' :' '_-')
  trap "pack train_$TAG \"train_*.log summary_*.md metrics_*.jsonl curves_*.png\"" EXIT
  NLEFT=$(echo $JOBS | wc -w)
  for job in $JOBS; do
    s=${job%%:*}; v=${job#*:}; eval O=\$OBJ_$s
    # this job's minutes: TRAIN_MIN, or its share of what is left of the call (LIMIT s) if that is less
    TM=$(awk -v t=$TRAIN_MIN -v l=$(( ${LIMIT:-570} - ($(date +%s) - T0) )) -v n=$NLEFT 'BEGIN {m=(l/n-25)/60; if (m<t) t=m; if (t<0.2) t=0.2; printf "%.2f", t}')
    NLEFT=$(( NLEFT - 1 ))
    case $v in morefusion|morefusion-occ) DEC=${DECAY_MF:-4800} ;; densefusion) DEC=${DECAY_DF:-5600} ;;
      *) echo "unknown variant '$v' in JOBS (morefusion, morefusion-occ, densefusion)"; exit 2 ;; esac
    [ -d $R/cache_$s/cache ] || { echo "no cache for $s: run STEP=data SETS=$s first"; exit 1; }
    mkdir -p $R/run_${s}_$v; ln -sfn $R/cache_$s/cache $R/run_${s}_$v/cache; S=$(date +%s)
    XLA_PYTHON_CLIENT_MEM_FRACTION=${TRAIN_MEM:-0.6} python3 -m experiments.train_posenet out=$R/run_${s}_$v dataset=$R/ds_$s $O \
      gen.enabled=false variants=[$v] $M $D train.batch_size=$BATCH train.lr=${LR:-0.0003} train.max_steps=${MAX_STEPS:-$DEC} \
      train.max_minutes=$TM train.schedule=warmup_cosine train.warmup_steps=${WARMUP:-200} train.decay_steps=$DEC \
      train.val_every=$VAL_EVERY train.patience=$PATIENCE train.log_every=${LOG_EVERY:-10} train.ckpt_minutes=1 \
      eval.enabled=false export.pack=false progress=false compile_cache=/tmp/jc > $R/train_${s}_$v.log 2>&1
    echo "train $s:$v rc=$? $(( $(date +%s) - S )) s"; grep -A2 "^| variant" $R/train_${s}_$v.log | tail -1
    mkdir -p $R/params_$s; cp $R/run_${s}_$v/params/* $R/params_$s/ 2>/dev/null
    cp $R/run_${s}_$v/train_summary.md $R/summary_${s}_$v.md 2>/dev/null
    cp $R/run_${s}_$v/$v/metrics.jsonl $R/metrics_${s}_$v.jsonl; cp $R/run_${s}_$v/$v/curves.png $R/curves_${s}_$v.png 2>/dev/null
  done ;;
eval)
  trap 'pack eval "eval_*.log eval_p/eval/*.md eval_p/eval/*.json eval_p/eval/*.png eval_y/eval/*.md eval_y/eval/*.json eval_y/eval/*.png"' EXIT
  for s in p y; do
    eval O=\$OBJ_$s; eval EF=\${EVAL_FRAMES_$(echo $s | tr py PY):-}; [ -n "$EF" ] || { [ $s = p ] && EF=500 || EF=720; }
    mkdir -p $R/eval_$s
    L=$(( ${LIMIT:-585} - ($(date +%s) - T0) - 20 )); [ $s = p ] && L=$(( L / 2 ))
    [ -d $R/params_$s ] || { echo "no params for $s: run its STEP=train jobs first"; continue; }
    timeout $L python3 -m experiments.eval_posenet out=$R/eval_$s params_dir=$R/params_$s dataset=$R/ds_$s $O \
      max_frames=$EF n_points=$NP n_boot=${N_BOOT:-1000} threads=12 progress=false \
      ${EVAL_ARGS:-refine=[none,icp]} compile_cache=/tmp/jc > $R/eval_$s.log 2>&1; echo "eval $s rc=$?"; tail -30 $R/eval_$s.log
  done ;;
*) echo "STEP must be data, train or eval"; exit 2 ;;
esac
echo "step $STEP wall $(( $(date +%s) - T0 )) s"
