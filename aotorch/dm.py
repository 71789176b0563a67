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

    def adjoint(self, phase: torch.Tensor) -> torch.Tensor:
        """N^T phase, the transpose of :meth:`surface`: [..., n_pix, n_pix] -> [..., n_act], H phase H^T at the valid
        actuators, in the dtype and on the device of ``phase`` (the influence functions cast to them)."""
        h = self.h1d.to(phase.device, phase.dtype)
        return (h @ phase @ h.T).flatten(-2)[..., self.actuator_index.to(phase.device)]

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

    def pupil_gram(self) -> tuple[torch.Tensor, torch.Tensor]:
        r"""(G, s) in float64 on the CPU: G = N_P^T N_P [n_act, n_act] and s = N_P^T 1 [n_act], N_P the DM on the
        pupil pixels P (mask M), from the separable influence functions:

            G[a, b] = sum_{y, x} M(y, x) h_ra(y) h_rb(y) h_ca(x) h_cb(x) = (Q M Q^T)[(r_a, r_b), (c_a, c_b)],

        Q[(r, r'), y] = h_r(y) h_r'(y) [n_a^2, n_pix]: 2 n_a^2 n_pix (n_pix + n_a^2) flop instead of the dense
        2 n_P n_act^2."""
        g = self.geometry
        h = self.h1d.to("cpu", torch.float64)                                    # [n_a, n_pix]
        n_a = h.shape[0]
        mask = torch.as_tensor(g.pupil, dtype=torch.float64)                     # [n_pix, n_pix], rows = y
        q = (h[:, None, :] * h[None, :, :]).reshape(n_a * n_a, -1)               # [n_a^2, n_pix]
        full = q @ mask @ q.T                                                    # [(r, r'), (c, c')]
        rc = torch.as_tensor(g.actuator_rc)
        r, c = rc[:, 0], rc[:, 1]
        return full[(r[:, None] * n_a + r[None, :]), (c[:, None] * n_a + c[None, :])], self.adjoint(mask)

    def fit_method(self, method: str = "auto") -> str:
        """The evaluation of :meth:`minimum_variance_fit`: ``direct`` up to 1000 actuators, else ``lattice``."""
        if method not in ("auto", "direct", "lattice"):
            raise ArgumentError("method", f"must be auto, direct or lattice, got {method!r}")
        return method if method != "auto" else "direct" if self.geometry.n_actuators <= 1000 else "lattice"

    def fit_flop(self, method: str = "auto") -> float:
        """Flop of :meth:`minimum_variance_fit` by ``method`` (the products; the two solves add 2 n_act^3)."""
        g = self.geometry
        n_act, n_a, n_pix = g.n_actuators, g.n_subaps + 1, g.n_pix
        if self.fit_method(method) == "direct":
            return 4.0 * int(g.pupil.sum()) * n_act ** 2
        return 2.0 * n_a ** 2 * n_pix * (n_pix + n_a ** 2) + 2.0 * n_act * n_a * n_pix * (n_pix + n_a)

    def minimum_variance_fit(self, L0: float, chunk: int = 8192, method: str = "auto") -> torch.Tensor:
        """F = (N_P^T N_P)^{-1} N_P^T Sigma_pa Sigma_aa^{-1} [n_act, n_act]: the commands minimising
        E || N u - phi ||^2 over the pupil pixels P given the phase at the actuators, for Von Karman phase.

        Sigma_pa Sigma_aa^{-1} phi_a is the conditional mean of the pupil phase given its actuator values (the
        Von Karman interpolation, independent of r0); N_P [n_pix_pupil, n_act] is the DM on the pupil pixels.
        Two exact evaluations of G = N_P^T N_P and C = N_P^T Sigma_pa:

        * ``direct``: chunked dense products of N_P with itself and with Sigma_pa, B_VK(r) by linear
          interpolation of a table every D / 2^16 (relative error < 1e-6); 4 n_P n_act^2 flop (16 m: 2.4e11);
        * ``lattice``: G from the separable influence functions (:meth:`pupil_gram`) and, since every actuator
          sits on the pixel lattice (a corner, half a pixel from the centres), Sigma_pa[:, a] is a crop of one
          table T[di, dj] = B_VK(pixel (|(di + 1/2, dj + 1/2)|)) of (2 n_pix + 1)^2 offsets, so that
          C[:, a] = (h (M o crop_a) h^T)[r_b, c_b]: 2 n_act n_a n_pix (n_pix + n_a) flop (40 m: 5.6e11, against
          5.4e13 direct), B_VK exact.

        ``auto``: ``direct`` up to 1000 actuators (8 m, 16 m), ``lattice`` above. Computed and returned in float64
        on the CPU (the caller casts).
        """
        from .turbulence import von_karman_covariance

        g = self.geometry
        method = self.fit_method(method)
        xy_a = torch.as_tensor(g.actuator_xy, dtype=torch.float64)
        if method == "lattice":
            gram, _ = self.pupil_gram()
            cross = self._lattice_cross(L0)
        else:
            gram, cross = self._direct_products(L0, chunk, xy_a)
        s_aa = von_karman_covariance(torch.cdist(xy_a, xy_a), 1.0, L0)
        return torch.linalg.solve(gram, torch.linalg.solve(s_aa, cross.T).T)     # cross Sigma_aa^{-1} (symmetric)

    def _direct_products(self, L0: float, chunk: int, xy_a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N_P^T N_P, N_P^T Sigma_pa) by chunked dense products over the pupil pixels (float64, CPU)."""
        from .turbulence import von_karman_covariance

        g = self.geometry
        step = g.diameter / 2 ** 16
        table = torch.as_tensor(von_karman_covariance(step * np.arange(int(1.5 * 2 ** 16) + 2), 1.0, L0))

        def cov(r: torch.Tensor) -> torch.Tensor:
            t = r / step
            i = t.long()
            return torch.lerp(table[i], table[i + 1], t - i)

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
        return gram, cross

    def _lattice_cross(self, L0: float) -> torch.Tensor:
        """C = N_P^T Sigma_pa [n_act, n_act] from crops of one covariance table (see :meth:`minimum_variance_fit`)."""
        from .turbulence import von_karman_covariance

        g = self.geometry
        n, q = g.n_pix, g.pixels_per_subap
        offsets = torch.arange(-n, n + 1, dtype=torch.float64) + 0.5                 # pixel centre - corner
        table = torch.as_tensor(von_karman_covariance(g.pixel_scale * torch.hypot(offsets[:, None],
                                                                                   offsets[None, :]).numpy(), 1.0, L0))
        mask = torch.as_tensor(g.pupil, dtype=torch.float64)
        cross = torch.empty(g.n_actuators, g.n_actuators, dtype=torch.float64)
        for a, (r, c) in enumerate(g.actuator_rc.tolist()):
            crop = table[n - r * q:2 * n - r * q, n - c * q:2 * n - c * q]             # B(x_p - x_a) [n_pix, n_pix]
            cross[:, a] = self.adjoint(mask * crop)                                   # N_P^T Sigma_pa[:, a]
        return cross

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
