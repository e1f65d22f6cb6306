"""Wind, rotor drag, motors and sensing of the 3D quadrotor's real-time wind protocol (ROS-free).

Each effect is a seeded class (one :class:`numpy.random.Generator` per effect, handed in by the
simulator, never global) with a frozen configuration, and each can be switched off.

Wind (:class:`DrydenWind`). Turbulence of Dryden type about a mean, per world axis::

    w(t) = mean(t) + sigma(t) * y(t)

``y`` is a unit-variance stationary coloured noise: first order on x, ``1 / (1 + T s)``, second
order on y and z, ``(1 + sqrt(3) T s) / (1 + T s)^2``, with ``T = L / V`` per axis (length scales
``L = (1.0, 0.75, 0.5) m``, advection speed ``V = 1.5 m/s``): a time series at the vehicle, the
same wherever it flies (frozen turbulence carried past it at V). The filters are discretised exactly
at the physics step: ``z_{k+1} = A_d z_k + chol(Q_d) xi_k`` with ``A_d = exp(A dt)`` and
``Q_d = P - A_d P A_d^T`` (``P`` the stationary covariance), and start from a stationary draw,
so ``y`` has unit variance at every step whatever the step size. ``mean`` and ``sigma`` move from
their start to their end values along ``smoothstep(t / ramp_s) = 3 s^2 - 2 s^3`` (clipped to
[0, 1]) over the 20 s episode. Scenarios (:func:`make_wind_config`):

    none      no wind
    mwi       mean (0.75, 0.2, 0.1) -> (1.5, 0.4, 0.2) m/s,   sigma (0.175, 0.125, 0.075) m/s held
    tii       mean (0.75, 0.2, 0.1) m/s held,                 sigma (0.175, 0.125, 0.075) -> (0.35, 0.25, 0.15)
    combined  both ramps

Spatial gradient (:func:`rotor_winds`): rotor i, at world offset ``r_i`` from the centre of mass,
sees the centre's wind scaled by ``max(0.25, 1 + r_i . g)`` with ``g = (4, -4, 0) 1/m``, so the two
sides of the vehicle feel different flow and the drag makes a torque.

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
import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from t2s_common.plants import rotations
from t2s_common.plants.quad3d import DISTURBANCES
from t2s_common.plants.quad3d_model import POS, QUAT, RATE, VEL

#: Names of the wind scenarios (the plant's ``disturbances``).
WIND_SCENARIOS: tuple[str, ...] = DISTURBANCES

_MEAN_START = (0.75, 0.2, 0.1)
_MEAN_END_MWI = (1.5, 0.4, 0.2)
_SIGMA_START = (0.175, 0.125, 0.075)
_SIGMA_END_TII = (0.35, 0.25, 0.15)
_ZERO3 = (0.0, 0.0, 0.0)


def _check_vector(owner: str, name: str, value: Any, size: int = 3, positive: bool = False,
                  non_negative: bool = False) -> tuple[float, ...]:
    try:
        vec = tuple(float(v) for v in value)
    except TypeError as exc:
        raise ValueError(f'{owner}.{name} must be {size} numbers, got {value!r}') from exc
    if len(vec) != size or not all(math.isfinite(v) for v in vec):
        raise ValueError(f'{owner}.{name} must be {size} finite numbers, got {value!r}')
    if positive and not all(v > 0.0 for v in vec):
        raise ValueError(f'{owner}.{name} must be > 0, got {value!r}')
    if non_negative and not all(v >= 0.0 for v in vec):
        raise ValueError(f'{owner}.{name} must be >= 0, got {value!r}')
    return vec


def _check_scalar(owner: str, name: str, value: Any, positive: bool = False,
                  non_negative: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f'{owner}.{name} must be a finite number, got {value!r}')
    if positive and not value > 0.0:
        raise ValueError(f'{owner}.{name} must be > 0, got {value!r}')
    if non_negative and not value >= 0.0:
        raise ValueError(f'{owner}.{name} must be >= 0, got {value!r}')


# ------------------------------------------------------------------------------------------------
# Wind
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WindConfig:
    """Parameters of the Dryden-type wind (see the module docstring); :func:`make_wind_config`
    fills them per scenario.
    """

    scenario: str = 'none'
    """One of :data:`WIND_SCENARIOS` (a label; the numbers below are what acts)."""
    mean_start_mps: tuple[float, float, float] = _ZERO3
    """Mean wind at t = 0, world frame."""
    mean_end_mps: tuple[float, float, float] = _ZERO3
    """Mean wind at t >= ramp_s."""
    sigma_start_mps: tuple[float, float, float] = _ZERO3
    """Turbulence standard deviation per axis at t = 0."""
    sigma_end_mps: tuple[float, float, float] = _ZERO3
    """Turbulence standard deviation per axis at t >= ramp_s."""
    ramp_s: float = 20.0
    """Duration of the smoothstep ramps of mean and sigma."""
    advection_speed_mps: float = 1.5
    """V in the filters' rates V / L."""
    length_scales_m: tuple[float, float, float] = (1.0, 0.75, 0.5)
    """Turbulence length scales L of the x, y, z channels."""
    gradient_per_m: tuple[float, float, float] = (4.0, -4.0, 0.0)
    """World-frame spatial gradient g of the wind's scale across the vehicle."""
    gradient_floor: float = 0.25
    """Lower bound of the per-rotor wind scale 1 + r_i . g."""

    def __post_init__(self) -> None:
        if self.scenario not in WIND_SCENARIOS:
            raise ValueError(f'WindConfig.scenario must be one of {WIND_SCENARIOS}, got {self.scenario!r}')
        for name in ('mean_start_mps', 'mean_end_mps', 'gradient_per_m'):
            object.__setattr__(self, name, _check_vector('WindConfig', name, getattr(self, name)))
        for name in ('sigma_start_mps', 'sigma_end_mps'):
            object.__setattr__(self, name, _check_vector('WindConfig', name, getattr(self, name),
                                                         non_negative=True))
        object.__setattr__(self, 'length_scales_m', _check_vector(
            'WindConfig', 'length_scales_m', self.length_scales_m, positive=True))
        _check_scalar('WindConfig', 'ramp_s', self.ramp_s, positive=True)
        _check_scalar('WindConfig', 'advection_speed_mps', self.advection_speed_mps, positive=True)
        _check_scalar('WindConfig', 'gradient_floor', self.gradient_floor, non_negative=True)

    @property
    def active(self) -> bool:
        """Whether any mean or sigma is non-zero."""
        return any(v != 0.0 for v in self.mean_start_mps + self.mean_end_mps
                   + self.sigma_start_mps + self.sigma_end_mps)


