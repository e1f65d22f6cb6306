"""Disturbances of the planar quadrotor: a time-varying x-acceleration a_w(t) and the payload mass
switch (docs/design.md).

Every disturbance is a deterministic part plus Gaussian noise ``N(0, noise_std^2)`` drawn from a
seeded :class:`numpy.random.Generator` handed in by the caller (one per episode, never global).
The deterministic formulas, with ``t`` in seconds and ``a_w`` in m/s^2::

    none         0
    linear       slope t
    periodic     amplitude sin(2 pi t / period_s + phase_rad) + drift_rate t
    polynomial   amplitude (sin(2 pi t / period_s + phase_rad) - 1) + drift_rate t
    linear_step  slope t for t < step_time_s, 2 slope t after
    payload      0 (the plant's mass becomes payload_mass_factor m at t >= payload_time_s)

Two named parameter sets (``PROTOCOLS``) fill the defaults: ``paper`` (the magnitudes of the paper)
and ``scaled`` (every deterministic part x100, noise unchanged); see
:func:`make_disturbance_config`.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Names of the disturbance kinds, the ideal plant first and payload last.
DISTURBANCE_KINDS: tuple[str, ...] = (
    'none', 'linear', 'periodic', 'polynomial', 'linear_step', 'payload')
#: Named parameter sets of the disturbance magnitudes.
PROTOCOLS: tuple[str, ...] = ('scaled', 'paper')

#: Noise standard deviation of every disturbed condition (m/s^2), the same under both protocols.
NOISE_STD_MPS2: float = 5e-4


@dataclass(frozen=True)
class DisturbanceConfig:
    """Parameters of one disturbance; only those used by ``kind`` matter (see module docstring)."""

    kind: str = 'none'
    """One of :data:`DISTURBANCE_KINDS`."""
    slope: float = 0.0
    """Slope kappa of 'linear' and 'linear_step', m/s^3."""
    amplitude: float = 0.0
    """Amplitude A of 'periodic' and 'polynomial', m/s^2."""
    period_s: float = 2.0
    """Period T of the sine of 'periodic' and 'polynomial', s (> 0)."""
    phase_rad: float = 0.0
    """Phase of the sine of 'periodic' and 'polynomial', rad."""
    drift_rate: float = 0.0
    """Linear drift added to 'periodic' and 'polynomial', m/s^3."""
    step_time_s: float = 10.0
    """Time at which 'linear_step' doubles its slope, s."""
    noise_std: float = 0.0
    """Standard deviation sigma of the additive Gaussian noise, m/s^2 (>= 0)."""
    payload_time_s: float = 10.0
    """Time from which 'payload' multiplies the plant's mass, s."""
    payload_mass_factor: float = 1.2
    """Factor on the plant's mass from payload_time_s on under 'payload' (> 0)."""

    def __post_init__(self) -> None:
        if self.kind not in DISTURBANCE_KINDS:
            raise ValueError(
                f'DisturbanceConfig.kind must be one of {DISTURBANCE_KINDS}, got {self.kind!r}')
        for field in dataclasses.fields(self):
            if field.name == 'kind':
                continue
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                    or not math.isfinite(value):
                raise ValueError(
                    f'DisturbanceConfig.{field.name} must be a finite number, got {value!r}')
        if self.noise_std < 0.0:
            raise ValueError(f'DisturbanceConfig.noise_std must be >= 0, got {self.noise_std!r}')
        if self.period_s <= 0.0:
            raise ValueError(f'DisturbanceConfig.period_s must be > 0, got {self.period_s!r}')
        if self.payload_mass_factor <= 0.0:
            raise ValueError(
                'DisturbanceConfig.payload_mass_factor must be > 0, got '
                f'{self.payload_mass_factor!r}')


# Defaults of each kind under the `paper` protocol (the paper's magnitudes). 'none' is the ideal plant: no noise.
_PAPER_DEFAULTS: dict[str, dict[str, float]] = {
    'none': {},
    'linear': {'slope': 1e-4, 'noise_std': NOISE_STD_MPS2},
    'periodic': {'amplitude': 0.003, 'period_s': 2.0, 'phase_rad': 0.0,
                 'noise_std': NOISE_STD_MPS2},
    'polynomial': {'amplitude': 1e-3, 'period_s': 20.0, 'phase_rad': 2.0, 'drift_rate': 2e-4,
                   'noise_std': NOISE_STD_MPS2},
    'linear_step': {'slope': 1e-4, 'step_time_s': 10.0, 'noise_std': NOISE_STD_MPS2},
    'payload': {'payload_time_s': 10.0, 'payload_mass_factor': 1.2, 'noise_std': NOISE_STD_MPS2},
}
# `scaled`: every deterministic part (slope, amplitude, drift_rate) x100, written out so the values
# are exact decimals rather than float products; noise and timing unchanged.
_SCALED_DEFAULTS: dict[str, dict[str, float]] = {
    'none': {},
    'linear': {'slope': 0.01, 'noise_std': NOISE_STD_MPS2},
    'periodic': {'amplitude': 0.3, 'period_s': 2.0, 'phase_rad': 0.0,
                 'noise_std': NOISE_STD_MPS2},
    'polynomial': {'amplitude': 0.1, 'period_s': 20.0, 'phase_rad': 2.0, 'drift_rate': 0.02,
                   'noise_std': NOISE_STD_MPS2},
    'linear_step': {'slope': 0.01, 'step_time_s': 10.0, 'noise_std': NOISE_STD_MPS2},
    'payload': {'payload_time_s': 10.0, 'payload_mass_factor': 1.2, 'noise_std': NOISE_STD_MPS2},
}
_PROTOCOL_DEFAULTS: dict[str, dict[str, dict[str, float]]] = {
    'scaled': _SCALED_DEFAULTS,
    'paper': _PAPER_DEFAULTS,
}


