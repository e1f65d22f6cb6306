"""The 3D protocol's ``strong`` wind: its parameters, its 1 - cosine gusts and their seeding (no
ROS, no PyBullet), and a short reference loop in which the wind, not the sensor, sets the error.
"""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from t2s_common.core.methods import load_method
from t2s_common.plants import get_plant
from t2s_controller.estimator import estimator_config_for
from t2s_sim.quad3d_wind import DiscreteGusts, DrydenWind, WindConfig, make_wind_config
from t2s_tools.experiments.reference_loop import run_episode

QUAD = get_plant('quad3d')


def test_strong_is_above_combined_and_has_gusts() -> None:
    strong, combined = make_wind_config('strong'), make_wind_config('combined')
    assert strong.active and strong.gusts_active and not combined.gusts_active
    assert strong.mean_start_mps == (2.5, 0.75, 0.25) and strong.mean_end_mps == (5.0, 1.5, 0.5)
    assert strong.sigma_start_mps == (0.6, 0.4, 0.25) and strong.sigma_end_mps == (1.2, 0.8, 0.5)
    assert (strong.gust_count, strong.gust_duration_s) == (4, 2.0)
    assert (strong.gust_peak_min_mps, strong.gust_peak_max_mps, strong.gust_window_s) == (2.0, 4.0, 20.0)
    for name in ('mean_start_mps', 'mean_end_mps', 'sigma_start_mps', 'sigma_end_mps'):
        assert all(s >= 2.0 * c for s, c in zip(getattr(strong, name), getattr(combined, name))), name
    # the other fields are the protocol's (length scales, gradient, ramp)
    assert (strong.ramp_s, strong.length_scales_m, strong.gradient_per_m) == \
        (combined.ramp_s, combined.length_scales_m, combined.gradient_per_m)
    assert make_wind_config('strong', gust_count=0).gusts_active is False


@pytest.mark.parametrize('field, value, match', [
    ('gust_count', -1, 'gust_count'), ('gust_count', 1.5, 'gust_count'), ('gust_count', True, 'gust_count'),
    ('gust_duration_s', 0.0, 'gust_duration_s'), ('gust_peak_min_mps', -1.0, 'gust_peak_min_mps'),
    ('gust_peak_max_mps', 1.0, 'gust_peak_max_mps must be >='), ('gust_window_s', 1.0, 'gust_window_s')])
