"""The feature models (:mod:`t2s_common.core.features`) as CasADi expressions (the MPC's side).

The residual ``A phi(z)`` and its Jacobian dr/d[x, u] by hand: 'rff'
``A diag(-sqrt(2/D) sin(W z + b)) W S``, 'rbf' ``-(1/l^2) A diag(phi) (1 z^T - C) S`` (S: the
normalisation's diag(1 / input_scale), scattered into the columns of the feature inputs, the other
columns 0). Called through :mod:`t2s_common.core.network_casadi`'s functions, which take any kind.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from t2s_common.core.features import rff_scale
from t2s_common.core.network import NetworkSpec


def _unpack(spec: NetworkSpec, theta):
    """(first (D x n_z): W or the centres C, bias (D x 1) or None, A (n_out x D)) of ``theta``."""
    width, n_z, n_out = spec.hidden[0], spec.n_features, spec.n_out
    first = ca.reshape(theta[:width * n_z], n_z, width).T   # row-major (D, n_z)
    offset = width * n_z
    bias = None
    if spec.features == 'rff':
        bias = theta[offset:offset + width]
        offset += width
    out = ca.reshape(theta[offset:offset + n_out * width], width, n_out).T
    return first, bias, out


def _normalised(spec: NetworkSpec, z0, n: int):
    """z (n_z x n) of the [x, u] columns ``z0``."""
    offset = ca.DM(np.asarray(spec.input_offset))
    inv_scale = ca.DM(1.0 / np.asarray(spec.input_scale))
    sel = z0[list(spec.feature_inputs), :]
    if n == 1:
        return (sel - offset) * inv_scale
    return (sel - ca.repmat(offset, 1, n)) * ca.repmat(inv_scale, 1, n)


def _scatter(spec: NetworkSpec) -> ca.DM:
    """(n_z x (nx + nu)) selection with 1 / input_scale at (k, feature_inputs[k])."""
    p = np.zeros((spec.n_features, spec.n_xu))
    for k, (col, scale) in enumerate(zip(spec.feature_inputs, spec.input_scale)):
        p[k, col] = 1.0 / scale
    return ca.sparsify(ca.DM(p))


def _features(spec: NetworkSpec, first, bias, z, n: int):
    """(phi (D x n), the rff pre-activations (D x n) or None)."""
    width = spec.hidden[0]
    if spec.features == 'rff':
        pre = ca.mtimes(first, z) + (bias if n == 1 else ca.repmat(bias, 1, n))
        return rff_scale(spec) * ca.cos(pre), pre
    d2 = (ca.repmat(ca.sum1(z * z), width, 1) - 2.0 * ca.mtimes(first, z)
          + ca.repmat(ca.sum2(first * first), 1, n))
    return ca.exp(-0.5 / spec.length_scale ** 2 * d2), None


def residual_and_jacobian(spec: NetworkSpec, x, u, theta, n: int):
    """(R (n_out x n), J (n_out x (nx + nu) n), stage k in columns m k .. m k + m - 1) of the
    stage columns ``x`` (nx x n), ``u`` (nu x n).
    """
    first, bias, out = _unpack(spec, theta)
    z = _normalised(spec, ca.vertcat(x, u), n)
    phi, pre = _features(spec, first, bias, z, n)
    r = ca.mtimes(out, phi)
    n_out, n_xu, n_z = spec.n_out, spec.n_xu, spec.n_features
    rows = [k for k in range(n) for _ in range(n_out)]        # stage index of each stacked row
    stacked = ca.repmat(out, n, 1)                             # (n_out n x D), block k = A
    if spec.features == 'rff':
        dphi = (-rff_scale(spec) * ca.sin(pre)).T              # (n x D), row = stage
        jz = ca.mtimes(stacked * dphi[rows, :], first)         # (n_out n x n_z)
    else:
        g = stacked * phi.T[rows, :]                           # A diag(phi_k), stacked
        rk = ca.sum2(g)                                        # A phi_k, stacked (n_out n x 1)
        jz = (-1.0 / spec.length_scale ** 2) * (
            ca.repmat(rk, 1, n_z) * z.T[rows, :] - ca.mtimes(g, first))
    g = ca.mtimes(jz, _scatter(spec))                          # vertcat(J_0..J_{n-1})
    g = ca.reshape(g, n_out, n_xu * n)                         # column j = stage j % n, input j // n
    perm = [stage + n * col for stage in range(n) for col in range(n_xu)]
    return r, g[:, perm]


def residual(spec: NetworkSpec, x, u, theta):
    """r (n_out x 1) of one stage."""
    first, bias, out = _unpack(spec, theta)
    phi, _ = _features(spec, first, bias, _normalised(spec, ca.vertcat(x, u), 1), 1)
    return ca.mtimes(out, phi)