def make_disturbance_config(kind: str, protocol: str = 'scaled',
                            **overrides: Any) -> DisturbanceConfig:
    """The :class:`DisturbanceConfig` of ``kind`` with the defaults of ``protocol``.

    Args:
        kind: one of :data:`DISTURBANCE_KINDS`.
        protocol: one of :data:`PROTOCOLS`.
        **overrides: field values that replace the defaults; a value of ``None`` is ignored, so a
            command line can pass all its optional arguments.

    Raises:
        ValueError: unknown kind or protocol, or an invalid resulting field value.
        TypeError: an override that is not a field of :class:`DisturbanceConfig`.
    """
    if protocol not in _PROTOCOL_DEFAULTS:
        raise ValueError(f'protocol must be one of {PROTOCOLS}, got {protocol!r}')
    if kind not in DISTURBANCE_KINDS:
        raise ValueError(f'kind must be one of {DISTURBANCE_KINDS}, got {kind!r}')
    names = {f.name for f in dataclasses.fields(DisturbanceConfig)} - {'kind'}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f'make_disturbance_config: unknown override(s) {unknown}')
    values = dict(_PROTOCOL_DEFAULTS[protocol][kind])
    values.update({k: v for k, v in overrides.items() if v is not None})
    return DisturbanceConfig(kind=kind, **values)


class Disturbance:
    """A seeded disturbance a_w(t) (m/s^2, on ddx) and the plant's mass factor.

    Args:
        config: the disturbance parameters.
        rng: the episode's generator; :meth:`sample` draws exactly one normal per call from it
            (also when ``noise_std`` is 0, so the stream does not depend on the noise level).
    """

    def __init__(self, config: DisturbanceConfig, rng: np.random.Generator) -> None:
        if not isinstance(config, DisturbanceConfig):
            raise TypeError(f'config must be a DisturbanceConfig, got {type(config).__name__}')
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f'rng must be a numpy.random.Generator, got {type(rng).__name__}')
        self._config = config
        self._rng = rng

    @property
    def config(self) -> DisturbanceConfig:
        """The parameters of this disturbance."""
        return self._config

    def deterministic_array(self, t_s: np.ndarray) -> np.ndarray:
        """Deterministic a_w (m/s^2) at the times ``t_s`` (s), same shape as ``t_s``.

        :meth:`deterministic` goes through this function, so both give bit-identical values.
        """
        t = np.asarray(t_s, dtype=float)
        c = self._config
        if c.kind == 'linear':
            return c.slope * t
        if c.kind == 'periodic':
            return c.amplitude * np.sin(2.0 * np.pi * t / c.period_s + c.phase_rad) \
                + c.drift_rate * t
        if c.kind == 'polynomial':
            return c.amplitude * (np.sin(2.0 * np.pi * t / c.period_s + c.phase_rad) - 1.0) \
                + c.drift_rate * t
        if c.kind == 'linear_step':
            return np.where(t < c.step_time_s, c.slope * t, 2.0 * c.slope * t)
        return np.zeros_like(t)  # 'none', 'payload'

    def deterministic(self, t_s: float) -> float:
        """Deterministic a_w (m/s^2) at time ``t_s`` (s), without noise."""
        return float(self.deterministic_array(np.asarray(t_s, dtype=float)))

    def sample(self, t_s: float) -> float:
        """a_w (m/s^2) at ``t_s``: the deterministic part plus one N(0, noise_std^2) draw."""
        return self.deterministic(t_s) + float(self._rng.normal(0.0, self._config.noise_std))

    def mass_factor(self, t_s: float) -> float:
        """Factor on the plant's true mass at ``t_s``: payload_mass_factor under 'payload' from
        payload_time_s on, else 1.0.
        """
        c = self._config
        if c.kind == 'payload' and t_s >= c.payload_time_s:
            return c.payload_mass_factor
        return 1.0
