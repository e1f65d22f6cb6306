"""Safety gate of learned updates and the nominal fallback (ROS-free, used by the controller core).

A weight update is well formed once :func:`~t2s_common.core.weights.validate_weight_set` accepts
it; it can still be harmful (an output layer scaled up, a network trained on garbage, a spoofed
publisher). Before the controller uses an update, :class:`UpdateGate` evaluates the residual it
would fly with on the most recent transitions the controller itself saw (:class:`SampleWindow`):

* **envelope**: no residual output on those samples (or, before there are any, at the probe
  points: hover at the reference) may exceed the physical envelope - ``max_linear_mps2`` for a
  linear acceleration output, ``max_angular_radps2`` for an angular one;
* **no worse**: its RMS prediction error on those samples (the learner's loss, square-rooted) may
  exceed the error of the weights it would replace by at most
  ``margin_mps2 + margin_ratio * error_in_use``.

:class:`FlightMonitor` watches the flight itself: ``fallback_qp_failures`` failed solves in a row,
or a position error that grew more than ``fallback_error_growth_m`` above the smallest error of the
episode so far, switch the controller to the nominal model (residual off). The fallback holds for
``window`` control steps, so that the update which ends it is judged on transitions flown on the
nominal model only, not on those of the degraded flight; after that the first update that passes
the gate brings the learned weights back. (Without the hold, the next fast update - two control
steps later on the 3D quadrotor - would pass the gate on the degraded flight's own samples and put
the weights that had just degraded the flight back in use, switch after switch.)

Everything here is generic in the plant's dimensions: a :class:`ResidualPlant` says what the
residual's target of one transition is, which outputs are linear or angular accelerations, and where
the position is in the state; :func:`residual_plant` builds it from a plant's description.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from t2s_common.core.features import feature_map
from t2s_common.core.network import NetworkSpec, network_input
from t2s_common.plants import Plant

#: Standard gravity (m/s^2): the unit of the linear envelope's default.
G_MPS2 = 9.80665
#: Kinds of residual output.
LINEAR, ANGULAR = 'linear', 'angular'


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of the update gate and of the nominal fallback."""

    enabled: bool = True
    """Gate updates and watch the flight; False: every well-formed newer update is used."""
    max_linear_mps2: float = 3.0 * G_MPS2
    """Largest plausible linear-acceleration residual (m/s^2; default 3 g)."""
    max_angular_radps2: float = 500.0
    """Largest plausible angular-acceleration residual (rad/s^2; the planar plant's whole
    differential-thrust authority is about 480 rad/s^2)."""
    margin_mps2: float = 0.1
    """Absolute part of the allowed increase of the RMS prediction error over the weights in use."""
    margin_ratio: float = 0.5
    """Relative part of that allowance (a fraction of the error of the weights in use)."""
    window: int = 50
    """Most recent transitions the gate evaluates an update on; also the shortest nominal
    fallback (control steps), so that the update ending it is judged on nominal flight only."""
    max_version_jump: int = 50
    """While a set's updates are flowing (one was accepted within the last ``window`` control
    steps and the controller has not declared the updates stopped since), a version of it more
    than this far ahead of the newest is rejected: a spoofed version far ahead would otherwise lock
    the genuine learner out even with harmless weights. A restarted learner (versions offset) is
    followed once its updates paused or were declared stopped."""
    min_samples: int = 5
    """Below this many transitions (at most ``window``) only the envelope is checked (at probe
    points and samples)."""
    fallback_qp_failures: int = 3
    """Failed solves in a row that switch the controller to the nominal model."""
    fallback_error_growth_m: float = math.nan
    """Position error above the smallest one of the episode so far that switches to nominal (m);
    NaN: the plant's (``Plant.fallback_error_growth_m``, set by the controller)."""
    fallback: bool = True
    """Switch to the nominal model when the flight degrades; False: the method alone (a
    degradation is counted and logged, the learned weights stay in use)."""

    def __post_init__(self) -> None:
        for name in ('max_linear_mps2', 'max_angular_radps2', 'fallback_error_growth_m'):
            value = getattr(self, name)
            if not (value > 0 or (name == 'fallback_error_growth_m' and math.isnan(value))):
                raise ValueError(f'SafetyConfig.{name} must be > 0, got {value!r}')
        for name in ('margin_mps2', 'margin_ratio'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f'SafetyConfig.{name} must be >= 0, got {value!r}')
        for name, lo in (('window', 1), ('min_samples', 1), ('fallback_qp_failures', 1),
                         ('max_version_jump', 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < lo:
                raise ValueError(f'SafetyConfig.{name} must be an integer >= {lo}, got {value!r}')


# ----------------------------------------------------------------------------------------------
# The plant's side: residual targets, output kinds, position
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ResidualPlant:
    """What the gate needs to know about a plant.

    ``target(x (n, nx), u (n, nu), x_next (n, nx), dt_s) -> (n, n_out)`` is the residual the
    learner would be trained on for those transitions; ``output_kinds`` says per residual output
    whether it is a linear or an angular acceleration; ``pos_idx`` are the position components of
    the state (tracking error).
    """

    target: Callable[[np.ndarray, np.ndarray, np.ndarray, float], np.ndarray]
    output_kinds: tuple[str, ...]
    pos_idx: tuple[int, ...]

    def envelope(self, config: SafetyConfig) -> np.ndarray:
        """Per-output bound of ``config``, shape (n_out,)."""
        return np.array([config.max_linear_mps2 if k == LINEAR else config.max_angular_radps2
                         for k in self.output_kinds])


def residual_plant(plant: Plant) -> ResidualPlant:
    """The gate's view of ``plant``: the residual of the accelerations at ``plant.residual_idx``
    with the learner's default target (observed velocity minus one RK4 interval of the nominal
    model, :meth:`nominal_step`, over dt), the output kinds of ``plant.residual_kinds``.
    """
    idx = list(plant.residual_idx)

    def target(x: np.ndarray, u: np.ndarray, x_next: np.ndarray, dt_s: float) -> np.ndarray:
        pred = plant.nominal_step(x, u, dt_s)
        return (x_next[:, idx] - pred[:, idx]) / dt_s

    return ResidualPlant(target, tuple(plant.residual_kinds),
                         tuple(int(i) for i in plant.position_idx))


# ----------------------------------------------------------------------------------------------
# Evaluating a residual network on samples (numpy; the controller never imports torch)
# ----------------------------------------------------------------------------------------------
def hidden_features(spec: NetworkSpec, theta: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Output of the last hidden layer of the network ``spec`` with weights ``theta`` (n_params,)
    at the network input rows ``inputs`` (n, input_dim); shape (n, hidden[-1]) (a feature model's
    features, :func:`~t2s_common.core.features.feature_map`).
    """
    if spec.is_feature_model:
        return feature_map(spec, theta, inputs)
    z = np.asarray(inputs, dtype=float)
    offset = 0
    for n_in, n_out in spec.layer_dims[:-1]:
        w = theta[offset:offset + n_in * n_out].reshape(n_out, n_in)
        offset += n_in * n_out
        z = z @ w.T + theta[offset:offset + n_out]
        offset += n_out
        np.maximum(z, 0.0, out=z)
    return z


def output_layer(spec: NetworkSpec, theta: np.ndarray, features: np.ndarray) -> np.ndarray:
    """The linear output layer of ``theta`` applied to :func:`hidden_features`; (n, n_out)."""
    n_in, n_out = spec.layer_dims[-1]
    start = spec.set_slices()['fast'].start
    w = theta[start:start + n_in * n_out].reshape(n_out, n_in)
    if spec.is_feature_model:        # no output bias
        return features @ w.T
    return features @ w.T + theta[start + n_in * n_out:]


def residual_forward(spec: NetworkSpec, theta: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Residual of the network ``spec`` with the flat weights ``theta`` (n_params,) at the network
    input rows ``inputs`` (n, input_dim); shape (n, n_out).
    """
    return output_layer(spec, theta, hidden_features(spec, theta, inputs))


class SampleWindow:
    """The most recent transitions ``(x_k, u_k) -> x_{k+1}`` the controller saw, as arrays.

    :meth:`add` takes each solved state with its time and the command answered; a transition is
    formed from two consecutive control steps (time apart = ``dt_s``), so a skipped state (realtime)
    breaks the chain instead of forming a wrong sample.
    """

    def __init__(self, plant: ResidualPlant, spec: NetworkSpec, dt_s: float, capacity: int) -> None:
        self._plant = plant
        self._spec = spec
        self._dt = float(dt_s)
        self._cap = int(capacity)
        self._inputs: list[np.ndarray] = []
        self._targets: list[np.ndarray] = []
        self._prev: tuple[np.ndarray, np.ndarray, float] | None = None
        self._cache: tuple[np.ndarray, np.ndarray] | None = None
        self.version = 0
        """Counts the changes of the window's transitions (for caches of evaluations on them)."""

    def __len__(self) -> int:
        return len(self._targets)

    def add(self, x: np.ndarray, u: np.ndarray, t_s: float) -> None:
        """State ``x`` at ``t_s`` was answered with command ``u``."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        prev = self._prev
        self._prev = (x, u, float(t_s))
        if prev is None or abs(t_s - prev[2] - self._dt) > 1e-3 * self._dt:
            return
        target = self._plant.target(prev[0][None, :], prev[1][None, :], x[None, :], self._dt)[0]
        if not (np.all(np.isfinite(target)) and np.all(np.isfinite(prev[1]))):
            return
        self._inputs.append(network_input(prev[0], prev[1], prev[2], self._spec))
        self._targets.append(target)
        if len(self._targets) > self._cap:
            del self._inputs[0], self._targets[0]
        self._cache = None
        self.version += 1

    def replace_last_command(self, u: np.ndarray) -> None:
        """The newest state was answered again (a re-solve with new weights): with ``u`` instead."""
        if self._prev is not None:
            self._prev = (self._prev[0], np.asarray(u, dtype=float), self._prev[2])

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Network inputs (n, input_dim) and residual targets (n, n_out) of the window."""
        if self._cache is None:
            if self._targets:
                self._cache = (np.array(self._inputs), np.array(self._targets))
            else:
                self._cache = (np.zeros((0, self._spec.input_dim)),
                               np.zeros((0, self._spec.n_out)))
        return self._cache

    def last_input(self) -> np.ndarray | None:
        """Network input of the newest answered state (even before it forms a transition)."""
        if self._prev is None:
            return None
        x, u, t = self._prev
        return network_input(x, u, t, self._spec)


# ----------------------------------------------------------------------------------------------
# The gate
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GateVerdict:
    """Outcome of :meth:`UpdateGate.check`."""

    accepted: bool
    reason: str
    """Why it was rejected ('' if accepted)."""
    n_samples: int
    """Transitions it was evaluated on."""
    peak_ratio: float
    """Largest residual output over its envelope (>1: outside)."""
    error: float
    """RMS prediction error of the candidate (NaN below ``min_samples``)."""
    error_in_use: float
    """RMS prediction error of the weights it would replace (NaN below ``min_samples``)."""


class UpdateGate:
    """Accepts or rejects a candidate weight vector against the recent samples (module docstring).

    Args:
        config: thresholds.
        plant: the plant's residual description.
        spec: the residual network.
        probe_inputs: network input rows checked against the envelope when there are no samples yet
            (n, input_dim): e.g. hover at the reference.
    """

    def __init__(self, config: SafetyConfig, plant: ResidualPlant, spec: NetworkSpec,
                 probe_inputs: np.ndarray) -> None:
        self.config = config
        self.spec = spec
        self._envelope = plant.envelope(config)
        if self._envelope.shape != (spec.n_out,):
            raise ValueError(f'the plant describes {self._envelope.size} residual outputs, the '
                             f'network has {spec.n_out}')
        self._probe = np.atleast_2d(np.asarray(probe_inputs, dtype=float))
        self._hidden_size = spec.set_slices()['fast'].start
        self._feature_cache: tuple[int, np.ndarray, np.ndarray] | None = None
        self._error_cache: tuple[int, np.ndarray | None, float] | None = None

    def check(self, candidate: np.ndarray, in_use: np.ndarray | None,
              window: SampleWindow) -> GateVerdict:
        """Verdict on flying with ``candidate`` (n_params,) instead of ``in_use`` (n_params,;
        ``None`` = the nominal model, residual 0), judged on ``window``.

        The window's hidden features are cached per hidden-layer weights, so judging an output
        layer (the fast set) costs one small matrix product; the error of ``in_use`` is cached too.
        """
        inputs, targets = window.arrays()
        n = len(targets)
        if n < min(self.config.min_samples, self.config.window):
            probe = [self._probe]
            last = window.last_input()
            if last is not None:
                probe.append(last[None, :])
            points = np.concatenate([inputs, *probe])
            pred = residual_forward(self.spec, candidate, points)
        else:
            pred = output_layer(self.spec, candidate, self._features(candidate, window, inputs))
        if not np.all(np.isfinite(pred)):
            return GateVerdict(False, 'its residual is not finite on the recent samples', n,
                               math.inf, math.nan, math.nan)
        ratio = np.abs(pred) / self._envelope
        peak = float(ratio.max())
        if peak > 1.0:
            row, col = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            return GateVerdict(
                False, f'its residual output {col} reaches {pred[row, col]:.3g} '
                f'(envelope +-{self._envelope[col]:.3g})', n, peak, math.nan, math.nan)
        if n < min(self.config.min_samples, self.config.window):
            return GateVerdict(True, '', n, peak, math.nan, math.nan)
        err = _rms(pred - targets)
        err_use = self._error_in_use(in_use, window, inputs, targets)
        allowed = err_use + self.config.margin_mps2 + self.config.margin_ratio * err_use
        if not err <= allowed:
            what = 'the nominal model' if in_use is None else 'the weights in use'
            return GateVerdict(
                False, f'it predicts the last {n} samples worse than {what}: RMS error {err:.3g} '
                f'against {err_use:.3g} (allowed {allowed:.3g})', n, peak, err, err_use)
        return GateVerdict(True, '', n, peak, err, err_use)

    def _features(self, theta: np.ndarray, window: SampleWindow, inputs: np.ndarray) -> np.ndarray:
        """:func:`hidden_features` of the window under ``theta``'s hidden layers (cached)."""
        hidden = theta[:self._hidden_size]
        cached = self._feature_cache
        if cached is None or cached[0] != window.version or not np.array_equal(cached[1], hidden):
            self._feature_cache = cached = (window.version, hidden.copy(),
                                            hidden_features(self.spec, theta, inputs))
        return cached[2]

    def _error_in_use(self, in_use: np.ndarray | None, window: SampleWindow, inputs: np.ndarray,
                      targets: np.ndarray) -> float:
        """RMS error of ``in_use`` (``None``: residual 0) on the window (cached)."""
        cached = self._error_cache
        if cached is not None and cached[0] == window.version and (
                (in_use is None and cached[1] is None) or
                (in_use is not None and cached[1] is not None and np.array_equal(cached[1], in_use))):
            return cached[2]
        if in_use is None:
            err = _rms(-targets)
        else:
            err = _rms(output_layer(self.spec, in_use, self._features(in_use, window, inputs))
                       - targets)
        self._error_cache = (window.version, None if in_use is None else in_use.copy(), err)
        return err


def _rms(diff: np.ndarray) -> float:
    """Square root of the mean over samples of the squared error norm (the learner's loss)."""
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


# ----------------------------------------------------------------------------------------------
# Watching the flight
# ----------------------------------------------------------------------------------------------
class FlightMonitor:
    """Decides when the flight has degraded: QP failures in a row, or a tracking error that grew
    past ``fallback_error_growth_m`` above the episode's smallest so far.
    """

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self.failures_in_row = 0
        self.min_error_m = math.inf
        self.switched_step: int | None = None
        """Control step of the latest switch to the nominal model (:meth:`rearm`; None: none)."""

    def observe(self, status: int, position_error_m: float) -> str:
        """One solve (``status`` 0 = ok) at a position error (m); returns why the flight has
        degraded, or ''.
        """
        self.failures_in_row = self.failures_in_row + 1 if status != 0 else 0
        if self.failures_in_row >= self.config.fallback_qp_failures:
            return f'{self.failures_in_row} failed solves in a row'
        if math.isfinite(position_error_m):
            self.min_error_m = min(self.min_error_m, position_error_m)
            growth = position_error_m - self.min_error_m
            if growth > self.config.fallback_error_growth_m:
                return (f'the position error grew to {position_error_m:.3f} m, '
                        f'{growth:.3f} m above its smallest ({self.min_error_m:.3f} m)')
        return ''

    def rearm(self, position_error_m: float | None = None, step: int | None = None) -> None:
        """After a switch (at control ``step``, if given): count failures afresh and measure
        growth from the current error.
        """
        self.failures_in_row = 0
        self.min_error_m = math.inf if position_error_m is None else float(position_error_m)
        if step is not None:
            self.switched_step = int(step)

    def may_return(self, step: int) -> bool:
        """Whether learned weights may come back at control ``step``: ``window`` steps after the
        latest switch to the nominal model (the gate's window then holds nominal flight only).
        """
        return self.switched_step is None or step - self.switched_step >= self.config.window


def probe_inputs(spec: NetworkSpec, states: Sequence[np.ndarray], u: np.ndarray,
                 times_s: Sequence[float]) -> np.ndarray:
    """Network input rows for the envelope's probe points: each state with input ``u`` at each
    time, shape (len(states) * len(times_s), input_dim).
    """
    rows = [network_input(np.asarray(x, dtype=float), u, t, spec) for x in states for t in times_s]
    return np.array(rows)


__all__ = [
    'ANGULAR', 'FlightMonitor', 'G_MPS2', 'GateVerdict', 'LINEAR', 'ResidualPlant', 'SafetyConfig',
    'SampleWindow', 'UpdateGate', 'hidden_features', 'output_layer',
    'probe_inputs', 'residual_forward', 'residual_plant',
]
