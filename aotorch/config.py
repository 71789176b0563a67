"""The config boundary: one typed schema per Hydra config group, registered in the ConfigStore.

Each field is declared once, in the schema of its group (here for telescope, atmosphere, wfs, dm, sim and model;
in its law's module for the controller group, see :data:`aotorch.controllers.CONTROLLERS`), with its type and
range. Hydra composes the YAML presets of ``conf/`` against these schemas, so unknown keys and wrong types stop at
composition; :func:`parse_config` turns the composed config into dataclass instances and checks every range and
cross-group constraint. Every error a user can make is a :class:`ConfigError` whose one line names the field;
``python -m aotorch`` prints it as ``aotorch: error: <field>: <what is allowed, what was given>`` and exits 2.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import importlib.util
import os
import re
from dataclasses import dataclass, field
from typing import Any, List, Mapping, Optional

import torch
from hydra.core.config_store import ConfigStore
from hydra.errors import HydraException
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

from .arguments import ArgumentError
from .cache import USER_CACHE, USER_CACHE_DOC
from .controllers import CONTROLLERS
from .controllers.layered import layered_form
from .estimation.layered import max_speed_cells
from .estimation.models import DRIVING_NOISE
from .estimation.samplers import SAMPLER_METHODS
from .schema import ConfigError, bounded, check_ranges, described, field_docs, one_of, validate
from .system import DM_FITS
from .turbulence import LayerProfile, TurbulencePrior, TurbulenceSchedule
from .wfs import WFS_MODELS

BURN_IN = 200          # frames of the default burn-in (sim.burn_in null) of runs longer than that


def _conf_dir() -> str:
    """The Hydra config folder, the one place the app, :func:`compose` and the tests find it: the top-level conf/
    of the source checkout that holds this aotorch package (run from the checkout, or ``pip install -e .``), else
    the copy a non-editable install ships as the package data ``aotorch/conf`` (pyproject.toml maps conf/ there)."""
    checkout = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if os.path.isfile(os.path.join(checkout, "pyproject.toml")) and \
            os.path.isfile(os.path.join(checkout, "conf", "config.yaml")):
        return os.path.join(checkout, "conf")
    return str(importlib.resources.files("aotorch") / "conf")


CONF_DIR = _conf_dir()


@dataclass
class TelescopeConfig:
    """``telescope=8m|16m|40m``: the pupil, the Shack-Hartmann and the presets of the laws on this telescope."""

    name: str = described("custom", doc="preset name (run directory, summary)")
    diameter: float = bounded(MISSING, 0, 100, lo_open=True, doc="telescope diameter (m)")
    n_subaps: int = bounded(MISSING, 2, 1000, doc="Shack-Hartmann subapertures per side")
    pixels_per_subap: int = bounded(10, 2, 64, doc="phase pixels per subaperture side")
    transmission_threshold: float = bounded(0.5, 0, 1, lo_open=True,
                                            doc="minimum illuminated fraction of a valid subaperture")
    domains_per_side: Optional[int] = bounded(None, 1, 1000, doc="LETKF preset: estimation domains per side")
    domain_margin: Optional[int] = bounded(None, 0, 1000, doc="LETKF preset: observation margin (subapertures)")
    domain_min_actuators: Optional[int] = bounded(None, 1, 1_000_000,
                                                  doc="LETKF preset: smaller domains merge into a neighbour")
    dm_fit: Optional[str] = one_of(None, DM_FITS, doc="preset of dm.fit on this telescope (null: interpolate)")


@dataclass
class ChangeConfig:
    """``atmosphere.change``: from frame ``at_step`` r0, the wind (all speeds scaled, or each layer's speed and
    direction) and/or the WFS noise change (a ramp over ramp_steps)."""

    at_step: Optional[int] = bounded(None, 0, 10**12, doc="first frame of the change (null, with every field "
                                                          "below null: no change)")
    r0: Optional[float] = bounded(None, 0.01, 100, doc="new Fried parameter (m); null: unchanged")
    wind_scale: Optional[float] = bounded(None, 0, 100, lo_open=True, doc="multiplier on all speeds; null: 1")
    ramp_steps: int = bounded(0, 0, 10**12, doc="0: a step; else a linear ramp over this many frames")
    noise_variance: Optional[float] = bounded(None, 0, 10_000, doc="new WFS noise variance (rad^2 per slope; a guide "
                                                                   "star flux change); null: unchanged")
    speeds: Optional[List[float]] = bounded(None, 0, 200, doc="new wind speed per layer (m/s; one entry per "
                                                              "atmosphere layer, not with wind_scale); null: unchanged")
    directions: Optional[List[float]] = bounded(None, -360, 360, doc="new wind direction per layer (deg from +x; one "
                                                                     "entry per layer); null: unchanged")

    def is_set(self) -> bool:
        """Whether any field says a change: the empty change (every field at its default) is no change."""
        return self != ChangeConfig()

    def check(self, run) -> list[tuple[str, str]]:
        if self.at_step is None:
            return [("atmosphere.change.at_step", "must be set (the first frame of the change) when the change sets "
                                                  "r0, wind_scale, noise_variance, speeds, directions or ramp_steps")]
        if all(v is None for v in (self.r0, self.wind_scale, self.noise_variance, self.speeds, self.directions)):
            return [("atmosphere.change", "sets none of r0, wind_scale, noise_variance, speeds, directions")]
        n_layers = len(run.atmosphere.speeds)
        for name in ("speeds", "directions"):
            values = getattr(self, name)
            if values is not None and len(values) != n_layers:
                return [(f"atmosphere.change.{name}", f"must have one entry per atmosphere layer ({n_layers}), got "
                                                      f"{len(values)}")]
        if self.speeds is not None and self.wind_scale is not None:
            return [("atmosphere.change.speeds", "must be null when atmosphere.change.wind_scale is set (either "
                                                 "every speed scaled, or each layer's new speed)")]
        if (self.speeds is not None or self.directions is not None) and run.model.layers is not None \
                and CONTROLLERS[run.controller.name].cls.needs_model and run.model.driving_noise == "layered":
            return [("model.layers", "must be null with a per-layer wind change (atmosphere.change.speeds or "
                                     "directions): the model's layers are the atmosphere's")]
        return []


@dataclass
class AtmosphereConfig:
    """``atmosphere=paper``: Von Karman frozen-flow layers at the science wavelength."""

    name: str = described("custom", doc="preset name")
    r0: float = bounded(MISSING, 0.01, 100, doc="Fried parameter (m) at the wavelength below")
    L0: float = bounded(MISSING, 0.1, 10_000, doc="outer scale (m)")
    wavelength: float = bounded(1.654e-6, 1e-8, 1e-3, doc="WFS and science wavelength (m)")
    speeds: List[float] = bounded(None, 0, 200, factory=lambda: [MISSING], doc="wind speed per layer (m/s)")
    directions: List[float] = bounded(None, -360, 360, factory=lambda: [MISSING],
                                      doc="wind direction per layer (deg from +x)")
    fractions: List[float] = bounded(None, 0, 1, factory=lambda: [MISSING], doc="relative Cn2 per layer")
    frequency: float = bounded(500.0, 1, 100_000, doc="loop frame rate (Hz)")
    boiling: Optional[List[float]] = bounded(None, 0, 1, hi_open=True, doc="fraction of each layer's variance "
                                                                          "renewed per frame (one entry per layer; "
                                                                          "null: frozen layers)")
    change: Optional[ChangeConfig] = described(factory=ChangeConfig, doc="non-stationary event (experiment="
                                                                          "nonstationary; on the command line "
                                                                          "atmosphere.change={at_step:1000,r0:0.35} "
                                                                          "or atmosphere.change.at_step=1000 ...)")

    @property
    def dt(self) -> float:
        return 1.0 / self.frequency

    def check(self, run) -> list[tuple[str, str]]:
        try:
            self.prior()
        except ArgumentError as err:             # the layer profile is validated where it is built
            return [(f"atmosphere.{err.argument}", err.detail)]
        if self.boiling is not None and len(self.boiling) != len(self.speeds):
            return [("atmosphere.boiling", f"must have one entry per layer ({len(self.speeds)}), got "
                                           f"{len(self.boiling)}")]
        return []

    def prior(self) -> TurbulencePrior:
        """The configured turbulence, as the laws and the profilers are told it."""
        return TurbulencePrior(self.r0, self.L0, LayerProfile(self.speeds, self.directions, self.fractions), self.dt)

    def schedule(self, noise_variance: float) -> TurbulenceSchedule:
        """The true turbulence at each frame: the configured r0 and ``noise_variance`` (the WFS's), and the change."""
        change = None if self.change is None else dataclasses.asdict(self.change)
        return TurbulenceSchedule.from_mapping(self.r0, noise_variance, change, self.prior().layers)


@dataclass
class WFSConfig:
    """``wfs``: the Shack-Hartmann measurement model and its noise."""

    noise_variance: float = bounded(0.1, 0, 10_000, doc="rad^2 per slope (noise=low|mid|high: 0.01 / 0.1 / 1)")
    model: str = one_of("fried", WFS_MODELS, doc="fried: corner-phase differences (the paper's D) | gradient: "
                                                 "mean pixel gradient")


@dataclass
class DMConfig:
    """``dm``: Gaussian influence functions and the fit of the estimated phase."""

    coupling: float = bounded(0.3, 0, 1, lo_open=True, hi_open=True, doc="influence at the neighbouring actuator")
    fit: Optional[str] = one_of("${telescope.dm_fit}", DM_FITS, doc="phase at actuators -> commands (null: "
                                                                    "interpolate)")


def _refines_velocities(run) -> bool:
    """Whether the run's law refines the layered model's velocities (its layered form says so)."""
    return getattr(layered_form(CONTROLLERS[run.controller.name].cls), "refines_velocities", False)


@dataclass
class ModelConfig:
    """``model=frozen_flow|ar1|layered``: the turbulence model the KF, ETKF and LETKF share (built once per run;
    layered: kf, etkf and letkf)."""

    driving_noise: str = one_of("frozen_flow", DRIVING_NOISE, doc="the paper's ar1 or frozen_flow random walk, or "
                                                                 "the predictive layered frozen-flow state")
    ar1: float = bounded(0.999, 0, 1, lo_open=True, hi_open=True, doc="AR1 coefficient a")
    horizon: int = bounded(20, 1, 100_000, doc="frozen_flow: frames whose increments Q matches")
    sampler: str = one_of("auto", SAMPLER_METHODS, doc="exact sampler of Sigma_phi and Q (same covariance)")
    oversample: int = bounded(2, 1, 16, doc="layered: grid cells per actuator pitch")
    margin: int = bounded(4, 4, 1000, doc="layered: grid cells beyond the actuator grid on every side")
    boiling: float = bounded(0.0, 0, 1, hi_open=True, doc="layered: fraction of a layer's variance renewed per frame")
    layers: Optional[int] = bounded(None, 1, 1000, doc="layered: the model carries the strongest this many of the "
                                                       "atmosphere's layers, fractions rescaled (null: all)")
    refine: Optional[bool] = described(None, doc="layered: the layered KF refines each layer's velocity from its "
                                                 "own j-frame forecasts of the slopes, and finds a layer that "
                                                 "turned (null: on with profiler=estimated, whose velocities are a "
                                                 "few degrees off and late after a turn)")
    refine_window: int = bounded(300, 10, 10**6, doc="layered: frames over which the velocity refinement averages "
                                                     "(and its time constant)")

    def carried_layers(self, run) -> int:
        """The layers the layered model carries: ``layers``, or (null) every atmosphere layer."""
        return len(run.atmosphere.speeds) if self.layers is None else self.layers

    def refines(self, run) -> bool:
        """Whether the layered model's velocities are refined by the law: ``refine``, or (null) with the
        estimated profiler on the layered KF (the one law that refines)."""
        if self.driving_noise != "layered":
            return False
        if self.refine is not None:
            return self.refine
        return run.profiler.name == "estimated" and _refines_velocities(run)

    def check(self, run) -> list[tuple[str, str]]:
        if not CONTROLLERS[run.controller.name].cls.needs_model:
            return []                      # a law without a turbulence model never builds it
        atm = run.atmosphere
        if self.driving_noise == "layered":
            forms = [name for name, law in CONTROLLERS.items() if layered_form(law.cls) is not None]
            if layered_form(CONTROLLERS[run.controller.name].cls) is None:
                return [("model.driving_noise", f"layered runs on the laws with a layered form ({', '.join(forms)}), "
                                                f"not on controller={run.controller.name}")]
            if self.layers is not None:
                if self.layers > len(atm.speeds):
                    return [("model.layers", f"must be at most the atmosphere's {len(atm.speeds)} layers, got "
                                             f"{self.layers}")]
                if run.profiler.fits_layers(run):
                    return [("model.layers", "the estimated profiler fits every atmosphere layer "
                                             "(profiler.layers, true by default with model=layered): use "
                                             "model.layers=null or profiler.layers=false")]
            if self.refine and not _refines_velocities(run):
                laws = [name for name, law in CONTROLLERS.items()
                        if getattr(layered_form(law.cls), "refines_velocities", False)]
                return [("model.refine", f"refines the velocities of {', '.join(laws)} on the layered model, not "
                                         f"of controller={run.controller.name}")]
            cells = run.telescope.diameter / run.telescope.n_subaps / self.oversample
            change = atm.change
            speeds = list(atm.speeds) if change is None else \
                [v * max(1.0, change.wind_scale or 1.0) for v in atm.speeds] + list(change.speeds or [])
            fastest = max(speeds, default=0.0) * atm.dt / cells
            if fastest > max_speed_cells(self.margin):
                return [("model.margin", f"must exceed 1 + the fastest layer's move per frame, {fastest:.3g} "
                                         f"cells (model.oversample = {self.oversample}"
                                         f"{', atmosphere.change included' if change is not None else ''}), "
                                         f"got {self.margin}")]
        if self.driving_noise == "frozen_flow" and not atm.prior().layers.moving:
            return [("model.driving_noise", "frozen_flow needs a moving layer (atmosphere.speeds > 0 with a "
                                            "fraction > 0); a static atmosphere has Q = 0: use model=ar1")]
        return []


@dataclass
class ProfilerConfig:
    """``profiler=oracle|estimated``: how the laws learn the turbulence parameters (r0, wind scale, WFS noise)."""

    name: str = one_of("oracle", ("oracle", "estimated"),
                       doc="oracle: the simulator's true parameters (a baseline) | estimated: from the POL slopes")
    window: int = bounded(500, 10, 10**6, doc="estimated: forgetting time of the slope statistics (frames)")
    interval: int = bounded(100, 1, 10**6, doc="estimated: frames between estimates")
    warmup: int = bounded(500, 1, 10**9, doc="estimated: frames before the first estimate reaches the law")
    tolerance: float = bounded(0.02, 0, 10, doc="estimated: relative change of an estimate that is reported")
    lags: Optional[int] = bounded(None, 3, 10_000, doc="estimated: largest slope lag (null: from the layer profile)")
    layers: Optional[bool] = described(None, doc="estimated: also each layer's speed, direction and Cn2 fraction "
                                                 "(lagged slope-difference maps, SLODAR-like); they replace the "
                                                 "configured layers of model=frozen_flow and layered (null: true "
                                                 "with model=layered, else false)")
    restart: float = bounded(0.15, 0, 10, doc="estimated: change detection, a relative threshold (0: off); when "
                                              "the short window's r0, wind or noise differs from the window's by "
                                              "more, the window forgets the frames before the change")
    restart_window: Optional[int] = bounded(None, 10, 10**6, doc="estimated: forgetting time of the change "
                                                                 "detector's short window (frames; null: window / 5)")

    def fits_layers(self, run) -> bool:
        """Whether the estimated profiler fits each layer: ``layers``, or (null) whether the run's law carries the
        layered model, whose forecast moves each layer by its own velocity."""
        if self.name != "estimated":
            return False
        if self.layers is not None:
            return self.layers
        return CONTROLLERS[run.controller.name].cls.needs_model and run.model.driving_noise == "layered"

    def check(self, run) -> list[tuple[str, str]]:
        if self.restart > 0 and self.restart_window is not None and self.restart_window >= self.window:
            return [("profiler.restart_window", f"must be shorter than profiler.window ({self.window}) to detect a "
                                                f"change, got {self.restart_window}")]
        return []


@dataclass
class SimConfig:
    """``sim``: run length, seeds, numerics and output."""

    steps: int = bounded(1000, 0, 10**9, doc="frames at the frame rate (0: build the system, write the geometry)")
    burn_in: Optional[int] = bounded(None, 0, 10**9, doc=f"frames excluded from the averages (null: "
                                                         f"{BURN_IN} frames, or half of a run of at most {BURN_IN})")
    seed: int = bounded(0, 0, 2**32 - 1, doc="seed of the turbulence, the noise and the ensembles")
    device: str = one_of("cpu", ("cpu", "cuda", "auto"), doc="where the tensors live")
    dtype: str = one_of("float64", ("float32", "float64"), doc="floating-point precision")
    log_interval: int = bounded(100, 1, 10**6, doc="frames between host syncs / TensorBoard writes")
    image_interval: int = bounded(500, 0, 10**9, doc="frames between residual-phase images (0: none)")
    image_scale: float = bounded(1.5, 0, 1000, lo_open=True, doc="colour scale of the residual-phase images: "
                                                               "+-image_scale rad (one scale for every run)")
    reference_interval: int = bounded(0, 0, 10**9, doc="the reference rows (summary reference_*: the "
                                                       "actuator-phase oracle with both DM fits, the DM fitting "
                                                       "limit) on every this-many-th frame (0: none)")
    draw_geometry: bool = described(False, doc="draw the pupil, actuators and, with controller=letkf, the domains "
                                               "into <run dir>/geometry.png and .svg (needs matplotlib: "
                                               ".[plots])")
    progress: bool = described(True, doc="progress bar")
    divergence_windows: int = bounded(3, 0, 10**6, doc="stop when the residual exceeds the open-loop turbulence in "
                                                        "this many consecutive log windows (0: only on blow-up)")
    cache_dir: Optional[str] = described(USER_CACHE, doc=f"offline results (DM fit, Riccati gains), a folder; "
                                                         f"{USER_CACHE}: one per user ({USER_CACHE_DOC}); null: none")
    threads: Optional[int] = bounded(None, 1, 1024, doc="torch / BLAS intra-op threads of this run (null: 1, "
                                                        "robust on a shared machine, where more busy-wait; a "
                                                        "Slurm job: its cpus_per_task)")
    workers: Optional[int] = bounded(None, 1, 1024, doc="threads of the LETKF's batched eigendecompositions, one "
                                                        "LAPACK thread each; no result depends on it (null: the "
                                                        "cores, divided by the jobs a launcher runs at once)")
    max_memory_gb: Optional[float] = bounded(None, 0, 1e6, lo_open=True,
                                             doc="refuse runs estimated above this (null: 80 % of the available)")

    def resolve(self) -> None:
        """Give the null defaults that depend on other fields their values (``burn_in``; ``burn_in_halved``, not a
        field, records that a short run got half its length, for the note the app prints)."""
        self.burn_in_halved = self.burn_in is None and 0 < self.steps <= BURN_IN
        if self.burn_in is None:
            self.burn_in = BURN_IN if self.steps > BURN_IN else self.steps // 2

    def check(self, run) -> list[tuple[str, str]]:
        out = []
        if self.steps and self.burn_in >= self.steps:
            out.append(("sim.burn_in", f"must be smaller than sim.steps ({self.steps}), got {self.burn_in}"))
        if self.device == "cuda" and not torch.cuda.is_available():
            out.append(("sim.device", "cuda was requested but no CUDA device is available; allowed here: cpu, auto"))
        if self.draw_geometry and importlib.util.find_spec("matplotlib") is None:
            out.append(("sim.draw_geometry", "needs matplotlib: pip install 'aotorch[plots]'"))
        return out

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float32": torch.float32, "float64": torch.float64}[self.dtype]

    @property
    def torch_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)


