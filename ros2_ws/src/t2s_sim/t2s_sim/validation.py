"""Checks of configuration fields: finite numbers and 3-vectors, with a ValueError naming the field."""
from __future__ import annotations

import math
import numbers
from typing import Any


def check_vector(owner: str, name: str, value: Any, size: int = 3, positive: bool = False,
                 non_negative: bool = False) -> tuple[float, ...]:
    """``value`` as a tuple of ``size`` finite floats (optionally all > 0 or >= 0)."""
    try:
        vec = tuple(float(v) for v in value)
    except TypeError as exc:
        raise ValueError(f'{owner}.{name} must be {size} numbers, got {value!r}') from exc
    if len(vec) != size or not all(math.isfinite(v) for v in vec):
        raise ValueError(f'{owner}.{name} must be {size} finite numbers, got {value!r}')
    if positive and not all(v > 0.0 for v in vec):
        raise ValueError(f'{owner}.{name} must be > 0, got {value!r}')
    if non_negative and not all(v >= 0.0 for v in vec):
        raise ValueError(f'{owner}.{name} must be >= 0, got {value!r}')
    return vec


def check_scalar(owner: str, name: str, value: Any, positive: bool = False,
                 non_negative: bool = False) -> None:
    """``value`` is a finite real number, not a bool (optionally > 0 or >= 0)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f'{owner}.{name} must be a finite number, got {value!r}')
    if positive and not value > 0.0:
        raise ValueError(f'{owner}.{name} must be > 0, got {value!r}')
    if non_negative and not value >= 0.0:
        raise ValueError(f'{owner}.{name} must be >= 0, got {value!r}')
