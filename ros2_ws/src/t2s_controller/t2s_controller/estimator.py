"""State estimator core (ROS-free): an error-state extended Kalman filter on the plant's model.

The sensor reports the state of ``d = delay_steps`` control steps ago plus a correlated noise
(each component an Ornstein-Uhlenbeck process of standard deviation ``measurement_std`` and
correlation time ``measurement_time_constant_s``). The filter keeps its estimate at the delayed
horizon, where the measurement applies (as PX4's EKF2 runs on a delayed horizon), and predicts
it forward over the last ``d`` applied commands to give the estimate of the current step.

Filter state at the horizon (``ne = plant.error_dim``, ``nr = len(plant.residual_idx)``):

* the plant state ``x`` (nx,), its error ``dx`` (ne,) taken by the plant's ``retract`` and
  ``difference`` (the 3D quadrotor's attitude as a body-frame rotation vector);
* acceleration disturbances ``b`` (nr,): what the nominal model misses (wind, rotor gain
  errors), added to the model's derivatives at the residual's indices, each a random walk;
* the sensor's noise ``n`` (ne,), so that its correlation is not mistaken for motion.

A step (:meth:`Estimator.step`) takes the measurement of control step ``k`` and the commands the
simulator applied before it: it predicts the horizon from ``k - d - 1`` to ``k - d`` with the
command applied over that step (RK4 of the plant's nominal model with ``b``; the Jacobians by
CasADi), updates with the measurement (``y (-) x = dx + n``), then predicts the state and its
covariance from ``k - d`` to ``k``. Until ``d`` steps have passed the sensor reports the initial
state, so the horizon stays at step 0.

No library does this: filterpy (last release 2018) and pykalman offer additive-state filters,
without a multiplicative attitude error, a delayed horizon or an augmented noise model; the
filter is about a hundred lines of NumPy around two CasADi functions.
"""
from __future__ import annotations

import logging
import math
import subprocess
from dataclasses import dataclass, field
from typing import Any, Mapping

import casadi as ca
import numpy as np

from t2s_common.plants import Plant, rk4_expression
from t2s_controller.compiled import BoundFunction, compile_cached
from t2s_controller.mpc import MpcConfig

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EstimatorConfig:
    """The sensor model and the process model's uncertainty (error-state order of the plant)."""

    dt_s: float = 0.02
    """Control period, s."""
    delay_steps: int = 1
    """Control steps by which the measurement lags the truth."""
    measurement_std: tuple[float, ...] = ()
    """Standard deviation of the sensor's noise per error component (ne,)."""
    measurement_time_constant_s: float = 0.1
    """Correlation time of the sensor's noise, s (0: white)."""
    process_std: tuple[float, ...] = ()
    """Noise density of the nominal model per error component, per sqrt(s) (ne,)."""
    disturbance_std: tuple[float, ...] = ()
    """Random-walk density of each acceleration disturbance, per sqrt(s) (nr,)."""
    initial_std: tuple[float, ...] = ()
    """Initial uncertainty of the state per error component (ne,)."""
    initial_disturbance_std: tuple[float, ...] = ()
    """Initial uncertainty of each acceleration disturbance (nr,)."""
    input_lag_s: float = 0.0
    """Time constant of a first-order lag between the command and what the actuators deliver
    (the rotors' spin-up), s; 0: none. The model steps with the lagged input's mean over the step."""
    white_std: float = 1e-6
    """White measurement noise on top of the correlated one (numerical floor)."""

    def __post_init__(self) -> None:
        if not (self.dt_s > 0.0 and math.isfinite(self.dt_s)):
            raise ValueError(f'EstimatorConfig.dt_s must be > 0, got {self.dt_s!r}')
        if isinstance(self.delay_steps, bool) or int(self.delay_steps) != self.delay_steps \
                or self.delay_steps < 0:
            raise ValueError(f'EstimatorConfig.delay_steps must be an integer >= 0, got '
                             f'{self.delay_steps!r}')
        object.__setattr__(self, 'delay_steps', int(self.delay_steps))
        for name in ('measurement_std', 'process_std', 'disturbance_std', 'initial_std',
                     'initial_disturbance_std'):
            values = tuple(float(v) for v in getattr(self, name))
            if not all(math.isfinite(v) and v >= 0.0 for v in values):
                raise ValueError(f'EstimatorConfig.{name} must be finite and >= 0, got {values!r}')
            object.__setattr__(self, name, values)
        tc = self.measurement_time_constant_s
        if not (math.isfinite(tc) and tc >= 0.0):
            raise ValueError(f'EstimatorConfig.measurement_time_constant_s must be >= 0, got {tc!r}')
        if not (math.isfinite(self.input_lag_s) and self.input_lag_s >= 0.0):
            raise ValueError(f'EstimatorConfig.input_lag_s must be >= 0, got {self.input_lag_s!r}')
        if not (math.isfinite(self.white_std) and self.white_std > 0.0):
            raise ValueError(f'EstimatorConfig.white_std must be > 0, got {self.white_std!r}')

    def check(self, plant: Plant) -> None:
        """Raise ValueError unless the vectors have the plant's sizes."""
        ne, nr = plant.error_dim, len(plant.residual_idx)
        for name, n in (('measurement_std', ne), ('process_std', ne), ('initial_std', ne),
                        ('disturbance_std', nr), ('initial_disturbance_std', nr)):
            if len(getattr(self, name)) != n:
                raise ValueError(f'estimator {name} must have {n} values for the {plant.name} '
                                 f'plant, got {len(getattr(self, name))}')