@dataclass
class RunConfig:
    """The whole run: one schema per group; ``controller`` is the schema of the law chosen."""

    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    wfs: WFSConfig = field(default_factory=WFSConfig)
    dm: DMConfig = field(default_factory=DMConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    profiler: ProfilerConfig = field(default_factory=ProfilerConfig)
    controller: Any = MISSING

    def check(self, run) -> list[tuple[str, str]]:
        out = []
        change = self.atmosphere.change
        if change is not None and self.sim.steps and change.at_step >= self.sim.steps:
            out.append(("atmosphere.change.at_step", f"must be smaller than sim.steps ({self.sim.steps}), "
                                                     f"got {change.at_step}"))
        # frozen flow is sampled at the frame rate: a layer crossing more than a subaperture per frame is a unit
        # mistake (mm/s for m/s, kHz for Hz), and would need screens of absurd size
        atm, pitch = self.atmosphere, self.telescope.diameter / self.telescope.n_subaps
        wind = max(atm.speeds, default=0.0) * max(1.0, (change.wind_scale or 1.0) if change else 1.0)
        if change is not None and change.speeds:
            wind = max(wind, max(change.speeds))
        if wind * atm.dt > pitch:
            move = f"a layer at {wind:g} m/s moves {wind * atm.dt:.3g} m per {atm.frequency:g} Hz frame, more than a " \
                   f"subaperture ({pitch:.3g} m)"
            if atm.frequency < 50:
                out.append(("atmosphere.frequency", f"{move}: the frame rate is in Hz (AO loops run at 100-5000 Hz)"))
            elif max(atm.speeds) > 60:
                out.append(("atmosphere.speeds", f"{move}: speeds are in m/s (turbulent layers move at 0-60 m/s)"))
            else:
                out.append(("telescope.n_subaps", f"{move}: use fewer, larger subapertures (telescope.diameter / "
                                                  f"n_subaps >= {wind * atm.dt:.3g} m) or a higher frame rate"))
        return out


def field_help(law: str) -> str:
    """The presets of each config group, then the fields of every group (and of the law ``law``): type, range or
    choices, meaning; for ``--help``."""
    lines = ["== Config groups (group=option) =="]
    for folder, _, files in sorted(os.walk(CONF_DIR, followlinks=True)):
        options = sorted(f[:-5] for f in files if f.endswith(".yaml"))
        if folder != CONF_DIR and options:             # nested groups too (hydra/launcher: aotorch_slurm)
            lines.append(f"  {os.path.relpath(folder, CONF_DIR)}: {', '.join(options)}")
    lines += ["", "== Fields (group.field=value; type, range, meaning) =="]
    groups = [(f.name, f.default_factory) for f in dataclasses.fields(RunConfig) if f.name != "controller"]
    groups.append(("controller", CONTROLLERS[law].schema if law in CONTROLLERS else None))
    for group, schema in groups:
        if schema is None:
            continue
        lines.append(f"  {group}:" + (f" ({law})" if group == "controller" else ""))
        for name, text in field_docs(schema).items():
            kind = getattr(schema.__dataclass_fields__[name].type, "__name__", schema.__dataclass_fields__[name].type)
            lines.append(f"    {group}.{name} ({kind}): {text}")
    return "\n".join(lines)


def job_dirname(overrides: str) -> str:
    """A sweep job's folder name from Hydra's ``override_dirname`` ('a=1,++controller.members=32'), without the
    override grammar's prefixes (+, ++, ~) that say how a key is set, not what it is."""
    return re.sub(r"(^|,)[+~]+", r"\1", overrides)


def _register() -> None:
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=RunConfig)
    for name, law in CONTROLLERS.items():
        cs.store(group="controller", name=f"{name}_schema", node=law.schema)
    if not OmegaConf.has_resolver("aotorch_fields"):
        OmegaConf.register_new_resolver("aotorch_fields", field_help)
    if not OmegaConf.has_resolver("aotorch_dirname"):
        OmegaConf.register_new_resolver("aotorch_dirname", job_dirname)


