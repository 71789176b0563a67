"""Memory estimates of everything that scales with user input, checked before anything is allocated.

Each estimate is in bytes, from the sizes alone (no allocation): the geometry (the illuminated-fraction grid of
32 x 32 samples per subaperture), the atmosphere (:func:`aotorch.atmosphere.atmosphere_bytes`), the
minimum-variance DM fit of the laws on the turbulence model, what grows with the run length (the per-frame series,
the profiler's history) and the control law's own (:meth:`aotorch.controllers.base.Controller.memory_bytes`).
The counts of valid actuators and slopes are bounded from the pupil area (pi/4 of the grid), so huge sizes are
refused before even the geometry is built.
"""
from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass

from .atmosphere import atmosphere_bytes
from .schema import ConfigError

GB = 1024 ** 3


def available_bytes() -> int:
    """MemAvailable of /proc/meminfo (Linux), else the free physical pages."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


@dataclass(frozen=True)
class Sizes:
    """Upper estimates of the system's sizes from its configuration: actuators, slopes, pupil pixels."""

    n_subaps: int
    n_pix: int
    n_act: int
    p: int

    @classmethod
    def of(cls, n_subaps: int, pixels_per_subap: int) -> Sizes:
        area = math.pi / 4
        n_act = math.ceil(area * (n_subaps + 2) ** 2)
        return cls(n_subaps, n_subaps * pixels_per_subap, n_act, 2 * math.ceil(area * (n_subaps + 1) ** 2))


def geometry_bytes(s: Sizes) -> int:
    """The illuminated-fraction grid (32 samples per subaperture side, float64 coordinates and bool mask) and
    the pupil masks."""
    grid = (32 * s.n_subaps) ** 2
    return 3 * 8 * grid + 9 * s.n_pix ** 2


def plant_bytes(s: Sizes, element: int) -> int:
    """DM influence, WFS weights, one frame's temporaries."""
    return element * (12 * s.n_pix ** 2 + 4 * s.n_pix * s.n_subaps)


def minimum_variance_fit_bytes(s: Sizes, chunk: int = 8192) -> int:
    """Gram and cross products [n_act^2], Sigma_aa, and the larger of the direct evaluation's [chunk, n_act] blocks
    and the lattice evaluation's separable Gram [n_a^2, n_a^2] and covariance table [(2 n_pix + 1)^2] (float64)."""
    n_a2 = (s.n_subaps + 1) ** 2
    return 8 * (4 * s.n_act ** 2 + max(3 * chunk * s.n_act, n_a2 ** 2 + 2 * n_a2 * s.n_pix + (2 * s.n_pix + 1) ** 2))


def reference_bytes(s: Sizes, steps: int, element: int) -> int:
    """The reference rows (:mod:`aotorch.references`): the separable Gram [n_a^2, n_a^2] and its factor
    Q [n_a^2, n_pix] (float64, n_a = n_subaps + 1), G, its eigenvectors and the projector [n_act^2] (float64), the
    two DM fits and three series of ``steps`` (the minimum-variance fit's build: :func:`run_estimate`)."""
    n_a2 = (s.n_subaps + 1) ** 2
    return 8 * (n_a2 ** 2 + 2 * n_a2 * s.n_pix + 4 * s.n_act ** 2) + 2 * element * s.n_act ** 2 \
        + 3 * element * steps


def series_bytes(steps: int, element: int, log_interval: int, estimates: int) -> int:
    """What grows with the run length: the per-frame residual and open-loop variances ([steps] each, in the run's
    dtype) and their float64 copies for the averages, one step time per log window (a Python float in a list) and,
    with the estimated profiler, its history of ``estimates`` entries (a small dict each)."""
    return steps * (2 * element + 3 * 8) + 32 * (steps // log_interval + 1) + 1024 * estimates


def run_estimate(run) -> list[tuple[str, str, int]]:
    """(driving field, what, bytes) of every allocation that scales with the input of the run config."""
    t, sim = run.telescope, run.sim
    s = Sizes.of(t.n_subaps, t.pixels_per_subap)
    element = 4 if sim.dtype == "float32" else 8
    import torch

    dtype = torch.float32 if element == 4 else torch.float64
    out = [("telescope.n_subaps", "the geometry", geometry_bytes(s)),
           ("telescope.n_subaps", "the plant (DM, WFS)", plant_bytes(s, element)),
           ("telescope.n_subaps", "the atmosphere", atmosphere_bytes(s.n_pix, len(run.atmosphere.speeds), dtype))]
    estimates = sim.steps // run.profiler.interval + 1 if run.profiler.name == "estimated" else 0
    out.append(("sim.steps", f"the per-frame series of {sim.steps} frames",
                series_bytes(sim.steps, element, sim.log_interval, estimates)))
    if sim.reference_interval:
        out.append(("sim.reference_interval", "the reference rows", reference_bytes(s, sim.steps, element)))
    from .controllers import CONTROLLERS
    from .controllers.layered import layered_form

    law = CONTROLLERS[run.controller.name].cls
    if law.needs_model and run.model.driving_noise == "layered":
        law = layered_form(law) or law        # the law that runs: its allocations on the layered state
    # built once for the laws on the turbulence model (they command by F) and for the reference rows
    if law.needs_model and run.dm.fit == "minimum_variance":
        out.append(("dm.fit", "the minimum-variance DM fit", minimum_variance_fit_bytes(s)))
    elif sim.reference_interval:
        out.append(("sim.reference_interval", "the minimum-variance DM fit", minimum_variance_fit_bytes(s)))
    return out + law.memory_bytes(run, s, element)


def check_memory(run, limit_gb: float | None) -> None:
    """Raise ConfigError('<field>: ...') when the estimate of the run exceeds ``limit_gb`` (None: 80 % of the
    memory available now). The field named is the one whose allocation is largest."""
    limit = 0.8 * available_bytes() if limit_gb is None else limit_gb * GB
    parts = run_estimate(run)
    total = sum(b for _, _, b in parts)
    if total <= limit:
        return
    field, what, biggest = max(parts, key=lambda p: p[2])
    value = functools.reduce(getattr, field.split("."), run)
    raise ConfigError(f"{field}: {value} needs about {total / GB:.3g} GB ({what}: {biggest / GB:.3g} GB), over "
                      f"sim.max_memory_gb = {limit / GB:.3g}")
