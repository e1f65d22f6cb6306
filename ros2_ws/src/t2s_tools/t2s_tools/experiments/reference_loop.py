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
episode announcement carries); ``dob`` the wrench of the estimator's disturbance estimate of the
step (what the estimator node publishes with its estimate, :meth:`Plant.estimated_disturbance`).

:func:`run_episode` collects the arrays of an episode. The loop itself is :meth:`Episode.steps`
(one :class:`LoopStep` per control step, weight sets offered through a hook), for the benchmarks
and tests that build the cores their own way (:func:`start_episode` builds them as
:func:`run_episode` does).
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from t2s_common.core.methods import MethodConfig
from t2s_common.core.weights import WeightSet
from t2s_common.plants import Plant, as_plant
from t2s_common.plants.planar_disturbance import DisturbanceConfig
from t2s_common.plants.planar_model import PlantParams
from t2s_controller.controller import GATE_REFUSAL, AppliedUpdate, Controller
from t2s_controller.estimator import Estimator, EstimatorConfig, estimator_config_for
from t2s_controller.factory import mpc_config_for
from t2s_controller.mpc import MpcConfig, MpcResult
from t2s_controller.safety import SafetyConfig
from t2s_learner.pairing import STATE_SOURCES, Transition, TransitionPairer, pairing_delay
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


def offer_update(controller: Controller, ws: WeightSet) -> None:
    """Offer ``ws`` as the node does: an update the safety gate refuses is dropped (the weights in
    use stay, counted in ``controller.gate_refusals``); any other refusal is a bug of the loop.
    """
    # The message carries float32; WeightSet already stores float32, as the node receives it.
    reason = controller.offer(ws)
    if reason is not None and not reason.startswith(GATE_REFUSAL):
        raise RuntimeError(f'reference loop: weight update rejected: {reason}')


@dataclass(frozen=True)
class LoopStep:
    """What one control step of :meth:`Episode.steps` did, in its order."""

    k: int
    """Control step."""
    t_s: float
    """Its time as the state message's stamp carries it, s."""
    measured: np.ndarray
    """The sensor's state of step k as transmitted, shape (nx,)."""
    x: np.ndarray
    """What the controller solved on: the estimate, or ``measured`` without an estimator, (nx,)."""
    result: MpcResult
    """The controller's answer."""
    applied: list[AppliedUpdate]
    """The queued weight sets the solve started using."""
    solve_wall_ms: float
    """Wall time of :meth:`Controller.solve` (``time.perf_counter``), ms."""
    solve_cpu_ms: float
    """CPU time of this thread in it (``time.thread_time``), ms."""
    outcome: Any
    """The simulator's step result (``applied_u``, ``state``, ``measured``, ``disturbance``)."""
    state: np.ndarray
    """True state after the step, as transmitted, (nx,)."""
    transitions: list[Transition]
    """Transitions the step completed, in order (the learner was given each and its updates were
    offered); none after a crash."""
    crash: str | None
    """The simulator's crash reason (the last step), or None."""


