"""Running statistics of the pseudo-open-loop slopes, with exponential forgetting: the lagged moments of the
slopes and of their neighbour differences (:class:`SlopeStatistics`, for r0, the noise and the wind scale) and
the lagged cross-covariance maps of the slope differences (:class:`LaggedDifferenceMaps`, for the per-layer
velocities). Both run on the slopes' device without host synchronisation; reading them synchronises."""
from __future__ import annotations

import math
from numbers import Real

import numpy as np
import torch

from ..arguments import ArgumentError, integer
from ..geometry import Geometry

__all__ = ["neighbour_differences", "SlopeStatistics", "LaggedDifferenceMaps", "SLOPES", "DIFFERENCES"]

SLOPES, DIFFERENCES = 0, 1           # channel rows of SlopeStatistics.moments()


def neighbour_differences(geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """Slope index pairs (first, second) [q] of the neighbour-difference channel z = y[first] - y[second].

    For every pair of valid subapertures (i, i') adjacent along x, then along y (row-major order of i): the x-slope
    pair (i, i') and then, after all x pairs, the y-slope pairs (i + n_sub, i' + n_sub), n_sub the number of valid
    subapertures; q = 2 x the number of adjacent pairs.
    """
    valid = geometry.valid_subaps
    index = -np.ones(valid.shape, dtype=np.int64)
    index[valid] = np.arange(geometry.n_valid_subaps)
    first, second = [], []
    for a, b in ((index[:, :-1], index[:, 1:]), (index[:-1, :], index[1:, :])):
        both = (a >= 0) & (b >= 0)
        first.append(a[both])
        second.append(b[both])
    first, second = np.concatenate(first), np.concatenate(second)
    n_sub = geometry.n_valid_subaps
    return np.concatenate([first, first + n_sub]), np.concatenate([second, second + n_sub])


class _ForgottenLaggedSums:
    """What the lagged running sums share: a ring of past frames (``_ring``), the sums (``_sums``), the frame count
    and the forgetting factor lambda; subclasses set them and ``_lag_values`` (the lags tau of the sums)."""

    @staticmethod
    def _forgetting(forgetting) -> float:
        """lambda, checked: a number in (0, 1]."""
        if not isinstance(forgetting, Real) or isinstance(forgetting, bool) or not 0.0 < forgetting <= 1.0:
            raise ArgumentError("forgetting", f"must be in (0, 1], got {forgetting!r}")
        return float(forgetting)

    def reset(self) -> None:
        """Forget every frame."""
        self._ring.zero_()
        self._sums.zero_()
        self.frames = 0

    def weights(self) -> np.ndarray:
        """W_k(tau) = sum_{j=tau}^{k-1} lambda^(k-1-j) per lag (k - tau for lambda = 1): the forgotten count of the
        frames that entered each lag's sum."""
        n = np.clip(self.frames - np.asarray(self._lag_values), 0, None).astype(float)
        lam = self.forgetting
        return n if lam == 1.0 else -np.expm1(n * math.log(lam)) / (1.0 - lam)


class SlopeStatistics(_ForgottenLaggedSums):
    r"""Lagged second moments of the POL slopes and of their neighbour differences, with exponential forgetting.

    Per frame k (counted from 0 since the last reset), with z_k = [y_k; y_k[first] - y_k[second]] [p + q]:

        S_c(tau) <- lambda S_c(tau) + sum_{r in c} z_{k,r} z_{k-tau,r},    tau = 0..L,  c = slopes | differences,
        W_k(tau) = sum_{j=tau}^{k-1} lambda^(k-1-j)   (frames that have a lag-tau partner; k - tau for lambda = 1),
        C_c(tau) = S_c(tau) / (n_c W_k(tau)),

    i.e. the lag-tau autocovariance averaged over the channel's n_c rows (p slopes, q differences) and over the
    frames with weights lambda^age: a sliding window of about 1 / (1 - lambda) frames (mean age; the variance of a
    forgotten mean of independent frames is that of (1 + lambda) / (1 - lambda) frames). Zero-mean slopes are
    assumed (reference slopes subtracted): a window mean would remove the slowly renewed large scales and bias C.

    Work per frame: O((p + q) (L + 1)) (one gather of the L + 1 ring rows and one [L+1, p+q] x [p+q, 2] product),
    on the device of the slopes and with no host synchronisation; :meth:`moments` synchronises.

    Parameters
    ----------
    n_slopes : p.
    first, second : [q] slope indices of the difference channel (:func:`neighbour_differences`).
    max_lag : L >= 0 (frames).
    forgetting : lambda in (0, 1] (1: no forgetting).
    device, dtype : of the slopes fed to :meth:`update` and of the running sums.
    """

    def __init__(self, n_slopes: int, first, second, max_lag: int, forgetting: float, device="cpu",
                 dtype: torch.dtype = torch.float64):
        self.n_slopes = integer("n_slopes", n_slopes, 1)
        self.max_lag = integer("max_lag", max_lag, 0)
        self.forgetting = self._forgetting(forgetting)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a real floating torch dtype, got {dtype!r}")
        first, second = np.asarray(first), np.asarray(second)
        if first.ndim != 1 or first.shape != second.shape or first.size == 0:
            raise ValueError(f"first and second must be equal non-empty 1-D index arrays, got shapes "
                             f"{first.shape} and {second.shape}")
        if min(first.min(), second.min()) < 0 or max(first.max(), second.max()) >= self.n_slopes:
            raise ValueError(f"first and second must index the {self.n_slopes} slopes")
        self.device, self.dtype = torch.device(device), dtype
        self.rows = np.array([self.n_slopes, first.size])                           # n_c
        self._pairs = torch.as_tensor(np.concatenate([first, second]), device=self.device)
        width = self.n_slopes + first.size
        channel = torch.zeros(width, 2, device=self.device, dtype=dtype)
        channel[:self.n_slopes, SLOPES] = 1
        channel[self.n_slopes:, DIFFERENCES] = 1
        self._channel = channel                                                     # [p + q, 2] one-hot
        ring = self.max_lag + 1
        slot = torch.arange(ring, device=self.device)
        self._lagged_slots = (slot[:, None] - slot[None, :]) % ring                # [ring, L+1]: slot of z_{k-tau}
        self._ring = torch.zeros(ring, width, device=self.device, dtype=dtype)
        self._sums = torch.zeros(self.max_lag + 1, 2, device=self.device, dtype=dtype)
        self._lag_values = np.arange(self.max_lag + 1)
        self.frames = 0

    def update(self, y_pol: torch.Tensor) -> None:
        """Add the POL slopes y_pol [p] of one frame (on ``device``, in ``dtype``)."""
        if not isinstance(y_pol, torch.Tensor) or y_pol.shape != (self.n_slopes,):
            raise ValueError(f"y_pol must be a tensor of shape ({self.n_slopes},), got "
                             f"{tuple(y_pol.shape) if isinstance(y_pol, torch.Tensor) else type(y_pol).__name__}")
        if y_pol.device != self.device or y_pol.dtype != self.dtype:
            raise ValueError(f"y_pol must be {self.dtype} on {self.device}, got {y_pol.dtype} on {y_pol.device}")
        slot = self.frames % (self.max_lag + 1)
        z = self._ring[slot]
        z[:self.n_slopes] = y_pol
        pairs = y_pol.index_select(0, self._pairs)                                  # [2q]: y[first]; y[second]
        torch.sub(pairs[:self._pairs.numel() // 2], pairs[self._pairs.numel() // 2:], out=z[self.n_slopes:])
        lagged = self._ring.index_select(0, self._lagged_slots[slot])             # [L+1, p+q]: z_{k-tau}
        self._sums.addmm_(lagged, z[:, None] * self._channel, beta=self.forgetting)
        self.frames += 1

    def moments(self) -> np.ndarray:
        """C [2, L+1] (float64, host): row SLOPES and row DIFFERENCES of C_c(tau), tau = 0..L; needs > L frames."""
        if self.frames <= self.max_lag:
            raise RuntimeError(f"moments need more than max_lag = {self.max_lag} frames, got {self.frames}")
        sums = self._sums.detach().to("cpu", torch.float64).numpy().T                # [2, L+1]
        return sums / (self.rows[:, None] * self.weights()[None, :])


class LaggedDifferenceMaps(_ForgottenLaggedSums):
    r"""Spatio-temporal cross-covariance maps of the longitudinal slope differences, with exponential forgetting.

    z_k^c [n, n]: channel c of frame k on the n x n subaperture grid, z^x(r, j) = s_x(r, j+1) - s_x(r, j) and
    z^y(r, j) = s_y(r+1, j) - s_y(r, j) where both subapertures are valid (mask m_c), 0 elsewhere. For the lags
    tau in ``lags`` and every offset delta = (row, col) in subapertures:

        S_tau^c(delta) <- lambda S_tau^c(delta) + sum_x z_{k-tau}^c(x) z_k^c(x + delta),
        C_tau^c(delta)  = S_tau^c(delta) / (N_c(delta) W_k(tau)),     N_c(delta) = sum_x m_c(x) m_c(x + delta),

    W_k(tau) as in :class:`SlopeStatistics`. The sums are kept in Fourier space on the (2n)^2 zero-padded grid
    (no wrap-around): FFT(S_tau) <- lambda FFT(S_tau) + conj(Z_{k-tau}) Z_k, one real 2-D FFT of [2, 2n, 2n] per
    frame and a ring of the last max(lags) + 1 transforms; :meth:`maps` inverts them (host sync). Frozen flow at
    velocity v puts the peak of a layer at delta = v tau dt / d (the phase at x + v tau dt now is the phase at x
    tau frames ago).

    Parameters
    ----------
    geometry : the subaperture grid (``valid_subaps``; slopes ordered x then y, valid subapertures row-major).
    lags : the lags tau >= 1 (frames).
    forgetting : lambda in (0, 1].
    device, dtype : of the slopes fed to :meth:`update`.
    """

    def __init__(self, geometry: Geometry, lags, forgetting: float, device="cpu", dtype: torch.dtype = torch.float64):
        self.lags = tuple(integer("lags", t, 1) for t in lags)
        if not self.lags:
            raise ArgumentError("lags", "must list at least one lag")
        self.forgetting = self._forgetting(forgetting)
        self.n = n = geometry.n_subaps
        self.size = 2 * n
        self.device, self.dtype = torch.device(device), dtype
        valid = geometry.valid_subaps
        mx, my = np.zeros_like(valid), np.zeros_like(valid)
        mx[:, :-1] = valid[:, :-1] & valid[:, 1:]
        my[:-1, :] = valid[:-1, :] & valid[1:, :]
        self._mask = torch.as_tensor(np.stack([mx, my]), device=self.device, dtype=dtype)          # [2, n, n]
        self._flat = torch.as_tensor(np.flatnonzero(valid.reshape(-1)), device=self.device)
        self.n_valid = int(valid.sum())
        complex_dtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        spectrum = (2, self.size, self.size // 2 + 1)
        self._ring = torch.zeros((max(self.lags) + 1, *spectrum), device=self.device, dtype=complex_dtype)
        self._sums = torch.zeros((len(self.lags), *spectrum), device=self.device, dtype=complex_dtype)
        self._grid = torch.zeros(2, n * n, device=self.device, dtype=dtype)
        self._z = torch.zeros(2, n, n, device=self.device, dtype=dtype)
        self._lags = torch.as_tensor(self.lags, device=self.device)
        m = np.fft.rfft2(np.stack([mx, my]).astype(float), s=(self.size, self.size))
        self.count = np.rint(np.fft.irfft2(np.conj(m) * m, s=(self.size, self.size)))                # N_c [2, 2n, 2n]
        self._lag_values = np.array(self.lags)
        self.frames = 0

    def update(self, y_pol: torch.Tensor) -> None:
        """Add one frame of slopes y_pol [p] (no host synchronisation)."""
        n = self.n
        self._grid[:, self._flat] = y_pol.view(2, self.n_valid)
        g, z = self._grid.view(2, n, n), self._z
        torch.sub(g[0, :, 1:], g[0, :, :-1], out=z[0, :, :-1])
        torch.sub(g[1, 1:, :], g[1, :-1, :], out=z[1, :-1, :])
        z.mul_(self._mask)
        spectrum = torch.fft.rfft2(z, s=(self.size, self.size))
        ring = self._ring.shape[0]
        slot = self.frames % ring
        self._ring[slot] = spectrum
        lagged = self._ring.index_select(0, (slot - self._lags) % ring)
        self._sums.mul_(self.forgetting).add_(lagged.conj_physical() * spectrum)
        self.frames += 1

    def maps(self, radius: int) -> tuple[np.ndarray, np.ndarray]:
        """(C [lags, 2, 2R+1, 2R+1], N [2, 2R+1, 2R+1]): the maps and pair counts at offsets -R..R (row, col),
        float64 on the host; needs more than max(lags) frames."""
        if self.frames <= max(self.lags):
            raise RuntimeError(f"maps need more than {max(self.lags)} frames, got {self.frames}")
        sums = torch.fft.irfft2(self._sums, s=(self.size, self.size)).to("cpu", torch.float64).numpy()
        order = np.r_[np.arange(-radius, 0), np.arange(radius + 1)] % self.size
        sums = sums[:, :, order][:, :, :, order]
        count = self.count[:, order][:, :, order]
        return sums / (np.maximum(count, 1.0)[None] * self.weights()[:, None, None, None]), count