_register()


def _schemas() -> dict[str, type]:
    """{group: schema class} of the fixed groups."""
    return {f.name: f.default_factory for f in dataclasses.fields(RunConfig) if f.name != "controller"}


def _did_you_mean(key: str) -> str:
    """' (it is model.ar1)' when the unknown ``group.field`` is a field of another group."""
    field_name = key.rpartition(".")[2]
    for group, schema in _schemas().items():
        if field_name in {f.name for f in dataclasses.fields(schema)} and not key.startswith(group + "."):
            return f" (it is {group}.{field_name})"
    return ""


def explain(err: BaseException) -> str:
    """One line for a composition / OmegaConf error: '<field>: <message>' (the field OmegaConf names)."""
    while err.__cause__ is not None and not isinstance(err, OmegaConfBaseException):
        err = err.__cause__
    key = getattr(err, "full_key", None)
    lines = [line.strip() for line in str(getattr(err, "msg", "") or err).strip().splitlines()]
    message = lines[0] if lines and lines[0] else type(err).__name__
    schema = getattr(err, "object_type", None)
    if isinstance(err, (ConfigAttributeError, ConfigKeyError)) and key and dataclasses.is_dataclass(schema):
        allowed = ", ".join(sorted(f.name for f in dataclasses.fields(schema)))
        return f"{key}: unknown field{_did_you_mean(key)}; allowed: {allowed}"
    starts = [i for i, line in enumerate(lines) if line.startswith("Available options")]
    if "Could not find" in message and starts:
        options = []
        for line in lines[starts[0] + 1:]:
            if not line or line.startswith("Config search path"):
                break
            options.append(line)
        message += f"; available: {', '.join(options)}"
    return f"{key}: {message}" if key else message


