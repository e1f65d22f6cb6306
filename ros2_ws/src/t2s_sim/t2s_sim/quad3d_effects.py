"""Rotor drag, motors and sensing of the 3D quadrotor's real-time wind protocol (ROS-free), and
the switches of every effect (the wind: :mod:`t2s_sim.quad3d_wind`).

Each effect is a seeded class (one :class:`numpy.random.Generator` per effect, handed in by the
simulator, never global) with a frozen configuration, and each can be switched off.

Rotor drag (:class:`RotorDrag`). Each rotor feels, in the body frame,
``F_i = -diag(c_xy, c_xy, c_z) omega_i v_rel_i`` with ``c_xy = 9.1785e-7``, ``c_z = 1.0311e-6``
N/(rad/s m/s), ``omega_i`` its speed (rad/s, from ``T_i = k_f rpm^2`` with the vehicle's k_f) and
``v_rel_i`` its velocity relative to the local air: vehicle velocity plus ``body rate x rotor
position`` minus the local wind.

Motors (:class:`Motors`). The thrust follows the command through a first-order lag (25 ms), times
a per-rotor gain ``1 + e_i`` with ``e_i`` uniform in [-5 %, 5 %] drawn once per episode, times
``1 + n_i(t)`` with ``n_i`` an Ornstein-Uhlenbeck noise of 1 % standard deviation and 0.05 s
correlation time.

Sensing (:class:`Sensor`). The measured state is the true state one control step (20 ms) old,
plus Ornstein-Uhlenbeck noise (0.1 s correlation): 0.01 m on position, 0.02 m/s on velocity,
0.01 rad per axis on attitude (a body-frame rotation vector composed with the true quaternion) and
0.02 rad/s on body rates.

Every Ornstein-Uhlenbeck process here is discretised exactly, ``n_{k+1} = a n_k + sigma sqrt(1 - a^2)
xi_k`` with ``a = exp(-dt / tau)``, and starts from its stationary distribution.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from t2s_common.plants import rotations
from t2s_common.plants.quad3d_model import POS, QUAT, RATE, VEL
from t2s_sim.quad3d_wind import WindConfig, make_wind_config
from t2s_sim.validation import check_scalar


# ------------------------------------------------------------------------------------------------
# Rotor drag
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DragConfig:
    """Rotor drag from the relative airflow at each rotor (see the module docstring)."""

    enabled: bool = True
    """Apply the rotor drag (off: no aerodynamic force at all)."""
    c_xy: float = 9.1785e-7
    """In-plane drag coefficient, N / (rad/s * m/s)."""
    c_z: float = 10.311e-7
    """Axial drag coefficient, N / (rad/s * m/s)."""

    def __post_init__(self) -> None:
        check_scalar('DragConfig', 'c_xy', self.c_xy, non_negative=True)
        check_scalar('DragConfig', 'c_z', self.c_z, non_negative=True)


def rotor_speeds_radps(thrusts_n: np.ndarray, thrust_coeff_n_per_rpm2: float) -> np.ndarray:
    """Rotor speeds (rad/s) from thrusts (N) by ``T = k_f rpm^2``, shape of ``thrusts_n``."""
    rpm = np.sqrt(np.maximum(np.asarray(thrusts_n, dtype=float), 0.0) / thrust_coeff_n_per_rpm2)
    return rpm * (2.0 * math.pi / 60.0)


def _skew(v: np.ndarray) -> np.ndarray:
    """``S(v)`` with ``S(v) w = v x w``, shape (3, 3)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class RotorDrag:
    """Rotor drag of the module docstring for fixed rotor positions.

    The cross products with the rotor positions are precomputed as matrices (one product each
    per call instead of a row-wise ``np.cross``, which costs ~20x more on arrays this small; the
    simulator calls this at every physics substep).

    Args:
        config: coefficients.
        rotor_positions_m: rotor positions in the body frame, (4, 3).
    """

    def __init__(self, config: DragConfig, rotor_positions_m: np.ndarray) -> None:
        self._config = config
        self._pos = np.asarray(rotor_positions_m, dtype=float)
        skews = [_skew(r) for r in self._pos]
        self._minus_skew_stack = -np.vstack(skews)   # (12, 3): rows of (omega x r_i) = -S(r_i) omega
        self._skew_row = np.hstack(skews)            # (3, 12): sum_i r_i x F_i
        self._coeff = np.array([config.c_xy, config.c_xy, config.c_z])
        self._sum_rows = np.tile(np.eye(3), 4)       # (3, 12): sum_i F_i

    @property
    def config(self) -> DragConfig:
        """The coefficients."""
        return self._config

    def forces(self, rotor_speeds: np.ndarray, velocity_world_mps: np.ndarray,
               rate_body_radps: np.ndarray, rot: np.ndarray, winds_world_mps: np.ndarray) -> np.ndarray:
        """Drag force on each rotor, body frame (N), shape (4, 3).

        Args:
            rotor_speeds: the rotors' speeds (rad/s, :func:`rotor_speeds_radps`), (4,).
            velocity_world_mps: velocity of the centre of mass, world frame, (3,).
            rate_body_radps: body rates, (3,).
            rot: body-to-world rotation, (3, 3).
            winds_world_mps: wind at each rotor, world frame, (4, 3) (or (3,) for the same wind at
                every rotor).
        """
        v_rel = (velocity_world_mps - winds_world_mps) @ rot \
            + (self._minus_skew_stack @ rate_body_radps).reshape(4, 3)
        return -(rotor_speeds[:, None] * self._coeff) * v_rel

    def wrench(self, forces_body_n: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Total force (world frame, N) and torque about the centre of mass (body frame, N m) of the
        per-rotor body-frame forces (4, 3), each of shape (3,).
        """
        flat = forces_body_n.reshape(-1)
        return rot @ (self._sum_rows @ flat), self._skew_row @ flat


# ------------------------------------------------------------------------------------------------
# Ornstein-Uhlenbeck noise
# ------------------------------------------------------------------------------------------------
class OrnsteinUhlenbeck:
    """Exactly discretised OU noise, stationary standard deviation ``std`` per component.

    Args:
        std: stationary standard deviation of each component, (k,).
        time_constant_s: correlation time tau (> 0).
        dt_s: step of :meth:`advance` (> 0).
        rng: generator; the constructor draws k normals (k components), each step k more.
    """

    def __init__(self, std: np.ndarray, time_constant_s: float, dt_s: float,
                 rng: np.random.Generator) -> None:
        check_scalar('OrnsteinUhlenbeck', 'time_constant_s', time_constant_s, positive=True)
        check_scalar('OrnsteinUhlenbeck', 'dt_s', dt_s, positive=True)
        self._std = np.asarray(std, dtype=float).reshape(-1)
        self._a = math.exp(-dt_s / time_constant_s)
        self._b = math.sqrt(1.0 - self._a * self._a)
        self._rng = rng
        self.value = self._std * rng.standard_normal(self._std.size)
        self._block_cache: dict[int, np.ndarray] = {}

    def advance(self) -> np.ndarray:
        """Move one step on and return the new value, shape (k,)."""
        return self.block(1)[1]

    def block(self, n: int) -> np.ndarray:
        """The current value and the next n, shape (n + 1, k); the process then stands at the
        last. Draws n k normals, step-major (as n calls of :meth:`advance`).
        """
        if n not in self._block_cache:
            j = np.arange(n + 1)
            expo = j[:, None] - j[None, :]
            self._block_cache[n] = np.where(expo >= 0, self._a ** np.maximum(expo, 0), 0.0)
        drive = np.empty((n + 1, self._std.size))
        drive[0] = self.value
        drive[1:] = self._b * self._std * self._rng.standard_normal((n, self._std.size))
        values = self._block_cache[n] @ drive
        self.value = values[-1].copy()
        return values


# ------------------------------------------------------------------------------------------------
# Motors
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MotorConfig:
    """First-order motors with a per-episode gain error and correlated thrust noise."""

    lag: bool = True
    """Apply the first-order lag."""
    time_constant_s: float = 0.025
    """Lag time constant tau."""
    gain_error: bool = True
    """Apply the per-rotor gain error."""
    gain_error_max: float = 0.05
    """Half-width of the uniform gain error (relative)."""
    noise: bool = True
    """Apply the thrust noise."""
    noise_rel_std: float = 0.01
    """Relative standard deviation of the thrust noise."""
    noise_time_constant_s: float = 0.05
    """Correlation time of the thrust noise."""

    def __post_init__(self) -> None:
        check_scalar('MotorConfig', 'time_constant_s', self.time_constant_s, positive=True)
        check_scalar('MotorConfig', 'gain_error_max', self.gain_error_max, non_negative=True)
        if self.gain_error_max >= 1.0:
            raise ValueError(f'MotorConfig.gain_error_max must be < 1, got {self.gain_error_max!r}')
        check_scalar('MotorConfig', 'noise_rel_std', self.noise_rel_std, non_negative=True)
        check_scalar('MotorConfig', 'noise_time_constant_s', self.noise_time_constant_s,
                     positive=True)


class Motors:
    """Four motors stepped at the physics rate.

    Args:
        config: the motor parameters.
        rng: this effect's generator: the constructor draws 4 uniforms (gains) and 4 normals
            (noise start), then 4 normals per physics step, whatever is switched on.
        dt_s: the physics step, s.
        thrust0_n: the rotors' thrust at the start, (4,).
    """

    def __init__(self, config: MotorConfig, rng: np.random.Generator, dt_s: float,
                 thrust0_n: np.ndarray) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f'rng must be a numpy.random.Generator, got {type(rng).__name__}')
        self._config = config
        draw = rng.uniform(-1.0, 1.0, 4)
        self.gain = 1.0 + (config.gain_error_max * draw if config.gain_error else np.zeros(4))
        self._noise = OrnsteinUhlenbeck(np.full(4, config.noise_rel_std), config.noise_time_constant_s,
                                        dt_s, rng)
        a = math.exp(-dt_s / config.time_constant_s)
        self._a = a
        # Mean of the lag's response over one step, relative to its start-to-target gap.
        self._mean_gap = config.time_constant_s / dt_s * (1.0 - a)
        self._thrust = np.asarray(thrust0_n, dtype=float).copy()

    @property
    def config(self) -> MotorConfig:
        """The motor parameters."""
        return self._config

    @property
    def thrust_n(self) -> np.ndarray:
        """The lag's state (thrust without noise) at the current instant, (4,)."""
        return self._thrust.copy()

    def reset(self, thrust_n: np.ndarray) -> None:
        """Set the lag's state (the gains and the noise go on)."""
        self._thrust = np.asarray(thrust_n, dtype=float).copy()

    def step(self, command_n: np.ndarray) -> np.ndarray:
        """Thrust (N) delivered over one physics step for the command ``command_n`` (4,), (4,)."""
        return self.step_block(command_n, 1)[0]

    def step_block(self, command_n: np.ndarray, n: int) -> np.ndarray:
        """Thrusts (N) delivered over n physics steps of the held command ``command_n`` (4,),
        shape (n, 4).

        With the lag, each is the mean of the exact first-order response over its step, and the
        state moves to the response's value at the end of the n steps.
        """
        target = self.gain * np.asarray(command_n, dtype=float)
        if self._config.lag:
            gap = self._thrust - target
            decay = self._a ** np.arange(n + 1)
            delivered = target + (self._mean_gap * decay[:n, None]) * gap
            self._thrust = target + decay[n] * gap
        else:
            delivered = np.tile(target, (n, 1))
            self._thrust = target
        noise = self._noise.block(n)[:n]
        if self._config.noise:
            delivered = delivered * (1.0 + noise)
        return delivered


# ------------------------------------------------------------------------------------------------
# Sensing
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorConfig:
    """Measurement delay and correlated measurement noise."""

    delay_steps: int = 1
    """Age of the measured state in control steps (0: no delay)."""
    noise: bool = True
    """Add the noise."""
    position_std_m: float = 0.01
    """Position noise, per axis."""
    velocity_std_mps: float = 0.02
    """Velocity noise, per axis."""
    attitude_std_rad: float = 0.01
    """Attitude noise, per component of a body-frame rotation vector."""
    rate_std_radps: float = 0.02
    """Body-rate noise, per axis."""
    time_constant_s: float = 0.1
    """Correlation time of the noise."""

    def __post_init__(self) -> None:
        if isinstance(self.delay_steps, bool) or int(self.delay_steps) != self.delay_steps \
                or self.delay_steps < 0:
            raise ValueError(f'SensorConfig.delay_steps must be an integer >= 0, got {self.delay_steps!r}')
        object.__setattr__(self, 'delay_steps', int(self.delay_steps))
        for name in ('position_std_m', 'velocity_std_mps', 'attitude_std_rad', 'rate_std_radps'):
            check_scalar('SensorConfig', name, getattr(self, name), non_negative=True)
        check_scalar('SensorConfig', 'time_constant_s', self.time_constant_s, positive=True)


class Sensor:
    """The delayed, noisy view of the state that the controller gets, at the control rate.

    Args:
        config: the sensing parameters.
        rng: this effect's generator: the constructor draws 12 normals, each :meth:`measure` 12.
        dt_s: the control period, s.
    """

    def __init__(self, config: SensorConfig, rng: np.random.Generator, dt_s: float) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f'rng must be a numpy.random.Generator, got {type(rng).__name__}')
        self._config = config
        std = np.repeat([config.position_std_m, config.velocity_std_mps, config.attitude_std_rad,
                         config.rate_std_radps], 3)
        self._noise = OrnsteinUhlenbeck(std, config.time_constant_s, dt_s, rng)
        self._queue: collections.deque[np.ndarray] = collections.deque(maxlen=config.delay_steps + 1)

    @property
    def config(self) -> SensorConfig:
        """The sensing parameters."""
        return self._config

    def reset(self, x0: np.ndarray) -> np.ndarray:
        """Start a run at the true state ``x0`` (13,) and return its measurement (13,).

        Until ``delay_steps`` steps have passed, the delayed state is ``x0``.
        """
        self.prime(x0)
        return self._noisy(self._queue[0])

    def prime(self, x0: np.ndarray) -> None:
        """Fill the delay line with ``x0`` (13,) without measuring (no random draw)."""
        x = np.asarray(x0, dtype=float)
        self._queue.clear()
        for _ in range(self._config.delay_steps + 1):
            self._queue.append(x.copy())

    def measure(self, x_true: np.ndarray) -> np.ndarray:
        """Record the true state of this control instant and return the measured one (13,)."""
        self._queue.append(np.asarray(x_true, dtype=float).copy())
        return self._noisy(self._queue[0])

    def _noisy(self, x: np.ndarray) -> np.ndarray:
        n = self._noise.value
        self._noise.advance()
        y = x.copy()
        if self._config.noise:
            y[POS] += n[0:3]
            y[VEL] += n[3:6]
            y[QUAT] = rotations.normalize(
                rotations.multiply(x[QUAT], rotations.from_rotation_vector(n[6:9])))
            y[RATE] += n[9:12]
        return y


