"""Argument checks of the physics components: a ValueError that names the argument (the app maps it to a field)."""
from __future__ import annotations

import math
from numbers import Integral, Real


def positive(name: str, value) -> float:
    """``value`` as a float; ValueError unless it is a positive finite number."""
    if not isinstance(value, Real) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def non_negative(name: str, value) -> float:
    """``value`` as a float; ValueError unless it is a finite number >= 0."""
    if not isinstance(value, Real) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def integer(name: str, value, minimum: int) -> int:
    """``value`` as an int; ValueError unless it is an integer >= ``minimum``."""
    if not isinstance(value, Integral) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)
