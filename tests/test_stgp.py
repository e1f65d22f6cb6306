"""Spatio-temporal sparse GP (stgp): batch equivalence, the temporal prior, the RBF-network mean (no ROS)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from t2s_learner.stgp import SpatioTemporalGP, StgpConfig, matern32_transition, rbf

NOISE = 0.36


def _batch_dtc(gp: SpatioTemporalGP, x: np.ndarray, y: np.ndarray, z_test: np.ndarray):
    """Closed-form batch DTC posterior of every output at z_test from all of (x, y) at once.

    Returns ``(mean, var_sor, var_dtc)``, each (n_test, n_out): Sigma = (K_UU + K_Uf K_fU / s2)^-1,
    mean = K_*U Sigma K_Uf y / s2, SoR variance K_*U Sigma K_U*, DTC adds k_** - K_*U K_UU^-1 K_U*.
    """
    cfg = gp.config
    u = gp.centres
    r_uu = rbf(u, u, cfg.length_scale) + cfg.jitter * np.eye(cfg.n_inducing)
    r_uf = rbf(u, x, cfg.length_scale)
    r_su = rbf(z_test, u, cfg.length_scale)
    n_test = z_test.shape[0]
    mean, var_sor, var_dtc = (np.zeros((n_test, cfg.n_outputs)) for _ in range(3))
    for o, var in enumerate(cfg.output_variances):
        k_uu, k_uf, k_su = var * r_uu, var * r_uf, var * r_su
        chol = np.linalg.cholesky(k_uu + k_uf @ k_uf.T / NOISE)
        a = np.linalg.solve(chol, k_su.T)                  # L^-1 K_U*
        b = np.linalg.solve(chol, k_uf @ y[:, o]) / NOISE
        mean[:, o] = a.T @ b
        var_sor[:, o] = np.sum(a * a, axis=0)
        c = np.linalg.solve(np.linalg.cholesky(k_uu), k_su.T)
        var_dtc[:, o] = var - np.sum(c * c, axis=0) + var_sor[:, o]
    return mean, var_sor, var_dtc


@pytest.mark.parametrize('with_predict', [False, True])
def test_static_limit_equals_batch_dtc_posterior(with_predict):
    # Three outputs in two variance groups, interleaved; a very long temporal length scale.
    cfg = StgpConfig(n_inducing=30, n_inputs=3, output_variances=(1.0, 4.0, 1.0),
                     temporal_length_scale_s=1e7, noise_variance=NOISE, sobol_seed=3)
    gp = SpatioTemporalGP(cfg)
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.0, 1.0, size=(60, 3))
    y = np.column_stack([np.sin(2 * x[:, 0]), 2 * np.cos(x[:, 1] + x[:, 2]), x[:, 0] * x[:, 1]])
    y = y + rng.normal(0.0, 0.6, size=y.shape)
    for xi, yi in zip(x, y):
        if with_predict:
            gp.predict(0.02)
        gp.update(xi, yi)
    z_test = rng.uniform(-1.5, 1.5, size=(25, 3))
    mean, var_sor, var_dtc = _batch_dtc(gp, x, y, z_test)
    np.testing.assert_allclose(gp.mean(z_test), mean, atol=1e-8, rtol=0)
    np.testing.assert_allclose(gp.variance(z_test, dtc=False), var_sor, atol=1e-8, rtol=0)
    np.testing.assert_allclose(gp.variance(z_test), var_dtc, atol=1e-8, rtol=0)
    # The data did something: the posterior is far from the prior.
    assert np.abs(mean).max() > 0.3
    assert np.all(var_dtc[:, 1] < 4.0) and var_dtc[:, 1].min() < 2.0


def test_prior_variance_per_output_at_the_3d_sizes():
    gp = SpatioTemporalGP()
    assert gp.centres.shape == (80, 13) and gp.mean_weights().shape == (80, 6)
    z = np.random.default_rng(1).uniform(-1.0, 1.0, size=(5, 13))
    np.testing.assert_allclose(gp.variance(z), np.tile([1.0, 1.0, 1.0, 4.0, 4.0, 4.0], (5, 1)), atol=1e-12)
    np.testing.assert_array_equal(gp.mean(z), np.zeros((5, 6)))


def test_matern32_transition_is_the_exact_discretisation():
    ell, dt = 0.7, 0.13
    lam = np.sqrt(3.0) / ell
    f = np.array([[0.0, 1.0], [-lam ** 2, -2.0 * lam]])
    a, q = matern32_transition(dt, ell)
    np.testing.assert_allclose(a, torch.linalg.matrix_exp(torch.from_numpy(f * dt)).numpy(), atol=1e-14)
    p_inf = np.diag([1.0, lam ** 2])
    np.testing.assert_allclose(f @ p_inf + p_inf @ f.T + np.diag([0.0, 4 * lam ** 3]), 0.0, atol=1e-12)
    np.testing.assert_allclose(q, p_inf - a @ p_inf @ a.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(q) > 0.0)


def test_predict_is_the_kronecker_transition():
    cfg = StgpConfig(n_inducing=10, n_inputs=2, output_variances=(1.0, 4.0), temporal_length_scale_s=0.7)
    gp = SpatioTemporalGP(cfg)
    rng = np.random.default_rng(2)
    for _ in range(5):
        gp.step(0.05, rng.uniform(-1, 1, 2), rng.normal(size=2))
    u = gp.centres
    r_uu = rbf(u, u, cfg.length_scale) + cfg.jitter * np.eye(10)
    z = rng.uniform(-1, 1, size=(4, 2))
    # Dense reference of one prediction: mean A m, covariance A P A^T + sigma^2 Q_t (x) R_UU.
    a, q = matern32_transition(0.13, 0.7)
    a_full = np.kron(a, np.eye(10))
    h = rbf(z, u, cfg.length_scale) @ np.linalg.inv(r_uu)
    state = gp._mean.copy()
    covs = gp._cov.copy()
    gp.predict(0.13)
    np.testing.assert_allclose(gp.mean(z), h @ (a_full @ state)[:10], atol=1e-12)
    for g, var in enumerate((1.0, 4.0)):
        p = a_full @ covs[g] @ a_full.T + var * np.kron(q, r_uu)
        np.testing.assert_allclose(gp.variance(z, dtc=False)[:, g], np.einsum('ij,jk,ik->i', h, p[:10, :10], h),
                                   atol=1e-10)


def _fed_at_one_point(ell_t: float):
    cfg = StgpConfig(n_inducing=12, n_inputs=1, output_variances=(1.0,), temporal_length_scale_s=ell_t)
    gp = SpatioTemporalGP(cfg)
    z0 = np.array([0.2])
    for _ in range(100):
        gp.step(0.02, z0, np.array([1.5]))
    return gp, z0[None]


def test_short_temporal_length_scale_forgets_after_the_data_stops():
    gp, z0 = _fed_at_one_point(0.5)
    static, _ = _fed_at_one_point(1e7)
    mean0, var0 = gp.mean(z0)[0, 0], gp.variance(z0)[0, 0]
    static_mean0 = static.mean(z0)[0, 0]
    assert mean0 > 1.2 and var0 < 0.1
    means, variances = [mean0], [var0]
    for _ in range(5):
        for _ in range(50):                                      # 1 s without data
            gp.predict(0.02)
            static.predict(0.02)
        means.append(gp.mean(z0)[0, 0])
        variances.append(gp.variance(z0)[0, 0])
    assert abs(means[-1]) < 0.02 * mean0                       # the mean has decayed ...
    assert variances[-1] == pytest.approx(1.0, abs=1e-3)       # ... and the variance is back at the prior
    assert np.all(np.diff(variances) > 0.0)
    # The static GP keeps what it learnt.
    assert static.mean(z0)[0, 0] == pytest.approx(static_mean0, rel=1e-6)
    assert static.variance(z0)[0, 0] < 0.1


def test_tracks_a_slowly_varying_function_better_than_a_static_gp():
    rng = np.random.default_rng(5)
    dt, n = 0.02, 2000                                           # 40 s at 50 Hz

    def truth(z, t):
        return 0.8 * np.sin(2 * np.pi * t / 20.0) + 0.4 * z[..., 0] - 0.3 * z[..., 1] ** 2

    gps = {ell: SpatioTemporalGP(StgpConfig(n_inducing=16, n_inputs=2, output_variances=(1.0,),
                                            temporal_length_scale_s=ell, sobol_seed=1))
           for ell in (5.0, 1e7)}
    z = np.zeros(2)
    errors = {ell: [] for ell in gps}
    for i in range(n):
        t = i * dt
        z = np.clip(z + rng.normal(0.0, 0.1, size=2), -1.0, 1.0)   # a wandering input
        y = truth(z, t) + rng.normal(0.0, 0.3)
        for ell, gp in gps.items():
            gp.predict(dt)
            if i >= n // 3:                                      # one-step-ahead error, after a warm-up
                errors[ell].append(gp.mean(z)[0, 0] - truth(z, t))
            gp.update(z, np.array([y]))
    rmse = {ell: float(np.sqrt(np.mean(np.square(e)))) for ell, e in errors.items()}
    assert rmse[5.0] < 0.15
    assert rmse[5.0] < 0.4 * rmse[1e7]


def test_mean_weights_are_the_rbf_network_output_layer():
    gp = SpatioTemporalGP()                                      # the 3D sizes
    rng = np.random.default_rng(7)
    for _ in range(40):
        gp.step(0.02, rng.uniform(-1, 1, 13), rng.normal(size=6) * [1, 1, 1, 2, 2, 2])
    alpha, c, ell = gp.mean_weights(), gp.centres, gp.length_scale
    assert ell == 1.5
    z = rng.uniform(-1.2, 1.2, size=(20, 13))
    hidden = np.exp(-np.sum((z[:, None, :] - c[None, :, :]) ** 2, axis=2) / (2 * ell ** 2))
    np.testing.assert_allclose(hidden @ alpha, gp.mean(z), atol=1e-12, rtol=0)
    assert np.abs(gp.mean(z)).max() > 0.05
    # Weights travel as float32: the network with float32 centres and alpha stays within 1e-5.
    c32, a32 = c.astype(np.float32).astype(float), alpha.astype(np.float32).astype(float)
    hidden32 = np.exp(-np.sum((z[:, None, :] - c32[None, :, :]) ** 2, axis=2) / (2 * ell ** 2))
    np.testing.assert_allclose(hidden32 @ a32, gp.mean(z), atol=1e-5, rtol=0)
    # The Jacobian the MPC linearises with, against central differences of the RBF network.
    z0, eps = z[0], 1e-6
    fd = np.column_stack([(gp.mean(z0 + eps * e) - gp.mean(z0 - eps * e))[0] / (2 * eps) for e in np.eye(13)])
    np.testing.assert_allclose(gp.mean_jacobian(z0), fd, atol=1e-7)


def test_long_run_covariance_stays_symmetric_positive_and_bounded():
    gp = SpatioTemporalGP()
    rng = np.random.default_rng(8)
    centre = rng.uniform(-0.5, 0.5, 13)
    for _ in range(600):                                         # 12 s of data near one point
        gp.step(0.02, centre + rng.normal(0.0, 0.05, 13), rng.normal(size=6))
    for cov in gp._cov:
        np.testing.assert_array_equal(cov, cov.T)
        assert np.linalg.eigvalsh(cov).min() > -1e-10
    var = gp.variance(rng.uniform(-1, 1, size=(10, 13)))
    assert np.all(var > 0.0) and np.all(var <= np.array([1, 1, 1, 4, 4, 4]) + 1e-9)


def test_deterministic_and_seeded_grid():
    def run(seed: int) -> SpatioTemporalGP:
        gp = SpatioTemporalGP(StgpConfig(sobol_seed=seed))
        rng = np.random.default_rng(9)
        for _ in range(20):
            gp.step(0.02, rng.uniform(-1, 1, 13), rng.normal(size=6))
        return gp

    a, b, c = run(4), run(4), run(5)
    np.testing.assert_array_equal(a.centres, b.centres)
    np.testing.assert_array_equal(a.mean_weights(), b.mean_weights())
    z = np.linspace(-1, 1, 13)
    np.testing.assert_array_equal(a.variance(z), b.variance(z))
    assert not np.allclose(a.centres, c.centres)
    # The grid fills its box (one bound per input here).
    lo, hi = -np.arange(1.0, 3.0, 0.5), np.arange(1.0, 3.0, 0.5)
    u = SpatioTemporalGP(StgpConfig(n_inputs=4, input_low=tuple(lo), input_high=tuple(hi))).centres
    assert np.all(u >= lo) and np.all(u <= hi)
    assert np.all(u.max(axis=0) - u.min(axis=0) > 0.8 * (hi - lo))


def test_rejects_bad_shapes_and_settings():
    gp = SpatioTemporalGP()
    with pytest.raises(ValueError):
        gp.update(np.zeros(12), np.zeros(6))
    with pytest.raises(ValueError):
        gp.update(np.zeros(13), np.zeros(3))
    with pytest.raises(ValueError):
        gp.predict(-0.02)
    with pytest.raises(ValueError):
        StgpConfig(noise_variance=0.0)
    with pytest.raises(ValueError):
        StgpConfig(input_low=1.0, input_high=1.0)