# ------------------------------------------------------------------------------------------------
# All effects
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Quad3dEffectsConfig:
    """Every effect of the protocol; :func:`make_effects_config` builds it from flat switches."""

    wind: WindConfig = field(default_factory=WindConfig)
    drag: DragConfig = field(default_factory=DragConfig)
    motors: MotorConfig = field(default_factory=MotorConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)


def make_effects_config(wind: str = 'none', rotor_drag: bool = True, motor_lag: bool = True,
                        motor_gain_error: bool = True, thrust_noise: bool = True,
                        measurement_delay_steps: int = 1, measurement_noise: bool = True,
                        **wind_overrides: Any) -> Quad3dEffectsConfig:
    """The protocol's effects with the given switches (defaults: all on, no wind)."""
    return Quad3dEffectsConfig(
        wind=make_wind_config(wind, **wind_overrides),
        drag=DragConfig(enabled=bool(rotor_drag)),
        motors=MotorConfig(lag=bool(motor_lag), gain_error=bool(motor_gain_error),
                           noise=bool(thrust_noise)),
        sensor=SensorConfig(delay_steps=measurement_delay_steps, noise=bool(measurement_noise)))


#: The ideal plant: no wind, no drag, ideal motors, exact and immediate measurements.
IDEAL_EFFECTS: Quad3dEffectsConfig = make_effects_config(
    'none', rotor_drag=False, motor_lag=False, motor_gain_error=False, thrust_noise=False,
    measurement_delay_steps=0, measurement_noise=False)
__all__ = [
    'DragConfig', 'IDEAL_EFFECTS', 'MotorConfig', 'Motors', 'OrnsteinUhlenbeck', 'Quad3dEffectsConfig',
    'RotorDrag', 'Sensor', 'SensorConfig', 'make_effects_config', 'rotor_speeds_radps',
]
