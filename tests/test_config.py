"""The config boundary: one typed schema per group, one declaration per field, one registry of laws, cache keys
that follow every field the cached result depends on.
"""
from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest
from conftest import REPO, load_run, state_of
from omegaconf import OmegaConf

from aotorch.config import CONF_DIR, RunConfig, compose, law_config, parse_config
from aotorch.controllers import CONTROLLERS
from aotorch.run import build_run, build_system
from aotorch.schema import ConfigError

T4 = ["telescope.name=t4", "telescope.diameter=4.0", "telescope.n_subaps=8", "telescope.domains_per_side=2",
      "telescope.domain_margin=1", "telescope.domain_min_actuators=1"]


def _schemas() -> list[type]:
    fixed = [f.default_factory for f in dataclasses.fields(RunConfig) if f.name != "controller"]
    nested = [f.type for s in fixed for f in dataclasses.fields(s) if dataclasses.is_dataclass(f.type)]
    return fixed + nested + [law.schema for law in CONTROLLERS.values()]


def test_each_field_is_declared_in_exactly_one_schema():
    """No schema re-declares a field of a schema it extends: every field has one declaration, one range."""
    for schema in _schemas():
        for f in dataclasses.fields(schema):
            owners = [c for c in schema.__mro__ if f.name in c.__dict__.get("__annotations__", {})]
            assert len(owners) == 1, (schema.__name__, f.name, [c.__name__ for c in owners])


def test_yaml_presets_declare_no_field_of_their_own():
    """conf/ only sets values of schema fields: every key of every preset is a field of its group's schema."""
    groups = {f.name: f.default_factory for f in dataclasses.fields(RunConfig) if f.name != "controller"}
    for group, schema in groups.items():
        folder = Path(CONF_DIR) / group
        for path in sorted(folder.glob("*.yaml")) if folder.exists() else []:
            keys = set(OmegaConf.load(path)) - {"defaults"}
            assert keys <= {f.name for f in dataclasses.fields(schema)}, (path, keys)
    for path in sorted((Path(CONF_DIR) / "controller").glob("*.yaml")):
        cfg = OmegaConf.load(path)
        assert list(cfg) == ["defaults"] and cfg.defaults[0] == f"{path.stem}_schema", path


def test_every_registered_law_has_its_preset_and_composes():
    for name, law in CONTROLLERS.items():
        assert (Path(CONF_DIR) / "controller" / f"{name}.yaml").exists()
        run = load_run("/tmp", [f"controller={name}", *state_of(name), *T4])
        assert isinstance(run.controller, law.schema) and run.controller.name == name


