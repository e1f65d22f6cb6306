"""Disturbances a_w(t): formulas under both protocols, noise, payload, validation."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from t2s_common.plants.planar_disturbance import (
    DISTURBANCE_KINDS,
    NOISE_STD_MPS2,
    PROTOCOLS,
    Disturbance,
    DisturbanceConfig,
    make_disturbance_config,
)

TIMES_S = np.array([0.0, 0.37, 1.0, 2.5, 9.99, 10.0, 13.1, 20.0])
DETERMINISTIC_KINDS = ('linear', 'periodic', 'polynomial', 'linear_step')


def _dist(kind: str, protocol: str = 'paper', seed: int = 0, **overrides) -> Disturbance:
    return Disturbance(make_disturbance_config(kind, protocol, **overrides),
                       np.random.default_rng(seed))


def _paper_formula(kind: str, t: float) -> float:
    """The formulas with the paper's magnitudes, written out independently of the module."""
    if kind == 'linear':
        return 1e-4 * t
    if kind == 'periodic':
        return 0.003 * math.sin(2.0 * math.pi * t / 2.0)
    if kind == 'polynomial':
        return 1e-3 * (math.sin(2.0 * math.pi * t / 20.0 + 2.0) - 1.0) + 2e-4 * t
    if kind == 'linear_step':
        return 1e-4 * t if t < 10.0 else 2e-4 * t
    return 0.0


def test_names() -> None:
    assert PROTOCOLS == ('scaled', 'paper')
    assert DISTURBANCE_KINDS == ('none', 'linear', 'periodic', 'polynomial', 'linear_step',
                                 'payload')


