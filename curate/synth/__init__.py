"""Embedded synthetic robot-data generator (see generator.py)."""
from .generator import run_synth, render_episode, episode_specs  # noqa: F401