def test_gust_fields_are_checked(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_wind_config('strong', **{field: value})


def test_a_gust_is_one_minus_cosine_along_a_horizontal_direction() -> None:
    cfg = make_wind_config('strong', gust_count=1)
    gust = DiscreteGusts(cfg, np.random.default_rng(3))
    t0, peak, d = gust.start_s[0], gust.peak_mps[0], gust.direction[0]
    assert 0.0 <= t0 <= 18.0 and 2.0 <= peak <= 4.0
    assert d[2] == 0.0 and np.linalg.norm(d) == pytest.approx(1.0)
    phase = np.array([-0.1, 0.0, 0.25, 0.5, 0.75, 1.0, 1.1])
    got = gust.velocity(t0 + 2.0 * phase)
    expected = np.where((phase >= 0) & (phase <= 1), 0.5 * peak * (1 - np.cos(2 * math.pi * phase)), 0.0)
    np.testing.assert_allclose(got, np.outer(expected, d), atol=1e-12)
    np.testing.assert_allclose(got[3], peak * d, rtol=1e-12)                 # the peak at mid-gust
    np.testing.assert_allclose(got[2], got[4], rtol=1e-12)                   # symmetric about it


def test_gusts_over_many_episodes_fill_their_ranges() -> None:
    cfg = make_wind_config('strong')
    draws = [DiscreteGusts(cfg, np.random.default_rng(s)) for s in range(300)]
    starts = np.concatenate([g.start_s for g in draws])
    peaks = np.concatenate([g.peak_mps for g in draws])
    azimuths = np.concatenate([np.arctan2(g.direction[:, 1], g.direction[:, 0]) for g in draws])
    assert starts.size == peaks.size == 1200
    assert starts.min() >= 0.0 and starts.max() <= 18.0 and abs(starts.mean() - 9.0) < 0.6
    assert peaks.min() >= 2.0 and peaks.max() <= 4.0 and abs(peaks.mean() - 3.0) < 0.07
    assert abs(np.mean(np.cos(azimuths))) < 0.1 and abs(np.mean(np.sin(azimuths))) < 0.1
    # gusts add where they overlap; a gust that overlaps no other peaks at its own peak speed
    t = np.arange(0.0, 20.0, 0.01)
    alone = 0
    for g in draws[:50]:
        assert np.linalg.norm(g.velocity(t), axis=1).max() <= g.peak_mps.sum() + 1e-12
        gap = np.abs(g.start_s[:, None] - g.start_s[None, :]) + 2.0 * np.eye(4)
        for k in np.flatnonzero(gap.min(axis=1) >= 2.0):
            np.testing.assert_allclose(g.velocity(g.start_s[k] + 1.0), g.peak_mps[k] * g.direction[k],
                                       atol=1e-12)
            alone += 1
    assert alone > 20


def test_the_gusts_add_to_the_turbulence_and_are_seeded() -> None:
    cfg = make_wind_config('strong')
    wind = DrydenWind(cfg, np.random.default_rng(7), 0.002)
    quiet = copy.deepcopy(wind)
    quiet.gusts = DiscreteGusts(WindConfig(), np.random.default_rng(0))     # the same wind without gusts
    t0 = float(wind.gusts.start_s[0])
    times = t0 + 0.002 * np.arange(1000)
    # the simulator's blocks: ten physics steps per control step, over one 2 s gust
    w = np.concatenate([wind.sample_block(t0 + 0.02 * i, 10) for i in range(100)])
    w_quiet = np.concatenate([quiet.sample_block(t0 + 0.02 * i, 10) for i in range(100)])
    assert np.linalg.norm(wind.gusts.velocity(times), axis=1).max() >= 2.0
    np.testing.assert_allclose(w - w_quiet, wind.gusts.velocity(times), atol=1e-12)
    again = DrydenWind(cfg, np.random.default_rng(7), 0.002)
    np.testing.assert_array_equal(again.gusts.start_s, wind.gusts.start_s)
    np.testing.assert_array_equal(again.sample_block(t0, 10), w[:10])
    other = DrydenWind(cfg, np.random.default_rng(8), 0.002)
    assert not np.array_equal(other.gusts.start_s, wind.gusts.start_s)
    # a reset draws new gusts from the same stream
    wind.reset()
    assert not np.array_equal(wind.gusts.start_s, again.gusts.start_s)


@pytest.mark.parametrize('scenario', ['none', 'mwi', 'combined'])
def test_a_wind_without_gusts_draws_nothing_for_them(scenario: str) -> None:
    rng, ref = np.random.default_rng(4), np.random.default_rng(4)
    DrydenWind(make_wind_config(scenario), rng, 0.002)
    ref.standard_normal(5)                                  # the filters' stationary start only
    assert rng.random() == ref.random()


def test_in_a_short_loop_nominal_errs_clearly_more_in_the_strong_wind() -> None:
    """Nominal on the estimator, circle, 6 s, seed 100: after the first second the wind raises
    the error by more than half (over 20 s, seeds 100-104, it more than doubles it:
    docs/quad3d.md); the same seed flies the same episode, within the thrust bounds."""
    est = estimator_config_for(QUAD, 0.02)

    def run(wind: str):
        return run_episode(load_method('nominal', plant=QUAD), 'circle', wind, 100, 6.0, plant=QUAD,
                           estimator=est)

    calm, strong, again = run('none'), run('strong'), run('strong')
    assert strong.reason == 'duration_reached'
    np.testing.assert_array_equal(again.states, strong.states)
    assert strong.mean_error_after(1.0) > 1.5 * calm.mean_error_after(1.0)
    assert float(strong.commands.max()) < QUAD.params.thrust_max_n
