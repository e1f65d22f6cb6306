"""Spatio-temporal sparse GP of the residual, updated online by a Kalman filter (ROS-free, NumPy).

The residual's outputs (3D plant: the accelerations [v (3), w (3)]) are independent GPs over the
normalised input z (n_in,) and time t, each with the separable covariance

    k((z, t), (z', t')) = sigma_o^2 exp(-|z - z'|^2 / (2 l^2)) * k_M32(t - t'),

k_M32 the unit-variance Matern-3/2 kernel of length scale ``temporal_length_scale_s``. The spatial
part is approximated on M inducing inputs U (a scrambled, seeded Sobol grid in a box of the
normalised inputs); the temporal part is written as its state-space model, so the inducing values
f_U(t) (M,) and their rates df_U/dt form a linear Gaussian state s = [f_U, df_U/dt] (2M,) per
output:

* transition over dt (exact discretisation of the Matern-3/2 SDE): s' = (A_t (x) I_M) s + q,
  q ~ N(0, Q_t (x) K_UU), A_t = expm(F dt) (2 x 2), Q_t = Pinf - A_t Pinf A_t^T, Pinf = diag(1, lam^2),
  lam = sqrt(3) / temporal length scale, K_UU = sigma_o^2 (R_UU + jitter I) the spatial prior;
* measurement (the deterministic training conditional, DTC, also called the projected process):
  y = h(z) f_U + e, h(z) = r(z, U) (R_UU + jitter I)^{-1}, e ~ N(0, noise_variance); r is the
  unit-variance RBF. There is no FITC-style diagonal correction in the noise.

One transition costs a fixed O(M^2) per covariance group (block arithmetic on the 2 x 2 structure
of A_t (x) I_M, then a symmetric rank-one downdate), independent of how much data has been seen. The
Kalman covariance does not depend on the targets, so outputs with equal prior variance (and the
shared noise variance) share one covariance: two groups on the 3D plant (translational, angular).

The posterior mean is an RBF network: mean_o(z) = sum_j alpha_jo exp(-|z - U_j|^2 / (2 l^2)) with
centres U and alpha = (R_UU + jitter I)^{-1} E[f_U] (:meth:`SpatioTemporalGP.mean_weights`); that
is all the MPC needs. The variance is for logging.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class StgpConfig:
    """Settings of :class:`SpatioTemporalGP` (defaults: the 3D plant's sizes)."""

    n_inducing: int = 80
    """M, the number of inducing inputs."""
    n_inputs: int = 13
    """n_in, the size of the normalised input z."""
    length_scale: float = 1.5
    """Spatial RBF length scale l (normalised input units), shared by all inputs and outputs."""
    temporal_length_scale_s: float = 5.0
    """Matern-3/2 length scale in time (s); large: the residual is nearly static."""
    output_variances: tuple[float, ...] = (1.0, 1.0, 1.0, 4.0, 4.0, 4.0)
    """Prior variance sigma_o^2 of each output (its length is n_out; 3D: [v (3), w (3)],
    (m/s^2)^2 and (rad/s^2)^2)."""
    noise_variance: float = 0.36
    """Variance of the target noise, the same for every output."""
    sobol_seed: int = 0
    """Seed of the scrambled Sobol grid of the inducing inputs."""
    input_low: float | tuple[float, ...] = -1.0
    """Lower corner of the box the grid covers (a scalar for every input, or one per input)."""
    input_high: float | tuple[float, ...] = 1.0
    """Upper corner of that box."""
    jitter: float = 1e-6
    """Added to the diagonal of the unit-variance R_UU before its Cholesky factorisation."""

    def __post_init__(self) -> None:
        if self.n_inducing < 1 or self.n_inputs < 1:
            raise ValueError('n_inducing and n_inputs must be positive')
        if min(self.length_scale, self.temporal_length_scale_s, self.noise_variance) <= 0.0:
            raise ValueError('length scales and noise_variance must be positive')
        if not self.output_variances or min(self.output_variances) <= 0.0:
            raise ValueError('output_variances must be a non-empty tuple of positive values')
        lo, hi = self.box()
        if np.any(hi <= lo):
            raise ValueError('input_high must exceed input_low in every input')

    @property
    def n_outputs(self) -> int:
        return len(self.output_variances)

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)``, each (n_inputs,): the box of the inducing grid."""
        lo = np.broadcast_to(np.asarray(self.input_low, dtype=float), (self.n_inputs,)).copy()
        hi = np.broadcast_to(np.asarray(self.input_high, dtype=float), (self.n_inputs,)).copy()
        return lo, hi


def sobol_grid(n: int, low: np.ndarray, high: np.ndarray, seed: int) -> np.ndarray:
    """n points (n, d) of a scrambled Sobol sequence (seeded, deterministic) in the box [low, high]."""
    low = np.asarray(low, dtype=float)
    high = np.asarray(high, dtype=float)
    engine = torch.quasirandom.SobolEngine(dimension=low.size, scramble=True, seed=seed)
    unit = engine.draw(n, dtype=torch.float64).numpy()
    return low + (high - low) * unit


def rbf(za: np.ndarray, zb: np.ndarray, length_scale: float) -> np.ndarray:
    """Unit-variance RBF exp(-|a - b|^2 / (2 l^2)) between the rows of za (n, d) and zb (m, d): (n, m)."""
    diff = np.atleast_2d(za)[:, None, :] - np.atleast_2d(zb)[None, :, :]
    return np.exp(np.einsum('ijk,ijk->ij', diff, diff) / (-2.0 * length_scale ** 2))


def matern32_transition(dt_s: float, length_scale_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation over dt_s of the unit-variance Matern-3/2 SDE with state [f, df/dt].

    Returns:
        ``(A, Q)``, each (2, 2): A = expm(F dt), F = [[0, 1], [-lam^2, -2 lam]], lam = sqrt(3) / l,
        and Q = Pinf - A Pinf A^T with the stationary covariance Pinf = diag(1, lam^2).
    """
    lam = math.sqrt(3.0) / length_scale_s
    e = math.exp(-lam * dt_s)
    a = e * np.array([[1.0 + lam * dt_s, dt_s],
                      [-lam * lam * dt_s, 1.0 - lam * dt_s]])
    p_inf = np.diag([1.0, lam * lam])
    q = p_inf - a @ p_inf @ a.T
    return a, 0.5 * (q + q.T)


