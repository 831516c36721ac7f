# SafePicking's three learned variants at the authors' scale on one GPU, then the full evaluation, in calls of
# <= 10 min on one warm machine (runs, checkpoints and the compile cache stay in /tmp between calls):
#   STEP=1 bash tools/gpu/safepicking_train.sh   # repeat: the three variants train side by side, each call resumes
#   STEP=2 bash tools/gpu/safepicking_train.sh   # repeat: eval_safepicking on the test piles (resumable), all cores
# Variants as the authors' released checkpoints: fusion_net and openloop_pose_net with noise training, conv_net
# without. Actors: the batched environment (IMPL=jax MJX-JAX, or warp once warp-lang is installed: setup.sh),
# ACTORS (256) episodes per round. A call's training stops cleanly after TRAIN_MIN (8) minutes (max_minutes; the
# checkpoint is written at the stop, so the next STEP=1 call goes on); CKPT (20) rounds between checkpoints.
# Piles are carried (generate them on any machine: experiments/README.md, SafePicking): TRAIN_PILES
# (.cache/sp_train) and TEST_PILES (.cache/sp_test). Sizes: N (700000) transitions, BATCH (128), CAP (50000),
# STEPS (5) motions per episode, MEM (0.28) GPU memory fraction per process, EVAL_PILES ([] = every test pile of
# the folder), TABLE_PILES (600: the tables over the first 600 piles valid for every method, as the design's),
# EVAL_S (540) s of evaluation per call, WORKERS (0 = every core), GIFS (5), R (/tmp/spt).
# Side by side, processes time-slice the GPU between CUDA contexts: three pose-network trainings got a third of one
# process' aggregate steps/s that way (2026-12-24). Measure the variants' rates alone and side by side in the first
# call (MPS=1 starts the CUDA MPS daemon in setup.sh; VARIANTS= one variant for a rate alone) before a long run.
# Each call leaves <= 8 files (< 16 MiB) in $OUT: sp_train.tgz (params.npz, metrics.jsonl, curve.png,
# summary.json and the log of each variant) or sp_eval.tgz (tables, summary, episode records, GIFs).
[ -n "$NO_SETUP" ] || source tools/gpu/setup.sh
R=${R:-/tmp/spt}; mkdir -p $R $OUT; T0=$(date +%s); STEP=${STEP:-1}
TRAIN_PILES=${TRAIN_PILES:-.cache/sp_train}; TEST_PILES=${TEST_PILES:-.cache/sp_test}
VARIANTS=${VARIANTS:-"fusion_net:true openloop_pose_net:true conv_net:false"}
pack_train() { tar czf $OUT/sp_train.tgz -C $R $(cd $R && ls -d */params.npz */metrics.jsonl */curve.png \
  */summary.json train_*.log 2>/dev/null) 2>/dev/null; }
echo "STEP=$STEP R=$R"
case $STEP in
1)
  [ -d $TRAIN_PILES ] || { echo "no train piles in $TRAIN_PILES (carry a gen_safepicking_piles folder)"; exit 1; }
  trap pack_train EXIT
  P=""
  for vn in $VARIANTS; do
    v=${vn%%:*}; noise=${vn##*:}
    XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.28} timeout $(( ${LIMIT:-585} - 20 )) python3 -m experiments.train_safepicking \
      out=$R/$v variant=$v noise=$noise piles.folder=$TRAIN_PILES actors=${ACTORS:-256} actor_backend=batched \
      actor_impl=${IMPL:-jax} n_transitions=${N:-700000} max_minutes=${TRAIN_MIN:-8} ckpt_every=${CKPT:-20} keep=2 \
      dqn.batch_size=${BATCH:-128} dqn.replay_capacity=${CAP:-50000} dqn.warmup_transitions=${WARMUP:-1000} \
      dqn.max_episode_steps=${STEPS:-5} progress=false compile_cache=/tmp/jc >> $R/train_$v.log 2>&1 &
    P="$P $!"
  done
  ( while sleep 60; do for vn in $VARIANTS; do v=${vn%%:*}; tail -1 $R/$v/metrics.jsonl 2>/dev/null | cut -c1-300; done
      pack_train; done ) & BG=$!
  wait $P; kill $BG 2>/dev/null
  for vn in $VARIANTS; do v=${vn%%:*}; echo "== $v"; tail -3 $R/train_$v.log; done
  echo "train wall $(( $(date +%s) - T0 )) s" ;;
2)
  [ -d $TEST_PILES ] || { echo "no test piles in $TEST_PILES (carry a gen_safepicking_piles folder)"; exit 1; }
  trap 'tar czf $OUT/sp_eval.tgz -C $R $(cd $R && ls -d eval/tables.md eval/summary.json eval/episodes eval/gifs eval.log 2>/dev/null) 2>/dev/null' EXIT
  M="idle,naive,heuristic,rrt_connect"
  for vn in $VARIANTS; do v=${vn%%:*}; [ -f $R/$v/params.npz ] && M="$M,$v:$R/$v" || echo "no params for $v: run STEP=1 first"; done
  timeout ${EVAL_S:-540} python3 -m experiments.eval_safepicking out=$R/eval methods=[$M] piles.folder=$TEST_PILES \
    piles.ids=${EVAL_PILES:-[]} table_piles=${TABLE_PILES:-600} max_steps=${STEPS:-5} gif_episodes=${GIFS:-5} workers=${WORKERS:-0} \
    compile_cache=/tmp/jc >> $R/eval.log 2>&1
  echo "eval rc=$? (124: cut off, rerun STEP=2 to go on) $(( $(date +%s) - T0 )) s"; tail -30 $R/eval.log ;;
esac
