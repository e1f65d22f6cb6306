"""ROS-free reference loop: one episode of Algorithm 1 with the core modules only.

It runs the same cores as the three nodes - :class:`~t2s_sim.simulator.Simulator`,
:class:`~t2s_controller.controller.Controller`, :class:`~t2s_learner.learner.Learner` - in the same
order and with the same numbers the messages carry (the pitch through the state message's
quaternion, weights as float32), so a lockstep run of the nodes gives the same mean error. It is the
regression oracle for the ROS stack and a quick way to try a configuration without ROS.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from t2s_common.core.disturbance import Disturbance, DisturbanceConfig
from t2s_common.core.methods import MethodConfig
from t2s_common.core.model import PlantParams, StateIdx, as_transmitted
from t2s_common.core.reference import mean_error
from t2s_controller.controller import Controller
from t2s_controller.mpc import MpcConfig
from t2s_sim.simulator import SimConfig, Simulator, sample_initial_state


@dataclass
class EpisodeResult:
    """Arrays of one episode (n control steps)."""

    states: np.ndarray
    """States x_0..x_n as transmitted, shape (n+1, 6)."""
    refs: np.ndarray
    """Position references of steps 0..n-1, shape (n, 2)."""
    commands: np.ndarray
    """Applied commands, shape (n, 2)."""
    solve_ms: np.ndarray
    """MPC step times, shape (n,)."""
    updates: dict[str, int] = field(default_factory=dict)
    """Number of weight sets applied per set (version > 0)."""
    wall_s: float = 0.0

    @property
    def mean_error(self) -> float:
        """Mean position error over the n control steps (docs/design.md, the metric)."""
        return mean_error(self.states[:-1], self.refs)


def run_episode(method: MethodConfig, task: str, disturbance: DisturbanceConfig, seed: int,
                duration_s: float = 20.0, mpc_config: MpcConfig | None = None,
                sim_config: SimConfig | None = None, plant: PlantParams | None = None
                ) -> EpisodeResult:
    """Run one lockstep episode without ROS; same seed and settings -> same numbers as the nodes."""
    t0 = time.perf_counter()
    plant = plant or PlantParams()
    sim_config = sim_config or SimConfig(duration_s=duration_s)
    mpc_config = mpc_config or MpcConfig(control_period_s=sim_config.control_dt_s)
    period_ns = int(round(1e9 / sim_config.control_rate_hz))
    dt_s = 1.0 / sim_config.control_rate_hz
    n_steps = int(round(duration_s * sim_config.control_rate_hz))

    rng = np.random.default_rng(seed)
    x0 = sample_initial_state(rng)
    sim = Simulator(sim_config, plant, Disturbance(disturbance, rng))
    sim.reset(x0)
    controller = Controller(mpc_config, plant, method, task, duration_s,
                            disturbance if method.oracle else None)
    learner = None
    if method.network is not None:
        from t2s_learner.learner import Learner, LearnerConfig
        learner = Learner(LearnerConfig(method=method, dt_s=dt_s, seed=seed), plant)
        for ws in learner.initial_weight_sets():
            _offer(controller, ws)

    states = [as_transmitted(sim.state())]
    refs, commands, solve_ms = [], [], []
    updates = {'fast': 0, 'slow': 0}
    try:
        for k in range(n_steps):
            t_s = k * period_ns * 1e-9
            result, applied = controller.solve(states[k], t_s)
            for a in applied:
                if a.version > 0:
                    updates[a.set_name] += 1
            ref = controller.reference.state(t_s)
            refs.append([ref[StateIdx.X], ref[StateIdx.Z]])
            solve_ms.append(result.solve_ms)
            step = sim.step(result.u)
            commands.append(step.applied_u)
            states.append(as_transmitted(step.state))
            if learner is not None:
                i = learner.add_transition(states[k], step.applied_u, states[k + 1], k * dt_s)
                for upd in learner.update(i, step=k):
                    for ws in upd.weight_sets:
                        _offer(controller, ws)
    finally:
        sim.close()
    return EpisodeResult(states=np.array(states), refs=np.array(refs), commands=np.array(commands),
                         solve_ms=np.array(solve_ms), updates=updates,
                         wall_s=time.perf_counter() - t0)


def _offer(controller: Controller, ws) -> None:
    # The message carries float32; WeightSet already stores float32, as the node receives it.
    reason = controller.offer(ws)
    if reason is not None:
        raise RuntimeError(f'reference loop: weight update rejected: {reason}')
