# One call on a rented GPU machine (<= 540 s with setup; LIMIT overrides): MJX pile settling and drops at the levers measured on the
# dev CPU (issue "GPU label generation", experiments/README.md "MJX-JAX levers"). Each step has a timeout and packs
# its results into $OUT/<step>.tgz as soon as it ends (bench_piles also rewrites its JSON after every row), so a call
# cut off midway still returns the finished steps. Same scenes on both backends; native runs on all host cores.
#   piles      primitives, 8 objects per pile, 2048 piles (per-batch composition), best CPU-measured settings (330 s:
#              the MJX-JAX row needs more than 200 s on an H100; compile times are logged as they happen):
#              grouped MJX collision + contact cap 96 + Newton 10 / line search 4 + phases stop at 98 % settled;
#              native with the same solver settings, same scenes (the ratio and height agreement are in the JSON)
#   drops      batched base vs streaming (refilled environments) + per-step levers, 65536 environments, vs native
#   ycb        YCB set (YCB_DIR from setup.sh), 8 objects, 1024 piles, best settings, both backends
#   piles_base the same 2048 piles with the exact defaults (grouped collision, no caps, 20/10 iterations)
#   piles_warp / ycb_warp  the piles / YCB sets on MuJoCo Warp (mjx_collision=warp, default solver, 12 contacts per
#              object) at WB piles (default 6144), native on the first PILES_B piles;
#              only where warp-lang is installed (2 parts: tools/gpu/warp_parts.sh). Warp builds its kernels on
#              the first run (177 s on a fresh machine, outside the timing; .warp/kernels.tgz carries them)
#   piles_warp_stream  Warp piles streamed (the gen_piles default): 8x WB piles through WB worlds;
#              bench_piles mjx_slots=, donated
#   ycb_warp_stream    the YCB set streamed, 4x WB piles through WB worlds
#   piles_warp_stream16 16x WB piles through WB worlds: less tail (the last wave's empty worlds) than 8x
#   piles_warp_stream8k 8x piles through 4/3 WB worlds (8192 at the default WB), donated
#   piles_warp_staged / piles_warp_nograph  Warp's CUDA graph mode: staged (one graph on fixed staging buffers) at
#              WB and 8192 piles; none (kernels launched one by one) at WB
#   piles_warp_donate  default graph mode, batch state donated to each chunk program (the default),
#              WB and 8192 piles in batch mode
#   gen_piles_warp    the label job itself: gen_piles with its defaults (auto backend, streamed through WB worlds,
#              per-pile classes, visibility in render worker processes) on 4x WB piles of 8 primitives (slower than the
#              bench rows: every world has a slot for each of the 14 classes)
#   gen_piles_warp_batch  the same with composition=per_batch (one class set per shard: no parked slots)
#   posenet_reduced / posenet_full  bench_posenet (train step, 10-object inference, frame -> refined poses)
# STEPS="piles_warp ycb_warp" runs only the named steps (e.g. a later call on the same warm machine, once warp is installed).
# Tiny CPU check of every command: SMOKE=1 bash tools/gpu/mjx_gpu.sh (OUT defaults to /tmp/mjx_gpu_out).
T0=$(date +%s)
if [ -z "$SMOKE" ]; then source tools/gpu/setup.sh; else export CLUTTERBOT_CACHE=${CLUTTERBOT_CACHE:-$PWD/.cache/clutterbot}; fi
OUT=${OUT:-/tmp/mjx_gpu_out}; mkdir -p $OUT
if [ -n "$SMOKE" ]; then TS=8; B=${LIMIT:-4000}; else TS=1; B=${LIMIT:-540}; fi  # CPU compiles are ~10x slower
R=/tmp/res_mjx; mkdir -p $R
left() { echo $(( B - ($(date +%s) - T0) )); }
# STEPS="a b": run only these steps (default: all whose needs are met)
step() { name=$1; t=$(( $2 * TS )); shift 2; [ -n "$STEPS" ] && [[ " $STEPS " != *" $name "* ]] && return
  l=$(( $(left) - 5 )); [ $t -gt $l ] && t=$l; [ $t -lt 20 ] && { echo "skip $name"; return; }
  echo "=== $name (${t}s, $(date +%T))"; timeout $t "$@" > $R/$name.log 2>&1; echo "rc=$?"; tail -14 $R/$name.log
  tar czf $OUT/$name.tgz -C $R $(ls $R | grep "^$name") 2>/dev/null; }
