# ReorientBot's two scorers trained on one GPU from carried label folders (gen_reorient_labels output), one call:
#   TOOL=l POSE=.cache/rb_l/pose WP=.cache/rb_l/wp bash tools/gpu/reorientbot_train.sh
# The pose and waypoint models train side by side (two processes on the GPU); each run's parameters, metrics,
# curve and summary come back in $OUT/rb_train_$TOOL.tgz (checkpoints stay on the machine).
# Env: TOOL (l), POSE / WP (label folders), STEPS_POSE / STEPS_WP (750 / 1250: the tool-I reduced-scale protocol of
# experiments/README.md), TRAIN / VAL ([0,400] / [400,480]) seed ranges, EVERY (250) validation and checkpoint steps.
[ -n "$NO_SETUP" ] || source tools/gpu/setup.sh
TOOL=${TOOL:-l}; R=${R:-/tmp/rbt}; mkdir -p $R $OUT; T0=$(date +%s)
trap 'tar czf $OUT/rb_train_$TOOL.tgz -C $R $(cd $R && ls -d */*_params.npz */*_metrics.jsonl */*_curve.png */summary.json *.log 2>/dev/null) 2>/dev/null' EXIT
P=""
for k in pose waypoint; do
  [ $k = pose ] && L=${POSE:-.cache/rb_l/pose} S=${STEPS_POSE:-750} || L=${WP:-.cache/rb_l/wp} S=${STEPS_WP:-1250}
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 python3 -m experiments.train_reorientbot out=$R/$k labels=$L tool=$TOOL models=[$k] \
    train_seeds=${TRAIN:-[0,400]} val_seeds=${VAL:-[400,480]} steps=$S val_every=${EVERY:-250} ckpt_every=${EVERY:-250} \
    compile_cache=/tmp/jc > $R/train_$k.log 2>&1 &
  P="$P $!"
done
wait $P
for k in pose waypoint; do tail -3 $R/train_$k.log; done
echo "wall $(( $(date +%s) - T0 )) s"
