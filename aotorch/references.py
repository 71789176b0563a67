r"""Reference rows: what this DM reaches with perfect knowledge, computed by the loop on the run's own screens.

Three residuals per observed frame k (piston removed, over the pupil pixels P, as the laws' sigma^2_k):

* the actuator-phase oracle, ``actuator_phase_<fit>``: the command that acts during frame k is the fit of the
  true phase at the actuators of frame k itself, u = F phi_a(phi_k): no WFS noise, no delay, no estimation
  error; with the minimum-variance fit F_mv (the Kalman-type laws' best) and the interpolating fit
  F_int = M_a^-1 beside it, so that the cost of commanding from actuator values alone is visible;
* the DM fitting limit, ``fitting_limit``: the least-squares projection of the pupil phase onto the influence
  functions, piston removed,

      u* = argmin_u || Pi (phi_P - N_P u) ||^2 = G^+ N_P^T Pi phi_P,   G = N_P^T Pi N_P   [n_act, n_act],

  Pi = I - 1 1^T / n_P (removes the pupil mean): the smallest residual of any command of this DM, so a bound
  on every controller.

Each is reported as the laws' coherent energy is, E = mean_k exp(-sigma^2_k) over the same frames after the same
burn-in (every ``interval``-th frame). No law receives any of this: the loop hands the reference the true phase
after the law's step.

N_P^T N_P comes from the separable influence functions (:meth:`aotorch.dm.DeformableMirror.pupil_gram`: 7e10 flop
at 40 m, against 2.7e13 for the dense N_P).
"""
from __future__ import annotations

import math

import torch

from .metrics import residual_variance
from .system import Plant

ROWS = ("actuator_phase_minimum_variance", "actuator_phase_interpolate", "fitting_limit")


class ReferenceRows:
    """The reference residuals of every ``interval``-th frame (see the module doc), kept on the device.

    Parameters
    ----------
    plant : the plant (geometry, DM, WFS, both DM fits through :meth:`Plant.fit`).
    steps : frames of the run.
    interval : every how many frames a reference is computed (>= 1).
    """

    def __init__(self, plant: Plant, steps: int, interval: int):
        self.plant, self.interval = plant, int(interval)
        dev, dt = plant.device, plant.dtype
        self.fits = {"actuator_phase_minimum_variance": plant.fit("minimum_variance"),
                     "actuator_phase_interpolate": plant.fit("interpolate")}
        gram, s = plant.dm.pupil_gram()
        n_pupil = int(plant.geometry.pupil.sum())
        lam, v = torch.linalg.eigh(gram - torch.outer(s, s) / n_pupil)           # G = N_P^T Pi N_P, PSD
        keep = lam > 1e-12 * lam.max()
        self.projector = ((v[:, keep] / lam[keep]) @ v[:, keep].T).to(dev, dt)   # G^+ [n_act, n_act]
        self.mask = torch.as_tensor(plant.geometry.pupil, device=dev, dtype=dt)
        self.sigma2 = {row: torch.full((steps,), math.nan, device=dev, dtype=dt) for row in ROWS}

    def _residual(self, phi: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return residual_variance(phi - self.plant.dm.surface(u), self.plant.pupil_index)

    def observe(self, k: int, phi: torch.Tensor) -> None:
        """The reference residuals of frame k's true phase phi [n_pix, n_pix] (every ``interval``-th frame)."""
        if k % self.interval:
            return
        a = self.plant.wfs.actuator_phase(phi)
        for row, fit in self.fits.items():
            self.sigma2[row][k] = self._residual(phi, fit @ a)
        inside = self.mask * (phi - phi.flatten()[self.plant.pupil_index].mean())  # Pi phi_P, 0 outside P
        b = self.plant.dm.adjoint(inside)                                          # N_P^T Pi phi_P [n_act]
        self.sigma2["fitting_limit"][k] = self._residual(phi, self.projector @ b)

    def summary(self, burn_in: int) -> dict[str, float]:
        """{'reference_<row>': E over the observed frames >= burn_in, 'reference_<row>_residual': mean sigma^2,
        'reference_frames': their count}."""
        out: dict[str, float] = {}
        for row, s2 in self.sigma2.items():
            s2 = s2[burn_in:].double().cpu()
            s2 = s2[~torch.isnan(s2)]
            out[f"reference_{row}"] = float(torch.exp(-s2).mean())
            out[f"reference_{row}_residual"] = float(s2.mean())
        out["reference_frames"] = int(s2.numel())
        return out
