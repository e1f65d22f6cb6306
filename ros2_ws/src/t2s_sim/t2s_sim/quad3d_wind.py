"""Wind of the 3D quadrotor's real-time wind protocol (ROS-free): Dryden turbulence about a ramped
mean, discrete gusts, and the wind's spatial gradient across the vehicle.

Like every effect (:mod:`t2s_sim.quad3d_effects`) the wind is a seeded class with a frozen
configuration; the scenario ``none`` switches it off.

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
    strong    mean (2.5, 0.75, 0.25) -> (5.0, 1.5, 0.5) m/s, sigma (0.6, 0.4, 0.25) -> (1.2, 0.8, 0.5),
              and four gusts

Gusts (:class:`DiscreteGusts`, scenario ``strong`` only). ``gust_count`` "1 - cosine" gusts per
episode, each along a horizontal direction of azimuth ``psi_k`` and adding to the wind::

    g_k(t) = A_k / 2 (1 - cos(2 pi (t - t_k) / T))  for t_k <= t <= t_k + T, 0 otherwise

with ``T = gust_duration_s`` (``strong``: 2 s), the peak ``A_k`` uniform in [``gust_peak_min_mps``,
``gust_peak_max_mps``] (``strong``: 2 to 4 m/s), the start ``t_k`` uniform in [0, ``gust_window_s`` - T]
(the 20 s episode) and ``psi_k`` uniform in [0, 2 pi). The gusts are drawn with the filters'
start, from the wind's generator; a scenario without gusts draws nothing for them.

Spatial gradient (:func:`rotor_winds`): rotor i, at world offset ``r_i`` from the centre of mass,
sees the centre's wind scaled by ``max(0.25, 1 + r_i . g)`` with ``g = (4, -4, 0) 1/m``, so the two
sides of the vehicle feel different flow and the drag makes a torque.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from t2s_common.plants.quad3d import DISTURBANCES
from t2s_sim.validation import check_scalar, check_vector

#: Names of the wind scenarios (the plant's ``disturbances``).
WIND_SCENARIOS: tuple[str, ...] = DISTURBANCES

_MEAN_START = (0.75, 0.2, 0.1)
_MEAN_END_MWI = (1.5, 0.4, 0.2)
_SIGMA_START = (0.175, 0.125, 0.075)
_SIGMA_END_TII = (0.35, 0.25, 0.15)
_ZERO3 = (0.0, 0.0, 0.0)
#: The ``strong`` scenario: mean and sigma ramps and gusts (module docstring).
_STRONG: dict[str, Any] = {
    'mean_start_mps': (2.5, 0.75, 0.25), 'mean_end_mps': (5.0, 1.5, 0.5),
    'sigma_start_mps': (0.6, 0.4, 0.25), 'sigma_end_mps': (1.2, 0.8, 0.5),
    'gust_count': 4, 'gust_duration_s': 2.0, 'gust_peak_min_mps': 2.0, 'gust_peak_max_mps': 4.0,
}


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
    gust_count: int = 0
    """Number of 1 - cosine gusts per episode (0: none)."""
    gust_duration_s: float = 1.0
    """Duration T of each gust, s."""
    gust_peak_min_mps: float = 0.0
    """Lower end of the uniform range of a gust's peak speed, m/s."""
    gust_peak_max_mps: float = 0.0
    """Upper end of that range, m/s."""
    gust_window_s: float = 20.0
    """The gusts start uniformly in [0, gust_window_s - gust_duration_s], s."""

    def __post_init__(self) -> None:
        if self.scenario not in WIND_SCENARIOS:
            raise ValueError(f'WindConfig.scenario must be one of {WIND_SCENARIOS}, got {self.scenario!r}')
        for name in ('mean_start_mps', 'mean_end_mps', 'gradient_per_m'):
            object.__setattr__(self, name, check_vector('WindConfig', name, getattr(self, name)))
        for name in ('sigma_start_mps', 'sigma_end_mps'):
            object.__setattr__(self, name, check_vector('WindConfig', name, getattr(self, name),
                                                        non_negative=True))
        object.__setattr__(self, 'length_scales_m', check_vector(
            'WindConfig', 'length_scales_m', self.length_scales_m, positive=True))
        check_scalar('WindConfig', 'ramp_s', self.ramp_s, positive=True)
        check_scalar('WindConfig', 'advection_speed_mps', self.advection_speed_mps, positive=True)
        check_scalar('WindConfig', 'gradient_floor', self.gradient_floor, non_negative=True)
        if isinstance(self.gust_count, bool) or int(self.gust_count) != self.gust_count \
                or self.gust_count < 0:
            raise ValueError(f'WindConfig.gust_count must be an integer >= 0, got {self.gust_count!r}')
        object.__setattr__(self, 'gust_count', int(self.gust_count))
        check_scalar('WindConfig', 'gust_duration_s', self.gust_duration_s, positive=True)
        check_scalar('WindConfig', 'gust_peak_min_mps', self.gust_peak_min_mps, non_negative=True)
        check_scalar('WindConfig', 'gust_peak_max_mps', self.gust_peak_max_mps, non_negative=True)
        if self.gust_peak_max_mps < self.gust_peak_min_mps:
            raise ValueError('WindConfig.gust_peak_max_mps must be >= gust_peak_min_mps, got '
                             f'{self.gust_peak_max_mps!r} < {self.gust_peak_min_mps!r}')
        check_scalar('WindConfig', 'gust_window_s', self.gust_window_s, positive=True)
        if self.gust_window_s < self.gust_duration_s:
            raise ValueError('WindConfig.gust_window_s must be >= gust_duration_s, got '
                             f'{self.gust_window_s!r} < {self.gust_duration_s!r}')

    @property
    def active(self) -> bool:
        """Whether any mean or sigma is non-zero, or there are gusts."""
        return self.gusts_active or any(v != 0.0 for v in self.mean_start_mps + self.mean_end_mps
                                        + self.sigma_start_mps + self.sigma_end_mps)

    @property
    def gusts_active(self) -> bool:
        """Whether there are gusts of non-zero peak."""
        return self.gust_count > 0 and self.gust_peak_max_mps > 0.0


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
    if scenario == 'strong':
        values = dict(_STRONG)
    elif scenario != 'none':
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