def make_wind_config(scenario: str, **overrides: Any) -> WindConfig:
    """The :class:`WindConfig` of ``scenario`` (module docstring), with field ``overrides``.

    Raises:
        ValueError: unknown scenario or invalid field value.
        TypeError: an override that is not a field of :class:`WindConfig`.
    """
    if scenario not in WIND_SCENARIOS:
        raise ValueError(f'wind scenario must be one of {WIND_SCENARIOS}, got {scenario!r}')
    names = {f.name for f in dataclasses.fields(WindConfig)} - {'scenario'}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f'make_wind_config: unknown override(s) {unknown}')
    values: dict[str, Any] = {}
    if scenario != 'none':
        mwi = scenario in ('mwi', 'combined')
        tii = scenario in ('tii', 'combined')
        values = {'mean_start_mps': _MEAN_START,
                  'mean_end_mps': _MEAN_END_MWI if mwi else _MEAN_START,
                  'sigma_start_mps': _SIGMA_START,
                  'sigma_end_mps': _SIGMA_END_TII if tii else _SIGMA_START}
    values.update({k: v for k, v in overrides.items() if v is not None})
    return WindConfig(scenario=scenario, **values)


def smoothstep(s: np.ndarray) -> np.ndarray:
    """``3 s^2 - 2 s^3`` of ``s`` clipped to [0, 1]."""
    c = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return c * c * (3.0 - 2.0 * c)


