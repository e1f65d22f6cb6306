"""Wind, rotor drag, motors and sensing of the 3D protocol, each alone (no ROS, no PyBullet).

Statistical checks use long seeded samples with tolerances of about 4 standard errors, the
standard errors computed for the correlated processes (see each test).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from t2s_common.plants import rotations
from t2s_common.plants.quad3d import hover_state
from t2s_common.plants.quad3d_model import QUAT, Quad3dParams
from t2s_sim.quad3d_effects import (
    DragConfig,
    MotorConfig,
    Motors,
    OrnsteinUhlenbeck,
    RotorDrag,
    Sensor,
    SensorConfig,
    make_effects_config,
    rotor_speeds_radps,
)
from t2s_sim.quad3d_wind import WIND_SCENARIOS, DrydenWind, WindConfig, make_wind_config, rotor_winds, smoothstep

PARAMS = Quad3dParams()
ROTORS = PARAMS.rotor_positions_m
D = PARAMS.moment_arm_m


# ------------------------------------------------------------------------------ wind
def test_scenarios() -> None:
    none = make_wind_config('none')
    assert not none.active
    mwi, tii, both = (make_wind_config(s) for s in ('mwi', 'tii', 'combined'))
    assert mwi.mean_start_mps == tii.mean_start_mps == both.mean_start_mps == (0.75, 0.2, 0.1)
    assert mwi.sigma_start_mps == tii.sigma_start_mps == both.sigma_start_mps == (0.175, 0.125, 0.075)
    assert mwi.mean_end_mps == both.mean_end_mps == (1.5, 0.4, 0.2)
    assert tii.mean_end_mps == (0.75, 0.2, 0.1) and mwi.sigma_end_mps == (0.175, 0.125, 0.075)
    assert tii.sigma_end_mps == both.sigma_end_mps == (0.35, 0.25, 0.15)
    for cfg in (mwi, tii, both):
        assert cfg.active and cfg.ramp_s == 20.0 and cfg.advection_speed_mps == 1.5
        assert cfg.length_scales_m == (1.0, 0.75, 0.5) and cfg.gradient_per_m == (4.0, -4.0, 0.0)
        assert cfg.gradient_floor == 0.25
    assert WIND_SCENARIOS == ('none', 'mwi', 'tii', 'combined', 'strong')
    assert make_wind_config('mwi', ramp_s=10.0, sigma_end_mps=None).ramp_s == 10.0
    with pytest.raises(ValueError, match='scenario'):
        make_wind_config('gusty')
    with pytest.raises(TypeError, match='unknown override'):
        make_wind_config('mwi', speed=3.0)
    with pytest.raises(ValueError, match='sigma_start_mps'):
        WindConfig(sigma_start_mps=(-0.1, 0.0, 0.0))
    with pytest.raises(ValueError, match='length_scales_m'):
        WindConfig(length_scales_m=(1.0, 0.0, 1.0))


def test_ramps_are_smoothsteps_over_the_episode() -> None:
    wind = DrydenWind(make_wind_config('combined'), np.random.default_rng(0), 0.002)
    np.testing.assert_allclose(wind.mean(0.0), [0.75, 0.2, 0.1])
    np.testing.assert_allclose(wind.mean(20.0), [1.5, 0.4, 0.2])
    np.testing.assert_allclose(wind.mean(30.0), [1.5, 0.4, 0.2])
    np.testing.assert_allclose(wind.mean(10.0), [1.125, 0.3, 0.15])       # smoothstep(1/2) = 1/2
    np.testing.assert_allclose(wind.sigma(5.0), np.array([0.175, 0.125, 0.075]) * (1 + 0.15625))
    np.testing.assert_allclose(wind.sigma(np.array([0.0, 20.0])), [[0.175, 0.125, 0.075], [0.35, 0.25, 0.15]])
    np.testing.assert_allclose(smoothstep(np.array([-1.0, 0.0, 0.25, 1.0, 2.0])), [0, 0, 0.15625, 1, 1])


@pytest.mark.parametrize('t_s', [0.0, 20.0])
def test_wind_mean_and_sigma_at_the_ramps_ends(t_s: float) -> None:
    """Sampled at a fixed time, the wind is stationary with the mean and sigma of that time.

    4000 samples 0.25 s apart (1000 s; the filters are discretised exactly, so the step size does
    not change the statistics). Standard errors for the slowest channel (x: first order, rate
    a = V / L = 1.5 1/s): the sample mean's is sigma sqrt(2 / (a T)) = 0.037 sigma, the sample
    std's relative one sqrt(1 / (a T)) = 0.026; the tolerances, 0.15 sigma and 10 %, are ~4 of
    them, and the start and end sigmas of the ramp differ by a factor 2.
    """
    wind = DrydenWind(make_wind_config('combined'), np.random.default_rng(12), 0.25)
    w = np.array([wind.sample(t_s) for _ in range(4000)])
    mean, sigma = wind.mean(t_s), wind.sigma(t_s)
    np.testing.assert_allclose(w.mean(axis=0), mean, atol=0.15 * sigma.max())
    np.testing.assert_allclose(w.std(axis=0, ddof=1), sigma, rtol=0.1)


def test_wind_correlation_is_drydens() -> None:
    """One-lag autocorrelation per channel at tau = 0.1 s: exp(-a tau) for the first-order x
    channel, (1 - a tau / 2) exp(-a tau) (Dryden's lateral form) for y and z, a = V / L.
    Standard error ~0.02 over 1000 s; tolerance 0.04.
    """
    wind = DrydenWind(make_wind_config('tii'), np.random.default_rng(8), 0.1)
    y = np.array([wind.sample(0.0) for _ in range(10000)])
    y = (y - y.mean(axis=0)) / y.std(axis=0)
    lag1 = np.mean(y[1:] * y[:-1], axis=0)
    a = 1.5 / np.array([1.0, 0.75, 0.5])
    expected = np.exp(-a * 0.1) * np.array([1.0, 1 - a[1] * 0.05, 1 - a[2] * 0.05])
    np.testing.assert_allclose(lag1, expected, atol=0.04)


def test_wind_is_seeded() -> None:
    cfg = make_wind_config('combined')
    a = [DrydenWind(cfg, np.random.default_rng(4), 0.002).sample(0.0) for _ in range(2)]
    b = DrydenWind(cfg, np.random.default_rng(5), 0.002).sample(0.0)
    np.testing.assert_array_equal(a[0], a[1])
    assert not np.array_equal(a[0], b)
    none = DrydenWind(make_wind_config('none'), np.random.default_rng(4), 0.002)
    np.testing.assert_array_equal(none.sample(3.0), np.zeros(3))


def test_spatial_gradient_scales_the_wind_per_rotor() -> None:
    cfg = make_wind_config('mwi')
    w = np.array([1.0, 0.5, 0.0])
    got = rotor_winds(w, np.eye(3), ROTORS, cfg)
    # 1 + r . (4, -4, 0): rotor 1 (+d, -d) 1 + 8d, rotor 3 (-d, +d) 1 - 8d, rotors 2 and 4 1.
    np.testing.assert_allclose(got, np.outer([1 + 8 * D, 1.0, 1 - 8 * D, 1.0], w), rtol=1e-15)
    # Yawed by 90 degrees the rotors swap sides: rotor 1 goes to (+d, +d) in the world.
    yawed = rotations.to_rotation_matrix(rotations.from_rotation_vector(np.array([0, 0, math.pi / 2])))
    got = rotor_winds(w, yawed, ROTORS, cfg)
    np.testing.assert_allclose(got[:, 0], [1.0, 1 + 8 * D, 1.0, 1 - 8 * D], rtol=1e-12)
    floor = rotor_winds(w, np.eye(3), ROTORS, make_wind_config('mwi', gradient_per_m=(-40.0, 40.0, 0.0)))
    np.testing.assert_allclose(floor[0], 0.25 * w)


# ------------------------------------------------------------------------------ drag
def test_rotor_speed_from_thrust() -> None:
    omega = rotor_speeds_radps(np.array([PARAMS.hover_thrust_n, 0.0]), 3.16e-10)
    assert omega[0] == pytest.approx(math.sqrt(PARAMS.hover_thrust_n / 3.16e-10) * 2 * math.pi / 60)
    assert omega[1] == 0.0


def test_drag_opposes_the_relative_airflow() -> None:
    drag = RotorDrag(DragConfig(), ROTORS)
    thrusts = PARAMS.u_hover
    omega = rotor_speeds_radps(thrusts, 3.16e-10)
    # Flying at +x through still air: every rotor is pushed back along -x by c_xy omega v.
    f = drag.forces(omega, np.array([2.0, 0.0, 0.0]), np.zeros(3), np.eye(3), np.zeros((4, 3)))
    np.testing.assert_allclose(f, np.outer(-9.1785e-7 * omega * 2.0, [1.0, 0.0, 0.0]), rtol=1e-15)
    # Hovering in a wind along +y and down: pushed along the wind, axial coefficient on z.
    wind = np.tile([0.0, 1.5, -0.5], (4, 1))
    f = drag.forces(omega, np.zeros(3), np.zeros(3), np.eye(3), wind)
    np.testing.assert_allclose(f[:, 1], 9.1785e-7 * omega * 1.5, rtol=1e-15)
    np.testing.assert_allclose(f[:, 2], -10.311e-7 * omega * 0.5, rtol=1e-15)
    # Any state: the force has a negative dot product with the body-frame relative velocity.
    rng = np.random.default_rng(0)
    for _ in range(20):
        rot = rotations.to_rotation_matrix(rotations.normalize(rng.normal(size=4)))
        v, rate, wind = rng.normal(size=3), rng.normal(size=3), rng.normal(size=(4, 3))
        f = drag.forces(omega, v, rate, rot, wind)
        v_rel = (v - wind) @ rot + np.cross(rate, ROTORS)
        assert np.all(np.einsum('ij,ij->i', f, v_rel) < 0.0)
    # Spinning about z at rest, each rotor's drag opposes its own tangential motion: a torque -z.
    f = drag.forces(omega, np.zeros(3), np.array([0.0, 0.0, 5.0]), np.eye(3), np.zeros((4, 3)))
    force, torque = drag.wrench(f, np.eye(3))
    np.testing.assert_allclose(force, 0.0, atol=1e-20)
    assert torque[2] == pytest.approx(-4 * 9.1785e-7 * omega[0] * 5.0 * PARAMS.arm_length_m ** 2, rel=1e-12)


def test_gradient_wind_makes_a_yaw_torque() -> None:
    """Wind along +x with the gradient (4, -4, 0): rotor 1 (+d, -d) sees 1 + 8d of it, rotor 3
    (-d, +d) 1 - 8d, so tau_z = d (F1 - F3) > 0 (forces along +x at y = -d and y = +d)."""
    drag = RotorDrag(DragConfig(), ROTORS)
    thrusts = PARAMS.u_hover
    omega = rotor_speeds_radps(thrusts, 3.16e-10)
    winds = rotor_winds(np.array([1.0, 0.0, 0.0]), np.eye(3), ROTORS, make_wind_config('mwi'))
    f = drag.forces(omega, np.zeros(3), np.zeros(3), np.eye(3), winds)
    force, torque = drag.wrench(f, np.eye(3))
    c_omega = 9.1785e-7 * rotor_speeds_radps(thrusts, 3.16e-10)[0]
    assert force[0] == pytest.approx(4.0 * c_omega, rel=1e-12)
    np.testing.assert_allclose(torque, [0.0, 0.0, D * c_omega * 16 * D], rtol=1e-12, atol=1e-22)


# ------------------------------------------------------------------------------ motors
def test_motor_lag_follows_the_first_order_response() -> None:
    dt, tau = 0.002, 0.025
    motors = Motors(MotorConfig(gain_error=False, noise=False), np.random.default_rng(0), dt,
                    PARAMS.u_hover)
    cmd = np.full(4, 0.1)
    delivered = np.array([motors.step(cmd) for _ in range(50)])
    t_end = dt * np.arange(1, 51)
    expected_state = 0.1 + (PARAMS.hover_thrust_n - 0.1) * np.exp(-t_end / tau)
    np.testing.assert_allclose(motors.thrust_n, expected_state[-1], rtol=1e-13)
    # the delivered thrust is the response's mean over each step: its integral is exact
    integral = 0.1 * 0.1 + (PARAMS.hover_thrust_n - 0.1) * tau * (1 - math.exp(-0.1 / tau))
    assert delivered[:, 0].sum() * dt == pytest.approx(integral, rel=1e-12)
    no_lag = Motors(MotorConfig(lag=False, gain_error=False, noise=False), np.random.default_rng(0),
                    dt, PARAMS.u_hover)
    np.testing.assert_array_equal(no_lag.step(cmd), cmd)


def test_motor_gain_error_is_per_seed_and_bounded() -> None:
    gains = np.array([Motors(MotorConfig(), np.random.default_rng(s), 0.002, PARAMS.u_hover).gain
                      for s in range(200)])
    assert np.all(np.abs(gains - 1.0) <= 0.05) and gains.std() > 0.02  # uniform on +-5 %: std 2.9 %
    again = Motors(MotorConfig(), np.random.default_rng(3), 0.002, PARAMS.u_hover).gain
    np.testing.assert_array_equal(again, gains[3])
    off = Motors(MotorConfig(gain_error=False), np.random.default_rng(3), 0.002, PARAMS.u_hover)
    np.testing.assert_array_equal(off.gain, np.ones(4))
    m = Motors(MotorConfig(lag=False, noise=False), np.random.default_rng(3), 0.002, PARAMS.u_hover)
    np.testing.assert_allclose(m.step(PARAMS.u_hover), gains[3] * PARAMS.u_hover, rtol=1e-15)


def test_thrust_noise_is_one_percent_ou() -> None:
    """20000 steps of 2 ms (40 s, 800 correlation times of 0.05 s): the relative std's standard
    error is ~sqrt(tau / T) = 3.5 % per rotor, 1.8 % over the 4; tolerance 8 %. The one-step
    autocorrelation exp(-dt / tau) = 0.961 (standard error ~0.003)."""
    motors = Motors(MotorConfig(lag=False, gain_error=False), np.random.default_rng(1), 0.002,
                    PARAMS.u_hover)
    rel = np.array([motors.step(PARAMS.u_hover) for _ in range(20000)]) / PARAMS.u_hover - 1.0
    assert rel.std() == pytest.approx(0.01, rel=0.08)
    lag1 = np.mean(rel[1:] * rel[:-1]) / np.mean(rel ** 2)
    assert lag1 == pytest.approx(math.exp(-0.002 / 0.05), abs=0.01)


def test_ou_process_stationary_std() -> None:
    ou = OrnsteinUhlenbeck(np.array([2.0, 0.5]), 0.1, 0.1, np.random.default_rng(2))
    x = np.array([ou.advance() for _ in range(20000)])  # 2000 s: std's relative SE ~ 0.5 %
    np.testing.assert_allclose(x.std(axis=0), [2.0, 0.5], rtol=0.03)


# ------------------------------------------------------------------------------ sensing
def _states(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = hover_state(rng.normal(size=3))
        x[QUAT] = rotations.normalize(rng.normal(size=4))
        x[7:] = rng.normal(size=6)
        out.append(x)
    return out


def test_measurement_delay_without_noise() -> None:
    sensor = Sensor(SensorConfig(noise=False), np.random.default_rng(0), 0.02)
    xs = _states(6)
    np.testing.assert_array_equal(sensor.reset(xs[0]), xs[0])
    for k in range(1, 6):
        np.testing.assert_array_equal(sensor.measure(xs[k]), xs[k - 1])
    two = Sensor(SensorConfig(delay_steps=2, noise=False), np.random.default_rng(0), 0.02)
    two.reset(xs[0])
    got = [two.measure(x) for x in xs[1:]]
    np.testing.assert_array_equal(got[0], xs[0])
    np.testing.assert_array_equal(got[3], xs[2])
    none = Sensor(SensorConfig(delay_steps=0, noise=False), np.random.default_rng(0), 0.02)
    none.reset(xs[0])
    np.testing.assert_array_equal(none.measure(xs[1]), xs[1])
    with pytest.raises(ValueError, match='delay_steps'):
        SensorConfig(delay_steps=-1)


def test_measurement_noise_levels() -> None:
    """5000 measurements 20 ms apart (100 s, 1000 correlation times of 0.1 s): the std's relative
    standard error is ~sqrt(tau / T) = 3.2 % per component, ~1.8 % over 3 axes; tolerance 8 %."""
    sensor = Sensor(SensorConfig(delay_steps=0), np.random.default_rng(3), 0.02)
    x = hover_state()
    sensor.reset(x)
    ys = np.array([sensor.measure(x) for _ in range(5000)])
    err = ys - x
    assert err[:, 0:3].std() == pytest.approx(0.01, rel=0.08)
    assert err[:, 7:10].std() == pytest.approx(0.02, rel=0.08)
    assert err[:, 10:13].std() == pytest.approx(0.02, rel=0.08)
    rotvec = rotations.to_rotation_vector(ys[:, QUAT])
    assert rotvec.std() == pytest.approx(0.01, rel=0.08)
    np.testing.assert_allclose(np.linalg.norm(ys[:, QUAT], axis=1), 1.0, rtol=1e-15)
    assert np.all(ys[:, 3] > 0.0)
    lag1 = np.mean(err[1:, 0] * err[:-1, 0]) / np.mean(err[:, 0] ** 2)
    assert lag1 == pytest.approx(math.exp(-0.02 / 0.1), abs=0.03)


def test_make_effects_config_switches() -> None:
    cfg = make_effects_config('tii', rotor_drag=False, motor_lag=False, motor_gain_error=False,
                              thrust_noise=False, measurement_delay_steps=0, measurement_noise=False)
    assert cfg.wind.scenario == 'tii' and not cfg.drag.enabled
    assert not (cfg.motors.lag or cfg.motors.gain_error or cfg.motors.noise)
    assert cfg.sensor.delay_steps == 0 and not cfg.sensor.noise
    full = make_effects_config()
    assert full.drag.enabled and full.motors.lag and full.motors.gain_error and full.motors.noise
    assert full.sensor.delay_steps == 1 and full.sensor.noise and full.wind.scenario == 'none'


def test_blocks_equal_single_steps() -> None:
    """The simulator draws a control step's wind and motor thrusts as one block: the same random
    streams and the same numbers (to round-off) as step-by-step sampling."""
    cfg = make_wind_config('combined')
    one, block = (DrydenWind(cfg, np.random.default_rng(9), 0.002) for _ in range(2))
    singles = np.array([one.sample(3.0 + 0.002 * j) for j in range(25)])
    blocks = np.vstack([block.sample_block(3.0, 10), block.sample_block(3.02, 10), block.sample_block(3.04, 5)])
    np.testing.assert_allclose(blocks, singles, rtol=1e-12, atol=1e-14)
    m1, m2 = (Motors(MotorConfig(), np.random.default_rng(2), 0.002, PARAMS.u_hover) for _ in range(2))
    cmd = np.array([0.05, 0.08, 0.1, 0.12])
    singles = np.array([m1.step(cmd) for _ in range(20)])
    blocks = np.vstack([m2.step_block(cmd, 10), m2.step_block(cmd, 10)])
    np.testing.assert_allclose(blocks, singles, rtol=1e-13)
    np.testing.assert_allclose(m2.thrust_n, m1.thrust_n, rtol=1e-13)
