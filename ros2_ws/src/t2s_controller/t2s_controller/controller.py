"""Controller core (ROS-free): the MPC of one method, its weights and their versions.

One :class:`Controller` per episode, used identically by the controller node and the ROS-free
reference loop. It owns the :class:`~t2s_controller.mpc.Mpc` built for the method (no residual for
``nominal``; the true stage disturbance for ``oracle``; the method's network otherwise), checks and
queues weight updates (:meth:`offer`), applies the queued ones before a solve (:meth:`solve`) and
says whether the updates due at a control step have arrived (:meth:`ready`, lockstep semantics of
Algorithm 1: see :func:`t2s_common.core.methods.required_versions`) and whether to wait for them
(:meth:`must_wait`: not once the updates have stopped).

:class:`StateGate` decides which received states the controller solves on (control grid, stamp
order, duplicates, episode end), with the resynchronisation that lets it recover from a spurious
stamp or a restarted simulator.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from t2s_common.core.disturbance import Disturbance, DisturbanceConfig, make_disturbance_config
from t2s_common.core.methods import MethodConfig, load_method, required_steps, required_versions
from t2s_common.core.model import PlantParams
from t2s_common.core.reference import Reference
from t2s_common.core.residual import (
    SET_NAMES,
    WeightSet,
    casadi_residual_jac_map,
    time_embedding_batch,
    validate_weight_set,
)
from t2s_controller.mpc import Mpc, MpcConfig, MpcResult
from t2s_controller.planar import planar_model
from t2s_controller.safety import (
    FlightMonitor,
    SafetyConfig,
    SampleWindow,
    UpdateGate,
    planar_residual_plant,
    probe_inputs,
)


@dataclass(frozen=True)
class AppliedUpdate:
    """A weight set that :meth:`Controller.solve` started using."""

    set_name: str
    version: int
    step: int


class Controller:
    """MPC + weights of one method.

    Args:
        mpc_config: MPC settings.
        plant: the nominal plant (the model's parameters; the oracle adds the true deviations).
        method: method parameter set.
        task: reference task name.
        duration_s: episode length (for the references' period).
        oracle_disturbance: the true disturbance configuration (used only by the oracle).
        safety: the update gate and nominal fallback (:mod:`t2s_controller.safety`; learned
            methods only); default :class:`SafetyConfig` ().
    """

    def __init__(self, mpc_config: MpcConfig, plant: PlantParams, method: MethodConfig,
                 task: str, duration_s: float,
                 oracle_disturbance: DisturbanceConfig | None = None,
                 safety: SafetyConfig | None = None) -> None:
        self.method = method
        self.plant = plant
        self.reference = Reference(task, duration_s)
        spec = method.network
        stage_params = None
        if method.oracle:
            if oracle_disturbance is None:
                raise ValueError('the oracle method needs the true disturbance configuration')
            truth = Disturbance(oracle_disturbance, np.random.default_rng(0))

            def stage_params(tau: np.ndarray) -> np.ndarray:
                mass = plant.mass_kg * np.array([truth.mass_factor(t) for t in tau])
                return np.column_stack([truth.deterministic_array(tau), mass])
        if spec is None:
            self.mpc = Mpc(mpc_config, planar_model(plant), self.reference.horizon,
                           stage_params=stage_params)
            self._slices = {}
        else:
            embed = spec.embed_dim
            self.mpc = Mpc(mpc_config, planar_model(plant), self.reference.horizon,
                           residual=casadi_residual_jac_map(spec, mpc_config.horizon_steps),
                           embedding=lambda t: time_embedding_batch(t, embed),
                           n_params=spec.n_params, stage_params=stage_params)
            self._slices = spec.set_slices()
        self.versions = {name: -1 for name in SET_NAMES} if spec is not None else {}
        self.trained_through = {name: -2 for name in SET_NAMES} if spec is not None else {}
        self._queued: dict[str, WeightSet] = {}
        self.updates_stopped = False
        """Set by :meth:`stop_waiting` when a due update did not come (the learner stopped); cleared
        by the next accepted update."""
        self.safety = SafetyConfig() if safety is None else safety
        self.gate_rejections = 0
        """Well-formed, newer updates the safety gate rejected (their versions were not taken)."""
        self.last_gate_rejection = ''
        """Why the gate rejected the latest of them."""
        self.fallbacks = 0
        """Times the flight degraded and the controller switched to the nominal model."""
        self.fallback = ''
        """While flying on the nominal model (residual off): why; '' otherwise."""
        self.safety_events: list[str] = []
        """Fallback switches since the caller last emptied the list (for its log)."""
        self._gate: UpdateGate | None = None
        if spec is not None and self.safety.enabled:
            residual_plant = planar_residual_plant(plant)
            self._window = SampleWindow(residual_plant, spec, mpc_config.control_period_s,
                                        self.safety.window)
            starts = self.reference.states(np.linspace(0.0, duration_s, 5))
            hover = np.full(2, plant.hover_thrust_n)
            self._gate = UpdateGate(self.safety, residual_plant, spec, probe_inputs(
                spec, starts, hover, np.linspace(0.0, duration_s, 5)))
            self._flight = FlightMonitor(self.safety)
            self._pos_idx = list(residual_plant.pos_idx)
        #: Weights the accepted sets (applied and queued) make up: what a candidate is compared with.
        self._accepted = self.mpc.weights().astype(float)
        self._step = -1                       # control step of the latest solve
        #: Per set: control step at which its latest update was accepted (the version-jump rule).
        self._last_accept_step: dict[str, int] = {}
        #: Sets whose next update may jump ahead (the updates stopped: a restarted learner).
        self._jump_ok: set[str] = set()

    # ------------------------------------------------------------------------------ weights
    @property
    def learns(self) -> bool:
        """Whether this method has a learned residual (and so expects weight updates)."""
        return self.method.network is not None

    def offer(self, ws: WeightSet) -> str | None:
        """Check a received weight set and queue it; returns None, or the reason it was rejected."""
        if not self.learns:
            return f'method {self.method.name} has no residual network'
        try:
            validate_weight_set(ws, self.method.network, expected_method=self.method.name)
        except ValueError as exc:
            return str(exc)
        newest = max(self.versions[ws.set_name],
                     self._queued[ws.set_name].version if ws.set_name in self._queued else -1)
        if ws.version == newest:
            return (f'{ws.set_name} version {ws.version} is not newer than {newest}: a repeated '
                    'update')
        if ws.version < newest:
            return f'{ws.set_name} version {ws.version} is not newer than {newest}: a stale update'
        if self._gate is not None:
            jump = ws.version - newest
            last = self._last_accept_step.get(ws.set_name)
            flowing = (ws.set_name not in self._jump_ok and last is not None
                       and self._step - last < self.safety.window)
            if newest >= 0 and flowing and jump > self.safety.max_version_jump:
                self.gate_rejections += 1
                reason = (f'its version jumps {jump} ahead of the newest ({newest}) while updates '
                          f'are flowing (at most {self.safety.max_version_jump})')
                self.last_gate_rejection = f'{ws.set_name} version {ws.version}: {reason}'
                return f'safety gate: {reason}'
            candidate = self._accepted.copy()
            candidate[self._slices[ws.set_name]] = ws.data
            verdict = self._gate.check(candidate, None if self.fallback else self._accepted,
                                       self._window)
            if not verdict.accepted:
                self.gate_rejections += 1
                self.last_gate_rejection = (f'{ws.set_name} version {ws.version}: '
                                            f'{verdict.reason}')
                return f'safety gate: {verdict.reason}'
            self._accepted = candidate
            self._last_accept_step[ws.set_name] = self._step
            self._jump_ok.discard(ws.set_name)
        self._queued[ws.set_name] = ws
        self.updates_stopped = False
        return None

    def ready(self, step: int) -> bool:
        """Whether every update due before control ``step`` is applied or queued (lockstep).

        A set is ready when its newest version has the count of updates due (Algorithm 1), or - a
        learner that skipped an update after a lost sample - was trained on the data the due update
        would have been trained on.
        """
        if not self.learns:
            return True
        need_version = required_versions(self.method, step)
        need_step = required_steps(self.method, step)
        for name in need_version:
            newest = self._queued.get(name)
            version = newest.version if newest is not None else self.versions[name]
            trained = newest.step if newest is not None else self.trained_through[name]
            if version < need_version[name] and (version < 0 or trained < need_step[name]):
                return False
        return True

    def must_wait(self, step: int) -> bool:
        """Whether a lockstep solve of ``step`` has to wait for due updates (not once they stopped)."""
        return self.learns and not self.updates_stopped and not self.ready(step)

    def stop_waiting(self) -> None:
        """A due update did not arrive in time: fly on the current weights, wait for none until an
        update is accepted again (:meth:`offer`).
        """
        self.updates_stopped = True
        self._jump_ok = set(SET_NAMES)

    def apply_queued(self) -> list[AppliedUpdate]:
        """Copy the queued weight sets into the MPC (numbers only, no rebuild).

        In the nominal fallback, a queued set (it passed the gate against the nominal model) ends
        the fallback: every accepted set is in use again.
        """
        applied = []
        for name in SET_NAMES:
            ws = self._queued.pop(name, None)
            if ws is None:
                continue
            if not self.fallback:
                self.mpc.set_weights(ws.data, start=self._slices[name].start)
            self.versions[name] = ws.version
            self.trained_through[name] = ws.step
            applied.append(AppliedUpdate(name, ws.version, ws.step))
        if applied and self.fallback:
            self.mpc.set_weights(self._accepted)
            sets = ', '.join(f'{a.set_name}:{a.version}' for a in applied)
            self.safety_events.append(f'learned weights back in use ({sets} passed the safety '
                                      f'gate); the nominal fallback ({self.fallback}) ends')
            self.fallback = ''
        return applied

    def _watch_flight(self, x: np.ndarray, t_s: float, result: MpcResult) -> None:
        """Remember the transition for the gate; switch to the nominal model if the flight degraded
        while learned weights were in use.
        """
        if self._gate is None:
            return
        self._window.add(x, result.u, t_s)
        error = float(np.linalg.norm(x[self._pos_idx] - self.reference.state(t_s)[self._pos_idx]))
        why = self._flight.observe(result.status, error)
        if why and not self.fallback:
            self.fallback = why
            self.fallbacks += 1
            self.mpc.set_weights(np.zeros(self.mpc.n_params))
            self._flight.rearm(error)
            self.safety_events.append(f'flight degraded ({why}): flying on the nominal model '
                                      '(residual off) until an update passes the safety gate')

    def safety_status(self) -> dict[str, Any]:
        """The gate's and the fallback's state for the diagnostics."""
        return {'gate_rejections': self.gate_rejections,
                'last_gate_rejection': self.last_gate_rejection,
                'fallbacks': self.fallbacks, 'nominal_fallback': bool(self.fallback),
                'fallback_reason': self.fallback}

    def weights_age_steps(self, step: int) -> int:
        """Control steps since the newest data the weights in use were trained on (-1: no residual)."""
        if not self.learns:
            return -1
        newest = max(self.trained_through.values())
        return step - newest - 1

    # -------------------------------------------------------------------------------- solve
    def solve(self, x: np.ndarray, t_s: float) -> tuple[MpcResult, list[AppliedUpdate]]:
        """Apply queued weights, then one MPC step from state ``x`` (6,) at time ``t_s``."""
        applied = self.apply_queued()
        result = self.mpc.solve(x, t_s)
        self._step = int(round(t_s / self.mpc.config.control_period_s))
        self._watch_flight(np.asarray(x, dtype=float), t_s, result)
        return result, applied

    def resolve(self) -> tuple[MpcResult, list[AppliedUpdate]] | None:
        """Apply queued weights and re-solve the last :meth:`solve`'s problem with them
        (:meth:`Mpc.resolve`); ``None`` if nothing is queued or there is nothing to re-solve.

        Realtime mode: an update that arrives after the state it was trained on reaches the command
        at once instead of one control period later.
        """
        if not self._queued or not self.mpc.can_resolve:
            return None
        applied = self.apply_queued()
        result = self.mpc.resolve()
        if result is not None and self._gate is not None:
            self._window.replace_last_command(result.u)
        return (result, applied) if result is not None else None

    def reset(self) -> None:
        """Forget the MPC's warm start (the next solve is a cold start), e.g. after a time jump."""
        self.mpc.reset()


@dataclass(frozen=True)
class StateVerdict:
    """What to do with one received state (:meth:`StateGate.admit`)."""

    action: str
    """``solve`` it, ``resend`` the command already computed for this stamp, ``ignore`` it quietly
    (re-sent while its solve waits, or the episode's final state) or ``reject`` it."""
    step: int = -1
    """Control step of the stamp (``solve``)."""
    reason: str = ''
    """Why it is rejected (``reject``), or that a ``solve`` resynchronised the time base."""
    resync: bool = False
    """``solve`` after a resynchronisation: the time base moved, start the MPC cold."""


class StateGate:
    """Which received states to solve on: control grid, stamp order, duplicates, episode end.

    A state is solved on if its stamp is on the control grid, newer than the latest admitted state
    and, in lockstep, at most one step ahead of it (the simulator publishes its states one step at a
    time). While the latest state waits for its weights (lockstep, bounded by the weight timeout)
    no other is admitted. The same stamp again is a re-send: identical -> the cached command is
    re-sent, different -> rejected as a duplicate. A state at the episode's end is ignored, beyond
    it rejected.

    Recovery: if states keep being rejected for their order (older, a duplicate, too far ahead) and
    none has been admitted or answered for ``resync_after_s``, the next such state is admitted and the time base
    follows it (``resync``) - a spurious stamp or a restarted simulator costs one
    ``resync_after_s``, which must stay below the simulator's ``command_timeout_s``.

    Args:
        period_ns: control period (stamps are multiples of it).
        n_steps: steps of the episode (states 0..n_steps-1 are answered).
        lockstep: apply the one-step-at-a-time rule.
        resync_after_s: see above.
    """

    def __init__(self, period_ns: int, n_steps: int, lockstep: bool, resync_after_s: float) -> None:
        self.period_ns = int(period_ns)
        self.n_steps = int(n_steps)
        self.lockstep = lockstep
        self.resync_after_s = float(resync_after_s)
        self.latest_stamp = -1
        """Stamp of the newest admitted state (-1: none yet)."""
        self._latest_x: np.ndarray | None = None
        self._answered = False
        self._t_admitted = 0.0

    def admit(self, x: np.ndarray, stamp_ns: int, now_s: float) -> StateVerdict:
        """Verdict on state ``x`` (6,) stamped ``stamp_ns``, received at ``now_s`` (monotonic s)."""
        step, rem = divmod(int(stamp_ns), self.period_ns)
        if stamp_ns < 0 or rem != 0:
            return StateVerdict('reject', reason=f'stamp {stamp_ns} ns is not on the '
                                f'{self.period_ns} ns control grid')
        same = stamp_ns == self.latest_stamp
        if same and np.array_equal(x, self._latest_x):
            return StateVerdict('resend' if self._answered else 'ignore', step)
        if step == self.n_steps and not same:
            return StateVerdict('ignore', step)  # the final state: nothing to answer
        if step > self.n_steps:
            return StateVerdict('reject', reason=f'step {step} is beyond the episode '
                                f'({self.n_steps} steps)')
        latest = self.latest_stamp // self.period_ns
        if self.latest_stamp >= 0 and not self._answered:
            # Bounded by the weight timeout; then it is answered and the rules below apply.
            return StateVerdict('reject', reason=f'step {step} arrived while step {latest} '
                                'waits for its weight updates')
        reason = ''
        if same:
            reason = f'stamp {stamp_ns} ns repeated with a different state (duplicate)'
        elif self.latest_stamp >= 0:
            if stamp_ns < self.latest_stamp:
                reason = f'stamp {stamp_ns} ns is older than the latest state ({self.latest_stamp} ns)'
            elif self.lockstep and step > latest + 1:
                reason = (f'step {step} jumps {step - latest} steps ahead of the latest state '
                          f'(step {latest}); lockstep states come one step at a time')
        resync = False
        if reason:
            if now_s - self._t_admitted < self.resync_after_s:
                return StateVerdict('reject', reason=reason)
            resync = True
            reason = (f'resynchronising: no state admitted for {now_s - self._t_admitted:.2f} s '
                      f'while states were rejected ({reason})')
        self.latest_stamp = int(stamp_ns)
        self._latest_x = np.array(x, dtype=float)
        self._answered = False
        self._t_admitted = now_s
        return StateVerdict('solve', int(step), reason, resync)

    def answered(self, now_s: float) -> None:
        """The latest admitted state has been answered (its command exists) at ``now_s``; the
        resynchronisation clock counts from here.
        """
        self._answered = True
        self._t_admitted = now_s


def controller_from_params(params: Mapping[str, Any],
                           plant: PlantParams | None = None) -> Controller:
    """Build the :class:`Controller` the controller node builds from its parameters.

    ``params`` has the node's parameter names (controller_node.PARAMS); NaN or None disturbance
    parameters mean the protocol's default. ``plant`` (default: the nominal plant with the thrust
    bounds ``thrust_min_n``/``thrust_max_n`` of ``params`` where given) is the model's plant. Used by
    the node and by ``replay.py --reproduce``.
    """
    if plant is None:
        nominal = PlantParams()
        plant = PlantParams(thrust_min_n=float(params.get('thrust_min_n', nominal.thrust_min_n)),
                            thrust_max_n=float(params.get('thrust_max_n', nominal.thrust_max_n)))
    method = load_method(params['method'])
    truth = None
    if method.oracle:
        overrides = {k: params.get(k) for k in ('amplitude', 'period_s', 'slope')}
        overrides = {k: (None if v is None or (isinstance(v, float) and math.isnan(v)) else v)
                     for k, v in overrides.items()}
        truth = make_disturbance_config(params['disturbance'], params['protocol'], **overrides)
    safety = safety_config_from_params(params)
    mpc_cfg = MpcConfig(horizon_steps=int(params['horizon_steps']),
                        horizon_s=float(params['horizon_s']), qp_solver=params['qp_solver'],
                        init_iterations=int(params['init_iterations']),
                        control_period_s=1.0 / float(params['control_rate_hz']))
    return Controller(mpc_cfg, plant, method, params['task'], float(params['duration_s']), truth,
                      safety)


#: Controller parameter name -> :class:`SafetyConfig` field.
SAFETY_PARAM_FIELDS = {
    'safety_gate': 'enabled', 'gate_max_linear_mps2': 'max_linear_mps2',
    'gate_max_angular_radps2': 'max_angular_radps2', 'gate_margin_mps2': 'margin_mps2',
    'gate_margin_ratio': 'margin_ratio', 'gate_window': 'window',
    'gate_min_samples': 'min_samples', 'gate_max_version_jump': 'max_version_jump',
    'fallback_qp_failures': 'fallback_qp_failures',
    'fallback_error_growth_m': 'fallback_error_growth_m',
}


def safety_config_from_params(params: Mapping[str, Any]) -> SafetyConfig:
    """:class:`SafetyConfig` of the controller parameters (:data:`SAFETY_PARAM_FIELDS`; a missing
    one keeps its default).
    """
    return SafetyConfig(**{field: params[name] for name, field in SAFETY_PARAM_FIELDS.items()
                           if name in params})
