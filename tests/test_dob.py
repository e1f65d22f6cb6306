"""The disturbance observer method (dob): the estimate's wrench, the controller that holds it, the
stack's parameters for it and its closed loop in the ROS-free reference loop (no ROS nodes).
"""
from __future__ import annotations

import argparse

import numpy as np
import pytest

from t2s_common.core.methods import load_method
from t2s_common.plants import get_plant
from t2s_common.plants.planar_disturbance import make_disturbance_config
from t2s_common.ros.params import ParameterError
from t2s_controller.controller import Controller
from t2s_controller.estimator import estimator_config_for
from t2s_controller.factory import mpc_config_for
from t2s_sim.quad3d_effects import make_effects_config
from t2s_tools.experiments.reference_loop import run_episode
from t2s_tools.stack.episode_params import handshake_params, node_params

QUAD = get_plant('quad3d')
PLANAR = get_plant('planar')
DOB_REFUSAL = "dob needs the estimator's disturbance estimate; the planar plant has no estimator"
B = np.array([0.3, -0.2, 0.15, 2.0, -1.5, 0.7])   # [a (world, m/s^2), alpha (body, rad/s^2)]


def test_the_estimate_is_the_wrench_that_causes_its_accelerations():
    """m a and J alpha, and in the model that wrench as a stage parameter moves the vehicle as
    the accelerations added at the residual's indices do."""
    wrench = QUAD.estimated_disturbance(B)
    p = QUAD.params
    np.testing.assert_allclose(wrench[:3], p.mass_kg * B[:3], rtol=1e-15)
    np.testing.assert_allclose(wrench[3:], np.asarray(p.inertia_diag) * B[3:], rtol=1e-15)
    f = QUAD.dynamics()
    x = np.array([0.1, -0.2, 1.1, 0.98, 0.1, -0.1, 0.1, 0.3, -0.1, 0.05, 0.4, -0.3, 0.2])
    x[3:7] /= np.linalg.norm(x[3:7])
    u = np.array([0.07, 0.08, 0.075, 0.072])
    by_wrench = np.asarray(f(x, u, wrench, np.zeros(6))).ravel()
    by_residual = np.asarray(f(x, u, np.zeros(6), B)).ravel()
    np.testing.assert_allclose(by_wrench, by_residual, rtol=1e-12, atol=1e-12)
    for bad in (B[:5], np.r_[B[:5], np.nan]):
        with pytest.raises(ValueError, match='6 finite values'):
            QUAD.estimated_disturbance(bad)


def test_the_planar_plant_refuses_dob():
    with pytest.raises(ValueError, match=DOB_REFUSAL):
        PLANAR.estimated_disturbance(np.zeros(3))
    with pytest.raises(ValueError, match=DOB_REFUSAL):
        Controller(mpc_config_for(PLANAR), PLANAR, load_method('dob'), 'stabilization', 20.0)
    with pytest.raises(ValueError, match=DOB_REFUSAL):
        run_episode(load_method('dob'), 'stabilization',
                    make_disturbance_config('periodic', 'scaled'), 42, duration_s=0.1)


def _quad_controller(method: str) -> Controller:
    truth = QUAD.oracle_truth({}) if load_method(method).oracle else None   # unit gains
    return Controller(mpc_config_for(QUAD), QUAD, load_method(method, plant=QUAD), 'circle', 20.0,
                      truth)


def test_dob_holds_the_estimate_as_the_oracle_holds_the_measured_wrench():
    """With the rotors' gains at one the oracle holds the measured wrench as it is: dob given the
    same wrench solves the same problem, to the bit; it holds the estimate of the step itself,
    the oracle the wrench of the step before."""
    dob, oracle = _quad_controller('dob'), _quad_controller('oracle')
    assert dob.holds_estimate and not dob.oracle_measured
    assert oracle.oracle_measured and not oracle.holds_estimate
    assert (dob.held_disturbance_step(7), oracle.held_disturbance_step(7)) == (7, 6)
    assert _quad_controller('nominal').held_disturbance_step(7) is None
    x = QUAD.reference('circle').states(np.zeros(1))[0]
    wrench = QUAD.estimated_disturbance(B * 0.1)
    for k in range(3):
        a, _ = dob.solve(x, k * 0.02, wrench)
        b, _ = oracle.solve(x, k * 0.02, wrench)
        np.testing.assert_array_equal(a.u, b.u)
    c, _ = _quad_controller('nominal').solve(x, 0.0)
    assert not np.allclose(a.u, c.u)                              # the wrench changes the plan


def _args(**kw) -> argparse.Namespace:
    base = {'plant': 'quad3d', 'method': 'dob', 'estimator': 'ekf', 'mode': 'lockstep',
            'duration': 2.0, 'seed': 42, 'task': 'circle', 'disturbance': 'mwi',
            'protocol': 'scaled', 'A': None, 'period': None, 'slope': None, 'noise_std': None,
            'physics_rate': None, 'horizon_s': 1.0, 'thrust_min': None, 'thrust_max': None}
    return argparse.Namespace(**{**base, **kw})


def test_the_stack_runs_dob_with_the_estimator_publishing_its_wrench():
    params = node_params(_args())
    assert params['estimator'] == {'publish_disturbance': True}
    assert params['controller']['state_source'] == 'estimate'
    for rec in (0, 1):   # the estimator waits for the controller (and the recorder) on it
        hs = handshake_params(params, learns=False, rec=rec)
        assert hs['estimator']['wait_disturbance_subscribers'] == 1 + rec
        assert hs['sim']['wait_disturbance_subscribers'] == rec    # not the truth
    assert 'publish_disturbance' not in node_params(_args(method='oracle'))['estimator']
    with pytest.raises(ParameterError, match='--estimator ekf'):
        node_params(_args(estimator='none'))
    with pytest.raises(ParameterError, match=DOB_REFUSAL):
        node_params(_args(plant='planar', task='stabilization', disturbance='periodic',
                          estimator='none'))


def test_under_a_steady_wind_dob_beats_nominal():
    """A steady 1.6 m/s wind without turbulence on the circle, both on the estimator's estimate:
    after the first second dob's mean position error is at most 0.8 of nominal's (0.44-0.63
    measured on these seeds)."""
    wind = (1.5, 0.4, 0.2)
    still = (0.0, 0.0, 0.0)
    effects = make_effects_config('mwi', mean_start_mps=wind, mean_end_mps=wind,
                                  sigma_start_mps=still, sigma_end_mps=still)
    for seed in (100, 101, 102):
        errors = {m: run_episode(load_method(m, plant=QUAD), 'circle', effects, seed,
                                 duration_s=4.0, plant=QUAD,
                                 estimator=estimator_config_for(QUAD, 0.02)).mean_error_after(1.0)
                  for m in ('nominal', 'dob')}
        assert errors['dob'] < 0.8 * errors['nominal'], (seed, errors)