def test_controller_modules_do_not_parse_config():
    """Laws receive typed configs: no controller module imports the config layer or its validation helpers."""
    for path in sorted((REPO / "aotorch" / "controllers").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                assert node.module not in ("config", "aotorch.config"), path
                names = {a.name for a in node.names}
                assert not names & {"require", "number", "choice", "reject_unknown", "validate"}, (path, names)


def test_system_and_plant_carry_no_run_config(tmp_path):
    system = build_system(load_run(tmp_path, T4))
    assert not hasattr(system, "config") and not hasattr(system.plant, "config")
    assert {f.name for f in dataclasses.fields(system)} == {"plant", "atmosphere", "schedule"}
    assert not any(f.name == "atmosphere" for f in dataclasses.fields(system.plant))


def test_bad_types_and_unknown_keys_stop_at_composition():
    for override, field in [("controller.gain=abc", "controller.gain"), ("sim.steps=1.5", "sim.steps"),
                            ("atmosphere.speeds=5", "atmosphere.speeds"), ("wfs.foo=1", "wfs.foo"),
                            ("telescope.n_subaps=[1]", "telescope.n_subaps")]:
        with pytest.raises(ConfigError, match=rf"^{field}"):
            compose([override])


def test_plain_mappings_are_checked_like_composed_configs():
    cfg = OmegaConf.to_container(compose(T4), resolve=True)
    assert parse_config(cfg) == parse_config(compose(T4))
    cfg["controller"]["gian"] = 0.3
    with pytest.raises(ConfigError, match=r"^controller\.gian: unknown field; allowed: gain, name"):
        parse_config(cfg)
    cfg["controller"] = {"name": "integrator", "gain": 2.5}
    with pytest.raises(ConfigError, match=r"^controller\.gain: must be in \(0, 2\), got 2\.5"):
        parse_config(cfg)
    with pytest.raises(ConfigError, match=r"^controller\.gain: must be in \(0, 2\), got 2\.5"):
        law_config("integrator", gain=2.5)


# ------------------------------------------------------------------------------------------- cache keys

KF_FIELDS = {
    "telescope.diameter": "4.2", "telescope.n_subaps": "9", "telescope.pixels_per_subap": "8",
    "telescope.transmission_threshold": "0.7",
    "atmosphere.r0": "0.4", "atmosphere.L0": "30", "atmosphere.speeds": "[7.5,12.5,16]",
    "atmosphere.directions": "[0,90,40]", "atmosphere.fractions": "[0.5,0.2,0.3]", "atmosphere.frequency": "600",
    "model.driving_noise": "ar1", "model.ar1": "0.99", "model.horizon": "10",
    "wfs.noise_variance": "0.2", "controller.model_noise": "0.01", "controller.tol": "1e-9",
    "controller.max_iter": "50",
}
NOT_KF_FIELDS = {"sim.steps": "20", "sim.seed": "3", "telescope.name": "other", "dm.coupling": "0.25",
                 "sim.log_interval": "7", "controller.mode": "retune"}


def _kf_key(tmp_path, *overrides):
    return build_run(load_run(tmp_path, ["controller=kf", *T4, "sim.steps=10", "sim.burn_in=0",
                                         *overrides])).controller.cache_key()


def test_kf_cache_key_changes_with_every_field_the_gain_depends_on(tmp_path):
    base = _kf_key(tmp_path)
    for field, value in KF_FIELDS.items():
        assert _kf_key(tmp_path, f"{field}={value}") != base, field
    for field, value in NOT_KF_FIELDS.items():
        assert _kf_key(tmp_path, f"{field}={value}") == base, field


def test_fit_cache_key_changes_with_geometry_coupling_and_outer_scale(tmp_path):
    def key(*overrides):
        return build_system(load_run(tmp_path, [*T4, *overrides])).plant.fit_key()

    base = key()
    for override in ("telescope.diameter=4.2", "telescope.n_subaps=9", "telescope.pixels_per_subap=8",
                     "telescope.transmission_threshold=0.7", "dm.coupling=0.25", "atmosphere.L0=30"):
        assert key(override) != base, override
    for override in ("atmosphere.r0=0.4", "wfs.noise_variance=0.2", "sim.seed=2"):
        assert key(override) == base, override


def test_damaged_cache_entries_are_recomputed(tmp_path, capsys):
    """A flipped byte or a truncated file is detected by its checksum, recomputed and replaced; never used."""
    run = load_run(tmp_path, ["controller=kf", *T4, "sim.steps=10", "sim.burn_in=0"])
    first = build_run(run).controller
    assert first.cache_hit is False
    (entry,) = Path(tmp_path).glob("kf-*.pt")
    assert build_run(run).controller.cache_hit is True
    blob = bytearray(entry.read_bytes())
    blob[-100] ^= 0x40
    entry.write_bytes(bytes(blob))
    again = build_run(run).controller
    assert again.cache_hit is False and "damaged" in capsys.readouterr().err
    assert (again.A1H == first.A1H).all()
    entry.write_bytes(entry.read_bytes()[:50])
    assert build_run(run).controller.cache_hit is False
    assert "damaged" in capsys.readouterr().err
    assert build_run(run).controller.cache_hit is True          # replaced by a good entry


def test_v1_cache_entries_are_read_and_checked(tmp_path, capsys):
    """Entries written before CRC-32 (v1: SHA-256 of the payload) are still used, and still checked."""
    import hashlib
    import io

    import torch

    from aotorch.cache import Cache

    cache = Cache(str(tmp_path))
    value = {"P": torch.arange(1000.0)}
    buf = io.BytesIO()
    torch.save(value, buf)
    payload = buf.getvalue()
    path = Path(cache.path("kf", "k" * 64))
    path.write_bytes(b"aotorch-cache-v1 " + hashlib.sha256(payload).hexdigest().encode() + b" " + b"k" * 64 +
                     b"\n" + payload)
    assert torch.equal(cache.load("kf", "k" * 64)["P"], value["P"])
    blob = bytearray(path.read_bytes())
    blob[-100] ^= 0x40
    path.write_bytes(bytes(blob))
    assert cache.load("kf", "k" * 64) is None and "damaged" in capsys.readouterr().err
    # a new entry is v2, CRC-32
    cache.store("kf", "k" * 64, value)
    assert path.read_bytes().startswith(b"aotorch-cache-v2 ") and torch.equal(cache.load("kf", "k" * 64)["P"],
                                                                             value["P"])


def test_unusable_cache_dir_is_a_config_error(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(ConfigError, match=r"^sim\.cache_dir: .* is a file"):
        build_system(load_run(afile, T4))


def test_the_default_cache_is_one_folder_per_user(monkeypatch, tmp_path):
    # the CLI and the API share it, whatever the working directory (no ./runs/cache left behind)
    from aotorch.cache import cache_directory

    monkeypatch.delenv("AOTORCH_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_directory("user") == str(tmp_path / "xdg" / "aotorch")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_directory("user") == str(tmp_path / "home" / ".cache" / "aotorch")
    monkeypatch.setenv("AOTORCH_CACHE_DIR", str(tmp_path / "mine"))
    assert cache_directory("user") == str(tmp_path / "mine")
    assert cache_directory("~/x") == str(tmp_path / "home" / "x") and cache_directory(None) is None
    monkeypatch.chdir(tmp_path)
    run = parse_config(compose(["sim.steps=0"]))
    assert run.sim.cache_dir == "user"
    build_system(run)
    assert (tmp_path / "mine").is_dir() and not (tmp_path / "runs").exists()


def test_import_aotorch_loads_neither_hydra_nor_tensorboard():
    # the numerics (etkf_analysis, ...) need torch only; compose / run_experiment import their modules when used
    import subprocess
    import sys

    code = ("import sys, aotorch\n"
            "heavy = sorted({m.split('.')[0] for m in sys.modules if m.startswith(('hydra', 'omegaconf', "
            "'tensorboard', 'torch.utils.tensorboard'))})\n"
            "assert heavy == [], heavy\n"
            "assert aotorch.SOLVERS == ('eigh', 'cholesky', 'newton_schulz')\n"
            "assert aotorch.compose(['sim.steps=0']).sim.steps == 0 and 'hydra' in sys.modules\n"
            "assert set(aotorch.__all__) <= set(dir(aotorch))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
