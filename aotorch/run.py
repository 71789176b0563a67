"""One experiment: validated config -> system -> turbulence model -> controller -> loop -> TensorBoard + summary.json.

This is the one place where config fields become the plain arguments of the physics components.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import time
from typing import Any, Mapping, NamedTuple

import torch

from .arguments import ArgumentError
from .atmosphere import FrozenFlowAtmosphere
from .cache import Cache, cache_directory, fingerprint, write_json_atomic
from .config import ModelConfig, RunConfig, parse_config, plain
from .controllers import CONTROLLERS, build_controller
from .controllers.base import Controller
from .dm import DeformableMirror
from .estimation.estimators import TurbulenceEstimator
from .estimation.layers import LayerVelocityEstimator
from .estimation.models import TurbulenceModel, build_model
from .estimation.profilers import EstimatedProfiler, OracleProfiler
from .geometry import Geometry, build_geometry
from .linalg import get_workers, set_workers
from .logger import RunLogger
from .loop import run_loop
from .memory import check_memory
from .metrics import coherent_energy
from .references import ReferenceRows
from .schema import ConfigError
from .system import Plant, System
from .wfs import FriedModel, ShackHartmann

log = logging.getLogger("aotorch")


@contextlib.contextmanager
def arguments_of(group: str, schema: Any, field: str | None = None):
    """Re-raise a component's ArgumentError about an argument named like a field of ``schema`` as a ConfigError
    naming ``<group>.<argument>``; any other ValueError names ``<group>.<field>`` (or the group)."""
    try:
        yield
    except ValueError as err:
        if isinstance(err, ArgumentError) and err.argument in {f.name for f in dataclasses.fields(schema)}:
            raise ConfigError(f"{group}.{err.argument}: {err.detail}") from None
        raise ConfigError(f"{group}{'.' + field if field else ''}: {err}") from None


def build_system(run: RunConfig) -> System:
    """The plant and atmosphere of a validated run config, on ``sim.device`` in ``sim.dtype``."""
    device, dtype = run.sim.torch_device, run.sim.torch_dtype
    t, a = run.telescope, run.atmosphere
    check_memory(run, run.sim.max_memory_gb)
    with arguments_of("telescope", t):
        geometry = build_geometry(t.diameter, t.n_subaps, t.pixels_per_subap, t.transmission_threshold)
    with arguments_of("atmosphere", a):
        schedule = a.schedule(run.wfs.noise_variance)
        atmosphere = FrozenFlowAtmosphere(
            n_pix=geometry.n_pix, pixel_scale=geometry.pixel_scale, r0=a.r0, L0=a.L0, speeds=a.speeds,
            directions_deg=a.directions, fractions=a.fractions, dt=a.dt, seed=run.sim.seed, device=device,
            dtype=dtype, schedule=schedule, boiling=a.boiling)
    with arguments_of("sim", run.sim):
        cache = Cache(cache_directory(run.sim.cache_dir))
    with arguments_of("dm", run.dm):
        plant = Plant(geometry=geometry, wfs=ShackHartmann(geometry, device, dtype, run.wfs.model),
                      fried=FriedModel(geometry, device, dtype), dm=DeformableMirror(geometry, run.dm.coupling, device,
                                                                                    dtype),
                      noise_variance=run.wfs.noise_variance, dm_fit=run.dm.fit or "interpolate", L0=a.L0,
                      device=device, dtype=dtype, cache=cache)
    return System(plant=plant, atmosphere=atmosphere, schedule=schedule)


def build_turbulence_model(run: RunConfig, plant: Plant) -> TurbulenceModel:
    """The run's shared turbulence model (``model`` group, the configured atmosphere as its prior)."""
    m = run.model
    prior = run.atmosphere.prior()
    if m.driving_noise == "layered" and m.layers is not None:
        prior = dataclasses.replace(prior, layers=prior.layers.strongest(m.layers))
    with arguments_of("model", m):
        return build_model(m.driving_noise, plant.geometry, prior, m.ar1, m.horizon, plant.device,
                           plant.dtype, m.sampler, oversample=m.oversample, margin=m.margin, boiling=m.boiling,
                           refine=m.refine_window if m.refines(run) else None)


def build_profiler(run: RunConfig, system: System):
    """The run's profiler: the oracle (reads the simulator's schedule) or the estimator (sees the plant only)."""
    p, plant, prior = run.profiler, system.plant, run.atmosphere.prior()
    if p.name == "oracle":
        return OracleProfiler(system.schedule)
    with arguments_of("profiler", p):
        estimator = TurbulenceEstimator(plant.geometry, plant.fried, prior, window=p.window, lags=p.lags,
                                        restart=p.restart, restart_window=p.restart_window)
    layers = None
    if p.fits_layers(run):
        with arguments_of("profiler", p, "layers"):
            layers = LayerVelocityEstimator(plant.geometry, prior, estimator.statistics.forgetting,
                                            plant.fried.device, plant.fried.dtype)
    with arguments_of("profiler", p):
        return EstimatedProfiler(plant, prior, estimator, layers, p.interval, p.warmup, p.tolerance)