def compose(overrides: list[str] = ()) -> DictConfig:
    """The composed (typed) config of ``python -m aotorch <overrides>``, for scripts and benchmarks.

    Raises ConfigError (one line naming the field) for an override Hydra or the schemas reject.
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        try:
            return hydra_compose("config", overrides=list(overrides))
        except (HydraException, OmegaConfBaseException) as err:
            raise ConfigError(explain(err)) from None


def _typed(cfg: DictConfig | Mapping) -> DictConfig:
    """``cfg`` merged into the schemas (a plain mapping is type-checked here as Hydra does at composition)."""
    plain = OmegaConf.to_container(cfg, resolve=False) if isinstance(cfg, DictConfig) else dict(cfg)
    if not isinstance(plain.get("controller"), Mapping):
        raise ConfigError("controller: config group is missing (e.g. controller=integrator)")
    name = plain["controller"].get("name")
    if name not in CONTROLLERS:
        raise ConfigError(f"controller.name: must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    base = OmegaConf.structured(RunConfig)
    base.controller = OmegaConf.structured(CONTROLLERS[name].schema)
    return OmegaConf.merge(base, plain)


def parse_config(cfg: DictConfig | Mapping) -> RunConfig:
    """Validate a composed config (Hydra's DictConfig, or a plain nested mapping) -> RunConfig.

    Raises ConfigError naming the field: unknown keys, wrong types, values outside their declared range, and the
    schemas' cross-group constraints.
    """
    try:
        run = OmegaConf.to_object(_typed(cfg))
    except OmegaConfBaseException as err:
        raise ConfigError(explain(err)) from None
    run.sim.resolve()
    if run.atmosphere.change is not None and not run.atmosphere.change.is_set():
        run.atmosphere.change = None          # the composed config holds an empty change node: no change
    validate(run)
    return run


def law_config(name: str, **fields) -> Any:
    """The schema instance of law ``name`` with ``fields`` set, its ranges checked (interpolations must be
    resolved; cross-group constraints need the whole run: :func:`parse_config`)."""
    if name not in CONTROLLERS:
        raise ConfigError(f"controller.name: must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    try:
        cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(CONTROLLERS[name].schema), fields))
    except OmegaConfBaseException as err:
        raise ConfigError(f"controller.{explain(err)}") from None
    check_ranges(cfg, "controller")
    return cfg


def plain(run: RunConfig) -> dict:
    """The run config as a plain nested dict (for summaries, hparams and fingerprints)."""
    return dataclasses.asdict(run)
