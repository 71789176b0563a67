"""The AR1 turbulence model shared by KF, ETKF and LETKF, its Von Karman sampler, and pseudo-open-loop slopes.

State x_k = [phi_k; phi_{k-1}] on the valid actuators (n = 2 n_act), dynamics
    x_{k+1} = A1 x_k + v_k,   A1 = [[a I, 0], [I, 0]],   Cov v = blockdiag((1 - a^2) Sigma_phi, 0),
observation (pseudo-open-loop slopes of the two-frame-delay loop)
    y_pol_k = y_k + M_int u_{k-2} = [0 D] x_k + w_k,   w_k ~ N(0, sigma_w^2 I).
Sigma_phi is the covariance of the sampler below, which equals the Von Karman covariance between actuator
positions (total r0) whenever its circulant embedding is positive (the default torus makes it so); every law
uses this same Sigma_phi so that a loss against the KF measures the ensemble approximation alone.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import torch

from ..atmosphere import fft_size, von_karman_covariance
from ..config import number, require
from ..geometry import Geometry


def torus_size(n_side: int, pitch: float, L0: float, r0: float = 1.0) -> tuple[int, np.ndarray]:
    """The smallest 5-smooth T >= max(2 n_side, 2.5 L0 / pitch) whose circulant embedding of the Von Karman
    covariance is non-negative (exact minimum-image distances for every actuator pair, no clipping; gives up
    after 4x and clips). Returns (T, eigenvalues lambda [T, T])."""
    need = max(2 * n_side, math.ceil(2.5 * L0 / pitch))
    T = fft_size(need)
    while True:
        i = np.arange(T)
        i = np.minimum(i, T - i)
        lam = np.fft.fft2(von_karman_covariance(pitch * np.hypot(i[:, None], i[None, :]), r0, L0)).real
        if lam.min() >= -1e-12 * lam.max() or T >= 4 * need:
            return T, lam
        T = fft_size(T + 1)


class VonKarmanSampler:
    """Draws phi ~ N(0, Sigma_phi) on the valid actuators by circulant embedding (Dietrich & Newsam 1997).

    On a T x T torus of pitch d the covariance c(r) = B_VK(|r|_min-image) is circulant with eigenvalues
    lambda = FFT2(c) (real); e = FFT2(sqrt(lambda / T^2) (xi_1 + i xi_2)), xi iid N(0, 1), has real and imaginary
    parts that are two independent samples of covariance circ(c). Negative lambda (a too small torus) are clipped
    to 0 and :attr:`covariance` is then the clipped embedding's covariance, computed exactly, never B_VK silently.

    Cost per draw of m members: m T^2 / 2 normal draws and ceil(m/2) complex FFTs of T x T, about
    2.5 m T^2 log2(T^2) flop (40 m, T = 162, m = 197: 0.2 GFLOP), instead of 2 n_act^2 m = 10.6 GFLOP for a
    dense Cholesky factor.
    ``method="cholesky"`` draws L xi with L the Cholesky factor of :attr:`covariance` (same law, cheaper for
    small pupils: the FFT's cost is dominated by drawing T^2 normals per two members); ``auto`` takes Cholesky up
    to 1000 actuators (8 m, 16 m) and the FFT above (40 m).

    Args:
        geometry: actuator grid; r0, L0 in m (r0 at the science wavelength); device, dtype of the samples;
        method: ``auto`` | ``fft`` | ``cholesky``.
    """

    def __init__(self, geometry: Geometry, r0: float, L0: float, device, dtype, method: str = "auto"):
        self.T, lam = torus_size(geometry.n_subaps + 1, geometry.pitch, L0, r0)
        self.clipped_fraction = float(-lam[lam < 0].sum() / np.abs(lam).sum())
        lam = np.clip(lam, 0.0, None)
        c_emb = np.fft.ifft2(lam).real                             # covariance of the embedding (== c if lam >= 0)
        rc = geometry.actuator_rc
        dr = (rc[:, None, 0] - rc[None, :, 0]) % self.T
        dc = (rc[:, None, 1] - rc[None, :, 1]) % self.T
        self.r0, self.L0 = float(r0), float(L0)
        self.covariance = torch.as_tensor(c_emb[dr, dc], device=device, dtype=dtype)      # [n_act, n_act]
        self._sqrt_lam = torch.as_tensor(np.sqrt(lam / self.T ** 2), device=device,
                                         dtype=torch.float64 if dtype == torch.float64 else torch.float32)
        self._flat = torch.as_tensor(rc[:, 0] * self.T + rc[:, 1], device=device)
        self.device, self.dtype = torch.device(device), dtype
        n = geometry.n_actuators
        if method == "auto":      # measured on 2 CPU cores: Cholesky is faster up to 16 m (877 actuators)
            method = "cholesky" if n <= 1000 else "fft"
        if method not in ("fft", "cholesky"):
            raise ValueError(f"controller.sampler must be one of auto, fft, cholesky, got {method!r}")
        self.method = method
        if method == "cholesky":
            jitter = 1e-12 * float(self.covariance.diagonal().mean())
            eye = torch.eye(n, device=device, dtype=torch.float64)
            self._chol = torch.linalg.cholesky(self.covariance.double() + jitter * eye).to(dtype)

    def sample(self, m: int, generator: torch.Generator) -> torch.Tensor:
        """m independent draws of N(0, covariance) -> [n_act, m]."""
        if self.method == "cholesky":
            xi = torch.randn(self._chol.shape[0], m, generator=generator, device=self.device, dtype=self.dtype)
            return self._chol @ xi
        h = (m + 1) // 2
        xi = torch.randn(2, h, self.T, self.T, generator=generator, device=self.device, dtype=self._sqrt_lam.dtype)
        e = torch.fft.fft2(self._sqrt_lam * torch.complex(xi[0], xi[1]))
        fields = torch.cat([e.real, e.imag], dim=0).reshape(2 * h, -1)[:m]
        return fields[:, self._flat].T.to(self.dtype).contiguous()


def parse_ar1(cfg: Mapping[str, Any]) -> float:
    """controller.ar1: the AR1 coefficient a, in (0, 1)."""
    return number(cfg, "ar1", "controller", lo=0, hi=1, lo_open=True, hi_open=True)


def scaled_model(a: float, r0_model: float, params: Mapping[str, float]) -> tuple[float, float]:
    """Model update for new turbulence parameters: Sigma_phi scales as (r0 / r0_model)^(-5/3) and the AR1
    decorrelation follows the wind, a -> a^wind_scale (a = exp(-v dt / l) for frozen flow). Returns
    (a_new, sigma_scale)."""
    scale = (params["r0"] / r0_model) ** (-5.0 / 3.0)
    a_new = a ** max(params["wind_scale"], 1e-6)
    require(0.0 < a_new < 1.0, "controller.ar1", f"the wind change gives a = {a_new}, outside (0, 1)")
    return a_new, scale
