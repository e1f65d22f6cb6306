"""Shared by the safety tests (test_safety_gate.py, test_safety_nodes.py): genuine weight updates
from the real learner flying the real controller without ROS, and harmful ones built from them.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from t2s_common.core.methods import load_method
from t2s_common.core.weights import WeightSet
from t2s_common.plants.planar_disturbance import Disturbance, make_disturbance_config
from t2s_common.plants.planar_model import PlantParams, as_transmitted
from t2s_controller.controller import Controller
from t2s_controller.mpc import MpcConfig
from t2s_controller.safety import SafetyConfig
from t2s_learner.learner import Learner, LearnerConfig
from t2s_sim.sim_base import SimConfig
from t2s_sim.simulator import Simulator, sample_initial_state

PLANT = PlantParams()
DT = 0.02


@dataclasses.dataclass
class Flight:
    controller: Controller
    learner: object
    genuine: list[WeightSet]


def fly(method: str = 't2s', steps: int = 120, seed: int = 42, safety: SafetyConfig | None = None,
        task: str = 'stabilization') -> Flight:
    """``steps`` lockstep control steps of ``method`` with its learner (the reference loop's
    order); every genuine update must pass the gate."""
    cfg = load_method(method)
    rng = np.random.default_rng(seed)
    sim = Simulator(SimConfig(duration_s=20.0), PLANT,
                    Disturbance(make_disturbance_config('periodic', 'scaled'), rng))
    sim.reset(sample_initial_state(rng))
    ctrl = Controller(MpcConfig(), PLANT, cfg, task, 20.0, safety=safety)
    learner = Learner(LearnerConfig(method=cfg, dt_s=DT, seed=seed), PLANT)
    genuine = []
    for ws in learner.initial_weight_sets():
        assert ctrl.offer(ws) is None
    x = as_transmitted(sim.state())
    try:
        for k in range(steps):
            result, _ = ctrl.solve(x, k * DT)
            step = sim.step(result.u)
            x_next = as_transmitted(step.state)
            i = learner.add_transition(x, step.applied_u, x_next, k * DT)
            for upd in learner.update(i, step=k):
                for ws in upd.weight_sets:
                    reason = ctrl.offer(ws)
                    assert reason is None, f'a genuine update was rejected: {reason}'
                    genuine.append(ws)
            x = x_next
    finally:
        sim.close()
    return Flight(ctrl, learner, genuine)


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