class DrydenWind:
    """The wind at the vehicle's centre, sampled every ``dt_s`` (see the module docstring).

    Args:
        config: the wind parameters.
        rng: this effect's generator; each :meth:`sample` draws 5 normals (the 1 + 2 + 2 filter
            states' noise, x then y then z), the constructor and :meth:`reset` 5 more.
        dt_s: the sampling step (the physics step), s.
    """

    def __init__(self, config: WindConfig, rng: np.random.Generator, dt_s: float) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f'rng must be a numpy.random.Generator, got {type(rng).__name__}')
        _check_scalar('DrydenWind', 'dt_s', dt_s, positive=True)
        self._config = config
        self._rng = rng
        self._dt_s = float(dt_s)
        rates = config.advection_speed_mps / np.asarray(config.length_scales_m)
        self._channels = [self._first_order(rates[0], dt_s)] \
            + [self._second_order(a, dt_s) for a in rates[1:]]
        self._mean0 = np.asarray(config.mean_start_mps)
        self._dmean = np.asarray(config.mean_end_mps) - self._mean0
        self._sigma0 = np.asarray(config.sigma_start_mps)
        self._dsigma = np.asarray(config.sigma_end_mps) - self._sigma0
        self._states: list[np.ndarray] = []
        self._block_cache: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}
        self.reset()

    @staticmethod
    def _first_order(a: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A_d, chol(Q_d), C, chol(P)) of dz = -a z dt + dW, y = z / sqrt(P), P = 1 / (2a)."""
        p = 1.0 / (2.0 * a)
        ad = np.array([[math.exp(-a * dt)]])
        cov = np.array([[p]])
        return ad, np.linalg.cholesky(cov - ad @ cov @ ad.T), np.array([1.0 / math.sqrt(p)]), \
            np.linalg.cholesky(cov)

    @staticmethod
    def _second_order(a: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Same for ``(1 + sqrt(3) s / a) / (1 + s / a)^2`` in controllable canonical form:
        ``z1' = z2, z2' = -a^2 z1 - 2 a z2 + w``, ``y = a^2 z1 + sqrt(3) a z2`` (then normalised).
        """
        a_mat = np.array([[0.0, 1.0], [-a * a, -2.0 * a]])
        # Stationary covariance: A P + P A^T + B B^T = 0 with B = [0, 1]^T.
        eye = np.eye(2)
        lyap = np.kron(eye, a_mat) + np.kron(a_mat, eye)
        cov = np.linalg.solve(lyap, -np.array([0.0, 0.0, 0.0, 1.0])).reshape(2, 2)
        cov = 0.5 * (cov + cov.T)
        # A = -a I + N with N^2 = 0, so exp(A dt) = exp(-a dt) (I + N dt).
        n_mat = a_mat + a * eye
        ad = math.exp(-a * dt) * (eye + n_mat * dt)
        c = np.array([a * a, math.sqrt(3.0) * a])
        var = float(c @ cov @ c)
        return ad, np.linalg.cholesky(cov - ad @ cov @ ad.T), c / math.sqrt(var), \
            np.linalg.cholesky(cov)

    @property
    def config(self) -> WindConfig:
        """The wind parameters."""
        return self._config

    def reset(self) -> None:
        """Draw the filters' states from their stationary distribution."""
        self._states = [chol_p @ self._rng.standard_normal(chol_p.shape[0])
                        for _, _, _, chol_p in self._channels]

    def mean(self, t_s: np.ndarray) -> np.ndarray:
        """Mean wind (m/s) at the times ``t_s``, shape ``t_s.shape + (3,)``."""
        s = smoothstep(np.asarray(t_s, dtype=float) / self._config.ramp_s)[..., None]
        return self._mean0 + s * self._dmean

    def sigma(self, t_s: np.ndarray) -> np.ndarray:
        """Turbulence standard deviation (m/s) per axis at ``t_s``, shape ``t_s.shape + (3,)``."""
        s = smoothstep(np.asarray(t_s, dtype=float) / self._config.ramp_s)[..., None]
        return self._sigma0 + s * self._dsigma

    def unit_turbulence(self) -> np.ndarray:
        """The current unit-variance turbulence y per axis, shape (3,)."""
        return np.array([c @ z for (_, _, c, _), z in zip(self._channels, self._states)])

    def _block_maps(self, n: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """Per channel, the linear maps of n filter steps: outputs ``y = Phi z0 + Gamma xi`` and
        end state ``z_n = A^n z0 + Lambda xi`` (xi the channel's n noise vectors, step-major).
        """
        if n not in self._block_cache:
            maps = []
            for ad, chol_q, c, _ in self._channels:
                dim = ad.shape[0]
                powers = [np.eye(dim)]
                for _ in range(n):
                    powers.append(ad @ powers[-1])
                phi = np.array([c @ powers[j] for j in range(n)])
                gamma = np.zeros((n, n * dim))
                lam = np.zeros((dim, n * dim))
                for i in range(n):
                    for j in range(i + 1, n):
                        gamma[j, i * dim:(i + 1) * dim] = c @ powers[j - 1 - i] @ chol_q
                    lam[:, i * dim:(i + 1) * dim] = powers[n - 1 - i] @ chol_q
                maps.append((phi, gamma, powers[n], lam))
            self._block_cache[n] = maps
        return self._block_cache[n]

    def sample_block(self, t0_s: float, n: int) -> np.ndarray:
        """Winds (m/s, world frame) at ``t0_s + j dt_s``, j = 0 .. n-1, shape (n, 3); the filters
        then stand at ``t0_s + n dt_s``. Draws 5 normals per sample (x, then y's 2, then z's 2).
        """
        s = smoothstep((t0_s + self._dt_s * np.arange(n)) / self._config.ramp_s)[:, None]
        xi = self._rng.standard_normal((n, 5))
        y = np.empty((n, 3))
        cols = ((0, 1), (1, 3), (3, 5))
        for axis, ((phi, gamma, a_n, lam), (lo, hi)) in enumerate(zip(self._block_maps(n), cols)):
            noise = xi[:, lo:hi].reshape(-1)
            z0 = self._states[axis]
            y[:, axis] = phi @ z0 + gamma @ noise
            self._states[axis] = a_n @ z0 + lam @ noise
        return self._mean0 + s * self._dmean + (self._sigma0 + s * self._dsigma) * y

    def sample(self, t_s: float) -> np.ndarray:
        """Wind (m/s, world frame) at ``t_s``, shape (3,); then advance the filters by ``dt_s``.

        Successive calls are ``dt_s`` apart in time (the caller's contract).
        """
        return self.sample_block(t_s, 1)[0]


def rotor_wind_scales(rot: np.ndarray, rotor_positions_m: np.ndarray, config: WindConfig) -> np.ndarray:
    """Scale ``max(floor, 1 + (R r_i) . g)`` of the centre's wind at each rotor, shape (4,).

    Args:
        rot: body-to-world rotation, (3, 3).
        rotor_positions_m: rotor positions in the body frame, (4, 3).
        config: gradient and floor.
    """
    # (R r_i) . g = r_i . (R^T g)
    return np.maximum(config.gradient_floor,
                      1.0 + rotor_positions_m @ (rot.T @ np.asarray(config.gradient_per_m)))


def rotor_winds(wind_centre_mps: np.ndarray, rot: np.ndarray, rotor_positions_m: np.ndarray,
                config: WindConfig) -> np.ndarray:
    """Wind at each rotor, ``max(floor, 1 + (R r_i) . g) w_centre``, world frame, shape (4, 3).

    Args:
        wind_centre_mps: wind at the centre of mass, (3,).
        rot: body-to-world rotation, (3, 3).
        rotor_positions_m: rotor positions in the body frame, (4, 3).
        config: gradient and floor.
    """
    scale = rotor_wind_scales(rot, rotor_positions_m, config)
    return scale[:, None] * np.asarray(wind_centre_mps)[None, :]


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
        _check_scalar('DragConfig', 'c_xy', self.c_xy, non_negative=True)
        _check_scalar('DragConfig', 'c_z', self.c_z, non_negative=True)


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
        _check_scalar('OrnsteinUhlenbeck', 'time_constant_s', time_constant_s, positive=True)
        _check_scalar('OrnsteinUhlenbeck', 'dt_s', dt_s, positive=True)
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
        _check_scalar('MotorConfig', 'time_constant_s', self.time_constant_s, positive=True)
        _check_scalar('MotorConfig', 'gain_error_max', self.gain_error_max, non_negative=True)
        if self.gain_error_max >= 1.0:
            raise ValueError(f'MotorConfig.gain_error_max must be < 1, got {self.gain_error_max!r}')
        _check_scalar('MotorConfig', 'noise_rel_std', self.noise_rel_std, non_negative=True)
        _check_scalar('MotorConfig', 'noise_time_constant_s', self.noise_time_constant_s,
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
            _check_scalar('SensorConfig', name, getattr(self, name), non_negative=True)
        _check_scalar('SensorConfig', 'time_constant_s', self.time_constant_s, positive=True)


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
    'DragConfig', 'DrydenWind', 'IDEAL_EFFECTS', 'MotorConfig', 'Motors', 'OrnsteinUhlenbeck',
    'Quad3dEffectsConfig', 'RotorDrag', 'Sensor', 'SensorConfig', 'WIND_SCENARIOS', 'WindConfig',
    'make_effects_config', 'make_wind_config', 'rotor_speeds_radps', 'rotor_wind_scales', 'rotor_winds',
    'smoothstep',
]
