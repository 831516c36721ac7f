"""Experiment scripts (``python -m experiments.<name> key=value ...``); see ``experiments/harness.py``."""

from experiments.harness import early_help, setup_rendering

setup_rendering()  # MUJOCO_GL before any script imports mujoco
early_help()  # `python -m experiments.<name> --help` answers before the script's heavy imports
