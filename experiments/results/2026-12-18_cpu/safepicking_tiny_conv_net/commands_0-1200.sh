cd /work/main && . /work/venv/bin/activate && export PYTHONPATH=$PWD JAX_PLATFORMS=cpu MUJOCO_GL=egl
R=/work/runs/sp_tiny; mkdir -p $R
date
python -m experiments.gen_safepicking_piles out=$R/train n=96 first=0 objects_per_pile=2 nthread=1 > $R/gen.log 2>&1
python -m experiments.gen_safepicking_piles out=$R/test n=9060 first=9000 objects_per_pile=2 nthread=1 >> $R/gen.log 2>&1
date
python -m experiments.train_safepicking out=$R/run variant=conv_net piles.folder=$R/train actors=2 n_transitions=1200 \
  dqn.batch_size=32 dqn.replay_capacity=5000 dqn.warmup_transitions=200 dqn.max_episode_steps=2 \
  dqn.epsilon_decay_iterations=300 progress=false > $R/train.log 2>&1
date
python -m experiments.eval_safepicking out=$R/eval piles.folder=$R/test methods=[random,naive,heuristic,conv_net:$R/run] \
  with_errors=false max_steps=2 gif_episodes=3 workers=2 > $R/eval.log 2>&1
date
