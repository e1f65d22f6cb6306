"""Feature-model residuals ('rff', 'rbf') and the ssi method, without ROS: the features and their
Jacobians in torch, CasADi and the safety gate, the plain gradient step of ssi's update, and ssi's
closed loop in the reference loop.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch

from t2s_common.core.features import feature_map, normalised_inputs
from t2s_common.core.methods import load_method, required_versions
from t2s_common.core.network import NetworkSpec, input_normalisation
from t2s_common.core.network_casadi import (
    casadi_residual,
    casadi_residual_jac,
    casadi_residual_jac_map,
)
from t2s_common.core.network_torch import flatten_params, input_jacobian, make_torch_module
from t2s_common.plants import get_plant
from t2s_common.plants.planar_disturbance import make_disturbance_config
from t2s_controller.safety import SafetyConfig, UpdateGate, residual_forward, residual_plant
from t2s_learner.learner import Learner, LearnerConfig, sample_target
from t2s_tools.experiments.reference_loop import run_episode

PLANTS = ('planar', 'quad3d')
KINDS = ('rff', 'rbf')
DT = 0.02


def _spec(plant: str, kind: str) -> NetworkSpec:
    return load_method('ssi', {'network.features': kind}, plant=plant).network


def _points(plant, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n states and inputs around hover."""
    rng = np.random.default_rng(seed)
    x = plant.learner_state_offset() + 0.3 * rng.standard_normal((n, plant.nx))
    u = plant.u_hover + 0.2 * (plant.u_max - plant.u_min) * rng.standard_normal((n, plant.nu))
    return x, u


def _theta(spec: NetworkSpec, seed: int = 1) -> tuple[torch.nn.Module, np.ndarray]:
    """A module with a non-zero output layer and its flat weights."""
    module = make_torch_module(spec, zero_output=False, generator=torch.Generator().manual_seed(seed))
    return module, flatten_params(module, spec).astype(float)


@pytest.mark.parametrize('plant_name', PLANTS)
def test_the_feature_models_have_the_plants_inputs_and_layout(plant_name):
    plant = get_plant(plant_name)
    spec = _spec(plant_name, 'rff')
    assert spec.feature_inputs == tuple(plant.feature_inputs)
    assert not set(plant.position_idx) & set(spec.feature_inputs)        # no position
    offset, scale = input_normalisation(plant, spec.n_xu)
    np.testing.assert_array_equal(spec.input_offset, offset[list(spec.feature_inputs)])
    np.testing.assert_array_equal(spec.input_scale, scale[list(spec.feature_inputs)])
    width, n_z, n_out = 50, len(plant.feature_inputs), len(plant.residual_idx)
    assert spec.param_layout() == [('layer1.weight', (width, n_z)), ('layer1.bias', (width,)),
                                   ('layer2.weight', (n_out, width))]
    assert _spec(plant_name, 'rbf').param_layout() == [('layer1.centres', (width, n_z)),
                                                       ('layer2.weight', (n_out, width))]
    assert spec.set_slices()['fast'] == slice(width * (n_z + 1), spec.n_params)
    assert len({spec.arch_hash(), _spec(plant_name, 'rbf').arch_hash(),
                load_method('t2s_no_time', plant=plant_name).network.arch_hash()}) == 3
    if plant_name == 'quad3d':
        assert n_z == 14 and spec.n_params - spec.set_slices()['fast'].start == 300   # 6 x 50


def test_a_feature_model_has_one_fixed_layer_and_no_time():
    with pytest.raises(ValueError, match='one hidden layer'):
        load_method('ssi', {'network.hidden': [50, 50]})
    with pytest.raises(ValueError, match='no time embedding'):
        load_method('ssi', {'network.use_time': True})
    with pytest.raises(ValueError, match='fixed'):
        load_method('ssi', {'schedules': [{'sets': ['slow'], 'every_steps': 1, 'batch_size': 1,
                                           'batch_mode': 'latest', 'lr': 0.1, 'iterations': 1}]})
    with pytest.raises(ValueError, match='features must be one of'):
        load_method('ssi', {'network.features': 'poly'})


