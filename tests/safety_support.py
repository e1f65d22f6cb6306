"""Shared by the safety tests (test_safety_gate.py, test_safety_nodes.py): genuine weight updates
from the real learner flying the real controller without ROS, and harmful ones built from them.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from t2s_common.core.methods import load_method
from t2s_common.core.weights import WeightSet
from t2s_common.plants.planar_disturbance import make_disturbance_config
from t2s_common.plants.planar_model import PlantParams
from t2s_controller.controller import Controller
from t2s_controller.safety import SafetyConfig
from t2s_learner.learner import Learner, LearnerConfig
from t2s_tools.experiments.reference_loop import start_episode

PLANT = PlantParams()
DT = 0.02


@dataclasses.dataclass
class Flight:
    controller: Controller
    learner: object
    genuine: list[WeightSet]


def fly(method: str = 't2s', steps: int = 120, seed: int = 42, safety: SafetyConfig | None = None,
        task: str = 'stabilization') -> Flight:
    """The first ``steps`` control steps of a 20 s episode of ``method`` with its learner in the
    reference loop (periodic disturbance); every update, the initial sets included, must pass the
    gate."""
    genuine = []

    def offer(controller: Controller, ws: WeightSet) -> None:
        reason = controller.offer(ws)
        assert reason is None, f'a genuine update was rejected: {reason}'
        if ws.version > 0:
            genuine.append(ws)

    with start_episode(load_method(method), task, make_disturbance_config('periodic', 'scaled'),
                       seed, 20.0, plant=PLANT, safety=safety) as ep:
        for _ in ep.steps(offer, n_steps=steps):
            pass
    return Flight(ep.controller, ep.learner, genuine)


def latest(flight: Flight, set_name: str) -> WeightSet:
    """The newest genuine update of ``set_name``."""
    return [ws for ws in flight.genuine if ws.set_name == set_name][-1]


def forged(ws: WeightSet, data: np.ndarray, version: int) -> WeightSet:
    """``ws`` with other numbers and another version (a valid header)."""
    return dataclasses.replace(ws, data=np.asarray(data, dtype=np.float32), version=version)


def shuffled_target_weights(flight: Flight, version: int, seed: int = 7) -> list[WeightSet]:
    """Both sets of a second learner trained, with the method's own schedules, on the flight's
    transitions with their residual targets shuffled across samples (same values, wrong samples)."""
    real = flight.learner
    cfg = real.config.method
    fake = Learner(LearnerConfig(method=cfg, dt_s=DT, seed=seed), PLANT)
    batch = real.buffer.latest(len(real.buffer))
    targets = batch.target[np.random.default_rng(seed).permutation(len(batch))]
    for i in range(len(batch)):
        fake.buffer.add(batch.x[i], batch.u[i], batch.t_s[i], targets[i])
        fake.update(i, step=i)
    full = fake.flat_params()
    return [WeightSet.from_params(cfg.network, s, full, version, len(batch) - 1, cfg.name)
            for s in ('slow', 'fast')]
