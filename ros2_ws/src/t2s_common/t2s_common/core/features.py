"""The feature models' fixed hidden layer in NumPy (the safety gate's side).

A feature model (:attr:`NetworkSpec.features` 'rff' or 'rbf') maps the network input rows to
``D = hidden[0]`` features of ``z = (input[feature_inputs] - input_offset) / input_scale``:

* 'rff': ``phi_j(z) = sqrt(2/D) cos(w_j . z + b_j)``, random Fourier features of the Gaussian kernel
  of length scale l (w_j ~ N(0, I / l^2), b_j ~ U(0, 2 pi) drawn at initialisation);
* 'rbf': ``phi_j(z) = exp(-|z - c_j|^2 / (2 l^2))``, Gaussian radial basis functions at the centres c_j.

The residual is ``A phi(z)`` with the output weights A (n_out, D), the fast set; the features'
parameters (w, b or c) are the slow set and never trained. The same map is built by
:mod:`t2s_common.core.network_torch` (learner) and :mod:`t2s_common.core.features_casadi` (MPC).
"""
from __future__ import annotations

import math

import numpy as np

from t2s_common.core.network import NetworkSpec


def normalised_inputs(spec: NetworkSpec, inputs: np.ndarray) -> np.ndarray:
    """``z = (inputs[:, feature_inputs] - input_offset) / input_scale`` of network input rows
    (n, input_dim): shape (n, n_z).
    """
    rows = np.atleast_2d(np.asarray(inputs, dtype=float))
    return (rows[:, list(spec.feature_inputs)] - np.asarray(spec.input_offset)) \
        / np.asarray(spec.input_scale)


def rff_scale(spec: NetworkSpec) -> float:
    """The factor sqrt(2 / D) of the random Fourier features."""
    return math.sqrt(2.0 / spec.hidden[0])


def feature_map(spec: NetworkSpec, theta: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Features phi (n, D) of the feature model ``spec`` with weights ``theta`` (n_params,) at the
    network input rows ``inputs`` (n, input_dim).
    """
    z = normalised_inputs(spec, inputs)
    width, n_z = spec.hidden[0], spec.n_features
    first = np.asarray(theta[:width * n_z], dtype=float).reshape(width, n_z)
    if spec.features == 'rff':
        bias = np.asarray(theta[width * n_z:width * (n_z + 1)], dtype=float)
        return rff_scale(spec) * np.cos(z @ first.T + bias)
    if spec.features == 'rbf':
        d2 = np.square(z[:, None, :] - first[None, :, :]).sum(axis=2)
        return np.exp(-0.5 * d2 / spec.length_scale ** 2)
    raise ValueError(f'{spec.features!r} is not a feature model')