class Built(NamedTuple):
    system: System
    model: TurbulenceModel | None
    controller: Controller


def build_run(run: RunConfig) -> Built:
    """System, shared turbulence model (Kalman-type laws only) and controller of a validated run config."""
    system = build_system(run)
    needs_model = CONTROLLERS[run.controller.name].cls.needs_model
    model = build_turbulence_model(run, system.plant) if needs_model else None
    controller = build_controller(system.plant, run.controller, model=model, seed=run.sim.seed)
    if needs_model:                 # the Kalman-type laws command through the DM fit: build it (or read it from
        _ = system.plant.fit_matrix  # the cache) with the run, not inside the first timed step
    return Built(system, model, controller)


def draw_geometry(run: RunConfig, geometry: Geometry, run_dir: str) -> list[str]:
    """Figure 1 of the run: <run_dir>/geometry.png and .svg (:func:`aotorch.figures.geometry_figure`), with what the
    law draws over the pupil (:meth:`aotorch.controllers.base.Controller.geometry_overlay`: the LETKF's partitions
    as it builds them). Returns the paths."""
    from .figures import geometry_figure, save

    c, t = run.controller, run.telescope
    overlay = CONTROLLERS[c.name].cls.geometry_overlay(c, geometry)
    title = (f"{t.name}: {t.n_subaps} x {t.n_subaps} subapertures ({geometry.n_valid_subaps} valid), "
             f"{geometry.n_actuators} actuators" + (f"; {overlay.caption}" if overlay.caption else ""))
    os.makedirs(run_dir, exist_ok=True)
    return save(geometry_figure(geometry, overlay.decompositions, overlay.margin, title),
                os.path.join(run_dir, "geometry"))


def setup_id(run: RunConfig) -> str:
    """Fingerprint of everything but the control law, its turbulence model and the bookkeeping (telescope,
    atmosphere with its change, WFS, DM, steps, burn-in, seed, dtype): the report pairs losses by it."""
    cfg = plain(run)
    for group in ("controller", "model"):
        cfg.pop(group)
    for key in ("progress", "log_interval", "image_interval", "image_scale", "draw_geometry", "cache_dir", "device",
                "divergence_windows", "max_memory_gb", "threads", "workers", "reference_interval"):
        cfg["sim"].pop(key)
    return fingerprint(cfg)[:16]


def model_id(run: RunConfig) -> str:
    """Fingerprint of the turbulence model group (laws on the same model_id share (a, Q))."""
    return fingerprint(plain(run)["model"])[:16]