class DiscreteGusts:
    """The 1 - cosine gusts of one episode (module docstring), drawn at construction.

    Args:
        config: the wind parameters (``gust_*``).
        rng: the wind's generator: draws ``3 gust_count`` uniforms (starts, peaks, azimuths, in
            that order, one array each); nothing without gusts.
    """

    def __init__(self, config: WindConfig, rng: np.random.Generator) -> None:
        k = config.gust_count if config.gusts_active else 0
        span = config.gust_window_s - config.gust_duration_s
        self.start_s: np.ndarray = rng.uniform(0.0, span, k) if k else np.zeros(0)
        """Start time t_k of each gust, s, (k,)."""
        self.peak_mps: np.ndarray = rng.uniform(config.gust_peak_min_mps, config.gust_peak_max_mps,
                                                k) if k else np.zeros(0)
        """Peak speed A_k of each gust, m/s, (k,)."""
        azimuth = rng.uniform(0.0, 2.0 * math.pi, k) if k else np.zeros(0)
        self.direction: np.ndarray = np.stack([np.cos(azimuth), np.sin(azimuth), np.zeros(k)], axis=1)
        """Unit direction of each gust, world frame, (k, 3)."""
        self._duration_s = config.gust_duration_s

    def velocity(self, t_s: np.ndarray) -> np.ndarray:
        """Sum of the gusts (m/s, world frame) at the times ``t_s``, shape ``t_s.shape + (3,)``."""
        t = np.asarray(t_s, dtype=float)
        if self.start_s.size == 0:
            return np.zeros(t.shape + (3,))
        phase = (t[..., None] - self.start_s) / self._duration_s          # (..., k)
        inside = (phase >= 0.0) & (phase <= 1.0)
        speed = np.where(inside, 0.5 * self.peak_mps * (1.0 - np.cos(2.0 * math.pi * phase)), 0.0)
        return speed @ self.direction


class DrydenWind:
    """The wind at the vehicle's centre, sampled every ``dt_s`` (see the module docstring).

    Args:
        config: the wind parameters.
        rng: this effect's generator; each :meth:`sample` draws 5 normals (the 1 + 2 + 2 filter
            states' noise, x then y then z), the constructor and :meth:`reset` 5 more and then
            the gusts' (:class:`DiscreteGusts`).
        dt_s: the sampling step (the physics step), s.
    """

    def __init__(self, config: WindConfig, rng: np.random.Generator, dt_s: float) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f'rng must be a numpy.random.Generator, got {type(rng).__name__}')
        check_scalar('DrydenWind', 'dt_s', dt_s, positive=True)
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
        self.gusts: DiscreteGusts = DiscreteGusts(WindConfig(), rng)
        """This episode's gusts (none outside the ``strong`` scenario)."""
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
        """Draw the filters' states from their stationary distribution, then new gusts."""
        self._states = [chol_p @ self._rng.standard_normal(chol_p.shape[0])
                        for _, _, _, chol_p in self._channels]
        self.gusts = DiscreteGusts(self._config, self._rng)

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
        t = t0_s + self._dt_s * np.arange(n)
        s = smoothstep(t / self._config.ramp_s)[:, None]
        xi = self._rng.standard_normal((n, 5))
        y = np.empty((n, 3))
        cols = ((0, 1), (1, 3), (3, 5))
        for axis, ((phi, gamma, a_n, lam), (lo, hi)) in enumerate(zip(self._block_maps(n), cols)):
            noise = xi[:, lo:hi].reshape(-1)
            z0 = self._states[axis]
            y[:, axis] = phi @ z0 + gamma @ noise
            self._states[axis] = a_n @ z0 + lam @ noise
        w = self._mean0 + s * self._dmean + (self._sigma0 + s * self._dsigma) * y
        if self._config.gusts_active:
            w += self.gusts.velocity(t)
        return w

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


__all__ = [
    'DiscreteGusts', 'DrydenWind', 'WIND_SCENARIOS', 'WindConfig', 'make_wind_config', 'rotor_wind_scales',
    'rotor_winds', 'smoothstep',
]
