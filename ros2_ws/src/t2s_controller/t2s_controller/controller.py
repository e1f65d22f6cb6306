"""Controller core (ROS-free): the MPC of one method, its weights and their versions.

One :class:`Controller` per episode, used identically by the controller node and the ROS-free
reference loop, for any plant (:mod:`t2s_common.plants`). It owns the
:class:`~t2s_controller.mpc.Mpc` built for the method from the plant (no residual for ``nominal``;
the true stage disturbance for ``oracle``, a known schedule or the measured disturbance held over
the horizon; the estimator's disturbance estimate held over the horizon for ``dob``; the method's
network otherwise), compensates a known measurement delay, checks and
queues weight updates (:meth:`offer`), applies the queued ones before a solve (:meth:`solve`) and
says whether the updates due at a control step have arrived (:meth:`ready`, lockstep semantics of
Algorithm 1: see :func:`t2s_common.core.methods.required_versions`) and whether to wait for them
(:meth:`must_wait`: not once the updates have stopped).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from t2s_common.core.methods import MethodConfig, required_steps, required_versions
from t2s_common.core.network import SET_NAMES, time_embedding_batch
from t2s_common.core.network_casadi import casadi_residual_jac_map
from t2s_common.core.weights import WeightSet, validate_weight_set
from t2s_common.plants import PlantLike, as_plant, discretize
from t2s_controller.compiled import BoundFunction
from t2s_controller.mpc import Mpc, MpcConfig, MpcResult, mpc_model
from t2s_controller.safety import (
    FlightMonitor,
    SafetyConfig,
    SampleWindow,
    UpdateGate,
    probe_inputs,
    residual_plant,
)


@dataclass(frozen=True)
class AppliedUpdate:
    """A weight set that :meth:`Controller.solve` started using."""

    set_name: str
    version: int
    step: int


#: How :meth:`Controller.offer` begins the reason of an update the safety gate refused (as
#: opposed to a malformed, stale or repeated one).
GATE_REFUSAL = 'safety gate: '

class Controller:
    """MPC + weights of one method.

    Args:
        mpc_config: MPC settings (``q_diag``/``r_diag`` sized for the plant;
            :func:`~t2s_controller.factory.mpc_config_for` starts from the plant's defaults).
        plant: the plant (:class:`~t2s_common.plants.Plant`, or anything
            :func:`~t2s_common.plants.as_plant` takes). The model's parameters; the oracle adds the
            true deviations.
        method: method parameter set.
        task: reference task name (one of ``plant.tasks``).
        duration_s: episode length (the planar references' period).
        oracle_disturbance: what the oracle knows (:meth:`Plant.oracle_truth`): for a plant whose
            oracle follows a known schedule (planar, :meth:`oracle_schedule`) the true disturbance
            configuration; a plant without one (quad3d) holds the measured disturbance given to
            :meth:`solve` over the horizon, completed by :meth:`Plant.oracle_held` with this
            truth (quad3d: the rotors' gains).
        safety: the update gate and nominal fallback (:mod:`t2s_controller.safety`; learned
            methods only); default :class:`SafetyConfig` ().
        measurement_delay_steps: control steps by which the received state lags the truth; the
            state is predicted forward that many steps with the nominal model and the controller's
            own last commands before each solve (0: solved on as received).
    """

    def __init__(self, mpc_config: MpcConfig, plant: PlantLike, method: MethodConfig,
                 task: str, duration_s: float,
                 oracle_disturbance: Any = None,
                 safety: SafetyConfig | None = None, measurement_delay_steps: int = 0) -> None:
        plant = as_plant(plant)
        delay = measurement_delay_steps
        if isinstance(delay, bool) or int(delay) != delay or delay < 0:
            raise ValueError(f'measurement_delay_steps must be an integer >= 0, got {delay!r}')
        self.method = method
        self.plant = plant
        self.reference = plant.episode_reference(task, duration_s)
        spec = method.network
        if spec is not None and spec.n_out != len(plant.residual_idx):
            raise ValueError(f'the {method.name} residual network has {spec.n_out} outputs, the '
                             f'{plant.name} plant corrects {len(plant.residual_idx)} accelerations: '
                             f'no residual network for this plant (load_method(name, plant=...) '
                             f'sizes it)')
        stage_params = None
        self._schedule = None
        self._held: np.ndarray | None = None
        self._oracle_truth = oracle_disturbance
        self._held_lag_steps = 0
        if method.estimated_disturbance:   # ValueError for a plant whose model cannot hold it
            plant.estimated_disturbance(np.zeros(len(plant.residual_idx)))
        elif method.oracle:
            self._schedule = plant.oracle_schedule(oracle_disturbance)
            self._held_lag_steps = 1
        if (method.oracle and self._schedule is None) or method.estimated_disturbance:
            held = self._held = np.array(plant.nominal_stage_params(), dtype=float)

            def stage_params(tau: np.ndarray) -> np.ndarray:
                return np.broadcast_to(held, (len(tau), held.size))
        elif self._schedule is not None:
            stage_params = self._schedule
        model = mpc_model(plant)
        if spec is None:
            self.mpc = Mpc(mpc_config, model, self.reference.horizon,
                           stage_params=stage_params)
            self._slices = {}
        else:
            embed = spec.embed_dim
            self.mpc = Mpc(mpc_config, model, self.reference.horizon,
                           residual=casadi_residual_jac_map(spec, mpc_config.horizon_steps),
                           embedding=lambda t: time_embedding_batch(t, embed),
                           n_params=spec.n_params, stage_params=stage_params)
            self._slices = spec.set_slices()
        self.measurement_delay_steps = int(delay)
        """Steps of measurement delay compensated before each solve."""
        self._period_s = mpc_config.control_period_s
        # control step -> command answered (delay > 0; a holding oracle: the latest)
        self._commands: dict[int, np.ndarray] = {}
        # The prediction's RK4 interval, called on fixed arrays (x, u, p in; x_next out).
        self._pred = {'x': np.zeros(plant.nx), 'u': np.zeros(plant.nu),
                      'p': np.zeros(plant.n_stage_params), 'r': np.zeros(len(plant.residual_idx))}
        self._pred_next = np.zeros(plant.nx)
        self._predict_fn = (BoundFunction(discretize(plant, self._period_s), self._pred,
                                          {'x_next': self._pred_next}) if delay else None)
        self.last_predicted_state: np.ndarray | None = None
        """The state the latest solve started from (the received one predicted over the delay)."""
        self.versions = {name: -1 for name in SET_NAMES} if spec is not None else {}
        self.trained_through = {name: -2 for name in SET_NAMES} if spec is not None else {}
        self._queued: dict[str, WeightSet] = {}
        self.updates_stopped = False
        """Set by :meth:`stop_waiting` when a due update did not come (the learner stopped); cleared
        by the next accepted update."""
        self.safety = SafetyConfig() if safety is None else safety
        if math.isnan(self.safety.fallback_error_growth_m):
            self.safety = dataclasses.replace(
                self.safety, fallback_error_growth_m=float(plant.fallback_error_growth_m))
        self.gate_refusals = 0
        """Well-formed, newer updates the safety gate rejected (their versions were not taken)."""
        self.last_gate_rejection = ''
        """Why the gate rejected the latest of them."""
        # set -> (version, trained-through step) of the newest update the gate refused on its
        # numbers: it arrived, so a lockstep solve does not wait for it (:meth:`ready`)
        self._refused: dict[str, tuple[int, int]] = {}
        self.fallbacks = 0
        """Times the flight degraded and the controller switched to the nominal model."""
        self.fallback_steps = 0
        """Control steps solved on the nominal model by the fallback (the residual switched off)."""
        self.failed_solves = 0
        """Solves (re-solves too) that failed or gave a non-finite command (the safe command
        was used)."""
        self.degradations = 0
        """Times the flight degraded while learned weights were in use, fallback or not."""
        self.fallback = ''
        """While flying on the nominal model (residual off): why; '' otherwise."""
        self.safety_events: list[str] = []
        """Fallback switches since the caller last emptied the list (for its log)."""
        self._gate: UpdateGate | None = None
        if spec is not None and self.safety.enabled:
            gate_plant = residual_plant(plant)
            self._window = SampleWindow(gate_plant, spec, mpc_config.control_period_s,
                                        self.safety.window)
            starts = self.reference.states(np.linspace(0.0, duration_s, 5))
            self._gate = UpdateGate(self.safety, gate_plant, spec, probe_inputs(
                spec, starts, np.asarray(plant.u_hover, dtype=float),
                np.linspace(0.0, duration_s, 5)))
            self._flight = FlightMonitor(self.safety)
            self._pos_idx = list(gate_plant.pos_idx)
        #: Weights the accepted sets (applied and queued) make up: what a candidate is compared with.
        self._accepted = self.mpc.weights().astype(float)
        self._step = -1                       # control step of the latest solve
        #: Per set: control step at which its latest update was accepted (the version-jump rule).
        self._last_accept_step: dict[str, int] = {}
        #: Sets whose next update may jump ahead (the updates stopped: a restarted learner).
        self._jump_ok: set[str] = set()

    @property
    def oracle_measured(self) -> bool:
        """Whether this is an oracle fed the measured disturbance (:meth:`solve`'s
        ``stage_params``), not a known schedule.
        """
        return self._held is not None and self.method.oracle

    @property
    def holds_estimate(self) -> bool:
        """Whether the MPC holds the estimator's disturbance estimate (``dob``: :meth:`solve`'s
        ``stage_params`` are :meth:`Plant.estimated_disturbance` of the estimate).
        """
        return self._held is not None and self.method.estimated_disturbance

    def held_disturbance_step(self, step: int) -> int | None:
        """Control step of the disturbance a lockstep solve of ``step`` holds: the oracle's
        measured wrench of the step before (it comes with the state of ``step``), the estimate of
        ``step`` itself; None for a method that holds none.
        """
        return None if self._held is None else step - self._held_lag_steps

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
                self.gate_refusals += 1
                reason = (f'its version jumps {jump} ahead of the newest ({newest}) while updates '
                          f'are flowing (at most {self.safety.max_version_jump})')
                self.last_gate_rejection = f'{ws.set_name} version {ws.version}: {reason}'
                return f'{GATE_REFUSAL}{reason}'
            candidate = self._accepted.copy()
            candidate[self._slices[ws.set_name]] = ws.data
            verdict = self._gate.check(candidate, None if self.fallback else self._accepted,
                                       self._window)
            if not verdict.accepted:
                self.gate_refusals += 1
                self.last_gate_rejection = (f'{ws.set_name} version {ws.version}: '
                                            f'{verdict.reason}')
                self._refused[ws.set_name] = (ws.version, ws.step)
                return f'{GATE_REFUSAL}{verdict.reason}'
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
        would have been trained on. An update the safety gate refused counts as arrived (the
        weights in use stay; waiting for it would only stall the episode).
        """
        if not self.learns:
            return True
        need_version = required_versions(self.method, step)
        need_step = required_steps(self.method, step)
        for name in need_version:
            newest = self._queued.get(name)
            version = newest.version if newest is not None else self.versions[name]
            trained = newest.step if newest is not None else self.trained_through[name]
            refused = self._refused.get(name)
            if refused is not None and refused[0] > version:
                version, trained = refused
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
        the fallback once it has lasted the gate's window (:meth:`FlightMonitor.may_return`): every
        accepted set is in use again.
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
        if applied and self.fallback and self._flight.may_return(self._step):
            self.mpc.set_weights(self._accepted)
            sets = ', '.join(f'{a.set_name}:{a.version}' for a in applied)
            self.safety_events.append(f'learned weights back in use ({sets} passed the safety '
                                      f'gate); the nominal fallback ({self.fallback}) ends')
            self.fallback = ''
        return applied

    def _watch_flight(self, x: np.ndarray, u: np.ndarray, t_x: float, x_now: np.ndarray,
                      t_s: float, status: int) -> None:
        """Remember the transition (state ``x`` at ``t_x`` answered with ``u``) for the gate;
        switch to the nominal model if the flight (state ``x_now`` at ``t_s``) degraded while
        learned weights were in use.
        """
        if self._gate is None:
            return
        if u is not None:
            self._window.add(x, u, t_x)
        error = float(np.linalg.norm(x_now[self._pos_idx]
                                     - self.reference.state(t_s)[self._pos_idx]))
        why = self._flight.observe(status, error)
        if not why or self.fallback:
            return
        self.degradations += 1
        self._flight.rearm(error, step=self._step)
        if not self.safety.fallback:   # the method alone: counted and reported, never switched off
            self.safety_events.append(f'flight degraded ({why}); the fallback is disabled: '
                                      'flying on with the learned weights')
            return
        self.fallback = why
        self.fallbacks += 1
        self.mpc.set_weights(np.zeros(self.mpc.n_params))
        self.safety_events.append(f'flight degraded ({why}): flying on the nominal model '
                                  f'(residual off) for at least {self.safety.window} steps, '
                                  'until an update passes the safety gate')

    def safety_status(self) -> dict[str, Any]:
        """The gate's and the fallback's state for the diagnostics."""
        return {'gate_refusals': self.gate_refusals,
                'last_gate_rejection': self.last_gate_rejection,
                'fallbacks': self.fallbacks, 'fallback_steps': self.fallback_steps,
                'degradations': self.degradations, 'failed_solves': self.failed_solves,
                'nominal_fallback': bool(self.fallback), 'fallback_reason': self.fallback}

    def weights_age_steps(self, step: int) -> int:
        """Control steps since the newest data the weights in use were trained on (-1: no residual)."""
        if not self.learns:
            return -1
        newest = max(self.trained_through.values())
        return step - newest - 1

    # -------------------------------------------------------------------------------- solve
    def solve(self, x: np.ndarray, t_s: float, stage_params: np.ndarray | None = None
              ) -> tuple[MpcResult, list[AppliedUpdate]]:
        """Apply queued weights, then one MPC step from the received state ``x`` (nx,) at time
        ``t_s``.

        ``stage_params`` (n_stage_params,): the disturbance measured at the step before (the
        quad3d oracle holds it over the horizon, with what its rotors' gains add) or
        :meth:`Plant.estimated_disturbance` of the estimate of this step (``dob`` holds it as
        given); the last one given stays in use while none comes; ignored by every other
        method. With a measurement delay of d steps, the MPC starts from ``x`` predicted over the
        last d control steps (:meth:`predict_received`).
        """
        applied = self.apply_queued()
        step = int(round(t_s / self._period_s))
        if self.fallback:
            self.fallback_steps += 1
        if self._held is not None and stage_params is not None:
            held = np.asarray(stage_params, dtype=float).reshape(-1)
            if held.shape != self._held.shape or not np.all(np.isfinite(held)):
                raise ValueError(f'stage_params must be {self._held.size} finite values, got '
                                 f'{stage_params!r}')
            # oracle: the disturbance of the step before this one, under the command answered there
            self._held[:] = held if self.holds_estimate else self.plant.oracle_held(
                self._oracle_truth, held, x, self._command_at(step - 1))
        if not self.measurement_delay_steps:
            result = self.mpc.solve(x, t_s)
            self.failed_solves += result.status != 0
            self._step = step
            if self._held is not None:
                self._commands = {step: result.u.copy()}
            x = np.asarray(x, dtype=float)
            self.last_predicted_state = x
            self._watch_flight(x, result.u, t_s, x, t_s, result.status)
            return result, applied
        x = np.asarray(x, dtype=float)
        x_now = self.predict_received(x, step)
        self.last_predicted_state = x_now
        result = self.mpc.solve(x_now, t_s)
        self.failed_solves += result.status != 0
        self._step = step
        self._commands[step] = result.u.copy()
        for old in [k for k in self._commands if k < step - self.measurement_delay_steps - 1]:
            del self._commands[old]
        # The received state is that of step - d, which the command of step - d acted on.
        j = step - self.measurement_delay_steps
        self._watch_flight(x, self._command_at(j) if j >= 0 else None, j * self._period_s,
                           x_now, t_s, result.status)
        return result, applied

    def prime(self) -> MpcResult:
        """Realtime start: solve the episode's problem at its reference's first state, t = 0, from
        cold (:meth:`Mpc.prime`), so that the first state is answered by an RTI step. Changes no
        other state of the controller (the first :meth:`solve` applies the queued weights).
        """
        return self.mpc.prime(self.reference.state(0.0), 0.0)

    def predict_received(self, x: np.ndarray, step: int) -> np.ndarray:
        """The received state ``x`` (nx,) of control ``step`` (the truth of ``step - d``, or of
        step 0 early in the episode) predicted to ``step``: one RK4 interval of the nominal model
        (the oracle's held disturbance included) per step from ``max(step - d, 0)`` on, with the
        command this controller answered at that step (held over a missed one).
        """
        x = np.asarray(x, dtype=float)
        if not self.measurement_delay_steps:
            return x
        arg = self._pred
        for j in range(max(step - self.measurement_delay_steps, 0), step):
            u = self._command_at(j)
            if u is None:
                continue
            arg['x'][:], arg['u'][:], arg['p'][:] = x, u, self._prediction_params(j)
            self._predict_fn.trigger()
            x = self._pred_next.copy()
        return x

    def _prediction_params(self, step: int) -> np.ndarray:
        """Stage parameters of the model over control ``step`` (the prediction over the delay)."""
        if self._held is not None:
            return self._held
        if self._schedule is not None:
            return self._schedule(np.array([step * self._period_s]))[0]
        return self.mpc.model.stage_params

    def _command_at(self, step: int) -> np.ndarray | None:
        """The command in effect over control ``step``: the latest answered at or before it."""
        if step in self._commands:
            return self._commands[step]
        earlier = [k for k in self._commands if k <= step]
        return self._commands[max(earlier)] if earlier else None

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
        if result is not None:
            self.failed_solves += result.status != 0
            if self.measurement_delay_steps:
                self._commands[self._step] = result.u.copy()
            elif self._gate is not None:
                self._window.replace_last_command(result.u)
        return (result, applied) if result is not None else None

    def reset(self) -> None:
        """Forget the MPC's warm start (the next solve is a cold start) and the commands of the
        delay compensation, e.g. after a time jump.
        """
        self.mpc.reset()
        self._commands.clear()
