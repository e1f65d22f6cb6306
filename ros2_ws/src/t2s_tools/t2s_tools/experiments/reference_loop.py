"""ROS-free reference loop: one episode of Algorithm 1 with the core modules only.

It runs the same cores as the three nodes - the plant's simulator
(:class:`~t2s_sim.simulator.Simulator` for ``planar``, :class:`~t2s_sim.quad3d_sim.Quad3dSimulator`
for ``quad3d``), :class:`~t2s_controller.controller.Controller`,
:class:`~t2s_learner.learner.Learner` - in the same order and with the same numbers the messages
carry (the planar pitch through the state message's quaternion, weights as float32), so a lockstep
run of the nodes gives the same mean error. It is the regression oracle for the ROS stack and a
quick way to try a configuration without ROS.

What the controller receives is what the state topic carries: for ``quad3d`` the delayed, noisy
measurement (the controller compensates the delay it is told); the metrics use the true states.
The ``quad3d`` oracle is given the true wind force and torque of the latest step (what the
disturbance topic carries when the state of the next step arrives) and the rotors' gains (what the
episode announcement carries).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from t2s_common.core.methods import MethodConfig
from t2s_common.plants import Plant, as_plant
from t2s_common.plants.planar_disturbance import DisturbanceConfig
from t2s_common.plants.planar_model import PlantParams
from t2s_controller.controller import GATE_REFUSAL, Controller
from t2s_controller.estimator import Estimator, EstimatorConfig
from t2s_controller.factory import mpc_config_for
from t2s_controller.mpc import MpcConfig
from t2s_learner.pairing import TransitionPairer
from t2s_sim.protocol import simulator_class
from t2s_sim.sim_base import SimConfig
from t2s_tools.bag.metrics import thrust_rate_rms


@dataclass
class EpisodeResult:
    """Arrays of one episode (n control steps)."""

    states: np.ndarray
    """True states x_0..x_n (planar: as transmitted), shape (n+1, nx)."""
    refs: np.ndarray
    """Position references of steps 0..n-1 (the plant's position components), shape (n, npos)."""
    commands: np.ndarray
    """Applied commands, shape (n, nu)."""
    solve_ms: np.ndarray
    """MPC step times, shape (n,)."""
    updates: dict[str, int] = field(default_factory=dict)
    """Number of weight sets applied per set (version > 0)."""
    wall_s: float = 0.0
    ref_states: np.ndarray | None = None
    """Full reference states of steps 0..n-1, shape (n, nx)."""
    measured: np.ndarray | None = None
    """States the sensor reported at steps 0..n-1, shape (n, nx)."""
    estimates: np.ndarray | None = None
    """States the controller solved on at steps 0..n-1 (the estimate, or the measurement
    without an estimator), shape (n, nx)."""
    plant: Any = None
    """The plant (:class:`~t2s_common.plants.Plant`) of the episode."""
    dt_s: float = 1.0 / SimConfig.control_rate_hz
    """Control period, s."""
    gate_refusals: int = 0
    """Weight updates the controller's safety gate refused (the weights in use stayed)."""
    fallbacks: int = 0
    """Times the controller switched to the nominal model after the flight degraded."""
    fallback_steps: int = 0
    """Control steps flown on the nominal model by the fallback (the residual off)."""
    degradations: int = 0
    """Times the flight degraded with learned weights in use (with the fallback disabled too)."""
    failed_solves: int = 0
    """Solves that failed (the safe command was used)."""
    reason: str = 'duration_reached'
    """How the episode ended: ``duration_reached`` or the simulator's crash reason (the arrays
    then end with the step of the crash, as the simulator node ends the episode there)."""

    def errors(self) -> np.ndarray:
        """Position error of each of the n control steps, shape (n,)."""
        return self.plant.tracking_error(self.states[:-1], self.ref_states)

    @property
    def mean_error(self) -> float:
        """Mean position error over the n control steps (docs/design.md, the metric)."""
        return float(np.mean(self.errors()))

    def mean_error_after(self, t_s: float) -> float:
        """Mean position error over the control steps at or after ``t_s`` (s)."""
        return float(np.mean(self.errors()[int(round(t_s / self.dt_s)):]))

    @property
    def max_error(self) -> float:
        """Largest position error of the episode, m."""
        return float(np.max(self.errors()))

    @property
    def thrust_rate_rms(self) -> float:
        """Step-to-step RMS change of the applied commands over the hover command (all inputs)."""
        return thrust_rate_rms(self.commands, self.plant.u_hover)

    @property
    def mean_attitude_error_rad(self) -> float:
        """Mean geodesic attitude error against the reference attitude, rad."""
        return float(np.mean(self.plant.attitude_error(self.states[:-1], self.ref_states)))


def start_simulator(plant: Plant, disturbance: Any, rng: np.random.Generator,
                    sim_config: SimConfig, task: str) -> tuple[Any, Any]:
    """The plant's simulator reset to an initial state of ``task`` drawn from ``rng`` (then its
    effects seeded from ``rng``, as the simulator node does), and what the oracle is built with
    (planar: ``disturbance``, a :class:`DisturbanceConfig`; quad3d: None, the oracle is given the
    measured wrench). quad3d ``disturbance``: a wind scenario or a ``Quad3dEffectsConfig``. The
    draws from ``rng`` are in the order of the simulator node: the initial state, then the
    simulator (``SimulatorProtocol.for_episode``); the truth is the plant's
    (:meth:`~t2s_common.plants.Plant.episode_oracle_truth`).
    """
    x0 = plant.sample_initial_state(rng, task)   # drawn before the simulator's generators spawn
    sim = simulator_class(plant).for_episode(plant, disturbance, sim_config, rng)
    sim.reset(x0)
    return sim, plant.episode_oracle_truth(disturbance, sim.oracle_announcement)


def protocol_sim_config(plant: Plant, duration_s: float) -> SimConfig:
    """The simulator timing of the plant's protocol (its simulator's physics rate, 50 Hz control)
    for an episode of ``duration_s``, as the simulator node resolves it.
    """
    return SimConfig(physics_rate_hz=float(simulator_class(plant).DEFAULT_PHYSICS_RATE_HZ),
                     duration_s=duration_s)


def transmitted(plant: Plant, x: np.ndarray) -> np.ndarray:
    """The state as a receiver of its nav_msgs/Odometry message sees it (planar: the pitch through
    the quaternion).
    """
    return plant.from_odometry(*plant.to_odometry(x))


def run_episode(method: MethodConfig, task: str, disturbance: DisturbanceConfig | Any, seed: int,
                duration_s: float = 20.0, mpc_config: MpcConfig | None = None,
                sim_config: SimConfig | None = None,
                plant: Plant | PlantParams | str | None = None,
                measurement_delay_steps: int | None = None,
                estimator: EstimatorConfig | None = None) -> EpisodeResult:
    """Run one lockstep episode without ROS; same seed and settings -> same numbers as the nodes.

    Args:
        method, task, seed, duration_s: the episode.
        disturbance: planar: the :class:`DisturbanceConfig`; quad3d: a wind scenario name (the
            protocol's other effects on) or a :class:`~t2s_sim.quad3d_effects.Quad3dEffectsConfig`.
        mpc_config: default: the plant's weights (:func:`mpc_config_for`) at the control period.
        sim_config: default: the plant's protocol timing for ``duration_s``
            (:func:`protocol_sim_config`).
        plant: a plant, its name or planar :class:`PlantParams` (default planar).
        measurement_delay_steps: what the controller compensates; default: the sensor's delay.
        estimator: the estimator node's filter (:class:`~t2s_controller.estimator.Estimator`):
            the controller then flies on its estimate of the current state (no delay to
            compensate); None: on the measurement, as without an estimator node.
    """
    t0 = time.perf_counter()
    plant = as_plant(plant)
    sim_config = sim_config or protocol_sim_config(plant, duration_s)
    mpc_config = mpc_config or mpc_config_for(plant, control_period_s=sim_config.control_dt_s)
    period_ns = int(round(1e9 / sim_config.control_rate_hz))
    dt_s = 1.0 / sim_config.control_rate_hz
    n_steps = int(round(duration_s * sim_config.control_rate_hz))
    if task not in plant.tasks:
        raise ValueError(f'task must be one of {plant.tasks} for the {plant.name} plant, got {task!r}')

    rng = np.random.default_rng(seed)
    sim, truth = start_simulator(plant, disturbance, rng, sim_config, task)
    delay = sim.measurement_delay_steps if measurement_delay_steps is None \
        else int(measurement_delay_steps)
    filt = Estimator(plant, estimator) if estimator is not None else None
    learner = None
    try:
        controller = Controller(mpc_config, plant, method, task, duration_s,
                                truth if method.oracle else None,
                                measurement_delay_steps=0 if filt is not None else delay)
        if method.network is not None:
            learner = make_learner(method, dt_s, seed, plant)
            # The learner node's pairing: sample k = (m_k, u_{k-d}, m_{k+1}) at (k - d) dt.
            pairer = TransitionPairer(delay, dt_s)
            for ws in learner.initial_weight_sets(step=pairer.first_sample - 1):
                _offer(controller, ws)
        states = [transmitted(plant, sim.state())]
        measured = [transmitted(plant, sim.measured_state())]
        if learner is not None:
            pairer.add_state(0, measured[0])
        refs, ref_states, commands, solve_ms, estimates = [], [], [], [], []
        updates = {'fast': 0, 'slow': 0}
        pos = list(plant.position_idx)
        wrench = None
        reason = 'duration_reached'
        for k in range(n_steps):
            t_s = k * period_ns * 1e-9
            x_in = measured[k]
            if filt is not None:
                x_in = transmitted(plant, filt.step(measured[k], k).x)
            estimates.append(x_in)
            result, applied = controller.solve(x_in, t_s, wrench)
            for a in applied:
                if a.version > 0:
                    updates[a.set_name] += 1
            ref = controller.reference.state(t_s)
            refs.append(ref[pos])
            ref_states.append(ref)
            solve_ms.append(result.solve_ms)
            step = sim.step(result.u)
            commands.append(step.applied_u)
            if filt is not None:
                filt.add_command(k, step.applied_u)
            states.append(transmitted(plant, step.state))
            measured.append(transmitted(plant, step.measured))
            wrench = step.disturbance   # what the disturbance topic carries with the next state
            if getattr(sim, 'crash', None) is not None:
                reason = sim.crash
                break
            if learner is not None:
                pairer.add_command(k, step.applied_u)
                pairer.add_state(k + 1, measured[k + 1])
                while (item := pairer.pop(0.0)) is not None:
                    i = learner.add_transition(item.x, item.u, item.x_next, item.t_s)
                    for upd in learner.update(i, step=item.step):
                        for ws in upd.weight_sets:
                            _offer(controller, ws)
    finally:
        sim.close()
    return EpisodeResult(states=np.array(states), refs=np.array(refs), commands=np.array(commands),
                         solve_ms=np.array(solve_ms), updates=updates,
                         wall_s=time.perf_counter() - t0, ref_states=np.array(ref_states),
                         measured=np.array(measured[:-1]), estimates=np.array(estimates),
                         plant=plant, dt_s=dt_s,
                         gate_refusals=controller.gate_refusals,
                         fallbacks=controller.fallbacks,
                         fallback_steps=controller.fallback_steps,
                         degradations=controller.degradations,
                         failed_solves=controller.failed_solves, reason=reason)


def make_learner(method: MethodConfig, dt_s: float, seed: int, plant: Plant):
    """The learner of ``method`` for ``plant`` with the episode's seed, as the learner node builds
    it (``method`` loaded for the plant: its network of the plant's sizes).
    """
    from t2s_learner.learner import Learner, LearnerConfig  # torch: loaded for a learned method only
    return Learner(LearnerConfig(method=method, dt_s=dt_s, seed=seed), plant)


def _offer(controller: Controller, ws) -> None:
    """Offer ``ws`` as the node does: an update the safety gate refuses is dropped (the weights in
    use stay, counted in ``controller.gate_refusals``); any other refusal is a bug of the loop.
    """
    # The message carries float32; WeightSet already stores float32, as the node receives it.
    reason = controller.offer(ws)
    if reason is not None and not reason.startswith(GATE_REFUSAL):
        raise RuntimeError(f'reference loop: weight update rejected: {reason}')
