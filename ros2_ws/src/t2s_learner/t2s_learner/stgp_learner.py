"""The stgp trainer (ROS-free): a :class:`~t2s_learner.stgp.SpatioTemporalGP` behind the learner's verbs.

The method's network is an 'rbf' feature model (:class:`~t2s_common.core.network.NetworkSpec`):
its centres (the slow set) are the GP's inducing inputs, fixed at version 0, and its output layer
(the fast set) is the GP's posterior mean weights alpha^T. :meth:`StgpLearner.add_transition`
forms the sample's target (the method's), its normalised feature inputs z (the network's
``feature_inputs``, ``input_offset``, ``input_scale``) and runs one GP transition: predict over the
time since the previous sample, update with (z, target). :meth:`StgpLearner.update` publishes the
fast set after every sample a schedule is due on. The GP's settings are the method's ``gp``
(:attr:`~t2s_common.core.methods.MethodConfig.gp`); the network gives M (``hidden[0]``), the input
size and the spatial length scale.
"""
from __future__ import annotations

import math
import time

import numpy as np

from t2s_common.core.features import normalised_inputs
from t2s_common.core.network import SET_NAMES, NetworkSpec, network_input
from t2s_common.core.weights import WeightSet
from t2s_common.plants import PlantLike, as_plant
from t2s_learner.buffers import SampleBuffer
from t2s_learner.learner import LearnerConfig, WeightUpdate, sample_target
from t2s_learner.learner_state import LearnerState
from t2s_learner.stgp import SpatioTemporalGP, StgpConfig


