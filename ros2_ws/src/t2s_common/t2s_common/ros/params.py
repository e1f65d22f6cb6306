"""Declaring node parameters from one table: default, description and a range check per name.

A node lists its parameters as :class:`ParamSpec` rows; :func:`declare` declares all of them with
their descriptions, :func:`read` reads the values (defaults overridden by ``--params-file`` /
``-p`` / the parameter services), validates each and raises :class:`ParameterError` naming the
offending parameter. The same table is what the
tests compare with the node's ``config/<node>.yaml``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException

from t2s_common.plants import as_plant


class ParameterError(ValueError):
    """A parameter value that a node refuses to start with."""


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter."""

    name: str
    default: Any
    description: str
    check: Callable[[Any], str | None] | None = None
    """Returns None if the value is acceptable, else the reason it is not."""


def one_of(*choices: str) -> Callable[[Any], str | None]:
    """Check: value is one of ``choices``."""
    return lambda v: None if v in choices else f'must be one of {", ".join(choices)}'


def positive(v: Any) -> str | None:
    """Check: a finite number > 0."""
    return None if isinstance(v, (int, float)) and math.isfinite(v) and v > 0 else 'must be > 0'


def non_negative(v: Any) -> str | None:
    """Check: a finite number >= 0."""
    return None if isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 else 'must be >= 0'


def number_list(v: Any) -> str | None:
    """Check: '' or comma-separated non-negative numbers (a vector parameter, '' = its default)."""
    if not isinstance(v, str):
        return 'must be a string'
    try:
        values = [float(w) for w in v.split(',')] if v.strip() else []
    except ValueError:
        return 'must be empty or comma-separated numbers'
    return None if all(w >= 0 for w in values) else 'must be non-negative'


def nan_or(check: Callable[[Any], str | None]) -> Callable[[Any], str | None]:
    """Check: NaN (meaning "the protocol's default") or passes ``check``."""
    return lambda v: None if isinstance(v, float) and math.isnan(v) else check(v)


def declare(node, specs: Sequence[ParamSpec]) -> None:
    """Declare ``specs`` on ``node`` with their descriptions (values from ``--params-file`` / ``-p``
    replace the defaults); a value of the wrong type raises :class:`ParameterError` naming it.
    """
    for spec in specs:
        try:
            node.declare_parameter(spec.name, spec.default,
                                   ParameterDescriptor(description=spec.description))
        except InvalidParameterTypeException as exc:
            raise ParameterError(f'parameter {spec.name!r} has the wrong type: expected '
                                 f'{type(spec.default).__name__} like the default '
                                 f'{spec.default!r} ({exc})') from None


def read(node, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """The current values of ``specs`` on ``node``, validated: {name: value}."""
    values = {spec.name: node.get_parameter(spec.name).value for spec in specs}
    validate(specs, values)
    return values


def validate(specs: Sequence[ParamSpec], values: dict[str, Any]) -> None:
    """Raise :class:`ParameterError` for the first value its spec's check rejects."""
    for spec in specs:
        if spec.check is not None:
            reason = spec.check(values[spec.name])
            if reason:
                raise ParameterError(f'parameter {spec.name!r} = {values[spec.name]!r} {reason}')


def thrust_bound_specs(what: str) -> tuple[ParamSpec, ParamSpec]:
    """``thrust_min_n`` / ``thrust_max_n`` rows (defaults: the input bounds of the default plant,
    :func:`~t2s_common.plants.as_plant` of None); ``what`` says whose bounds they are (the plant's,
    the model's).
    """
    nominal = as_plant(None)
    return (ParamSpec('thrust_min_n', float(nominal.u_min[0]), f'lower bound of each side\'s thrust '
                      f'(N), {what}', non_negative),
            ParamSpec('thrust_max_n', float(nominal.u_max[0]), f'upper bound of each side\'s thrust '
                      f'(N), {what}', positive))


def thrust_bounds(values: dict[str, Any], u_min: float, u_max: float) -> tuple[float, float]:
    """A node's ``thrust_min_n``/``thrust_max_n`` parameters, NaN meaning the plant's bound
    (``u_min``, ``u_max``, N).

    Raises :class:`ParameterError` naming both when they are inconsistent (not 0 <= min < max).
    """
    lo, hi = float(values['thrust_min_n']), float(values['thrust_max_n'])
    lo, hi = (u_min if math.isnan(lo) else lo), (u_max if math.isnan(hi) else hi)
    if not 0.0 <= lo < hi:
        raise ParameterError(f"parameter 'thrust_min_n' = {lo!r} must be below parameter "
                             f"'thrust_max_n' = {hi!r}")
    return lo, hi


def defaults(specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """{name: default} of a parameter table (what config/<node>.yaml must contain)."""
    return {s.name: s.default for s in specs}
