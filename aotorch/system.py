"""The simulated SCAO system: the plant a control law knows, and the atmosphere only the loop sees."""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import torch

from .arguments import ArgumentError
from .atmosphere import FrozenFlowAtmosphere
from .cache import Cache, announced, fingerprint
from .dm import DeformableMirror
from .geometry import Geometry
from .turbulence import TurbulenceSchedule
from .wfs import FriedModel, ShackHartmann, corner_matrix

DM_FITS = ("interpolate", "minimum_variance")


@dataclass
class Plant:
    """Everything a control law may know: the geometry, the WFS and its Fried model D, the DM, the nominal WFS
    noise variance (rad^2 per slope, as calibrated), the DM fit, the offline-results cache, device and dtype.
    Never the turbulence itself.

    Parameters
    ----------
    dm_fit : ``interpolate`` | ``minimum_variance`` (see :attr:`fit_matrix`).
    L0 : the outer scale (m) the minimum-variance fit assumes.
    cache : where offline results (DM fit, Riccati gains) are kept; ``Cache(None)`` computes every time.
    """

    geometry: Geometry
    wfs: ShackHartmann
    fried: FriedModel
    dm: DeformableMirror
    noise_variance: float
    dm_fit: str
    L0: float
    device: torch.device
    dtype: torch.dtype
    cache: Cache = field(default_factory=lambda: Cache(None))

    def __post_init__(self):
        if self.dm_fit not in DM_FITS:
            raise ArgumentError("dm_fit", f"must be one of {', '.join(DM_FITS)}, got {self.dm_fit!r}")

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
        """M_int = S N [p, n_act], the true slopes of each actuator poke.

        Fried WFS: the map of :meth:`dm_slopes` applied to every poke at once. Poke b puts the surface
        (C H^T)[:, r_b] (C H^T)[:, c_b]^T on the subaperture corners, so the corner values at the actuators are
        G[a, b] = (C H^T)[r_a, r_b] (C H^T)[c_a, c_b]  [n_act, n_act] and M_int = D G (sparse D): two
        products of [n_act, n_act] instead of n_act full-surface pokes. The gradient WFS pokes the full surface."""
        if self.wfs.model != "fried":
            return self.dm.interaction_matrix(self.wfs)
        rc = torch.as_tensor(self.geometry.actuator_rc, device=self.device)
        Hc = self._corner_influence
        G = Hc[rc[:, 0]][:, rc[:, 0]] * Hc[rc[:, 1]][:, rc[:, 1]]
        return self.fried.apply(G)

    @cached_property
    def _corner_influence(self) -> torch.Tensor:
        """C H^T [n_subaps+1, n_subaps+1]: commands on the actuator grid -> DM surface at the subaperture corners,
        along one axis (:func:`aotorch.wfs.corner_matrix`)."""
        return corner_matrix(self.geometry, self.device, self.dtype) @ self.dm.h1d.T

    def dm_slopes(self, u: torch.Tensor) -> torch.Tensor:
        """S N u [p]: the WFS slopes of the DM surface of commands u [n_act] (= M_int u). For the Fried WFS the
        surface is needed only at the corners, (C H^T) U (C H^T)^T: two [n_subaps+1]^2 products instead of the
        n_pix^2 surface (the same linear map, to rounding)."""
        if self.wfs.model != "fried":
            return self.wfs.slopes(self.dm.surface(u))
        na = self.geometry.n_subaps + 1
        grid = u.new_zeros(na * na)
        grid[self.dm.actuator_index] = u
        Hc = self._corner_influence
        corners = (Hc @ grid.reshape(na, na) @ Hc.T).reshape(-1)
        return self.fried.apply(corners[self.dm.actuator_index])

    def fit_key(self) -> str:
        """Fingerprint of everything the minimum-variance fit depends on: its evaluation
        (:meth:`DeformableMirror.fit_method`), the geometry, the coupling and L0."""
        return fingerprint("fit", 3, self.dm.fit_method(), self.geometry, self.dm.coupling, self.L0)

    @cached_property
    def fit_matrix(self) -> torch.Tensor:
        """F [n_act, n_act]: phase at the actuators -> commands, by ``dm_fit`` (:meth:`fit`)."""
        return self.fit(self.dm_fit)

    def fit(self, kind: str) -> torch.Tensor:
        """The DM fit ``kind`` [n_act, n_act] on the plant's device and dtype: ``interpolate``
        (DeformableMirror.fit_matrix, cached under a fingerprint of the geometry and the coupling) or
        ``minimum_variance`` (DeformableMirror.minimum_variance_fit, cached under a fingerprint of the geometry,
        the coupling and L0).
        """
        if kind not in DM_FITS:
            raise ArgumentError("fit", f"must be one of {', '.join(DM_FITS)}, got {kind!r}")
        g = self.geometry
        if kind == "interpolate":                   # float64 M_a^{-1}, cached; cast as dm.fit_matrix does
            prefix, key = "fiti", fingerprint("fit-interpolate", 1, g, self.dm.coupling)
            compute = lambda: self.dm.fit_matrix(dtype=torch.float64).cpu()     # noqa: E731
        else:
            prefix, key = "fit", self.fit_key()
            flop = self.dm.fit_flop() + 2.0 * g.n_actuators ** 3
            compute = lambda: self.dm.minimum_variance_fit(self.L0)      # noqa: E731
            if flop > 1e10:
                compute = announced(f"computing the minimum-variance DM fit of {g.n_actuators} actuators "
                                    f"({self.dm.fit_method()}, {flop:.1e} flop, a float64 result of "
                                    f"{8 * g.n_actuators ** 2 / 1e9:.2g} GB; cached)", compute)
        fit, _ = self.cache.get(prefix, key, compute)
        return fit.to(self.device, self.dtype)


@dataclass
class System:
    """The plant, the atmosphere that drives it and ``schedule``, the truth at each frame (r0, wind scale, WFS
    noise): the loop owns all three; a law receives only ``plant``. ``schedule`` None: the atmosphere's, which
    must then be stationary, with the plant's noise variance."""

    plant: Plant
    atmosphere: FrozenFlowAtmosphere
    schedule: TurbulenceSchedule | None = None

    def __post_init__(self):
        atm = self.atmosphere
        if self.schedule is None:
            if atm.schedule.final != atm.schedule.initial:
                raise ArgumentError("schedule", "must be the one the atmosphere runs on (its turbulence changes)")
            self.schedule = TurbulenceSchedule.stationary(atm.r0, self.plant.noise_variance)
        elif self.schedule is not atm.schedule:
            raise ArgumentError("schedule", "must be the one the atmosphere runs on (atmosphere.schedule)")
        if self.schedule.initial.noise_variance != self.plant.noise_variance:
            raise ArgumentError("schedule", f"must start at the plant's noise variance {self.plant.noise_variance}, "
                                            f"got {self.schedule.initial.noise_variance}")
