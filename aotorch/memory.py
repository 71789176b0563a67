"""Memory estimates of everything that scales with user input, checked before anything is allocated.

Each estimate is in bytes, from the sizes alone (no allocation): the geometry (the illuminated-fraction grid of
32 x 32 samples per subaperture), the atmosphere (:func:`aotorch.atmosphere.atmosphere_bytes`), the dense
interaction matrix and reconstructor of the integrator, the KF (Riccati doubling iterates and the gain), the
minimum-variance DM fit, the ensembles ([n, m] blocks, local LETKF batches, Gram matrices, sampler draws) and what
grows with the run length (the per-frame series, the profiler's history).
The counts of valid actuators and slopes are bounded from the pupil area (pi/4 of the grid), so huge sizes are
refused before even the geometry is built.
"""
from __future__ import annotations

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


def integrator_bytes(s: Sizes, element: int) -> int:
    """M_int [p, n_act] built in chunks, M^T M and its factor [n_act^2], the reconstructor [n_act, p]."""
    return element * (3 * s.p * s.n_act + 3 * s.n_act ** 2)


def kf_bytes(s: Sizes) -> int:
    """Dense D [p, n_act], Q, the doubling iterates (A_k, G_k, H_k, the [n, 2n] solve and products: ~10 n^2),
    the innovation covariance [p, p] and the gain [2 n_act, p] (float64)."""
    return 8 * (2 * s.p * s.n_act + 10 * s.n_act ** 2 + s.p ** 2 + 3 * s.p * s.n_act)


def minimum_variance_fit_bytes(s: Sizes, chunk: int = 8192) -> int:
    """Gram and cross products [n_act^2], Sigma_aa, the [chunk, n_act] blocks (float64)."""
    return 8 * (4 * s.n_act ** 2 + 3 * chunk * s.n_act)


def ensemble_bytes(s: Sizes, members: int, element: int, *, local: tuple[int, int, int] | None = None,
                   torus: int | None = None) -> int:
    """X [2 n_act, m] and its forecast, HX [p, m], the driving noise [n_act, m], the analysis temporaries; with
    ``local`` = (B, n_max, p_max) the padded LETKF batches [B, n_max, m], [B, p_max, m] and the Gram and
    eigenvectors [B, m, m]; a Cholesky sampler's factor [n_act^2] or, with ``torus`` T, the FFT draws
    [m, T, T] (complex, twice)."""
    m = members
    total = element * (8 * s.n_act * m + 3 * s.p * m + 4 * m * m)
    if local is not None:
        B, n_max, p_max = local
        total += element * B * (3 * n_max * m + 3 * p_max * m + 4 * m * m)
    total += 16 * 2 * m * torus ** 2 if torus else 8 * s.n_act ** 2
    return total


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
    name = run.controller.name
    if name == "integrator":
        out.append(("telescope.n_subaps", "the integrator's interaction matrix", integrator_bytes(s, element)))
    if name == "kf":
        out.append(("telescope.n_subaps", "the KF Riccati solve", kf_bytes(s)))
    if name in ("kf", "etkf", "letkf") and run.dm.fit == "minimum_variance":
        out.append(("dm.fit", "the minimum-variance DM fit", minimum_variance_fit_bytes(s)))
    if name in ("etkf", "letkf"):
        c = run.controller
        local = None
        if name == "letkf":
            side = math.ceil((t.n_subaps + 1) / c.domains_per_side) + 1        # + 1: merged edge slivers
            n_max = 2 * side ** 2
            p_max = 2 * (side + 1 + 2 * c.margin) ** 2
            local = (c.partitions * c.domains_per_side ** 2, n_max, p_max)
        fft = run.model.sampler == "fft" or (run.model.sampler == "auto" and s.n_act > 1000)
        pitch = t.diameter / t.n_subaps
        torus = max(2 * (t.n_subaps + 1), math.ceil(2.5 * run.atmosphere.L0 / pitch)) if fft else None
        out.append(("controller.members", f"the ensemble of {c.members} members",
                    ensemble_bytes(s, c.members, element, local=local, torus=torus)))
    return out


def check_memory(run, limit_gb: float | None) -> None:
    """Raise ConfigError('<field>: ...') when the estimate of the run exceeds ``limit_gb`` (None: 80 % of the
    memory available now). The field named is the one whose allocation is largest."""
    limit = 0.8 * available_bytes() if limit_gb is None else limit_gb * GB
    parts = run_estimate(run)
    total = sum(b for _, _, b in parts)
    if total <= limit:
        return
    field, what, biggest = max(parts, key=lambda p: p[2])
    value = {"sim.steps": run.sim.steps, "telescope.n_subaps": run.telescope.n_subaps, "dm.fit": run.dm.fit,
             "controller.members": getattr(run.controller, "members", None)}[field]
    raise ConfigError(f"{field}: {value} needs about {total / GB:.3g} GB ({what}: {biggest / GB:.3g} GB), over "
                      f"sim.max_memory_gb = {limit / GB:.3g}")
