# Short GPU benchmarks of ReorientBot (scoring, planning, labels) and SafePicking (learner, batched MJX-JAX env vs
# native on all cores), one call of <= 10 min: source tools/gpu/setup.sh first (or NO_SETUP=1), then
#   bash tools/gpu/short_bench.sh
# Env: RB_S / SP_S (330 / 200) s limits of the two benchmarks, RB_SCORERS (the tool-I scorers in experiments/results) for the learned planning rows, SP_EPISODES (256) batched episodes, R (/tmp/sb).
[ -n "$NO_SETUP" ] || source tools/gpu/setup.sh
R=${R:-/tmp/sb}; mkdir -p $R $OUT; T0=$(date +%s)
trap 'tar czf $OUT/short_bench.tgz -C $R $(cd $R && ls -d */table.md */summary.json *.log 2>/dev/null) 2>/dev/null' EXIT
timeout ${RB_S:-330} python3 -m experiments.bench_reorientbot out=$R/bench_reorientbot piles.generate=12 \
  scoring.poses=40960 scoring.waypoint_poses=1000 scoring.repeats=50 planning.tasks=5 planning.max_plans=96 \
  planning.max_poses=0 planning.rrt_timeout=1.0 planning.scorers=${RB_SCORERS:-experiments/results/2026-12-18_cpu/reorientbot_learned_i/scorers} labels.backends=[mujoco,mjx] labels.seeds=8 labels.samples_per_seed=100 \
  labels.rrt_timeout=1.0 labels.workers=0 labels.ik_batch=64 compile_cache=/tmp/jc > $R/bench_reorientbot.log 2>&1
echo "bench_reorientbot rc=$? $(( $(date +%s) - T0 )) s"; tail -40 $R/bench_reorientbot.log
timeout ${SP_S:-200} python3 -m experiments.bench_safepicking out=$R/bench_safepicking tasks=[learner,env] \
  piles.generate=16 piles.objects_per_pile=8 env.episodes=${SP_EPISODES:-256} env.max_steps=5 batched.impl=jax \
  learner.batch_size=128 learner.replay_capacity=50000 learner.steps=50 compile_cache=/tmp/jc > $R/bench_safepicking.log 2>&1
echo "bench_safepicking rc=$? $(( $(date +%s) - T0 )) s"; tail -30 $R/bench_safepicking.log
