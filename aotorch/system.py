"""The simulated SCAO system: geometry, atmosphere, WFS, DM and noise, as tensors on one device."""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from .atmosphere import FrozenFlowAtmosphere
from .config import ConfigError, RunConfig
from .dm import DeformableMirror
from .geometry import Geometry, build_geometry
from .wfs import FriedModel, ShackHartmann


def cached(cache_dir: str | None, prefix: str, key: str, compute):
    """compute() once per ``key`` (any torch.save-able value): kept as ``<cache_dir>/<prefix>-<sha256(key)>.pt``,
    written to a temporary file then renamed, so concurrent sweep jobs never read half a file.
    Returns (value, hit)."""
    if not cache_dir:
        return compute(), False
    path = os.path.join(cache_dir, f"{prefix}-{hashlib.sha256(key.encode()).hexdigest()[:20]}.pt")
    if os.path.exists(path):
        return torch.load(path, map_location="cpu"), True
    value = compute()
    os.makedirs(cache_dir, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix=".tmp")
    os.close(fd)
    torch.save(value, tmp)
    os.replace(tmp, path)
    return value, False


@dataclass
class System:
    """Everything a control law may know about the plant (never the turbulence itself).

    Attributes: geometry, atmosphere, wfs (geometric SH), fried (model matrix D), dm, noise_variance
    (rad^2 per slope), device, dtype, and the run config (``config``).
    """

    config: RunConfig
    geometry: Geometry
    atmosphere: FrozenFlowAtmosphere
    wfs: ShackHartmann
    fried: FriedModel
    dm: DeformableMirror
    noise_variance: float
    device: torch.device
    dtype: torch.dtype

    @cached_property
    def pupil(self) -> torch.Tensor:
        """[n_pix, n_pix] bool pupil mask on the device."""
        return torch.as_tensor(self.geometry.pupil, device=self.device)

    @cached_property
    def pupil_index(self) -> torch.Tensor:
        """[n_pupil] flat indices of the pupil pixels (integer indexing needs no host sync on a GPU)."""
        return torch.as_tensor(np.flatnonzero(self.geometry.pupil), device=self.device)

    @cached_property
    def interaction_matrix(self) -> torch.Tensor:
        """M_int = S N [p, n_act], the true slopes of each actuator poke."""
        return self.dm.interaction_matrix(self.wfs)

    def dm_slopes(self, u: torch.Tensor) -> torch.Tensor:
        """S N u [..., p]: the WFS slopes of the DM surface of commands u [..., n_act] (= M_int u)."""
        return self.wfs.slopes(self.dm.surface(u))

    @cached_property
    def fit_matrix(self) -> torch.Tensor:
        """F [n_act, n_act]: phase at the actuators -> commands, by ``dm.fit``: ``interpolate``
        (DeformableMirror.fit_matrix) or ``minimum_variance`` (DeformableMirror.minimum_variance_fit, cached in
        ``sim.cache_dir`` under a hash of the geometry, coupling and L0)."""
        if self.config.sim.dm_fit == "interpolate":
            return self.dm.fit_matrix()
        g, L0 = self.geometry, self.config.atmosphere.L0
        key = json.dumps([1, g.diameter, g.n_subaps, g.pixels_per_subap, g.threshold, self.dm.coupling, L0])
        fit, _ = cached(self.config.sim.cache_dir, "fit", key, lambda: self.dm.minimum_variance_fit(L0).cpu())
        return fit.to(self.device, self.dtype)

    def turbulence_params(self, k: int) -> dict:
        """The turbulence parameters (r0, wind_scale) in force at frame k, as an ideal profiler would report."""
        return self.atmosphere.params(k)


def build_system(cfg: RunConfig, steps: int | None = None) -> System:
    """Build the plant described by a validated config on ``cfg.sim.device``."""
    try:
        return _build(cfg, steps)
    except ValueError as err:        # a component rejected a value the config layer let through
        raise ConfigError(str(err)) from None


def _build(cfg: RunConfig, steps: int | None) -> System:
    device, dtype = cfg.sim.torch_device(), cfg.sim.torch_dtype
    t, a = cfg.telescope, cfg.atmosphere
    geometry = build_geometry(t.diameter, t.n_subaps, t.pixels_per_subap, t.transmission_threshold)
    atmosphere = FrozenFlowAtmosphere(
        n_pix=geometry.n_pix, pixel_scale=geometry.pixel_scale, r0=a.r0, L0=a.L0, speeds=a.speeds,
        directions_deg=a.directions, fractions=a.fractions, dt=a.dt,
        seed=cfg.sim.seed, device=device, dtype=dtype,
        schedule=None if a.change is None else a.change.as_schedule())
    return System(config=cfg, geometry=geometry, atmosphere=atmosphere,
                  wfs=ShackHartmann(geometry, device, dtype, cfg.sim.wfs_model), fried=FriedModel(geometry, device, dtype),
                  dm=DeformableMirror(geometry, cfg.sim.dm_coupling, device, dtype),
                  noise_variance=cfg.sim.noise_variance, device=device, dtype=dtype)
