"""The controller core built from flat parameters (ROS-free), as the controller node builds it.

:func:`controller_from_params` makes a :class:`~t2s_controller.controller.Controller` from the
controller node's parameter names (the node, ``replay.py --reproduce``, the benchmarks);
:func:`mpc_config_for` an :class:`~t2s_controller.mpc.MpcConfig` from a plant's defaults;
:func:`safety_config_from_params` the :class:`~t2s_controller.safety.SafetyConfig` of the gate's
parameters.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

from t2s_common.core.methods import load_method
from t2s_common.plants import Plant, PlantLike, as_plant, get_plant
from t2s_controller.controller import Controller
from t2s_controller.mpc import MpcConfig
from t2s_controller.safety import SafetyConfig


def mpc_config_for(plant: Plant, **overrides: Any) -> MpcConfig:
    """:class:`MpcConfig` with the plant's default weights (``plant.mpc_defaults``), overridden
    by ``overrides`` (any MpcConfig field).
    """
    return MpcConfig(**{**as_plant(plant).mpc_defaults, **overrides})


def _weights(text: Any, n: int, name: str) -> tuple[float, ...] | None:
    """Weights of a parameter: '' / None -> None (the plant's), else n comma-separated numbers."""
    if text is None or (isinstance(text, str) and not text.strip()):
        return None
    values = tuple(float(v) for v in str(text).split(',')) if isinstance(text, str) \
        else tuple(float(v) for v in text)
    if len(values) != n:
        raise ValueError(f'{name} needs {n} weights for this plant, got {len(values)}: {text!r}')
    return values


def _bound(params: Mapping[str, Any], name: str, default: float) -> float:
    value = params.get(name)
    return default if value is None or (isinstance(value, float) and math.isnan(value)) \
        else float(value)


def controller_from_params(params: Mapping[str, Any],
                           plant: PlantLike = None) -> Controller:
    """Build the :class:`Controller` the controller node builds from its parameters.

    ``params`` has the node's parameter names
    (:data:`~t2s_controller.controller_node_params.PARAMS`): ``plant`` (default ``planar``),
    ``measurement_delay_steps`` (default 0), ``q_diag``/``r_diag`` (''/missing: the plant's
    defaults), NaN or None disturbance parameters mean the protocol's default. ``plant``
    (default: the plant named by ``params['plant']`` with the thrust bounds
    ``thrust_min_n``/``thrust_max_n`` of ``params`` where given and not NaN) is the model's plant.
    Used by the node and by ``replay.py --reproduce``.
    """
    if plant is None:
        base = get_plant(params.get('plant') or 'planar')
        lo = _bound(params, 'thrust_min_n', float(base.params.thrust_min_n))
        hi = _bound(params, 'thrust_max_n', float(base.params.thrust_max_n))
        plant = dataclasses.replace(base, params=dataclasses.replace(
            base.params, thrust_min_n=lo, thrust_max_n=hi))
    plant = as_plant(plant)
    method = load_method(params['method'], plant=plant)  # the network of the plant's sizes
    truth = plant.oracle_truth(params) if method.oracle else None
    safety = safety_config_from_params(params)
    weights = {name: w for name, n in (('q_diag', plant.nx), ('r_diag', plant.nu))
               if (w := _weights(params.get(name), n, name)) is not None}
    mpc_cfg = mpc_config_for(plant, horizon_steps=int(params['horizon_steps']),
                             horizon_s=float(params['horizon_s']), qp_solver=params['qp_solver'],
                             init_iterations=int(params['init_iterations']),
                             control_period_s=1.0 / float(params['control_rate_hz']), **weights)
    return Controller(mpc_cfg, plant, method, params['task'], float(params['duration_s']), truth,
                      safety, int(params.get('measurement_delay_steps', 0)))


#: Controller parameter name -> :class:`SafetyConfig` field.
SAFETY_PARAM_FIELDS = {
    'safety_gate': 'enabled', 'gate_max_linear_mps2': 'max_linear_mps2',
    'gate_max_angular_radps2': 'max_angular_radps2', 'gate_margin_mps2': 'margin_mps2',
    'gate_margin_ratio': 'margin_ratio', 'gate_window': 'window',
    'gate_min_samples': 'min_samples', 'gate_max_version_jump': 'max_version_jump',
    'fallback_qp_failures': 'fallback_qp_failures',
    'fallback_error_growth_m': 'fallback_error_growth_m', 'fallback_enabled': 'fallback',
}


def safety_config_from_params(params: Mapping[str, Any]) -> SafetyConfig:
    """:class:`SafetyConfig` of the controller parameters (:data:`SAFETY_PARAM_FIELDS`; a missing
    one keeps its default).
    """
    return SafetyConfig(**{field: params[name] for name, field in SAFETY_PARAM_FIELDS.items()
                           if name in params})
