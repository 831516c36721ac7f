"""Experiment scripts (``python -m experiments.<name> key=value ...``); see ``experiments/harness.py``."""

from experiments.harness import setup_rendering

setup_rendering()  # MUJOCO_GL before any script imports mujoco
