cd /work/main && . /work/venv/bin/activate && export PYTHONPATH=$PWD JAX_PLATFORMS=cpu MUJOCO_GL=egl
R=/work/runs/sp_tiny
date
python -m experiments.train_safepicking out=$R/run variant=conv_net piles.folder=$R/train actors=2 n_transitions=3000 \
  dqn.batch_size=32 dqn.replay_capacity=5000 dqn.warmup_transitions=200 dqn.max_episode_steps=2 \
  dqn.epsilon_decay_iterations=300 progress=false > $R/train2.log 2>&1
date
python -m experiments.eval_safepicking out=$R/eval3000 piles.folder=$R/test methods=[random,naive,heuristic,conv_net:$R/run] \
  with_errors=false max_steps=2 gif_episodes=3 workers=2 > $R/eval3000.log 2>&1
date