@pytest.mark.parametrize('kind', DETERMINISTIC_KINDS)
@pytest.mark.parametrize('t_s', TIMES_S)
def test_paper_formulas(kind: str, t_s: float) -> None:
    assert _dist(kind, 'paper').deterministic(t_s) == pytest.approx(
        _paper_formula(kind, t_s), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize('kind', DETERMINISTIC_KINDS)
def test_scaled_is_100_times_paper(kind: str) -> None:
    paper = _dist(kind, 'paper').deterministic_array(TIMES_S)
    scaled = _dist(kind, 'scaled').deterministic_array(TIMES_S)
    np.testing.assert_allclose(scaled, 100.0 * paper, rtol=1e-12, atol=1e-15)


def test_paper_defaults() -> None:
    lin = make_disturbance_config('linear', 'paper')
    assert (lin.slope, lin.noise_std) == (1e-4, 5e-4)
    per = make_disturbance_config('periodic', 'paper')
    assert (per.amplitude, per.period_s, per.phase_rad, per.drift_rate) == (0.003, 2.0, 0.0, 0.0)
    poly = make_disturbance_config('polynomial', 'paper')
    assert (poly.amplitude, poly.period_s, poly.phase_rad, poly.drift_rate) == (
        1e-3, 20.0, 2.0, 2e-4)
    step = make_disturbance_config('linear_step', 'paper')
    assert (step.slope, step.step_time_s) == (1e-4, 10.0)


def test_scaled_defaults_are_the_spec_values() -> None:
    assert make_disturbance_config('linear').slope == 0.01
    assert make_disturbance_config('periodic').amplitude == 0.3
    poly = make_disturbance_config('polynomial')
    assert (poly.amplitude, poly.drift_rate) == (0.1, 0.02)
    assert make_disturbance_config('linear_step').slope == 0.01


@pytest.mark.parametrize('protocol', PROTOCOLS)
@pytest.mark.parametrize('kind', DISTURBANCE_KINDS)
def test_noise_level_of_each_condition(protocol: str, kind: str) -> None:
    expected = 0.0 if kind == 'none' else NOISE_STD_MPS2
    assert make_disturbance_config(kind, protocol).noise_std == expected


def test_periodic_drift_and_phase() -> None:
    d = _dist('periodic', 'scaled', amplitude=0.1, period_s=4.0, phase_rad=0.5, drift_rate=0.02)
    t = 3.3
    assert d.deterministic(t) == pytest.approx(
        0.1 * math.sin(2.0 * math.pi * t / 4.0 + 0.5) + 0.02 * t, rel=1e-12)


def test_linear_step_switches_at_step_time() -> None:
    d = _dist('linear_step', 'paper', step_time_s=5.0)
    assert d.deterministic(np.nextafter(5.0, 0.0)) == pytest.approx(1e-4 * 5.0, rel=1e-12)
    assert d.deterministic(5.0) == pytest.approx(2e-4 * 5.0, rel=1e-12)


@pytest.mark.parametrize('kind', DISTURBANCE_KINDS)
def test_deterministic_array_matches_scalar(kind: str) -> None:
    d = _dist(kind, 'scaled')
    arr = d.deterministic_array(TIMES_S)
    assert arr.shape == TIMES_S.shape
    assert np.array_equal(arr, [d.deterministic(t) for t in TIMES_S])
    grid = d.deterministic_array(TIMES_S.reshape(2, 4))
    assert grid.shape == (2, 4)


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_payload_and_none_have_no_deterministic_part(protocol: str) -> None:
    for kind in ('none', 'payload'):
        assert np.all(_dist(kind, protocol).deterministic_array(TIMES_S) == 0.0)


def test_noise_statistics() -> None:
    d = _dist('linear', 'paper', seed=3)
    t = 2.0
    samples = np.array([d.sample(t) for _ in range(20000)]) - d.deterministic(t)
    sigma = NOISE_STD_MPS2
    assert abs(samples.mean()) < 4.0 * sigma / math.sqrt(samples.size)
    assert samples.std() == pytest.approx(sigma, rel=0.03)


def test_sample_draws_one_normal_from_the_given_rng() -> None:
    d = _dist('periodic', 'scaled', seed=11)
    ref = np.random.default_rng(11)
    for t in TIMES_S:
        assert d.sample(t) == d.deterministic(t) + ref.normal(0.0, NOISE_STD_MPS2)


def test_seeding() -> None:
    def draws(seed: int) -> list[float]:
        d = _dist('linear', 'scaled', seed=seed)
        return [d.sample(t) for t in TIMES_S]
    assert draws(42) == draws(42)
    assert draws(42) != draws(43)


def test_zero_noise_still_advances_the_stream() -> None:
    rng = np.random.default_rng(5)
    d = Disturbance(make_disturbance_config('linear', noise_std=0.0), rng)
    assert d.sample(1.0) == d.deterministic(1.0)
    assert rng.bit_generator.state != np.random.default_rng(5).bit_generator.state


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_payload_mass_factor(protocol: str) -> None:
    d = _dist('payload', protocol)
    assert d.mass_factor(0.0) == 1.0
    assert d.mass_factor(np.nextafter(10.0, 0.0)) == 1.0
    assert d.mass_factor(10.0) == 1.2
    assert d.mass_factor(15.0) == 1.2
    custom = _dist('payload', protocol, payload_time_s=2.0, payload_mass_factor=1.5)
    assert (custom.mass_factor(1.9), custom.mass_factor(2.0)) == (1.0, 1.5)


@pytest.mark.parametrize('kind', [k for k in DISTURBANCE_KINDS if k != 'payload'])
def test_other_kinds_keep_the_mass(kind: str) -> None:
    assert all(_dist(kind).mass_factor(t) == 1.0 for t in TIMES_S)


def test_overrides_and_none_overrides() -> None:
    cfg = make_disturbance_config('periodic', 'scaled', amplitude=0.5, period_s=None,
                                  noise_std=None, phase_rad=None)
    assert cfg.amplitude == 0.5
    assert cfg.period_s == 2.0
    assert cfg.noise_std == NOISE_STD_MPS2
    with pytest.raises(TypeError, match='amplitud'):
        make_disturbance_config('periodic', amplitud=0.5)


def test_unknown_kind_and_protocol() -> None:
    with pytest.raises(ValueError, match='kind'):
        make_disturbance_config('sawtooth')
    with pytest.raises(ValueError, match='protocol'):
        make_disturbance_config('linear', 'paperish')
    with pytest.raises(ValueError, match='kind'):
        DisturbanceConfig(kind='sawtooth')


@pytest.mark.parametrize('field, value', [
    ('noise_std', -1e-3), ('period_s', 0.0), ('period_s', -2.0), ('payload_mass_factor', 0.0),
    ('slope', math.nan), ('amplitude', math.inf)])
def test_invalid_fields_name_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        DisturbanceConfig(kind='periodic', **{field: value})
    with pytest.raises(ValueError, match=field):
        make_disturbance_config('periodic', **{field: value})


def test_config_is_frozen_and_disturbance_checks_types() -> None:
    cfg = make_disturbance_config('linear')
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.slope = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        Disturbance(cfg, np.random.RandomState(0))  # type: ignore[arg-type]
