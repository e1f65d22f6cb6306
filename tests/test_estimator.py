"""The estimator core (t2s_controller.estimator) on the plant models, without ROS.

The true system here is the 3D plant's own discrete model, so the filter's model is exact but for
what a test adds: the sensor's delay and correlated noise (drawn as the simulator's sensor draws
them), a constant acceleration disturbance.

* no noise: the estimate of step k is the true state of step k (the delay compensated over the
  applied commands), to rounding;
* the protocol's noise: the estimate's error is well below the raw measurement's in every group;
* a constant disturbance is estimated;
* bad input: a clear ValueError, nothing of the filter changed.
"""
from __future__ import annotations

import numpy as np
import pytest

from t2s_common.plants import discretize, get_plant, rotations
from t2s_common.plants.quad3d import hover_state
from t2s_common.plants.quad3d_model import POS, QUAT, RATE, VEL
from t2s_controller.estimator import Estimator, EstimatorConfig, estimator_config_for

QUAD = get_plant('quad3d')
DT = 0.02
STEP = discretize(QUAD, DT)
SIGMA = np.repeat([0.01, 0.02, 0.01, 0.02], 3)   # position, velocity, attitude, rates


def _flight(n: int, seed: int, noise: bool, accel: np.ndarray | None = None):
    """True states x_0..x_n of the exact model near hover (commands hover plus a small random
    walk), the applied commands and the delayed (one step), noisy measurements m_0..m_n-1."""
    rng = np.random.default_rng(seed)
    a = np.exp(-DT / 0.1)
    n_ou = SIGMA * rng.standard_normal(12)
    r = np.zeros(6) if accel is None else accel
    x, xs, us, ys = hover_state(), [hover_state()], [], []
    du = np.zeros(4)
    for k in range(n):
        xt = xs[max(k - 1, 0)]
        y = xt.copy()
        if noise:
            y[POS] += n_ou[0:3]
            y[VEL] += n_ou[3:6]
            y[QUAT] = rotations.normalize(rotations.multiply(
                xt[QUAT], rotations.from_rotation_vector(n_ou[6:9])))
            y[RATE] += n_ou[9:12]
            n_ou = a * n_ou + np.sqrt(1 - a * a) * SIGMA * rng.standard_normal(12)
        ys.append(y)
        du = 0.98 * du + 0.002 * rng.standard_normal(4)
        u = QUAD.u_hover * (1.0 + du)
        us.append(u)
        x = np.asarray(STEP(x, u, np.zeros(6), r)).ravel()
        xs.append(x)
    return np.array(xs), np.array(us), np.array(ys)


def _run(est: Estimator, us: np.ndarray, ys: np.ndarray) -> np.ndarray:
    out = []
    for k, y in enumerate(ys):
        if k:
            est.add_command(k - 1, us[k - 1])
        est.last = est.step(y, k)
        out.append(est.last.x)
    return np.array(out)


def _errors(a: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    att = [np.linalg.norm(rotations.to_rotation_vector(rotations.multiply(
        rotations.conjugate(t[QUAT]), x[QUAT]))) for x, t in zip(a, truth)]
    return {'pos': float(np.sqrt(np.mean(np.sum((a[:, POS] - truth[:, POS]) ** 2, 1)))),
            'vel': float(np.sqrt(np.mean(np.sum((a[:, VEL] - truth[:, VEL]) ** 2, 1)))),
            'att': float(np.sqrt(np.mean(np.square(att)))),
            'rate': float(np.sqrt(np.mean(np.sum((a[:, RATE] - truth[:, RATE]) ** 2, 1))))}


def test_without_noise_the_estimate_is_the_current_true_state():
    cfg = estimator_config_for(QUAD, DT, input_lag_s=0.0, measurement_std=(1e-9,) * 12)
    xs, us, ys = _flight(150, seed=1, noise=False)
    est = _run(Estimator(QUAD, cfg), us, ys)
    raw = _errors(ys, xs[:-1])
    err = _errors(est, xs[:-1])
    assert raw['vel'] > 1e-3                      # the delay alone is an error of the raw state
    assert max(err.values()) < 1e-6, err


def test_the_protocols_noise_is_filtered_in_every_group():
    cfg = estimator_config_for(QUAD, DT, input_lag_s=0.0)
    xs, us, ys = _flight(500, seed=2, noise=True)
    est = _run(Estimator(QUAD, cfg), us, ys)
    raw = _errors(ys[50:], xs[50:-1])
    err = _errors(est[50:], xs[50:-1])
    for group in ('pos', 'vel', 'att', 'rate'):
        assert err[group] < 0.8 * raw[group], (group, err, raw)
    # position and attitude better than the noise alone (without the delay's part)
    floor = np.sqrt(3) * SIGMA[[0, 6]]
    assert err['pos'] < 0.7 * floor[0] and err['att'] < 0.7 * floor[1], (err, floor)


def test_a_constant_acceleration_disturbance_is_estimated():
    accel = np.array([0.3, -0.2, 0.1, 2.0, -1.0, 0.5])   # m/s^2, rad/s^2 at the residual's indices
    cfg = estimator_config_for(QUAD, DT, input_lag_s=0.0)
    xs, us, ys = _flight(200, seed=3, noise=False, accel=accel)
    est = Estimator(QUAD, cfg)
    _run(est, us, ys)
    assert np.allclose(est.last.disturbance, accel, rtol=0.1, atol=0.05), est.last.disturbance


def test_bad_input_is_refused_and_changes_nothing():
    cfg = estimator_config_for(QUAD, DT)
    est = Estimator(QUAD, cfg)
    with pytest.raises(ValueError, match='13 finite values'):
        est.step(np.full(13, np.nan), 0)
    first = est.step(hover_state(), 0)
    with pytest.raises(ValueError, match=r'commands of steps \[0\]'):
        est.step(hover_state(), 1)                 # the command applied over step 0 is missing
    est.add_command(0, QUAD.u_hover)
    with pytest.raises(ValueError, match='after that of step 0'):
        est.step(hover_state(), 0)
    again = est.step(hover_state(), 1)
    assert again.step == 1 and np.allclose(again.x, first.x, atol=1e-9)   # hover stays hover
    with pytest.raises(ValueError, match='measurement_std must have 12 values'):
        EstimatorConfig(dt_s=DT, measurement_std=(0.1,) * 3, process_std=(0.1,) * 12,
                        disturbance_std=(0.1,) * 6, initial_std=(0.1,) * 12,
                        initial_disturbance_std=(0.1,) * 6).check(QUAD)
    with pytest.raises(ValueError, match='delay_steps'):
        EstimatorConfig(delay_steps=-1)


def test_the_planar_plant_runs_the_same_filter():
    planar = get_plant('planar')
    est = Estimator(planar, estimator_config_for(planar, DT))
    x0 = planar.reference('stabilization').states(np.zeros(1))[0]
    out = est.step(x0, 0)
    assert out.x.shape == (planar.nx,) and out.covariance.shape == (planar.nx, planar.nx)
    assert np.allclose(out.x, x0, atol=1e-6)
