"""The ROS-free reference loop's episode of what ``run_stack.py`` flies by default (planar,
``stabilization``, the ``periodic`` disturbance, the scaled protocol): what the node tests compare
a lockstep stack episode with, bit for bit.
"""
from __future__ import annotations

from t2s_common.core.methods import load_method
from t2s_common.plants.planar_disturbance import make_disturbance_config
from t2s_tools.experiments.reference_loop import EpisodeResult, run_episode


def reference_episode(method: str, seed: int, duration_s: float = 20.0) -> EpisodeResult:
    """The default planar episode of ``method`` and ``seed`` (``duration_s`` of sim time, s)."""
    return run_episode(load_method(method), 'stabilization',
                       make_disturbance_config('periodic', 'scaled'), seed, duration_s=duration_s)
