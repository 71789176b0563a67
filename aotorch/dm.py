"""Zonal deformable mirror: separable Gaussian influence functions, command -> fine phase, command fit."""
from __future__ import annotations

import math

import numpy as np
import torch

from .arguments import ArgumentError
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
            raise ArgumentError("coupling", f"must be in (0, 1), got {coupling}")
        self.geometry, self.coupling = geometry, float(coupling)
        ns, n_pix, d = geometry.n_subaps, geometry.n_pix, geometry.pitch
        x_act = (torch.arange(ns + 1, device=device, dtype=dtype) - ns / 2) * d
        x_pix = (torch.arange(n_pix, device=device, dtype=dtype) + 0.5 - n_pix / 2) * geometry.pixel_scale
        self.h1d = torch.exp(math.log(coupling) * ((x_pix[None, :] - x_act[:, None]) / d) ** 2)  # [ns+1, n_pix]
        self.actuator_index = torch.as_tensor(geometry.actuator_flat, device=device)   # valid -> grid (flat)
        self.device, self.dtype = torch.device(device), dtype

    def surface(self, u: torch.Tensor) -> torch.Tensor:
        """Fine phase N u for commands u [..., n_act] -> [..., n_pix, n_pix]."""
        na = self.geometry.n_subaps + 1
        grid = u.new_zeros(*u.shape[:-1], na * na)
        grid[..., self.actuator_index] = u
        grid = grid.reshape(*u.shape[:-1], na, na)
        return self.h1d.T @ grid @ self.h1d

    def influence_at_actuators(self) -> torch.Tensor:
        """M_a [n_act, n_act], M_a[a, b] = h(x_a - x_b): the DM surface at the actuator positions."""
        rc = torch.as_tensor(self.geometry.actuator_rc, device=self.device, dtype=self.dtype)
        dr = rc[:, None, 0] - rc[None, :, 0]
        dc = rc[:, None, 1] - rc[None, :, 1]
        return torch.exp(math.log(self.coupling) * (dr ** 2 + dc ** 2))

    def fit_matrix(self, dtype: torch.dtype | None = None) -> torch.Tensor:
        """F = M_a^{-1} [n_act, n_act]: commands whose surface interpolates a phase given at the actuators.

        The control laws estimate the phase only at the actuator positions; u = F phi makes the DM surface
        equal phi there (N u)(x_a) = phi_a, and the Gaussian influence functions interpolate in between.
        M_a is symmetric positive definite (condition number about 15 for c = 0.3), so F is well conditioned.
        Returned in ``dtype`` (default: the DM's).
        """
        from .riccati import flush_tiny

        # in float64 with the subnormal far couplings set to 0 (subnormal arithmetic is slow on CPUs)
        m = flush_tiny(self.influence_at_actuators().to(torch.float64))
        return flush_tiny(torch.cholesky_inverse(torch.linalg.cholesky(m))).to(dtype or self.dtype)

    def minimum_variance_fit(self, L0: float, chunk: int = 8192) -> torch.Tensor:
        """F = (N_P^T N_P)^{-1} N_P^T Sigma_pa Sigma_aa^{-1} [n_act, n_act]: the commands minimising
        E || N u - phi ||^2 over the pupil pixels P given the phase at the actuators, for Von Karman phase.

        Sigma_pa Sigma_aa^{-1} phi_a is the conditional mean of the pupil phase given its actuator values (the
        Von Karman interpolation, independent of r0); N_P [n_pix_pupil, n_act] is the DM on the pupil pixels.
        Sigma is evaluated by linear interpolation of B_VK(r) tabulated every D / 2^16 (relative error < 1e-6);
        cost 2 n_pupil n_act^2 flop (16 m: 1.2e11), meant for up to a few thousand actuators.
        Computed and returned in float64 on the CPU (the caller casts).
        """
        from .turbulence import von_karman_covariance

        g = self.geometry
        step = g.diameter / 2 ** 16
        table = torch.as_tensor(von_karman_covariance(step * np.arange(int(1.5 * 2 ** 16) + 2), 1.0, L0))

        def cov(r: torch.Tensor) -> torch.Tensor:
            t = r / step
            i = t.long()
            return torch.lerp(table[i], table[i + 1], t - i)

        xy_a = torch.as_tensor(g.actuator_xy, dtype=torch.float64)
        rc = torch.as_tensor(g.actuator_rc)
        rows, cols = torch.nonzero(torch.as_tensor(g.pupil), as_tuple=True)
        ps = g.pixel_scale
        xy_p = torch.stack([cols, rows], dim=1).double() * ps + (0.5 * ps - g.diameter / 2)
        h = self.h1d.to("cpu", torch.float64)
        gram = torch.zeros(g.n_actuators, g.n_actuators, dtype=torch.float64)
        cross = torch.zeros_like(gram)
        for start in range(0, len(rows), chunk):
            sl = slice(start, start + chunk)
            n_p = h[rc[:, 0]][:, rows[sl]].T * h[rc[:, 1]][:, cols[sl]].T          # [chunk, n_act]
            s_pa = cov(torch.cdist(xy_p[sl], xy_a))                                 # [chunk, n_act]
            gram += n_p.T @ n_p
            cross += n_p.T @ s_pa
        s_aa = von_karman_covariance(torch.cdist(xy_a, xy_a), 1.0, L0)
        return torch.linalg.solve(gram, torch.linalg.solve(s_aa, cross.T).T)     # cross Sigma_aa^{-1} (symmetric)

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
