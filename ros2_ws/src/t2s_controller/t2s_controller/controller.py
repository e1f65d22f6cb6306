"""Controller core (ROS-free): the MPC of one method, its weights and their versions.

One :class:`Controller` per episode, used identically by the controller node and the ROS-free
reference loop. It owns the :class:`~t2s_controller.mpc.Mpc` built for the method (no residual for
``nominal``; the true stage disturbance for ``oracle``; the method's network otherwise), checks and
queues weight updates (:meth:`offer`), applies the queued ones before a solve (:meth:`solve`) and
says whether the updates due at a control step have arrived (:meth:`ready`, lockstep semantics of
Algorithm 1: see :func:`t2s_common.core.methods.required_versions`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from t2s_common.core.disturbance import Disturbance, DisturbanceConfig, make_disturbance_config
from t2s_common.core.methods import MethodConfig, load_method, required_versions
from t2s_common.core.model import PlantParams
from t2s_common.core.reference import Reference
from t2s_common.core.residual import (SET_NAMES, WeightSet, casadi_residual_jac_map,
                                      time_embedding_batch, validate_weight_set)
from t2s_controller.mpc import Mpc, MpcConfig, MpcResult


@dataclass(frozen=True)
class AppliedUpdate:
    """A weight set that :meth:`Controller.solve` started using."""

    set_name: str
    version: int
    step: int


class Controller:
    """MPC + weights of one method.

    Args:
        mpc_config: MPC settings.
        plant: the nominal plant (the model's parameters; the oracle adds the true deviations).
        method: method parameter set.
        task: reference task name.
        duration_s: episode length (for the references' period).
        oracle_disturbance: the true disturbance configuration (used only by the oracle).
    """

    def __init__(self, mpc_config: MpcConfig, plant: PlantParams, method: MethodConfig,
                 task: str, duration_s: float,
                 oracle_disturbance: DisturbanceConfig | None = None) -> None:
        self.method = method
        self.plant = plant
        self.reference = Reference(task, duration_s)
        spec = method.network
        stage_params = None
        if method.oracle:
            if oracle_disturbance is None:
                raise ValueError('the oracle method needs the true disturbance configuration')
            truth = Disturbance(oracle_disturbance, np.random.default_rng(0))

            def stage_params(tau: np.ndarray) -> np.ndarray:
                mass = plant.mass_kg * np.array([truth.mass_factor(t) for t in tau])
                return np.column_stack([truth.deterministic_array(tau), mass])
        if spec is None:
            self.mpc = Mpc(mpc_config, plant, self.reference.horizon, stage_params=stage_params)
            self._slices = {}
        else:
            embed = spec.embed_dim
            self.mpc = Mpc(mpc_config, plant, self.reference.horizon,
                           residual=casadi_residual_jac_map(spec, mpc_config.horizon_steps),
                           embedding=lambda t: time_embedding_batch(t, embed),
                           n_params=spec.n_params, stage_params=stage_params)
            self._slices = spec.set_slices()
        self.versions = {name: -1 for name in SET_NAMES} if spec is not None else {}
        self.trained_through = {name: -2 for name in SET_NAMES} if spec is not None else {}
        self._queued: dict[str, WeightSet] = {}

    # ------------------------------------------------------------------------------ weights
    @property
    def learns(self) -> bool:
        """Whether this method has a learned residual (and so expects weight updates)."""
        return self.method.network is not None

    def offer(self, ws: WeightSet) -> str | None:
        """Check a received weight set and queue it; returns None, or the reason it was rejected."""
        if not self.learns:
            return f'method {self.method.name} has no residual network'
        try:
            validate_weight_set(ws, self.method.network, expected_method=self.method.name)
        except ValueError as exc:
            return str(exc)
        newest = max(self.versions[ws.set_name],
                     self._queued[ws.set_name].version if ws.set_name in self._queued else -1)
        if ws.version <= newest:
            return (f'{ws.set_name} version {ws.version} is not newer than {newest} '
                    '(stale or repeated update)')
        self._queued[ws.set_name] = ws
        return None

    def ready(self, step: int) -> bool:
        """Whether every update due before control ``step`` is applied or queued (lockstep)."""
        if not self.learns:
            return True
        need = required_versions(self.method, step)
        for name, version in need.items():
            have = self._queued[name].version if name in self._queued else self.versions[name]
            if have < version:
                return False
        return True

    def apply_queued(self) -> list[AppliedUpdate]:
        """Copy the queued weight sets into the MPC (numbers only, no rebuild)."""
        applied = []
        for name in SET_NAMES:
            ws = self._queued.pop(name, None)
            if ws is None:
                continue
            self.mpc.set_weights(ws.data, start=self._slices[name].start)
            self.versions[name] = ws.version
            self.trained_through[name] = ws.step
            applied.append(AppliedUpdate(name, ws.version, ws.step))
        return applied

    def weights_age_steps(self, step: int) -> int:
        """Control steps since the newest data the weights in use were trained on (-1: no residual)."""
        if not self.learns:
            return -1
        newest = max(self.trained_through.values())
        return step - newest - 1

    # -------------------------------------------------------------------------------- solve
    def solve(self, x: np.ndarray, t_s: float) -> tuple[MpcResult, list[AppliedUpdate]]:
        """Apply queued weights, then one MPC step from state ``x`` (6,) at time ``t_s``."""
        applied = self.apply_queued()
        return self.mpc.solve(x, t_s), applied


def controller_from_params(params: Mapping[str, Any]) -> Controller:
    """Build the :class:`Controller` the controller node builds from its parameters.

    ``params`` has the node's parameter names (controller_node.PARAMS); NaN or None disturbance
    parameters mean the protocol's default. Used by the node and by ``replay.py --reproduce``.
    """
    method = load_method(params['method'])
    truth = None
    if method.oracle:
        overrides = {k: params.get(k) for k in ('amplitude', 'period_s', 'slope')}
        overrides = {k: (None if v is None or (isinstance(v, float) and math.isnan(v)) else v)
                     for k, v in overrides.items()}
        truth = make_disturbance_config(params['disturbance'], params['protocol'], **overrides)
    mpc_cfg = MpcConfig(horizon_steps=int(params['horizon_steps']),
                        horizon_s=float(params['horizon_s']), qp_solver=params['qp_solver'],
                        init_iterations=int(params['init_iterations']),
                        control_period_s=1.0 / float(params['control_rate_hz']))
    return Controller(mpc_cfg, PlantParams(), method, params['task'], float(params['duration_s']),
                      truth)
