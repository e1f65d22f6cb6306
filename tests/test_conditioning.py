"""Conditioning probe (t2s_tools.experiments.conditioning): its matrix statistics on known small
cases, and the probe reading back the MPC's own linearisation without changing a solve.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from t2s_common.core.methods import load_method
from t2s_common.core.network import time_embedding_batch
from t2s_common.core.network_casadi import casadi_residual_jac_map
from t2s_common.plants.planar import PlanarPlant
from t2s_common.plants.planar_reference import Reference
from t2s_controller.mpc import STATUS_OK, Mpc, MpcConfig, mpc_model
from t2s_tools.experiments.conditioning import (
    LinearisationProbe,
    column_norms,
    first_step,
    hessian_stats,
    spectral_norm,
    spectral_radius,
    transition_norm,
)


def test_spectral_radius_of_known_matrices():
    assert spectral_radius(np.array([[1.1, 5.0], [0.0, 0.5]])) == pytest.approx(1.1)
    theta = 0.3
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    assert spectral_radius(1.2 * rot) == pytest.approx(1.2)     # complex pair
    assert spectral_radius(np.array([[0.0, 4.0], [1.0, 0.0]])) == pytest.approx(2.0)


def test_spectral_norm_and_transition_norm():
    assert spectral_norm(np.diag([3.0, -4.0])) == pytest.approx(4.0)
    assert spectral_norm(np.zeros((3, 0))) == 0.0
    # a Jordan block: spectral radius 1, but its powers grow linearly
    jordan = np.array([[1.0, 1.0], [0.0, 1.0]])
    assert spectral_radius(jordan) == pytest.approx(1.0)
    assert transition_norm([jordan] * 20) == pytest.approx(spectral_norm(np.array([[1.0, 20.0],
                                                                                    [0.0, 1.0]])))
    assert transition_norm([np.diag([1.1, 0.5])] * 20) == pytest.approx(1.1 ** 20)
    # the order of the product: A1 A0, not A0 A1
    a0, a1 = np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[0.0, 1.0], [0.0, 0.0]])
    assert transition_norm([a0, a1]) == 0.0 and spectral_norm(a0 @ a1) == 1.0


def test_hessian_stats():
    h = np.array([[100.0, 0.0], [0.0, 1.0]])
    s = hessian_stats(h)
    assert (s.max_abs, s.eig_min, s.eig_max) == pytest.approx((100.0, 1.0, 100.0))
    assert s.cond == pytest.approx(100.0)
    assert hessian_stats(np.array([[1.0, 2.0], [2.0, 1.0]])).cond == math.inf   # indefinite
    assert math.isnan(hessian_stats(np.array([[np.inf, 0.0], [0.0, 1.0]])).cond)


def test_column_norms_and_first_step():
    assert column_norms(np.array([[3.0, 0.0], [4.0, 1.0]]), ['a', 'b']) == pytest.approx(
        {'a': 5.0, 'b': 1.0})
    samples = [{'step': 0, 'v': 1.0}, {'step': 25, 'v': 3.0}, {'step': 50, 'v': 9.0}]
    assert first_step(samples, 'v', 2.0) == 25
    assert first_step(samples, 'v', 10.0) is None


def _planar_residual_mpc() -> tuple[Mpc, int]:
    spec = load_method('t2s').network
    config = MpcConfig()
    mpc = Mpc(config, mpc_model(PlanarPlant()), Reference('stabilization', 20.0).horizon,
              residual=casadi_residual_jac_map(spec, config.horizon_steps),
              embedding=lambda t: time_embedding_batch(t, spec.embed_dim), n_params=spec.n_params)
    return mpc, spec.n_params


def test_probe_reads_the_mpc_linearisation_and_changes_no_solve():
    probed, n_params = _planar_residual_mpc()
    plain, _ = _planar_residual_mpc()
    theta = 0.05 * np.random.default_rng(3).standard_normal(n_params)
    for mpc in (probed, plain):
        mpc.set_weights(theta)
    probe = LinearisationProbe(probed)
    x = np.array([0.1, 0.0, 0.9, 0.0, 0.05, 0.0])
    for k in range(3):
        a, b = probed.solve(x, 0.02 * k), plain.solve(x, 0.02 * k)
        assert a.status == b.status == STATUS_OK
        assert np.array_equal(a.u, b.u) and np.array_equal(a.x_pred, b.x_pred)
    # the captured point is the one the Hessian was computed at
    data = probed._qp_data_fn(**{k: v.T if v.ndim == 2 else v  # numpy (n, m) is CasADi's m x n
                                 for k, v in probe.point.items()})  # noqa: SLF001
    np.testing.assert_array_equal(np.array(data['h']), probe.hessian)
    m = probe.stage_matrices()
    n, nx, nu = 20, 6, 2
    assert m['a'].shape == m['a_nom'].shape == (n, nx, nx) and m['b'].shape == (n, nx, nu)
    assert m['jx'].shape == (n, 3, nx) and m['ju'].shape == (n, 3, nu)
    # the residual changes A (its Jacobian chained in); the nominal A does not depend on it
    assert not np.allclose(m['a'], m['a_nom'])
    probed.set_weights(np.zeros(n_params))
    probed.solve(x, 0.06)
    zero = probe.stage_matrices()
    np.testing.assert_allclose(zero['a'], zero['a_nom'], rtol=0, atol=1e-12)
    assert np.all(zero['r'] == 0.0) and np.all(zero['jx'] == 0.0)


def test_input_jacobian_matches_autograd_and_is_differentiable():
    import torch

    from t2s_common.core.network import NetworkSpec
    from t2s_common.core.network_torch import input_jacobian, make_torch_module

    spec = NetworkSpec((8, 8), False, n_out=3, nx=4, nu=2)
    module = make_torch_module(spec, generator=torch.Generator().manual_seed(1))
    inp = torch.randn(5, spec.input_dim, generator=torch.Generator().manual_seed(2))
    scale = torch.tensor([1.0, 2.0, 0.5, 4.0])
    jac = input_jacobian(module, inp, slice(0, 4), scale)
    for b in range(5):
        full = torch.autograd.functional.jacobian(module, inp[b:b + 1]).reshape(3, spec.input_dim)
        torch.testing.assert_close(jac[b], full[:, :4] / scale)
    grads = torch.autograd.grad(jac.square().sum(), list(module.parameters()), allow_unused=True)
    assert grads[0] is not None and grads[0].abs().sum() > 0   # reaches the first layer


def _steepness(config: dict) -> tuple[float, float]:
    """Mean over the samples of |dr/dx|^2 and |dr/du|^2 (raw units) after a planar t2s learner
    trained with ``config`` on closed-loop-like data whose true residual is steep in vx."""
    import torch

    from t2s_learner.learner import Learner, LearnerConfig

    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 0.05, (150, 6)) + np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    u = 0.13 + rng.normal(0.0, 0.005, (150, 2))
    u[:, 0] += 0.1 * x[:, 1]   # the command follows the state: dr/du and dr/dx are not separable
    learner = Learner(LearnerConfig(method=load_method('t2s'), seed=1, **config))
    for i in range(150):
        x_next = x[i].copy()
        x_next[1] += 0.02 * 30.0 * x[i][1]   # a 30/s slope in x's acceleration
        learner.add_transition(x[i], u[i], x_next, 0.02 * i)
        learner.update(i)
    inp = learner._input(x, u, 0.02 * np.arange(150))  # noqa: SLF001
    full = torch.func.vmap(torch.func.jacrev(learner.module))(inp).detach()
    full = full / torch.from_numpy(learner._in_scale.astype(np.float32))  # noqa: SLF001 (raw units)
    return (float(full[:, :, :6].square().sum((1, 2)).mean()),
            float(full[:, :, 6:8].square().sum((1, 2)).mean()))


def test_jacobian_penalties_flatten_the_residual_in_the_state_and_in_the_input():
    jx0, ju0 = _steepness({})
    jx1, _ = _steepness({'jacobian_penalty': 1.0})
    _, ju1 = _steepness({'input_jacobian_penalty': 1e-3})
    jx2, ju2 = _steepness({'jacobian_penalty': 1.0, 'input_jacobian_penalty': 1e-3})
    assert jx1 < 0.5 * jx0 and ju1 < 0.5 * ju0
    assert jx2 < 0.5 * jx0 and ju2 < 0.5 * ju0


def test_jacobian_penalties_are_checked():
    from t2s_learner.learner import LearnerConfig

    method = load_method('t2s')
    for bad in (-1.0, float('nan'), float('inf')):
        with pytest.raises(ValueError, match='input_jacobian_penalty'):
            LearnerConfig(method=method, input_jacobian_penalty=bad)
