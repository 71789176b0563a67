"""The validation layer: Hydra/OmegaConf config -> typed, checked dataclasses.

Every error a user can make raises :class:`ConfigError` with one line naming the field and what is allowed;
``python -m aotorch`` prints that line and exits with status 2 before anything is written.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from typing import Any, Mapping

import torch


class ConfigError(ValueError):
    """A user-facing configuration error: one line, naming the field."""


def require(ok: bool, field: str, message: str) -> None:
    """Raise ConfigError('field: message') unless ``ok``."""
    if not ok:
        raise ConfigError(f"{field}: {message}")


def number(cfg: Mapping[str, Any], key: str, prefix: str, kind: type = float, *, lo: float | None = None,
           hi: float | None = None, lo_open: bool = False, hi_open: bool = False) -> Any:
    """Read cfg[key] as ``kind`` (int or float) and check lo <= value <= hi (open ends when asked)."""
    field = f"{prefix}.{key}"
    require(key in cfg and cfg[key] is not None, field, "is required")
    value = cfg[key]
    if kind is int:
        require(isinstance(value, int) and not isinstance(value, bool), field, f"must be an integer, got {value!r}")
    else:
        require(isinstance(value, (int, float)) and not isinstance(value, bool), field,
                f"must be a number, got {value!r}")
        value = float(value)
        require(math.isfinite(value), field, f"must be finite, got {value}")
    rng = f"{'(' if lo_open else '['}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{')' if hi_open else ']'}"
    if lo is not None:
        require(value > lo if lo_open else value >= lo, field, f"must be in {rng}, got {value}")
    if hi is not None:
        require(value < hi if hi_open else value <= hi, field, f"must be in {rng}, got {value}")
    return value


def choice(cfg: Mapping[str, Any], key: str, prefix: str, allowed: tuple[str, ...]) -> str:
    value = cfg.get(key)
    require(isinstance(value, str) and value in allowed, f"{prefix}.{key}",
            f"must be one of {', '.join(allowed)}, got {value!r}")
    return value


def reject_unknown(cfg: Mapping[str, Any], prefix: str, known) -> None:
    """Typos in field names fail loudly instead of being ignored."""
    extra = sorted(set(cfg) - set(known))
    require(not extra, f"{prefix}.{extra[0] if extra else ''}", f"unknown field; allowed: {', '.join(sorted(known))}")


@dataclass(frozen=True)
class TelescopeConfig:
    name: str
    diameter: float
    n_subaps: int
    pixels_per_subap: int
    transmission_threshold: float
    domains_per_side: int | None = None
    domain_margin: int | None = None
    domain_min_actuators: int | None = None
    dm_fit: str | None = None

    @classmethod
    def parse(cls, cfg: Mapping[str, Any]) -> "TelescopeConfig":
        """The domain_* fields are the LETKF presets of this telescope (read by conf/controller/letkf.yaml) and
        dm_fit its default DM fit (read by dm.fit in conf/config.yaml)."""
        p = "telescope"
        reject_unknown(cfg, p, [f.name for f in fields(cls)])
        return cls(name=str(cfg.get("name", "custom")),
                   diameter=number(cfg, "diameter", p, lo=0, lo_open=True),
                   n_subaps=number(cfg, "n_subaps", p, int, lo=2),
                   pixels_per_subap=number(cfg, "pixels_per_subap", p, int, lo=2),
                   transmission_threshold=number(cfg, "transmission_threshold", p, lo=0, hi=1, lo_open=True),
                   **{k: cfg.get(k) for k in ("domains_per_side", "domain_margin", "domain_min_actuators", "dm_fit")})


@dataclass(frozen=True)
class ChangeConfig:
    """A non-stationary event: from frame ``at_step`` r0 and/or the wind speeds change (ramp over ramp_steps)."""
    at_step: int
    r0: float | None
    wind_scale: float | None
    ramp_steps: int

    @classmethod
    def parse(cls, cfg: Mapping[str, Any]) -> "ChangeConfig":
        p = "atmosphere.change"
        reject_unknown(cfg, p, [f.name for f in fields(cls)])
        r0 = None if cfg.get("r0") is None else number(cfg, "r0", p, lo=0, lo_open=True)
        # > 0: the AR1 laws follow the wind as a -> a^wind_scale, which must stay below 1
        ws = None if cfg.get("wind_scale") is None else number(cfg, "wind_scale", p, lo=0, hi=100, lo_open=True)
        require(r0 is not None or ws is not None, p, "sets neither r0 nor wind_scale")
        return cls(at_step=number(cfg, "at_step", p, int, lo=0), r0=r0, wind_scale=ws,
                   ramp_steps=0 if cfg.get("ramp_steps") is None else number(cfg, "ramp_steps", p, int, lo=0))

    def as_schedule(self) -> dict:
        return {"at_step": self.at_step, "r0": self.r0, "wind_scale": self.wind_scale, "ramp_steps": self.ramp_steps}


@dataclass(frozen=True)
class AtmosphereConfig:
    name: str
    r0: float
    L0: float
    wavelength: float
    speeds: tuple[float, ...]
    directions: tuple[float, ...]
    fractions: tuple[float, ...]
    frequency: float
    change: ChangeConfig | None

    @classmethod
    def parse(cls, cfg: Mapping[str, Any]) -> "AtmosphereConfig":
        p = "atmosphere"
        reject_unknown(cfg, p, [f.name for f in fields(cls)])
        lists = {}
        for key in ("speeds", "directions", "fractions"):
            value = cfg.get(key)
            field = f"{p}.{key}"
            require(isinstance(value, (list, tuple)) and len(value) > 0, field, f"must be a non-empty list, got {value!r}")
            require(all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value),
                    field, f"must hold finite numbers, got {list(value)}")
            lists[key] = tuple(float(v) for v in value)
        n = len(lists["speeds"])
        for key in ("directions", "fractions"):
            require(len(lists[key]) == n, f"{p}.{key}", f"must have one entry per layer ({n}), got {len(lists[key])}")
        require(all(v >= 0 for v in lists["speeds"]), f"{p}.speeds", "must be >= 0 m/s")
        require(all(v >= 0 for v in lists["fractions"]) and abs(sum(lists["fractions"]) - 1) < 1e-6,
                f"{p}.fractions", f"must be >= 0 and sum to 1, got {list(lists['fractions'])}")
        change = cfg.get("change")
        require(change is None or isinstance(change, Mapping), f"{p}.change",
                f"must be null or a mapping {{at_step, r0, wind_scale, ramp_steps}}, got {change!r}")
        return cls(name=str(cfg.get("name", "custom")),
                   r0=number(cfg, "r0", p, lo=0, lo_open=True),
                   L0=number(cfg, "L0", p, lo=0, lo_open=True),
                   wavelength=number(cfg, "wavelength", p, lo=0, lo_open=True),
                   frequency=number(cfg, "frequency", p, lo=0, lo_open=True),
                   change=None if change is None else ChangeConfig.parse(change), **lists)

    @property
    def dt(self) -> float:
        return 1.0 / self.frequency


@dataclass(frozen=True)
class SimConfig:
    steps: int
    burn_in: int
    seed: int
    device: str
    dtype: str
    log_interval: int
    image_interval: int
    progress: bool
    noise_variance: float
    dm_coupling: float
    wfs_model: str
    dm_fit: str
    cache_dir: str

    @classmethod
    def parse(cls, sim: Mapping[str, Any], wfs: Mapping[str, Any], dm: Mapping[str, Any]) -> "SimConfig":
        p = "sim"
        known = ["steps", "burn_in", "seed", "device", "dtype", "log_interval", "image_interval", "progress",
                 "cache_dir"]
        reject_unknown(sim, p, known)
        reject_unknown(wfs, "wfs", ["noise_variance", "model"])
        reject_unknown(dm, "dm", ["coupling", "fit"])
        steps = number(sim, "steps", p, int, lo=0)
        burn_in = number(sim, "burn_in", p, int, lo=0)
        require(steps == 0 or burn_in < steps, "sim.burn_in",
                f"must be smaller than sim.steps ({steps}), got {burn_in}")
        require(isinstance(sim.get("progress"), bool), "sim.progress", "must be true or false")
        return cls(steps=steps, burn_in=burn_in, seed=number(sim, "seed", p, int, lo=0),
                   device=choice(sim, "device", p, ("cpu", "cuda", "auto")),
                   dtype=choice(sim, "dtype", p, ("float32", "float64")),
                   log_interval=number(sim, "log_interval", p, int, lo=1),
                   image_interval=number(sim, "image_interval", p, int, lo=0),
                   progress=sim["progress"],
                   noise_variance=number(wfs, "noise_variance", "wfs", lo=0),
                   dm_coupling=number(dm, "coupling", "dm", lo=0, hi=1, lo_open=True, hi_open=True),
                   wfs_model=choice(wfs, "model", "wfs", ("fried", "gradient")),
                   dm_fit=choice({"fit": dm.get("fit") or "interpolate"}, "fit", "dm", ("interpolate", "minimum_variance")),
                   cache_dir=str(sim.get("cache_dir") or "runs/cache"))

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float32": torch.float32, "float64": torch.float64}[self.dtype]

    def torch_device(self) -> torch.device:
        """Resolve ``auto`` and check that a requested GPU exists."""
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        require(self.device != "cuda" or torch.cuda.is_available(), "sim.device",
                "cuda was requested but no CUDA device is available; allowed here: cpu, auto")
        return torch.device(self.device)


@dataclass(frozen=True)
class RunConfig:
    telescope: TelescopeConfig
    atmosphere: AtmosphereConfig
    sim: SimConfig
    controller: Mapping[str, Any]


CONF_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")


def compose(overrides: list[str] = ()) -> dict:
    """The composed config of ``python -m aotorch <overrides>`` as a plain dict, for scripts and benchmarks."""
    from hydra import compose as hydra_compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = hydra_compose("config", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def parse_config(cfg: Mapping[str, Any]) -> RunConfig:
    """Validate a composed config (a plain nested dict, e.g. OmegaConf.to_container(cfg, resolve=True))."""
    for group in ("telescope", "atmosphere", "sim", "wfs", "dm", "controller"):
        require(isinstance(cfg.get(group), Mapping), group, "config group is missing")
    controller = dict(cfg["controller"])
    require(isinstance(controller.get("name"), str), "controller.name", "is required")
    run = RunConfig(telescope=TelescopeConfig.parse(cfg["telescope"]),
                    atmosphere=AtmosphereConfig.parse(cfg["atmosphere"]),
                    sim=SimConfig.parse(cfg["sim"], cfg["wfs"], cfg["dm"]),
                    controller=controller)
    change = run.atmosphere.change
    require(change is None or run.sim.steps == 0 or change.at_step < run.sim.steps, "atmosphere.change.at_step",
            f"must be smaller than sim.steps ({run.sim.steps}), got {change.at_step if change else None}")
    return run