def default_threads(concurrent_jobs: int = 1) -> int:
    """The cores this process may use, shared by the jobs that run at once (at least 1)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cores // max(1, concurrent_jobs))


def set_threads(threads: int, workers: int | None = None) -> None:
    """torch intra-op threads and the BLAS / OpenMP pools (threadpoolctl) of this process, and the worker threads
    of the batched eigendecompositions (:func:`aotorch.linalg.set_workers`; None: unchanged)."""
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    threadpool_limits(limits=threads)
    if workers is not None:
        set_workers(workers)


def run_experiment(cfg: RunConfig | Mapping[str, Any], run_dir: str,
                   share: tuple[int, int] | None = None) -> dict[str, Any]:
    """Run the experiment described by ``cfg`` (a RunConfig, or a composed config to validate), writing into
    ``run_dir``.

    ``share``: the (threads, workers) that ``sim.threads`` / ``sim.workers`` null stand for (default: 1 intra-op
    thread, and the cores as eigendecomposition workers; a launcher's job gets its share of the cores).
    Validation (ConfigError) happens before anything is written; summary.json is written last, atomically.
    Returns the summary.
    """
    run = cfg if isinstance(cfg, RunConfig) else parse_config(cfg)
    sim = run.sim
    threads, workers = share or (1, default_threads())
    set_threads(sim.threads or threads, sim.workers or workers)
    t0 = time.perf_counter()
    if sim.steps == 0:
        system = build_system(run)
        if sim.draw_geometry:
            draw_geometry(run, system.plant.geometry, run_dir)
        summary = _summary_head(run, system)
        write_json_atomic(os.path.join(run_dir, "summary.json"), summary)
        return summary
    system, _, controller = build_run(run)
    if sim.draw_geometry:
        draw_geometry(run, system.plant.geometry, run_dir)
    summary = _summary_head(run, system)
    summary["build_s"] = time.perf_counter() - t0
    log.info("built %s / %s in %.2f s", run.telescope.name, run.controller.name, summary["build_s"])
    profiler = build_profiler(run, system)
    references = ReferenceRows(system.plant, sim.steps, sim.reference_interval) if sim.reference_interval else None
    logger = RunLogger(run_dir, sim.burn_in, sim.image_scale)
    try:
        result = run_loop(system, controller, sim.steps, seed=sim.seed, log_interval=sim.log_interval,
                          image_interval=sim.image_interval, logger=logger, progress=sim.progress,
                          divergence_windows=sim.divergence_windows, profiler=profiler, references=references)
    except BaseException:
        logger.writer.close()          # what was logged stays readable; no summary.json
        raise
    s2 = result.sigma2[sim.burn_in:].double()
    mean_s2 = float(s2.mean())
    summary.update({
        "coherent_energy": float(coherent_energy(s2).mean()),
        "coherent_energy_marechal": math.exp(-mean_s2),
        "residual_variance": mean_s2,
        "open_loop_variance": float(result.open_loop[sim.burn_in:].double().mean()),
        "wall_s": result.wall_s, "ms_per_step": result.ms_per_step,
        "ms_per_step_median_window": result.ms_per_step_median_window,
    })
    summary.update(controller.summary())
    summary.update(profiler.summary())
    if references is not None:
        summary.update(references.summary(sim.burn_in))
    if CONTROLLERS[run.controller.name].cls.needs_model:
        summary["model_id"] = model_id(run)
    logger.close(hparams(run), {k: summary[k] for k in ("coherent_energy", "residual_variance", "ms_per_step")})
    write_json_atomic(os.path.join(run_dir, "summary.json"), summary)
    log.info("%d frames in %.2f s (%.3g ms per frame): coherent energy %.6g", sim.steps, result.wall_s,
             result.ms_per_step, summary["coherent_energy"])
    return summary


def _hparam_kinds() -> dict[str, type]:
    """{``controller.<field>``: float or str} over every registered law's schema, and the model's fields: the
    hparams every run writes (numbers as float, text and flags as str)."""
    kinds: dict[str, type] = {}
    for prefix, schemas in (("controller", [law.schema for law in CONTROLLERS.values()]), ("model", [ModelConfig])):
        for schema in schemas:
            for f in dataclasses.fields(schema):
                numeric = any(t in str(f.type) for t in ("int", "float")) and "str" not in str(f.type)
                kinds.setdefault(f"{prefix}.{f.name}", float if numeric else str)
    return kinds


def hparams(run: RunConfig) -> dict[str, Any]:
    """The run's TensorBoard hparams, with the same keys in every run: the setup (telescope, noise, steps, burn-in,
    seed, dtype, profiler), the model's fields and the union of every law's fields, so that the HParams table of a
    logdir with several laws has a column for each. A field the run's law (or a law without a turbulence model)
    does not have is NaN (numbers) or '' (text); flags are 'true' / 'false'."""
    cfg = plain(run)
    given = {f"controller.{k}": v for k, v in cfg["controller"].items()}
    if CONTROLLERS[run.controller.name].cls.needs_model:
        given.update({f"model.{k}": v for k, v in cfg["model"].items()})
    out: dict[str, Any] = {"telescope": run.telescope.name, "controller": run.controller.name,
                           "noise_variance": run.wfs.noise_variance, "steps": run.sim.steps,
                           "burn_in": run.sim.burn_in, "seed": run.sim.seed, "dtype": run.sim.dtype,
                           "profiler": run.profiler.name}
    for key, kind in _hparam_kinds().items():
        value = given.get(key)
        if kind is float:
            out[key] = float(value) if isinstance(value, (int, float)) else math.nan
        else:
            out[key] = "" if value is None else str(value).lower() if isinstance(value, bool) else str(value)
    return out


def _summary_head(run: RunConfig, system: System) -> dict[str, Any]:
    g = system.plant.geometry
    return {"telescope": run.telescope.name, "controller": run.controller.name, "n_actuators": g.n_actuators,
            "n_subaps": g.n_valid_subaps, "n": g.n_state, "p": g.n_slopes, "n_pix": g.n_pix, "steps": run.sim.steps,
            "burn_in": run.sim.burn_in, "seed": run.sim.seed, "device": str(system.plant.device),
            "dtype": run.sim.dtype, "noise_variance": run.wfs.noise_variance, "setup_id": setup_id(run),
            "threads": torch.get_num_threads(), "workers": get_workers()}