J=/tmp/jc
if [ -n "$SMOKE" ]; then  # tiny sizes for the CPU check
  PB=4; PY=2; WB=4; DB=8; DN=8; DQ=8; OBJ=3; NT=2; YCB_DIR=${YCB_DIR:-/tmp/ycb/models}
  PS="drop_steps=100 settle_steps=100 max_retries=0"; DS="drop.max_time=0.2 stream_factor=2"
  GS="drop_steps=100 settle_steps=100 max_retries=0 backend=mujoco contact_sheet=2 render_size=32"
else
  PB=${PILES_B:-1024}; PY=${YCB_B:-1024}; WB=${WARP_B:-6144}; DB=65536; DN=8192; DQ=2048; OBJ=8; NT=0; PS=""; GS=""
  DS="stream_factor=8"
fi
P="python3 -m experiments.bench_piles classes=[] objects_per_pile=$OBJ composition=per_batch nthread=$NT compile_cache=$J $PS"
BEST="max_contact_points=96 iterations=10 ls_iterations=4 stop_fraction=0.98"
step piles 330 $P batches=[$PB] backends=[mjx,mujoco] $BEST out=$R/piles/bench_piles.json
# MuJoCo Warp through MJX (impl="warp"), when warp-lang is installed (tools/gpu/warp_parts.sh)
if python3 -c "import warp" 2>/dev/null; then
  step piles_warp 400 $P batches=[$WB] backends=[mjx,mujoco] native_piles=$PB mjx_collision=warp out=$R/piles_warp/bench_piles.json
  [ -d "$YCB_DIR" ] && step ycb_warp 200 $P objects=ycb objects_dir=$YCB_DIR batches=[$WB] backends=[mjx,mujoco] \
    native_piles=$PY mjx_collision=warp out=$R/ycb_warp/bench_piles.json
  step piles_warp_stream 260 $P batches=[$(( WB * 8 ))] mjx_slots=$WB backends=[mjx,mujoco] native_piles=$PB \
    mjx_collision=warp out=$R/piles_warp_stream/bench_piles.json
  [ -d "$YCB_DIR" ] && step ycb_warp_stream 240 $P objects=ycb objects_dir=$YCB_DIR batches=[$(( WB * 4 ))] \
    mjx_slots=$WB backends=[mjx,mujoco] native_piles=$PY mjx_collision=warp out=$R/ycb_warp_stream/bench_piles.json
  # 8192 worlds, donated (12288 undonated was slower than 6144 on the H200; 8192 failed to allocate in batch mode on the H100)
  step piles_warp_stream8k 300 $P batches=[$(( WB * 32 / 3 ))] mjx_slots=$(( WB * 4 / 3 )) backends=[mjx,mujoco] \
    native_piles=$PB mjx_collision=warp out=$R/piles_warp_stream8k/bench_piles.json
  step piles_warp_stream16 420 $P batches=[$(( WB * 16 ))] mjx_slots=$WB backends=[mjx,mujoco] native_piles=$PB \
    mjx_collision=warp out=$R/piles_warp_stream16/bench_piles.json
  # Warp's CUDA graph mode (MJX default "warp": a graph per set of buffer addresses), at WB piles and at 8192 (4/3 WB),
  # which failed to allocate on an H100 in batch mode with at most 7.4 GB of the GPU in use
  step piles_warp_staged 270 $P batches=[$WB,$(( WB * 4 / 3 ))] backends=[mjx,mujoco] native_piles=$(( PB / 2 )) \
    mjx_collision=warp warp_graph_mode=warp_staged out=$R/piles_warp_staged/bench_piles.json
  # the default graph mode with the state donated to each chunk (XLA reuses the buffers: the same addresses again)
  step piles_warp_donate 250 $P batches=[$WB,$(( WB * 4 / 3 ))] backends=[mjx,mujoco] native_piles=$(( PB / 2 )) \
    mjx_collision=warp mjx_donate=true out=$R/piles_warp_donate/bench_piles.json
  # (piles_warp / ycb_warp / staged / nograph run with the default mjx_donate=true; add mjx_donate=false to compare)
  step piles_warp_nograph 200 $P batches=[$WB] backends=[mjx,mujoco] native_piles=$PB mjx_collision=warp \
    warp_graph_mode=none out=$R/piles_warp_nograph/bench_piles.json
  # the label job (shards stay in /tmp: 24576 piles are over the 16 MiB a returned file may have; manifest + sheet come back)
  GP="python3 -m experiments.gen_piles n=$(( WB * 4 )) objects_per_pile=$OBJ nthread=$NT compile_cache=$J $GS"
  for g in gen_piles_warp:per_pile gen_piles_warp_batch:per_batch; do n=${g%%:*}; c=${g##*:}
    step $n 560 bash -c "$GP composition=$c out=/tmp/$n && mkdir -p $R/$n && cp /tmp/$n/*.json /tmp/$n/*.png $R/$n/"; done
  # reorientation drops on MuJoCo Warp (one batch per class) against the best MJX-JAX lever, same run
  # (per-class groups of a mixed batch: 2x the MJX-JAX batch so that each of the 14 groups has ~9k drops)
  step drops_warp 180 python3 -m experiments.bench_drops batch=$(( DB * 2 )) native_drops=$DN quality_drops=$DQ \
    nthread=$NT $DS levers=[warp,warp+stop99] compile_cache=$J out=$R/drops_warp
  # Warp's compiled CUDA kernels (minutes to build on a fresh machine): brought back so that a later machine can
  # carry them (setup.sh unpacks .warp/kernels.tgz into ~/.cache/warp)
  if [ -d ~/.cache/warp ]; then tar czf /tmp/warp_kernels.tgz -C ~/.cache warp && \
    [ $(stat -c %s /tmp/warp_kernels.tgz) -lt 16000000 ] && cp /tmp/warp_kernels.tgz $OUT/warp_kernels.tgz; fi
else echo "no warp-lang: skip piles_warp"; fi
# (measured rates of these levers: experiments/README.md, bench_drops)
step drops 120 python3 -m experiments.bench_drops batch=$DB native_drops=$DN quality_drops=$DQ nthread=$NT $DS \
  levers=[stream+chunk10+dt6ms,stream+chunk10+dt6ms+maxt1.5,stream] compile_cache=$J out=$R/drops
# is the GPU full at 65536 slots? the best streaming lever with twice the slots
step drops_slots 90 python3 -m experiments.bench_drops batch=$(( DB * 2 )) native_drops=$DN quality_drops=$DQ \
  nthread=$NT $DS levers=[stream+chunk10+dt6ms] compile_cache=$J out=$R/drops_slots
# pose network speed (issue "pose network"), random parameters (speed does not depend on them), 1 generated scene:
# the reduced network that was trained on the device and the thesis' full-size one
PN="python3 -m experiments.bench_posenet train_steps=20 infer_reps=20 e2e.reps=5 variants=[morefusion,densefusion] compile_cache=$J"
[ -n "$SMOKE" ] && PN="python3 -m experiments.bench_posenet"
step posenet_reduced 120 $PN out=$R/posenet_reduced model.image_size=128 model.grid_size=32 model.width_mult=0.5 model.trunk_blocks=[2,2,2,2] \
  model.compute_dtype=bfloat16 batch_size=32 n_points=500 n_model_points=300
if [ -d "$YCB_DIR" ]; then
  step ycb 150 $P objects=ycb objects_dir=$YCB_DIR batches=[$PY] backends=[mjx,mujoco] $BEST out=$R/ycb/bench_piles.json
else echo "no YCB_DIR: skip ycb"; fi
[ -z "$SMOKE" ] && step posenet_full 150 $PN out=$R/posenet_full model.image_size=256 model.grid_size=32 model.width_mult=1.0 \
  model.trunk_blocks=[2,2,2,2] model.compute_dtype=bfloat16 batch_size=16 n_points=1000 n_model_points=500 e2e.dataset=$R/posenet_reduced/dataset
step piles_base 130 $P batches=[$PB] backends=[mjx,mujoco] out=$R/piles_base/bench_piles.json
echo "total $(( $(date +%s) - T0 ))s"