@dataclass
class Episode:
    """The cores of one lockstep episode, built as the nodes build them, and its loop.

    A context manager: leaving it closes the simulator.
    """

    plant: Plant
    sim: Any
    """The simulator (:class:`t2s_sim.protocol.SimulatorProtocol`), reset to the first state."""
    controller: Controller
    n_steps: int
    """Control steps of the episode."""
    learner: Any = None
    """The method's :class:`~t2s_learner.learner.Learner` (None: nothing is learned)."""
    delay_steps: int = 0
    """The sensor's delay: how the transitions are paired (:class:`TransitionPairer`)."""
    estimator: Estimator | None = None
    """The estimator node's filter, whose estimate the controller flies on (None: the measurement)."""
    learner_state_source: str = 'sensor'
    """The learner node's ``state_source``: its samples pair the measurements ('sensor') or the
    estimates ('estimate', needs :attr:`estimator`) (:func:`~t2s_learner.pairing.pairing_delay`)."""

    @property
    def dt_s(self) -> float:
        """Control period, s."""
        return 1.0 / self.sim.config.control_rate_hz

    def steps(self, offer: Callable[[Controller, WeightSet], None] = offer_update,
              n_steps: int | None = None) -> Iterator[LoopStep]:
        """Run the episode, once (``n_steps``, default :attr:`n_steps`; it ends early at a crash),
        one :class:`LoopStep` per control step: the estimator (if any), the controller, the simulator,
        the pairing and the learner, in the nodes' order. Weight sets, the learner's initial ones
        first, reach the controller through ``offer(controller, ws)``.
        """
        plant, sim, controller, learner, filt = (self.plant, self.sim, self.controller,
                                                 self.learner, self.estimator)
        period_ns = int(round(1e9 / sim.config.control_rate_hz))
        # The learner node's pairing: sample k = (m_k, u_{k-d}, m_{k+1}) at (k - d) dt, or of the
        # estimates (e_k, u_k, e_{k+1}) at k dt.
        on_estimate = self.learner_state_source == 'estimate'
        if on_estimate and filt is None:
            raise ValueError('learner_state_source \'estimate\' needs the estimator')
        pairer = TransitionPairer(pairing_delay(self.learner_state_source, self.delay_steps),
                                  self.dt_s)
        holds_estimate = controller.holds_estimate
        if holds_estimate and filt is None:
            raise ValueError(f'method {controller.method.name} needs the estimator')
        estimated: dict[str, np.ndarray] = {}   # dob: the wrench of the latest estimate
        if learner is not None:
            for ws in learner.initial_weight_sets(step=pairer.first_sample - 1):
                offer(controller, ws)

        def estimate(measured: np.ndarray, k: int) -> np.ndarray:
            """What the controller solves on at step k (the estimator node's message); for a
            method that holds the estimate, the wrench of step k too (its other message).
            """
            if filt is None:
                return measured
            est = filt.step(measured, k)
            if holds_estimate:
                estimated['wrench'] = plant.estimated_disturbance(est.disturbance)
            return transmitted(plant, est.x)

        measured = transmitted(plant, sim.measured_state())
        x_in = estimate(measured, 0)
        pairer.add_state(0, x_in if on_estimate else measured)
        wrench = None
        for k in range(self.n_steps if n_steps is None else n_steps):
            t_s = k * period_ns * 1e-9
            c0 = time.thread_time()
            t0 = time.perf_counter()
            result, applied = controller.solve(
                x_in, t_s, estimated['wrench'] if holds_estimate else wrench)
            wall_ms = (time.perf_counter() - t0) * 1e3
            cpu_ms = (time.thread_time() - c0) * 1e3
            outcome = sim.step(result.u)
            if filt is not None:
                filt.add_command(k, outcome.applied_u)
            measured_next = transmitted(plant, outcome.measured)
            wrench = outcome.disturbance   # what the disturbance topic carries with the next state
            crash = getattr(sim, 'crash', None)
            transitions = []
            x_next = None
            if crash is None:
                # the estimate of step k + 1 (the estimator takes command k, then measurement k + 1)
                x_next = estimate(measured_next, k + 1)
                pairer.add_command(k, outcome.applied_u)
                pairer.add_state(k + 1, x_next if on_estimate else measured_next)
                while (item := pairer.pop(0.0)) is not None:
                    transitions.append(item)
                    if learner is not None:
                        i = learner.add_transition(item.x, item.u, item.x_next, item.t_s)
                        for upd in learner.update(i, step=item.step):
                            for ws in upd.weight_sets:
                                offer(controller, ws)
            yield LoopStep(k, t_s, measured, x_in, result, applied, wall_ms, cpu_ms, outcome,
                           transmitted(plant, outcome.state), transitions, crash)
            if crash is not None:
                return
            measured, x_in = measured_next, x_next

    def __enter__(self) -> Episode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.sim.close()


def start_episode(method: MethodConfig, task: str, disturbance: DisturbanceConfig | Any,
                  seed: int, duration_s: float = 20.0, mpc_config: MpcConfig | None = None,
                  sim_config: SimConfig | None = None,
                  plant: Plant | PlantParams | str | None = None,
                  measurement_delay_steps: int | None = None,
                  estimator: EstimatorConfig | None = None,
                  safety: SafetyConfig | None = None,
                  learner_state_source: str | None = None,
                  learner: Mapping[str, Any] | None = None) -> Episode:
    """The cores of the episode :func:`run_episode` runs (its arguments), drawn from the episode's
    generator in the nodes' order; ``safety``: the controller's (default :class:`SafetyConfig`);
    ``learner``: :class:`~t2s_learner.learner.LearnerConfig` fields over the node's defaults
    (e.g. ``jacobian_penalty``).
    """
    plant = as_plant(plant)
    sim_config = sim_config or protocol_sim_config(plant, duration_s)
    mpc_config = mpc_config or mpc_config_for(plant, control_period_s=sim_config.control_dt_s)
    dt_s = 1.0 / sim_config.control_rate_hz
    if estimator is None and method.estimated_disturbance:   # dob: the plant's estimator
        estimator = estimator_config_for(plant, dt_s)
    source = learner_source(plant, estimator is not None, learner_state_source)
    if task not in plant.tasks:
        raise ValueError(f'task must be one of {plant.tasks} for the {plant.name} plant, got {task!r}')
    rng = np.random.default_rng(seed)
    sim, truth = start_simulator(plant, disturbance, rng, sim_config, task)
    delay = sim.measurement_delay_steps if measurement_delay_steps is None \
        else int(measurement_delay_steps)
    try:
        filt = Estimator(plant, estimator) if estimator is not None else None
        controller = Controller(mpc_config, plant, method, task, duration_s,
                                truth if method.oracle else None, safety,
                                measurement_delay_steps=0 if filt is not None else delay)
        core = make_learner(method, dt_s, seed, plant, **(learner or {})) \
            if method.network is not None else None
    except BaseException:
        sim.close()
        raise
    return Episode(plant, sim, controller, int(round(duration_s * sim_config.control_rate_hz)),
                   core, delay, filt, source)


