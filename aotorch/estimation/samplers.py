"""Exact samplers of stationary Gaussian random fields on the actuator grid (circulant embedding, Cholesky).

A covariance function c(dy, dx) (separations in m, numpy, vectorised) defines C_ij = c(x_i - x_j) between the
valid actuators; both samplers draw z ~ N(0, C_emb) with C_emb the covariance of the circulant embedding, equal to
C whenever the embedding is non-negative (:func:`torus_size` looks for such a torus).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from scipy.fft import next_fast_len

from ..geometry import Geometry

CovarianceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
SAMPLER_METHODS = ("auto", "fft", "cholesky")


def torus_eigenvalues(T: int, pitch: float, fn: CovarianceFn) -> np.ndarray:
    """lambda = FFT2(c) [T, T] of the circulant embedding of c on a T x T torus (minimum-image separations)."""
    i = np.arange(T)
    i = pitch * np.where(i <= T // 2, i, i - T).astype(float)
    c = fn(i[:, None] + 0 * i[None, :], 0 * i[:, None] + i[None, :])
    c = 0.5 * (c + np.roll(np.flip(c, (0, 1)), 1, (0, 1)))        # c(-r) = c(r) exactly, also at T / 2
    return np.fft.fft2(c).real


def torus_size(n_side: int, pitch: float, L0: float, fn: CovarianceFn) -> tuple[int, np.ndarray]:
    """The smallest 5-smooth T >= max(2 n_side, 2.5 L0 / pitch) whose circulant embedding of c is non-negative
    (exact minimum-image separations for every actuator pair, no clipping; gives up after 4x and clips).
    Returns (T, eigenvalues lambda [T, T])."""
    need = max(2 * n_side, math.ceil(2.5 * L0 / pitch))
    T = next_fast_len(need, real=True)
    while True:
        lam = torus_eigenvalues(T, pitch, fn)
        if lam.min() >= -1e-12 * lam.max() or T >= 4 * need:
            return T, lam
        T = next_fast_len(T + 1, real=True)


class CirculantSampler:
    """Draws z ~ N(0, C) on the valid actuators, C_ij = c(x_i - x_j) a stationary covariance, by circulant
    embedding (Dietrich & Newsam 1997).

    On a T x T torus of pitch d the covariance c(minimum-image separation) is circulant with eigenvalues
    lambda = FFT2(c) (real, c even); e = FFT2(sqrt(lambda / T^2) (xi_1 + i xi_2)), xi iid N(0, 1), has real and
    imaginary parts that are two independent samples of covariance circ(c) (members 2j and 2j + 1 of a draw); the
    FFT is evaluated on the rows and columns of the torus that hold actuators only.
    Negative lambda (a too small torus) are clipped to 0 and :meth:`covariance` [n_act, n_act] is then the
    clipped embedding's covariance, computed exactly, never c silently.

    Cost per draw of m members: m T^2 / 2 complex normal draws and ceil(m/2) complex FFTs of T x T, about
    2.5 m T^2 log2(T^2) flop (40 m, T = 162, m = 197: 0.2 GFLOP), instead of 2 n_act^2 m = 10.6 GFLOP for a
    dense Cholesky factor.
    ``method="cholesky"`` draws L xi with L the Cholesky factor of the covariance (same law, cheaper for small
    pupils: the FFT's cost is dominated by drawing T^2 normals per two members); ``auto`` takes Cholesky up to
    1000 actuators (8 m, 16 m) and the FFT above (40 m). The factor is built on the first draw.

    Parameters
    ----------
    geometry : actuator grid.
    fn : c(dy, dx), separations in m.
    L0 : outer scale (m); sets the smallest torus.
    device, dtype : of the samples.
    method : ``auto`` | ``fft`` | ``cholesky``.
    T : a torus size to use as is (None: :func:`torus_size`).
    """

    def __init__(self, geometry: Geometry, fn: CovarianceFn, L0: float, device, dtype, method: str = "auto",
                 T: int | None = None):
        self._build(geometry.actuator_rc, geometry.n_subaps + 1, geometry.pitch, fn, L0, device, dtype, method, T)

    @classmethod
    def on_grid(cls, rc: np.ndarray, pitch: float, fn: CovarianceFn, L0: float, device, dtype,
                method: str = "auto") -> CirculantSampler:
        """The same sampler on any points ``rc`` [n, 2] (int row, col) of a square grid of spacing ``pitch`` (m),
        e.g. every cell of a layer's grid (:class:`aotorch.estimation.layered.LayeredModel`)."""
        sampler = cls.__new__(cls)
        sampler._build(np.asarray(rc), int(np.max(rc)) + 1, pitch, fn, L0, device, dtype, method, None)
        return sampler

    def _build(self, rc, n_side, pitch, fn, L0, device, dtype, method, T) -> None:
        if method not in SAMPLER_METHODS:
            raise ValueError(f"method must be one of {', '.join(SAMPLER_METHODS)}, got {method!r}")
        if T is None:
            self.T, lam = torus_size(n_side, pitch, L0, fn)
        else:
            self.T, lam = T, torus_eigenvalues(T, pitch, fn)
        self.clipped_fraction = float(np.clip(-lam, 0.0, None).sum() / max(np.abs(lam).sum(), np.finfo(float).tiny))
        lam = np.clip(lam, 0.0, None)
        self._c_emb = np.fft.ifft2(lam).real                       # covariance of the embedding (== c if lam >= 0)
        self._rc = rc
        real = torch.float64 if dtype == torch.float64 else torch.float32
        self._complex = torch.complex128 if real == torch.float64 else torch.complex64
        self._sqrt_lam_2 = torch.as_tensor(np.sqrt(2 * lam / self.T ** 2), device=device, dtype=real)
        # the FFT is pruned to the rows / columns that hold actuators: last axis over all T rows, then the first
        # axis only on the columns kept (fft2 computes the same axes in the same order: the same numbers at the
        # project's tori, T = 125 and 162, checked bit for bit; within rounding at others, e.g. complex128 T = 48)
        self._rows, self._cols = int(self._rc[:, 0].max()) + 1, int(self._rc[:, 1].max()) + 1
        self._flat = torch.as_tensor(self._rc[:, 0] * self._cols + self._rc[:, 1], device=device)
        self.device, self.dtype = torch.device(device), dtype
        # Cholesky draws cost 2 n_act^2 m flop, the FFT's about 2.5 m T^2 log2(T^2) plus T^2 m / 2 normals: the
        # factor wins on small pupils (up to 16 m, 877 actuators)
        self.method = method if method != "auto" else ("cholesky" if len(rc) <= 1000 else "fft")
        self._chol = None

    def covariance(self, dtype: torch.dtype = torch.float64, device="cpu") -> torch.Tensor:
        """The exact covariance of the draws between the actuators [n_act, n_act] (from the float64 embedding)."""
        rc = self._rc
        dr = (rc[:, None, 0] - rc[None, :, 0]) % self.T
        dc = (rc[:, None, 1] - rc[None, :, 1]) % self.T
        return torch.as_tensor(self._c_emb[dr, dc], device=device, dtype=dtype)

    def sample(self, m: int, generator: torch.Generator, scale: float = 1.0) -> torch.Tensor:
        """scale times m independent draws of N(0, covariance) -> [n_act, m] (``scale * sample(m)`` bit for bit),
        from ``generator``'s standard normals: [n_act, m] real (Cholesky) or [(m + 1) / 2, T, T] complex (FFT)."""
        if self.method == "cholesky":
            if self._chol is None:
                # the covariance rounded to the sample dtype, factorised in float64, the factor rounded back
                cov = self.covariance(self.dtype, self.device).double()
                jitter = 1e-12 * float(cov.diagonal().mean())
                eye = torch.eye(cov.shape[0], device=self.device, dtype=torch.float64)
                self._chol = torch.linalg.cholesky(cov + jitter * eye).to(self.dtype)
            xi = torch.randn(len(self._rc), m, generator=generator, device=self.device, dtype=self.dtype)
            z = self._chol @ xi
            return z if scale == 1.0 else torch.mul(z, scale)
        h = (m + 1) // 2
        # complex normals with E|xi|^2 = 1 (real and imaginary parts of variance 1/2, hence sqrt(2) in
        # _sqrt_lam_2): one draw of 2 T^2 values is cheaper than two real ones
        xi = torch.randn(h, self.T, self.T, generator=generator, device=self.device, dtype=self._complex)
        xi.mul_(self._sqrt_lam_2)
        e = torch.fft.fft(xi, dim=-1)[..., : self._cols]
        e = torch.fft.fft(e, dim=-2)[:, : self._rows].reshape(h, -1).index_select(1, self._flat)   # [h, n_act]
        # member 2j is the real part of field j, member 2j + 1 its imaginary part
        z = torch.view_as_real(e.T.contiguous()).reshape(-1, 2 * h)[:, :m].to(self.dtype)
        return z.contiguous() if scale == 1.0 else torch.mul(z, scale)