class StgpLearner(LearnerState):
    """Samples, the spatio-temporal GP and its published RBF network of one stgp method.

    Args:
        config: the learner's settings (its method's network: 'rbf', of the plant's sizes).
        plant: the vehicle (:func:`~t2s_common.plants.as_plant`).
    """

    def __init__(self, config: LearnerConfig, plant: PlantLike = None) -> None:
        self._config = config
        self._plant = as_plant(plant)
        self._method = config.method
        spec = config.method.network
        n_target = len(self._plant.residual_idx)
        if spec is None or spec.features != 'rbf':
            raise ValueError(f'method {self._method.name!r}: the stgp trainer needs an rbf network')
        if (spec.nx, spec.nu, spec.n_out) != (self._plant.nx, self._plant.nu, n_target):
            raise ValueError(f'the network of method {self._method.name!r} does not have the sizes of '
                             f'plant {self._plant.name!r}: load it with load_method(name, plant=...)')
        self._spec: NetworkSpec = spec
        gp_config = StgpConfig(n_inducing=spec.hidden[0], n_inputs=spec.n_features,
                               length_scale=spec.length_scale, **dict(self._method.gp))
        if gp_config.n_outputs != n_target:
            raise ValueError(f'method {self._method.name!r}: gp.output_variances has '
                             f'{gp_config.n_outputs} entries, plant {self._plant.name!r} has {n_target} outputs')
        self._gp = SpatioTemporalGP(gp_config)
        self._buffer = SampleBuffer(config.buffer_capacity, nx=self._plant.nx, nu=self._plant.nu,
                                    n_target=n_target)
        self._versions = {s: 0 for s in SET_NAMES}
        self._t_last: float | None = None
        self._z_last: np.ndarray | None = None
        self._innovation = (math.nan, math.nan)
        self._step_ms = 0.0

    # --- accessors (config, spec, plant, buffer, n_samples, versions: LearnerState) ---------
    @property
    def gp(self) -> SpatioTemporalGP:
        """The GP (treat as read-only outside the learner)."""
        return self._gp

    def flat_params(self) -> np.ndarray:
        """theta (n_params,) float32 of the rbf network: the centres (M, n_z), then alpha^T (n_out, M)."""
        return np.concatenate([self._gp.centres.reshape(-1),
                               self._gp.mean_weights().T.reshape(-1)]).astype(np.float32)

    def predict(self, x: np.ndarray, u: np.ndarray, t_s: np.ndarray | float) -> np.ndarray:
        """Posterior mean of the residual at (n, nx) states and (n, nu) inputs: (n, n_out) (or (n_out,))."""
        mean = self._gp.mean(self._z(x, u, t_s))
        return mean[0] if np.ndim(x) == 1 else mean

    def _z(self, x: np.ndarray, u: np.ndarray, t_s) -> np.ndarray:
        return normalised_inputs(self._spec, network_input(x, u, t_s, self._spec))

    # --- verbs -------------------------------------------------------------------------------
    def initial_weight_sets(self, step: int = -1) -> list[WeightSet]:
        """Version-0 weight sets of both sets, fast first (the prior: alpha = 0)."""
        flat = self.flat_params()
        return [WeightSet.from_params(self._spec, s, flat, 0, step, self._method.name) for s in SET_NAMES]

    def add_transition(self, x_i: np.ndarray, u_i: np.ndarray, x_next: np.ndarray, t_i: float) -> int:
        """Insert sample (x_i (nx,), u_i (nu,), x_{i+1} (nx,)) observed at t_i (s) and condition the
        GP on it; returns its index i.

        Raises:
            ValueError: on wrong shapes, non-finite values or a time before the previous sample's.
        """
        nx, nu = self._plant.nx, self._plant.nu
        x_i = np.asarray(x_i, dtype=float).reshape(-1)
        u_i = np.asarray(u_i, dtype=float).reshape(-1)
        x_next = np.asarray(x_next, dtype=float).reshape(-1)
        if x_i.size != nx or x_next.size != nx or u_i.size != nu:
            raise ValueError(f'transition needs x_i ({nx},), u_i ({nu},), x_next ({nx},); '
                             f'got {x_i.size}, {u_i.size}, {x_next.size}')
        target = sample_target(x_i, u_i, x_next, self._config.dt_s, self._plant, self._config.target)
        if not (np.all(np.isfinite(x_i)) and np.all(np.isfinite(u_i)) and np.all(np.isfinite(target))
                and math.isfinite(t_i)):
            raise ValueError('transition has non-finite values; not inserted')
        if self._t_last is not None and t_i < self._t_last:
            raise ValueError(f'sample at t = {t_i} s is older than the previous one ({self._t_last} s)')
        t0 = time.perf_counter()
        z = self._z(x_i, u_i, t_i)[0]
        self._gp.predict(0.0 if self._t_last is None else float(t_i) - self._t_last)
        before = float(np.sum(np.square(self._gp.mean(z)[0] - target)))
        self._gp.update(z, target)
        after = float(np.sum(np.square(self._gp.mean(z)[0] - target)))
        self._step_ms = 1e3 * (time.perf_counter() - t0)
        self._t_last, self._z_last, self._innovation = float(t_i), z, (before, after)
        return self._buffer.add(x_i, u_i, float(t_i), target)

    def update(self, i: int, step: int | None = None) -> list[WeightUpdate]:
        """Publish the GP's mean weights for each schedule due after sample ``i`` (the newest).

        The update's ``loss_before`` and ``loss_after`` are the newest sample's squared error before
        and after the GP was conditioned on it, ``compute_ms`` that GP transition plus the weight
        extraction, and ``variance`` the GP's posterior variance (per output) at its input.
        """
        if i != self._buffer.n_added - 1:
            raise ValueError(f'update({i}) must follow the insertion of sample {i}; the newest sample '
                             f'is {self._buffer.n_added - 1}')
        step = i if step is None else int(step)
        out = []
        for schedule in self._method.schedules:
            if not schedule.is_due(step):
                continue
            t0 = time.perf_counter()
            flat = self.flat_params()
            sets = []
            for s in schedule.sets:
                self._versions[s] += 1
                sets.append(WeightSet.from_params(self._spec, s, flat, self._versions[s], i, self._method.name))
            variance = tuple(float(v) for v in self._gp.variance(self._z_last)[0])
            compute_ms = self._step_ms + 1e3 * (time.perf_counter() - t0)
            out.append(WeightUpdate(schedule, i, tuple(sets), self._innovation[0], self._innovation[1],
                                    compute_ms, 1, variance=variance))
        return out