def estimator_config_for(plant: Plant, dt_s: float, **overrides: Any) -> EstimatorConfig:
    """The plant's :attr:`estimator_defaults` at the control period ``dt_s``, with ``overrides``."""
    cfg = EstimatorConfig(dt_s=dt_s, **{**plant.estimator_defaults, **overrides})
    cfg.check(plant)
    return cfg


@dataclass(frozen=True)
class Estimate:
    """The estimate of one control step."""

    step: int
    """Control step the estimate is valid for."""
    x: np.ndarray
    """Estimated state, (nx,)."""
    covariance: np.ndarray
    """Covariance of its error state, (ne, ne)."""
    disturbance: np.ndarray
    """Estimated acceleration disturbances at the residual's indices, (nr,)."""
    innovation: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Measurement minus prediction at the horizon, (ne,)."""


class Estimator:
    """The error-state EKF of the module docstring, for one episode of ``plant``.

    Args:
        plant: the vehicle (its nominal model, error state and residual indices).
        config: the sensor and process model (:func:`estimator_config_for`).
    """

    def __init__(self, plant: Plant, config: EstimatorConfig) -> None:
        config.check(plant)
        self.plant = plant
        self.config = config
        ne, nr = plant.error_dim, len(plant.residual_idx)
        self._ne, self._nr = ne, nr
        self._bind(_functions(plant, config.dt_s), np.asarray(plant.nominal_stage_params(),
                                                              dtype=float))
        dt = config.dt_s
        tc = config.measurement_time_constant_s
        self._a = math.exp(-dt / tc) if tc > 0.0 else 0.0
        sm = np.asarray(config.measurement_std)
        n = 2 * ne + nr
        self._n = n
        # Discrete process noise of [dx, b, n] over one step.
        self._q = np.diag(np.concatenate([np.asarray(config.process_std) ** 2 * dt,
                                          np.asarray(config.disturbance_std) ** 2 * dt,
                                          (1.0 - self._a ** 2) * sm ** 2]))
        self._r = np.eye(ne) * config.white_std ** 2
        # the transition of [dx, b, n]: F_x and F_b filled per step, b held, n decays
        self._a_big = np.eye(n)
        self._a_big[ne + nr:, ne + nr:] *= self._a
        self._p0 = np.diag(np.concatenate([np.asarray(config.initial_std) ** 2,
                                           np.asarray(config.initial_disturbance_std) ** 2,
                                           sm ** 2]))
        lag = config.input_lag_s
        # the lagged input over a step of command u from delivered u0: u + (u0 - u) * decay at
        # its end, u + (u0 - u) * mean_share on average over it
        self._decay = math.exp(-dt / lag) if lag > 0.0 else 0.0
        self._mean_share = lag / dt * (1.0 - self._decay) if lag > 0.0 else 0.0
        self._u0 = np.asarray(plant.u_hover, dtype=float)
        self._commands: dict[int, np.ndarray] = {}
        self.reset()

    def reset(self) -> None:
        """Forget the episode: the next :meth:`step` starts the filter from its measurement."""
        self._x: np.ndarray | None = None
        self._b = np.zeros(self._nr)
        self._noise = np.zeros(self._ne)
        self._p = self._p0.copy()
        self._delivered = self._u0.copy()
        self._horizon = 0
        self._last_step = -1
        self._commands.clear()
        self.steps = 0
        """Estimates made since the reset."""

    # ------------------------------------------------------------------------------- inputs
    def add_command(self, step: int, u: np.ndarray) -> None:
        """The command (nu,) the simulator applied over control ``step``."""
        self._commands[int(step)] = np.array(u, dtype=float).reshape(-1)

    def has_commands_before(self, step: int) -> bool:
        """Whether every command :meth:`step` needs for the measurement of ``step`` is known."""
        lo = self._horizon if self._x is not None else max(step - self.config.delay_steps, 0)
        return all(j in self._commands for j in range(lo, step))

    # --------------------------------------------------------------------------------- step
    def step(self, y: np.ndarray, step: int) -> Estimate:
        """Fuse the measurement ``y`` (nx,) of control ``step``; the estimate of that step.

        Raises:
            ValueError: ``y`` not finite or of the wrong size, ``step`` not after the last one,
                or a command of the steps before it missing (:meth:`has_commands_before`).
        """
        y = np.asarray(y, dtype=float).reshape(-1)
        if y.size != self.plant.nx or not np.all(np.isfinite(y)):
            raise ValueError(f'measurement must be {self.plant.nx} finite values, got {y!r}')
        step = int(step)
        horizon = max(step - self.config.delay_steps, 0)
        if self._x is not None and step <= self._last_step:
            raise ValueError(f'measurement of step {step} after that of step {self._last_step}')
        if not self.has_commands_before(step):
            lo = self._horizon if self._x is not None else horizon
            missing = [j for j in range(lo, step) if j not in self._commands]
            raise ValueError(f'commands of steps {missing} are needed for step {step}')
        if self._x is None:                       # the first measurement starts the filter
            self._x = y.copy()
            self._horizon = horizon
        ne, nr = self._ne, self._nr
        a = self._a
        while self._horizon < horizon:            # predict the horizon, one step at a time
            x_next, f_x, f_b, self._delivered = self._propagate(
                self._x, self._commands[self._horizon], self._delivered)
            big = self._a_big
            big[:ne, :ne] = f_x
            big[:ne, ne:ne + nr] = f_b
            self._p = big @ self._p @ big.T + self._q
            self._x = x_next
            self._noise = a * self._noise
            self._horizon += 1
        # update with y (-) x = dx + n
        innovation = self._difference(self._x, y) - self._noise
        # H = [I 0 I]: P H' is the sum of two column blocks, H P H' of four blocks
        ph = self._p[:, :ne] + self._p[:, ne + nr:]
        s = ph[:ne] + ph[ne + nr:] + self._r
        gain = np.linalg.solve(s, ph.T).T
        z = gain @ innovation
        self._x = self._retract(self._x, z[:ne])
        self._b = self._b + z[ne:ne + nr]
        self._noise = self._noise + z[ne + nr:]
        p_new = self._p - gain @ ph.T
        self._p = 0.5 * (p_new + p_new.T)
        # the current step: the horizon predicted over the commands since
        x, cov, delivered = self._x, self._p[:ne, :ne], self._delivered
        q_x = self._q[:ne, :ne]
        for j in range(self._horizon, step):
            x, f_x, _, delivered = self._propagate(x, self._commands[j], delivered)
            cov = f_x @ cov @ f_x.T + q_x
        for old in [j for j in self._commands if j < self._horizon]:
            del self._commands[old]
        self._last_step = step
        self.steps += 1
        return Estimate(step=step, x=x, covariance=0.5 * (cov + cov.T), disturbance=self._b.copy(),
                        innovation=innovation)

    def _propagate(self, x: np.ndarray, u: np.ndarray, delivered: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One step from ``x`` under command ``u`` with the actuators at ``delivered``: the next
        state, its Jacobians and what the actuators deliver at the step's end.
        """
        a = self._args
        a['x'][:], a['u'][:], a['r'][:] = x, u + (delivered - u) * self._mean_share, self._b
        self._step_fn.trigger()
        out = self._outs
        # CasADi fills the Jacobians column-major: the C-order buffers hold their transposes
        return (out['x_next'].copy(), out['f_x'].T.copy(), out['f_b'].T.copy(),
                u + (delivered - u) * self._decay)

    def _retract(self, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        self._rx[:], self._rdx[:] = x, dx
        self._retract_fn.trigger()
        return self._rout.copy()

    def _difference(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        self._dx[:], self._dy[:] = x, y
        self._diff_fn.trigger()
        return self._dout.copy()

    def _bind(self, functions: list[ca.Function], p_nom: np.ndarray) -> None:
        """Compile the filter's functions (the MPC's compile cache; on failure they stay
        interpreted, logged) and bind them to fixed arrays (buffer calls, no conversion).
        """
        try:
            cfg = MpcConfig()
            functions, _, _, _ = compile_cached(functions, cfg.compiler, cfg.compile_flags)
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            _log.warning('estimator: compiling the filter failed, it runs interpreted: %s', exc)
        step, retract, diff = functions
        nx, nu, ne, nr = self.plant.nx, self.plant.nu, self._ne, self._nr
        self._args = {'x': np.zeros(nx), 'u': np.zeros(nu), 'p': p_nom.copy(), 'r': np.zeros(nr)}
        self._outs = {'x_next': np.zeros(nx), 'f_x': np.zeros((ne, ne)), 'f_b': np.zeros((nr, ne))}
        self._step_fn = BoundFunction(step, self._args, self._outs)
        self._rx, self._rdx, self._rout = np.zeros(nx), np.zeros(ne), np.zeros(nx)
        self._retract_fn = BoundFunction(retract, {'x': self._rx, 'dx': self._rdx},
                                         {'x_out': self._rout})
        self._dx, self._dy, self._dout = np.zeros(nx), np.zeros(nx), np.zeros(ne)
        self._diff_fn = BoundFunction(diff, {'x': self._dx, 'y': self._dy}, {'d': self._dout})


def _functions(plant: Plant, dt_s: float) -> list[ca.Function]:
    """CasADi ``step(x, u, p, r) -> (x_next, f_x, f_b)`` (one RK4 interval and its dense
    error-state Jacobians at ``dx = 0``), ``retract(x, dx) -> x_out`` and
    ``difference(x, y) -> d``.
    """
    x, u, p, r, x_next = rk4_expression(plant, dt_s)
    ne = plant.error_dim
    dx = ca.SX.sym('dx', ne)
    xs = ca.SX.sym('xs', plant.nx)
    ys = ca.SX.sym('ys', plant.nx)
    retract = ca.Function(f'{plant.name}_est_retract', [xs, dx], [plant.retract(xs, dx)],
                          ['x', 'dx'], ['x_out'])
    diff = ca.Function(f'{plant.name}_est_difference', [xs, ys], [plant.difference(xs, ys)],
                       ['x', 'y'], ['d'])
    stepped = ca.Function('stepped', [x, u, p, r], [x_next])
    db = ca.SX.sym('db', r.size1())
    err = diff(x_next, stepped(retract(x, dx), u, p, r + db))
    both = ca.vertcat(dx, db)
    zero = ca.DM.zeros(both.size1())
    f_x = ca.densify(ca.substitute(ca.jacobian(err, dx), both, zero))
    f_b = ca.densify(ca.substitute(ca.jacobian(err, db), both, zero))
    step = ca.Function(f'{plant.name}_est_step', [x, u, p, r], [x_next, f_x, f_b],
                       ['x', 'u', 'p', 'r'], ['x_next', 'f_x', 'f_b'])
    return [step, retract, diff]


def config_from_params(plant: Plant, dt_s: float, params: Mapping[str, Any]) -> EstimatorConfig:
    """:func:`estimator_config_for` with the node parameters that are set (``delay_steps`` >= 0,
    the vectors as comma-separated text, '' for the plant's).
    """
    overrides: dict[str, Any] = {}
    if int(params.get('delay_steps', -1)) >= 0:
        overrides['delay_steps'] = int(params['delay_steps'])
    tc = float(params.get('measurement_time_constant_s', float('nan')))
    if math.isfinite(tc):
        overrides['measurement_time_constant_s'] = tc
    for name in ('measurement_std', 'process_std', 'disturbance_std', 'initial_std',
                 'initial_disturbance_std'):
        text = str(params.get(name, '') or '').strip()
        if text:
            try:
                overrides[name] = tuple(float(v) for v in text.split(','))
            except ValueError:
                raise ValueError(f'estimator {name} must be comma-separated numbers, got '
                                 f'{text!r}') from None
    return estimator_config_for(plant, dt_s, **overrides)


__all__ = ['Estimate', 'Estimator', 'EstimatorConfig', 'config_from_params', 'estimator_config_for']
