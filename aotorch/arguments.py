"""Argument checks of the physics components: an :class:`ArgumentError` that names the argument.

Arguments are named like the config fields they come from (``directions``, ``cache_dir``, ``ar1``, ...), so the
app turns an error into '<group>.<field>: ...' by reading ``argument`` (:func:`aotorch.run.arguments_of`).
"""
from __future__ import annotations

import math
from numbers import Integral, Real


class ArgumentError(ValueError):
    """A ValueError about one argument: ``argument`` (its name) and ``detail`` (what is allowed, what was given);
    str() is '<argument> <detail>'."""

    def __init__(self, argument: str, detail: str):
        super().__init__(f"{argument} {detail}")
        self.argument, self.detail = argument, detail


def positive(name: str, value) -> float:
    """``value`` as a float; ArgumentError unless it is a positive finite number."""
    if not isinstance(value, Real) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise ArgumentError(name, f"must be a positive finite number, got {value!r}")
    return float(value)


def non_negative(name: str, value) -> float:
    """``value`` as a float; ArgumentError unless it is a finite number >= 0."""
    if not isinstance(value, Real) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
        raise ArgumentError(name, f"must be a finite number >= 0, got {value!r}")
    return float(value)


def integer(name: str, value, minimum: int) -> int:
    """``value`` as an int; ArgumentError unless it is an integer >= ``minimum``."""
    if not isinstance(value, Integral) or isinstance(value, bool) or value < minimum:
        raise ArgumentError(name, f"must be an integer >= {minimum}, got {value!r}")
    return int(value)
