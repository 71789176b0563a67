"""Zonal deformable mirror: separable Gaussian influence functions, command -> fine phase, command fit."""
from __future__ import annotations

import math

import torch

from .geometry import Geometry


class DeformableMirror:
    """One actuator per valid Fried corner, Gaussian influence functions with coupling c (0.3):

        h(x, y) = c^((x/d)^2 + (y/d)^2) = exp(ln(c) (x^2 + y^2) / d^2),   h(d, 0) = c,

    so the surface of commands u (rad of phase at lambda) is N u = H_y^T U H_x, with U [n_subaps+1, n_subaps+1]
    the commands on the actuator grid (0 at invalid corners) and H [n_subaps+1, n_pix] the 1-D influence
    sampled at pixel centres: two small matmuls instead of a dense [n_pix^2, n_act] matrix.

    .. note:: The DM is instantaneous (no dynamics); the loop applies u_k during frame k+1.
    """

    def __init__(self, geometry: Geometry, coupling: float = 0.3,
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float64):
        if not 0.0 < coupling < 1.0:
            raise ValueError(f"dm.coupling must be in (0, 1), got {coupling}")
        self.geometry, self.coupling = geometry, float(coupling)
        ns, n_pix, d = geometry.n_subaps, geometry.n_pix, geometry.pitch
        x_act = (torch.arange(ns + 1, device=device, dtype=dtype) - ns / 2) * d
        x_pix = (torch.arange(n_pix, device=device, dtype=dtype) + 0.5 - n_pix / 2) * geometry.pixel_scale
        self.h1d = torch.exp(math.log(coupling) * ((x_pix[None, :] - x_act[:, None]) / d) ** 2)  # [ns+1, n_pix]
        rc = torch.as_tensor(geometry.actuator_rc, device=device)
        self._flat = rc[:, 0] * (ns + 1) + rc[:, 1]
        self.device, self.dtype = torch.device(device), dtype

    def surface(self, u: torch.Tensor) -> torch.Tensor:
        """Fine phase N u for commands u [..., n_act] -> [..., n_pix, n_pix]."""
        na = self.geometry.n_subaps + 1
        grid = u.new_zeros(*u.shape[:-1], na * na)
        grid[..., self._flat] = u
        grid = grid.reshape(*u.shape[:-1], na, na)
        return self.h1d.T @ grid @ self.h1d

    def influence_at_actuators(self) -> torch.Tensor:
        """M_a [n_act, n_act], M_a[a, b] = h(x_a - x_b): the DM surface at the actuator positions."""
        rc = torch.as_tensor(self.geometry.actuator_rc, device=self.device, dtype=self.dtype)
        dr = rc[:, None, 0] - rc[None, :, 0]
        dc = rc[:, None, 1] - rc[None, :, 1]
        return torch.exp(math.log(self.coupling) * (dr ** 2 + dc ** 2))

    def fit_matrix(self) -> torch.Tensor:
        """F = M_a^{-1} [n_act, n_act]: commands whose surface interpolates a phase given at the actuators.

        The control laws estimate the phase only at the actuator positions; u = F phi makes the DM surface
        equal phi there (N u)(x_a) = phi_a, and the Gaussian influence functions interpolate in between.
        M_a is symmetric positive definite (diagonally dominant for c = 0.3), so F is well conditioned.
        """
        m = self.influence_at_actuators()
        return torch.cholesky_inverse(torch.linalg.cholesky(m))

    def interaction_matrix(self, wfs, chunk: int = 128) -> torch.Tensor:
        """M_int [p, n_act]: geometric WFS slopes of each actuator poke, M_int[:, a] = S(N e_a).

        Exact for the simulated WFS (both linear), so y_pol = y + M_int u_{k-2} removes the DM exactly.
        """
        n = self.geometry.n_actuators
        cols = []
        for start in range(0, n, chunk):
            idx = torch.arange(start, min(start + chunk, n), device=self.device)
            pokes = torch.zeros(len(idx), n, device=self.device, dtype=self.dtype)
            pokes[torch.arange(len(idx), device=self.device), idx] = 1.0
            cols.append(wfs.slopes(self.surface(pokes)).T)
        return torch.cat(cols, dim=1)
