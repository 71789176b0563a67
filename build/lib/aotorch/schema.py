"""Declaring config fields: a typed dataclass field with its allowed range, in one place.

A schema (a dataclass, one per Hydra config group, registered in the ConfigStore by :mod:`aotorch.config`) declares
each field once with :func:`bounded`, :func:`one_of` or :func:`described`; OmegaConf checks the types and rejects
unknown keys when Hydra composes, and :func:`validate` checks the declared ranges and the schema's own cross-group
``check(run)`` (a list of ``(field, message)`` for each violated constraint). Every error a user can make is a
:class:`ConfigError` whose one line names the field.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable


class ConfigError(ValueError):
    """A user-facing configuration error: one line, naming the field."""


@dataclass(frozen=True)
class Bounds:
    """lo <= value <= hi (an open end excludes the bound); None: unbounded on that side."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __str__(self) -> str:
        lo = "-inf" if self.lo is None else _fmt(self.lo)
        hi = "inf" if self.hi is None else _fmt(self.hi)
        return f"{'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"

    def contains(self, value: float) -> bool:
        if self.lo is not None and not (value > self.lo if self.lo_open else value >= self.lo):
            return False
        return self.hi is None or (value < self.hi if self.hi_open else value <= self.hi)


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e16 else f"{x:g}"


def bounded(default: Any, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
            hi_open: bool = False, doc: str = "", factory: Callable | None = None):
    """A numeric field (or list of numbers) whose values must lie in the given range; always finite."""
    meta = {"bounds": Bounds(lo, hi, lo_open, hi_open), "doc": doc}
    return field(default_factory=factory, metadata=meta) if factory else field(default=default, metadata=meta)


def one_of(default: Any, choices: tuple, doc: str = ""):
    """A field that takes one of ``choices`` (None is allowed only when the field is Optional)."""
    return field(default=default, metadata={"choices": tuple(choices), "doc": doc})


def described(default: Any = dataclasses.MISSING, doc: str = "", factory: Callable | None = None):
    """A field with no range beyond its type."""
    if factory:
        return field(default_factory=factory, metadata={"doc": doc})
    return field(default=default, metadata={"doc": doc})


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_value(name: str, value: Any, meta) -> None:
    bounds, choices = meta.get("bounds"), meta.get("choices")
    if choices is not None and value is not None and value not in choices:
        raise ConfigError(f"{name}: must be one of {', '.join(map(str, choices))}, got {value!r}")
    if bounds is None or value is None:
        return
    for v in value if isinstance(value, (list, tuple)) else [value]:
        if not _is_number(v) or not math.isfinite(v):
            raise ConfigError(f"{name}: must be a finite number in {bounds}, got {value!r}")
        if not bounds.contains(v):
            raise ConfigError(f"{name}: must be in {bounds}, got {value!r}")


def check_ranges(obj: Any, prefix: str = "") -> None:
    """Check every declared range and choice of the dataclass ``obj`` and its nested schemas.

    Raises ConfigError('<prefix>.<field>: <what is allowed>, got <value>') for the first violation.
    """
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}.{f.name}" if prefix else f.name
        if dataclasses.is_dataclass(value):
            check_ranges(value, name)
        else:
            _check_value(name, value, f.metadata)


def _check_constraints(obj: Any, run: Any) -> None:
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _check_constraints(value, run)
    check = getattr(obj, "check", None)
    if check is not None:
        for field_name, message in check(run):
            raise ConfigError(f"{field_name}: {message}")


def validate(run: Any) -> None:
    """Check the whole run config: every declared range (:func:`check_ranges`), then each schema's cross-group
    ``check(run)``, innermost first. Raises ConfigError naming the field."""
    check_ranges(run)
    _check_constraints(run, run)


def field_docs(schema: type) -> dict[str, str]:
    """{field: 'doc (range)'} of a schema class, for help texts."""
    out = {}
    for f in dataclasses.fields(schema):
        text = f.metadata.get("doc", "")
        if "bounds" in f.metadata:
            text += f" {f.metadata['bounds']}"
        if "choices" in f.metadata:
            text += f" ({' | '.join(map(str, f.metadata['choices']))})"
        out[f.name] = text.strip()
    return out
