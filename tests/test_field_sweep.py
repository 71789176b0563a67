"""Every numeric config field against hostile values: NaN, inf, 0, a negative value, 1e300 and a string.

Each value must either run normally (a short in-process run on a small telescope, with a finite summary) or stop
with a ConfigError whose one line names the field: never another exception, never a non-finite summary. The
fields come from the schemas themselves (fixed groups and every registered law), so a new field is covered the
day it is declared.

Hydra composes the base config of each law once (:func:`_base`, ~0.3 s a composition); each case parses its
override with Hydra's own override parser and sets the value on a copy, which is what composition does with a
value override of an existing key. (Checked: on every case the two give the same ConfigError line or the same
RunConfig; tests/test_config.py composes real overrides end to end.)
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import typing

import pytest
from conftest import state_of
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from aotorch.config import ChangeConfig, RunConfig, compose, explain, parse_config
from aotorch.controllers import CONTROLLERS
from aotorch.run import run_experiment
from aotorch.schema import ConfigError

VALUES = ("nan", "inf", "0", "-1", "1e300", "abc")
T4 = ["telescope.name=t4", "telescope.diameter=4.0", "telescope.n_subaps=8", "telescope.domains_per_side=2",
      "telescope.domain_margin=1", "telescope.domain_min_actuators=1", "sim.steps=20", "sim.burn_in=5",
      "sim.log_interval=10", "sim.image_interval=0", "controller.members=8"]


def _numeric(tp) -> str | None:
    """'scalar' or 'list' for int / float fields (Optional included), else None."""
    args = [a for a in typing.get_args(tp) if a is not type(None)] or [tp]
    base = args[0]
    if typing.get_origin(base) in (list, typing.List):
        return "list" if typing.get_args(base)[0] in (int, float) else None
    return "scalar" if base in (int, float) and base is not bool else None


def _fields(schema, prefix):
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        kind = _numeric(hints[f.name])
        if kind:
            yield f"{prefix}.{f.name}", kind


def _cases():
    groups = {f.name: f.default_factory for f in dataclasses.fields(RunConfig) if f.name != "controller"}
    for group, schema in groups.items():
        for field, kind in _fields(schema, group):
            yield "letkf" if group == "model" else "integrator", field, kind
    for field, kind in _fields(ChangeConfig, "atmosphere.change"):
        yield "integrator", field, kind
    seen = set()
    for name, law in CONTROLLERS.items():
        for field, kind in _fields(law.schema, "controller"):
            if (name, field) not in seen:
                seen.add((name, field))
                yield name, field, kind


CASES = [(law, field, kind, value) for law, field, kind in _cases() for value in VALUES]


def _override(field, kind, value):
    return f"{field}=[{value},{value},{value}]" if kind == "list" else f"{field}={value}"


def base_overrides(law: str, field: str) -> tuple[str, ...]:
    extra = ["experiment=nonstationary", "atmosphere.change.at_step=10"] if field.startswith("atmosphere.change") \
        else []
    overrides = [f"controller={law}", *state_of(law), "sim.progress=false", *T4, *extra]
    if "members" not in {f.name for f in dataclasses.fields(CONTROLLERS[law].schema)}:
        overrides.remove("controller.members=8")
    return tuple(overrides)


@functools.lru_cache(maxsize=None)
def _base(overrides: tuple[str, ...]):
    return compose(list(overrides))


def load_case(cache_dir, law: str, field: str, kind: str, value: str) -> RunConfig:
    """parse_config of the base config with ``field`` set to the hostile value as Hydra parses it on the command
    line (ConfigError, one line, for a value the schemas reject)."""
    cfg = copy.deepcopy(_base(base_overrides(law, field)))
    try:
        OmegaConf.update(cfg, field, OverridesParser.create().parse_override(_override(field, kind, value)).value())
    except OmegaConfBaseException as err:
        raise ConfigError(explain(err)) from None
    cfg.sim.cache_dir = str(cache_dir)
    return parse_config(cfg)


@pytest.mark.parametrize("law, field, kind, value", CASES, ids=[f"{c[0]}-{c[1]}={c[3]}" for c in CASES])
def test_a_hostile_value_runs_or_names_its_field(tmp_path, law, field, kind, value):
    try:
        run = load_case(tmp_path / "cache", law, field, kind, value)
        summary = run_experiment(run, str(tmp_path / "run"))
    except ConfigError as err:
        line = str(err)
        assert "\n" not in line and line.startswith(field), line
        assert not (tmp_path / "run" / "summary.json").exists()
        return
    written = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert written == json.loads(json.dumps(summary))
    for key, v in written.items():
        assert not (isinstance(v, float) and not math.isfinite(v)), (key, v)