@pytest.mark.parametrize('plant_name', PLANTS)
@pytest.mark.parametrize('kind', KINDS)
def test_torch_casadi_and_the_gate_give_the_same_features_and_jacobians(plant_name, kind):
    """Values: torch (float32) and the gate's NumPy forward pass agree with CasADi; Jacobians:
    CasADi's hand-written one (per stage and batched over stages) equals CasADi's AD, and torch's
    (the learner's Jacobian penalty) agrees with them."""
    plant = get_plant(plant_name)
    spec = _spec(plant_name, kind)
    module, theta = _theta(spec)
    n = 6
    x, u = _points(plant, n)
    inputs = np.hstack([x, u])
    gate = residual_forward(spec, theta, inputs)
    assert np.abs(gate).max() > 1e-2                                 # not trivially zero
    with torch.no_grad():
        np.testing.assert_allclose(module(torch.tensor(inputs, dtype=torch.float32)).numpy(),
                                   gate, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(module[0](torch.tensor(inputs, dtype=torch.float32)).numpy(),
                                   feature_map(spec, theta, inputs), rtol=1e-4, atol=1e-6)
        jac_torch = input_jacobian(module, torch.tensor(inputs, dtype=torch.float32),
                                   slice(0, spec.n_xu)).numpy()
    psi = np.zeros(spec.embed_dim)
    xs, us = ca.SX.sym('x', spec.nx), ca.SX.sym('u', spec.nu)
    r_sym = casadi_residual(spec, 'SX')(xs, us, psi, theta)
    jac_ad = ca.Function('ad_jacobian', [xs, us], [ca.jacobian(r_sym, ca.vertcat(xs, us))])
    batched = casadi_residual_jac_map(spec, n)
    mapped = casadi_residual_jac_map(spec, n, impl='map')
    r_all, j_all = (np.array(v) for v in batched(x.T, u.T, np.zeros((spec.embed_dim, n)), theta))
    r_map, j_map = (np.array(v) for v in mapped(x.T, u.T, np.zeros((spec.embed_dim, n)), theta))
    m = spec.n_xu
    for k in range(n):
        r, jac = (np.array(v) for v in casadi_residual_jac(spec)(x[k], u[k], psi, theta))
        expected = np.array(jac_ad(x[k], u[k]))
        assert np.abs(expected).max() > 1e-2
        np.testing.assert_allclose(r.ravel(), gate[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jac, expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(jac_torch[k], expected, rtol=1e-4,
                                   atol=1e-5 * np.abs(expected).max())
        np.testing.assert_allclose(r_all[:, k], gate[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(j_all[:, m * k:m * (k + 1)], expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(j_map[:, m * k:m * (k + 1)], jac)
        np.testing.assert_array_equal(r_map[:, k], r.ravel())
        others = [c for c in range(m) if c not in spec.feature_inputs]
        assert not np.any(jac[:, others])                           # inputs it does not see


def test_rff_features_approximate_the_gaussian_kernel():
    """phi(z) . phi(z') estimates exp(-|z - z'|^2 / (2 l^2)) (many features: within 0.03)."""
    spec = load_method('ssi', {'network.hidden': [20000], 'network.length_scale': 0.7}).network
    _, theta = _theta(spec)
    plant = get_plant('planar')
    x, u = _points(plant, 8, seed=3)
    inputs = np.hstack([x, u])
    phi = feature_map(spec, theta, inputs)
    z = normalised_inputs(spec, inputs)
    d2 = np.square(z[:, None, :] - z[None, :, :]).sum(axis=2)
    np.testing.assert_allclose(phi @ phi.T, np.exp(-d2 / (2 * 0.7 ** 2)), atol=0.03)


@pytest.mark.parametrize('plant_name', PLANTS)
def test_the_ssi_update_is_one_plain_gradient_step_and_the_features_stay(plant_name):
    """After each sample: alpha <- alpha - 2 eta e phi^T, e = alpha phi(z_i) - target_i (the rk4
    target of the newest sample), eta = 0.5; quad3d: eta = 0.05 and the gradient of the Jacobian
    penalty too, 2 alpha (l_x K_x K_x^T + l_u K_u K_u^T), K = d phi / d[x, u] in raw units. The
    features' parameters never change."""
    plant = get_plant(plant_name)
    method = load_method('ssi', plant=plant_name)
    (schedule,) = method.schedules
    assert (schedule.sets, schedule.every_steps, schedule.batch_size, schedule.batch_mode,
            schedule.optimizer, schedule.iterations, schedule.lr) == \
        (('fast',), 1, 1, 'latest', 'sgd', 1, 0.5 if plant_name == 'planar' else 0.05)
    eta = schedule.lr
    assert method.target == 'rk4' and method.zero_output_init
    penalties = (method.jacobian_penalty, method.input_jacobian_penalty)
    assert penalties == ((0.0, 0.0) if plant_name == 'planar' else (1.0, 1e-3))
    assert required_versions(method, 10) == {'fast': 10, 'slow': 0}
    learner = Learner(LearnerConfig(method=method, dt_s=DT, seed=7), plant)
    spec = learner.spec
    fast = spec.set_slices()['fast']
    theta0 = learner.flat_params().astype(float)
    assert not np.any(theta0[fast])                                 # residual starts at 0
    x, u = _points(plant, 6, seed=5)
    theta = theta0.copy()
    for i in range(5):
        x_next = plant.nominal_step(x[i][None], u[i][None], DT)[0]
        x_next[list(plant.residual_idx)] += DT * np.linspace(0.5, -0.3, spec.n_out)   # a push
        assert learner.add_transition(x[i], u[i], x_next, i * DT) == i
        (update,) = learner.update(i)
        assert [w.set_name for w in update.weight_sets] == ['fast']
        phi = feature_map(spec, theta, np.r_[x[i], u[i]][None])[0]
        alpha = theta[fast].reshape(spec.n_out, -1)
        err = alpha @ phi - sample_target(x[i], u[i], x_next, DT, plant, 'rk4')
        k_x, k_u = np.split(_rff_jacobian(spec, theta, np.r_[x[i], u[i]]), [spec.nx], axis=1)
        gram = penalties[0] * k_x @ k_x.T + penalties[1] * k_u @ k_u.T
        theta[fast] = (alpha - eta * (2 * np.outer(err, phi) + 2 * alpha @ gram)).reshape(-1)
        after = learner.flat_params().astype(float)
        np.testing.assert_allclose(after[fast], theta[fast], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(after[:fast.start], theta0[:fast.start])
        np.testing.assert_allclose(update.loss_before, err @ err, rtol=1e-4)
        theta = after
    assert learner.versions == {'fast': 5, 'slow': 0}


def _rff_jacobian(spec: NetworkSpec, theta: np.ndarray, inp: np.ndarray) -> np.ndarray:
    """d phi / d[x, u] (D, nx + nu) of the rff features at one raw input row."""
    width, n_z = spec.hidden[0], spec.n_features
    w = theta[:width * n_z].reshape(width, n_z)
    b = theta[width * n_z:width * (n_z + 1)]
    z = normalised_inputs(spec, inp[None])[0]
    jac = np.zeros((width, spec.n_xu))
    jac[:, list(spec.feature_inputs)] = (-np.sqrt(2 / width) * np.sin(w @ z + b))[:, None] * w \
        / np.asarray(spec.input_scale)
    return jac


def test_the_gate_judges_a_feature_model_on_its_samples():
    """The gate's forward pass takes the feature model: a scaled-up output layer is refused."""
    plant = get_plant('quad3d')
    spec = _spec('quad3d', 'rff')
    _, theta = _theta(spec)
    gate = UpdateGate(SafetyConfig(), residual_plant(plant), spec,
                      np.r_[plant.learner_state_offset(), plant.u_hover][None])
    from t2s_controller.safety import SampleWindow
    window = SampleWindow(residual_plant(plant), spec, DT, 50)
    x, u = _points(plant, 40, seed=2)
    for k in range(40):
        window.add(x[k] * 0.1 + plant.learner_state_offset() * 0.9, u[k], k * DT)
    zero = theta.copy()
    zero[spec.set_slices()['fast']] = 0.0
    assert gate.check(zero, None, window).accepted
    huge = theta.copy()
    huge[spec.set_slices()['fast']] *= 1e4
    verdict = gate.check(huge, zero, window)
    assert not verdict.accepted and 'envelope' in verdict.reason


def test_the_ssi_reference_loop_is_deterministic():
    runs = [run_episode(load_method('ssi'), 'stabilization',
                        make_disturbance_config('periodic', 'scaled'), 100, duration_s=2.0)
            for _ in range(2)]
    assert runs[0].updates == {'fast': 99, 'slow': 0}              # after samples 0..98
    assert runs[0].mean_error == runs[1].mean_error
    np.testing.assert_array_equal(runs[0].commands, runs[1].commands)


@pytest.mark.slow
def test_ssi_beats_nominal_on_the_3d_circle_under_combined():
    """Circle, `combined` wind, 10 s, seed 100: no crash, no fallback, below nominal's mean error
    (0.0167 against 0.0184 measured)."""
    plant = get_plant('quad3d')
    runs = {m: run_episode(load_method(m, plant=plant), 'circle', 'combined', 100, duration_s=10.0,
                           plant=plant) for m in ('nominal', 'ssi')}
    ssi = runs['ssi']
    assert ssi.reason == 'duration_reached' and ssi.fallback_steps == 0 and ssi.failed_solves == 0
    assert ssi.updates == {'fast': 498, 'slow': 0}
    assert ssi.mean_error < 0.95 * runs['nominal'].mean_error, \
        (ssi.mean_error, runs['nominal'].mean_error)


@pytest.mark.slow
def test_ssi_beats_nominal_on_planar_stabilization_under_the_periodic_disturbance():
    """20 s, seed 100 (0.0357 against nominal's 0.0452 measured)."""
    disturbance = make_disturbance_config('periodic', 'scaled')
    errors = {m: run_episode(load_method(m), 'stabilization', disturbance, 100).mean_error
              for m in ('nominal', 'ssi')}
    assert errors['ssi'] < 0.9 * errors['nominal'], errors


def test_the_gate_passes_ssis_own_updates_and_refuses_a_scaled_up_one():
    """An update at every step, each judged by the gate on the recent samples: all of a genuine
    flight pass; its newest output layer scaled up 1000 times does not."""
    from safety_support import fly, forged, latest

    flight = fly('ssi', steps=120)
    assert [ws.version for ws in flight.genuine] == list(range(1, 121))
    ws = latest(flight, 'fast')
    reason = flight.controller.offer(forged(ws, ws.data * 1000.0, ws.version + 1))
    assert reason is not None and ('envelope' in reason or 'worse' in reason), reason


@pytest.mark.parametrize('plant_name', PLANTS)
def test_an_rbf_model_flies_through_the_learner_the_gate_and_the_mpc(plant_name):
    """The rbf kind end to end (ssi's schedule on rbf features): every update passes the gate and
    the MPC solves every step."""
    plant = get_plant(plant_name)
    method = load_method('ssi', {'network.features': 'rbf'}, plant=plant_name)
    task, disturbance = (('stabilization', make_disturbance_config('periodic', 'scaled'))
                         if plant_name == 'planar' else ('circle', 'combined'))
    run = run_episode(method, task, disturbance, 100, duration_s=1.0, plant=plant)
    assert run.reason == 'duration_reached' and run.failed_solves == 0 and run.gate_refusals == 0
    delay = 0 if plant_name == 'planar' else 1          # the 3D sensor reports a step late
    assert run.updates == {'fast': 49 - delay, 'slow': 0} and np.isfinite(run.mean_error)