class SpatioTemporalGP:
    """Online DTC sparse GP with a Matern-3/2 temporal prior on its inducing values.

    Usage per transition: :meth:`predict` over the time since the last one, then :meth:`update`
    with the normalised input z (n_in,) and the residual target y (n_out,). The state starts at the
    stationary prior (mean 0). Deterministic: no randomness beyond the seeded Sobol grid.
    """

    def __init__(self, config: StgpConfig | None = None) -> None:
        self.config = config or StgpConfig()
        cfg = self.config
        m = cfg.n_inducing
        lo, hi = cfg.box()
        self._centres = sobol_grid(m, lo, hi, cfg.sobol_seed)
        r_uu = rbf(self._centres, self._centres, cfg.length_scale)
        self._r_uu = 0.5 * (r_uu + r_uu.T) + cfg.jitter * np.eye(m)
        chol = torch.linalg.cholesky(torch.from_numpy(self._r_uu))
        #: L^{-1}, L the Cholesky factor of R_UU + jitter I (by a triangular solve; cond(L) is the
        #: square root of cond(R_UU)). (R_UU + jitter I)^{-1} b = L^{-T} (L^{-1} b).
        self._chol_inv = torch.linalg.solve_triangular(
            chol, torch.eye(m, dtype=chol.dtype), upper=False).numpy()
        variances = np.asarray(cfg.output_variances, dtype=float)
        unique = list(dict.fromkeys(variances.tolist()))
        #: Prior variance (G,) and output indices of each covariance group, in order of appearance.
        self._group_var = np.asarray(unique, dtype=float)
        self._group_idx = [np.flatnonzero(variances == v) for v in unique]
        self._cached_dt: float | None = None
        self._a_t = np.eye(2)
        self._q_blocks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.reset()

    # ------------------------------------------------------------------------------------------
    @property
    def centres(self) -> np.ndarray:
        """Inducing inputs U = the RBF network's centres (M, n_in), normalised input units."""
        return self._centres.copy()

    @property
    def length_scale(self) -> float:
        """Spatial length scale l of the RBF features (normalised input units)."""
        return self.config.length_scale

    @property
    def n_updates(self) -> int:
        """Number of :meth:`update` calls since the last :meth:`reset`."""
        return self._n_updates

    def reset(self) -> None:
        """Back to the stationary prior: mean 0, covariance sigma_o^2 (Pinf (x) R_UU) per group."""
        m = self.config.n_inducing
        lam = math.sqrt(3.0) / self.config.temporal_length_scale_s
        self._mean = np.zeros((2 * m, self.config.n_outputs))
        prior = np.kron(np.diag([1.0, lam * lam]), self._r_uu)
        #: Covariances (G, 2M, 2M) of the groups' states [f_U, df_U/dt].
        self._cov = self._group_var[:, None, None] * prior[None]
        self._n_updates = 0

    def features(self, z: np.ndarray) -> np.ndarray:
        """RBF features exp(-|z - U_j|^2 / (2 l^2)) of z (n, n_in) or (n_in,): (n, M)."""
        return rbf(np.asarray(z, dtype=float), self._centres, self.config.length_scale)

    def _solve_r(self, b: np.ndarray) -> np.ndarray:
        """(R_UU + jitter I)^{-1} b = L^{-T} (L^{-1} b) for b (M, k) or (M,)."""
        return self._chol_inv.T @ (self._chol_inv @ b)

    def _projection(self, z: np.ndarray) -> np.ndarray:
        """h(z) = r(z, U) (R_UU + jitter I)^{-1}: (n, M)."""
        return self._solve_r(self.features(z).T).T

    # ------------------------------------------------------------------------------------------
    def predict(self, dt_s: float) -> None:
        """Advance the state by dt_s (s) under the Matern-3/2 prior: m' = A m, P' = A P A^T + Q,
        A = A_t (x) I_M, Q = sigma_o^2 Q_t (x) R_UU.
        """
        if dt_s < 0.0:
            raise ValueError(f'dt_s must be non-negative, got {dt_s}')
        if dt_s == 0.0:
            return
        m = self.config.n_inducing
        if self._cached_dt != dt_s:
            self._a_t, q_t = matern32_transition(dt_s, self.config.temporal_length_scale_s)
            scaled = self._group_var[:, None, None] * self._r_uu[None]
            self._q_blocks = (q_t[0, 0] * scaled, q_t[0, 1] * scaled, q_t[1, 1] * scaled)
            self._cached_dt = dt_s
        (a00, a01), (a10, a11) = self._a_t
        q_ff, q_fd, q_dd = self._q_blocks
        mean_f, mean_d = self._mean[:m], self._mean[m:]
        self._mean = np.concatenate([a00 * mean_f + a01 * mean_d, a10 * mean_f + a11 * mean_d])
        # Block (i, j) of (A_t (x) I) P (A_t (x) I)^T is sum_kl a_ik a_jl P_kl, P_df = P_fd^T; every
        # diagonal block is a sum of symmetric terms, so P stays exactly symmetric.
        p = self._cov
        pff, pfd, pdd = p[:, :m, :m], p[:, :m, m:], p[:, m:, m:]
        pdf = pfd.transpose(0, 2, 1)
        sym = pfd + pdf
        new_ff = a00 * a00 * pff + a00 * a01 * sym + a01 * a01 * pdd + q_ff
        new_dd = a10 * a10 * pff + a10 * a11 * sym + a11 * a11 * pdd + q_dd
        new_fd = a00 * a10 * pff + a00 * a11 * pfd + a01 * a10 * pdf + a01 * a11 * pdd + q_fd
        p[:, :m, :m] = new_ff
        p[:, m:, m:] = new_dd
        p[:, :m, m:] = new_fd
        p[:, m:, :m] = new_fd.transpose(0, 2, 1)

    def update(self, z: np.ndarray, y: np.ndarray) -> None:
        """Condition on one target y (n_out,) observed at the normalised input z (n_in,), now.

        Each output's measurement is y_o = h(z) f_U,o + e (DTC). Every group's covariance gets the
        rank-one downdate P <- P - w w^T, w = P h^T / sqrt(S), S = h P h^T + noise: exactly
        symmetric as computed (w_i w_j = w_j w_i), and S >= noise > 0 bounds the gain.
        """
        z = np.asarray(z, dtype=float).reshape(-1)
        y = np.asarray(y, dtype=float).reshape(-1)
        if z.size != self.config.n_inputs or y.size != self.config.n_outputs:
            raise ValueError(f'z must be ({self.config.n_inputs},) and y ({self.config.n_outputs},), '
                             f'got {z.shape} and {y.shape}')
        m = self.config.n_inducing
        h = self._projection(z)[0]                               # (M,), acts on the f_U block
        g = h @ self._cov[:, :m, :]                              # P h^T per group (G, 2M), P symmetric
        s = g[:, :m] @ h + self.config.noise_variance            # innovation variance (G,)
        innovation = y - h @ self._mean[:m]                      # (n_out,)
        for k, idx in enumerate(self._group_idx):
            self._mean[:, idx] += np.outer(g[k] / s[k], innovation[idx])
        w = g / np.sqrt(s)[:, None]                              # g g^T / S = w w^T
        self._cov -= w[:, :, None] * w[:, None, :]
        self._n_updates += 1

    def step(self, dt_s: float, z: np.ndarray, y: np.ndarray) -> None:
        """One transition: :meth:`predict` over dt_s, then :meth:`update` with (z, y)."""
        self.predict(dt_s)
        self.update(z, y)

    # ------------------------------------------------------------------------------------------
    def mean_weights(self) -> np.ndarray:
        """alpha (M, n_out): the posterior mean at z is ``features(z) @ alpha``."""
        return self._solve_r(self._mean[:self.config.n_inducing])

    def mean(self, z: np.ndarray) -> np.ndarray:
        """Posterior mean of the residual at z (n, n_in) or (n_in,): (n, n_out)."""
        return self._projection(z) @ self._mean[:self.config.n_inducing]

    def mean_jacobian(self, z: np.ndarray) -> np.ndarray:
        """d mean / dz at one z (n_in,): (n_out, n_in), the linearisation the MPC uses per stage."""
        z = np.asarray(z, dtype=float).reshape(-1)
        phi = self.features(z)[0]                                # (M,)
        dphi = phi[:, None] * (self._centres - z) / self.config.length_scale ** 2
        return self.mean_weights().T @ dphi

    def variance(self, z: np.ndarray, dtc: bool = True) -> np.ndarray:
        """Posterior variance of the latent residual (no target noise) at z (n, n_in): (n, n_out).

        ``dtc=True``: the DTC predictive variance sigma_o^2 (1 - h r^T) + h P_ff h^T, which returns
        to the prior sigma_o^2 far from data; ``dtc=False``: the subset-of-regressors variance
        h P_ff h^T alone (the variance of the projected function).
        """
        m = self.config.n_inducing
        r = self.features(z)
        h = self._solve_r(r.T).T
        out = np.zeros((h.shape[0], self.config.n_outputs))
        for g, idx in enumerate(self._group_idx):
            v = np.einsum('ij,jk,ik->i', h, self._cov[g, :m, :m], h)
            if dtc:
                v = v + self._group_var[g] * (1.0 - np.einsum('ij,ij->i', h, r))
            out[:, idx] = v[:, None]
        return out