def learner_source(plant: Plant, estimates: bool, state_source: str | None = None) -> str:
    """The learner's ``state_source``: ``state_source`` if given, else the plant's
    :attr:`~t2s_common.plants.Plant.learner_state_source` when the controller flies on the
    estimate (``estimates``), else 'sensor'. 'estimate' needs ``estimates``.
    """
    source = state_source or (plant.learner_state_source if estimates else 'sensor')
    if source not in STATE_SOURCES:
        raise ValueError(f'learner state_source must be one of {STATE_SOURCES}, got {source!r}')
    if source == 'estimate' and not estimates:
        raise ValueError('learner state_source \'estimate\' needs the estimator')
    return source


def run_episode(method: MethodConfig, task: str, disturbance: DisturbanceConfig | Any, seed: int,
                duration_s: float = 20.0, mpc_config: MpcConfig | None = None,
                sim_config: SimConfig | None = None,
                plant: Plant | PlantParams | str | None = None,
                measurement_delay_steps: int | None = None,
                estimator: EstimatorConfig | None = None,
                learner_state_source: str | None = None,
                safety: SafetyConfig | None = None) -> EpisodeResult:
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
            compensate); None: on the measurement, as without an estimator node (a method that
            holds the estimator's disturbance estimate, ``dob``: the plant's estimator,
            :func:`~t2s_controller.estimator.estimator_config_for`).
        learner_state_source: what the learner's samples pair, 'sensor' or 'estimate' (needs
            ``estimator``); default :func:`learner_source` (the plant's choice with an estimator).
        safety: the controller's update gate and nominal fallback (default
            :class:`SafetyConfig`, as the controller node's defaults); ``fallback=False`` flies
            the method alone.
    """
    t0 = time.perf_counter()
    with start_episode(method, task, disturbance, seed, duration_s, mpc_config, sim_config, plant,
                       measurement_delay_steps, estimator, safety=safety,
                       learner_state_source=learner_state_source) as ep:
        plant, controller, dt_s = ep.plant, ep.controller, ep.dt_s
        states = [transmitted(plant, ep.sim.state())]
        measured, refs, ref_states, commands, solve_ms, estimates = [], [], [], [], [], []
        updates = {'fast': 0, 'slow': 0}
        pos = list(plant.position_idx)
        reason = 'duration_reached'
        for s in ep.steps():
            measured.append(s.measured)
            estimates.append(s.x)
            for a in s.applied:
                if a.version > 0:
                    updates[a.set_name] += 1
            ref = controller.reference.state(s.t_s)
            refs.append(ref[pos])
            ref_states.append(ref)
            solve_ms.append(s.result.solve_ms)
            commands.append(s.outcome.applied_u)
            states.append(s.state)
            if s.crash is not None:
                reason = s.crash
    return EpisodeResult(states=np.array(states), refs=np.array(refs), commands=np.array(commands),
                         solve_ms=np.array(solve_ms), updates=updates,
                         wall_s=time.perf_counter() - t0, ref_states=np.array(ref_states),
                         measured=np.array(measured), estimates=np.array(estimates),
                         plant=plant, dt_s=dt_s,
                         gate_refusals=controller.gate_refusals,
                         fallbacks=controller.fallbacks,
                         fallback_steps=controller.fallback_steps,
                         degradations=controller.degradations,
                         failed_solves=controller.failed_solves, reason=reason)


def make_learner(method: MethodConfig, dt_s: float, seed: int, plant: Plant, **overrides: Any):
    """The learner of ``method`` for ``plant`` with the episode's seed, as the learner node builds
    it (``method`` loaded for the plant: its network of the plant's sizes); ``overrides``: other
    :class:`~t2s_learner.learner.LearnerConfig` fields.
    """
    # torch: loaded for a learned method only
    from t2s_learner.factory import make_learner as learner_core
    from t2s_learner.learner import LearnerConfig
    return learner_core(LearnerConfig(method=method, dt_s=dt_s, seed=seed, **overrides), plant)
