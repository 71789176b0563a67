"""Von Karman random phase screens: FFT screens with Lane et al. subharmonics on a periodic grid.

The theory (the PSD) lives in :mod:`aotorch.turbulence`; screens are indexed ``[row = y, col = x]``, pixel size
``dx`` (m). :class:`aotorch.atmosphere.FrozenFlowAtmosphere` draws its initial layers here.
"""

from __future__ import annotations

import math

import torch
from scipy.fft import next_fast_len

from .arguments import ArgumentError, integer, positive
from .turbulence import von_karman_psd

__all__ = ["von_karman_screens", "periodic_screens", "fft_size"]

# Levels of Lane et al. subharmonics added below the FFT grid's fundamental.
_SUBHARMONIC_LEVELS = 3
# Screen elements per FFT batch; bounds the peak memory of the generator
# (2^22 complex128 elements = 64 MiB per temporary).
BATCH_ELEMENTS = 2**22


def fft_size(n: int) -> int:
    """Smallest integer >= n whose only prime factors are 2, 3 and 5 (``scipy.fft.next_fast_len(n, real=True)``)."""
    return next_fast_len(max(int(n), 1), real=True)


def _screen_spectrum(ny: int, nx: int, dx: float, r0: float, L0: float):
    r"""Fourier modes of the screen generator and their variances.

    Main grid (periodic ``ny`` x ``nx`` grid, spacing dx):
    :math:`f_x = k/(n_x dx)`, :math:`f_y = l/(n_y dx)` (FFT order), variance
    :math:`\sigma^2_{kl} = W(f_{kl})\,\Delta f_x \Delta f_y` with the f = 0
    mode removed.  Subharmonics (Lane et al. 1992), level p = 1..3:
    :math:`f = (m \Delta f_x / 3^p,\ n \Delta f_y / 3^p)`,
    :math:`m, n \in \{-1, 0, 1\}`, (m, n) != (0, 0), variance
    :math:`W(f)\,\Delta f_x \Delta f_y / 9^p`.

    Returns
    -------
    var_main [ny, nx] (float64, CPU), and for the 8 * 3 = 24 subharmonics
    fx_sub [24], fy_sub [24], var_sub [24] (float64, CPU).
    """
    dfx, dfy = 1.0 / (nx * dx), 1.0 / (ny * dx)
    fx = torch.fft.fftfreq(nx, d=dx, dtype=torch.float64)
    fy = torch.fft.fftfreq(ny, d=dx, dtype=torch.float64)
    var_main = von_karman_psd(torch.hypot(fy[:, None], fx[None, :]), r0, L0) * (dfx * dfy)
    var_main[0, 0] = 0.0

    levels = torch.arange(1, _SUBHARMONIC_LEVELS + 1, dtype=torch.float64)[:, None]
    m, n = torch.meshgrid(torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64),
                          torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64), indexing="ij")
    off_centre = (m != 0) | (n != 0)
    m, n = m[off_centre][None, :], n[off_centre][None, :]
    shrink = 3.0 ** -levels
    fx_sub = (m * dfx * shrink).reshape(-1)
    fy_sub = (n * dfy * shrink).reshape(-1)
    var_sub = (von_karman_psd(torch.hypot(fx_sub, fy_sub), r0, L0)
               * (dfx * dfy * (shrink**2).expand(-1, m.shape[1]).reshape(-1)))
    return var_main, fx_sub, fy_sub, var_sub


def periodic_screens(count: int, ny: int, nx: int, dx: float, r0: float, L0: float,
                             generator: torch.Generator) -> torch.Tensor:
    r"""Independent Von Karman screens on a periodic ``ny`` x ``nx`` grid (rad).

    .. math::
        z(\mathbf x) = \sum_{\mathbf k} \sigma_{\mathbf k} w_{\mathbf k}
            e^{2\pi i \mathbf f_{\mathbf k}\cdot\mathbf x}
          + \sum_{s} \sigma_s w_s e^{2\pi i \mathbf f_s\cdot\mathbf x},
        \qquad w = g_1 + i g_2,\ g_{1,2} \sim N(0, 1)

    (modes and variances from :func:`_screen_spectrum`; the first sum is one
    FFT).  Because the mode set is symmetric under f -> -f, Re z and Im z are
    independent real screens with covariance :math:`\sum \sigma^2 \cos(2\pi
    \mathbf f\cdot\Delta\mathbf x)`: each complex FFT yields two screens.

    Generated on the CPU in float64, in batches of about ``BATCH_ELEMENTS``
    elements; the result depends only on (count, ny, nx, dx, r0, L0) and the
    generator state.

    Returns
    -------
    screens [count, ny, nx], float64, CPU.
    """
    var_main, fx_sub, fy_sub, var_sub = _screen_spectrum(ny, nx, dx, r0, L0)
    # Real amplitudes scale the real and imaginary noise separately: a
    # complex-by-complex product would cost several times more.
    amp_main = var_main.sqrt()
    amp_sub = var_sub.sqrt()
    two_pi_i = 2j * math.pi
    # The subharmonic sum is separable: e^{2 pi i (fx x + fy y)} = ex(x) ey(y).
    ex = torch.exp(two_pi_i * fx_sub[:, None] * (torch.arange(nx, dtype=torch.float64) * dx))  # [24, nx]
    ey = torch.exp(two_pi_i * fy_sub[:, None] * (torch.arange(ny, dtype=torch.float64) * dx))  # [24, ny]

    n_complex = (count + 1) // 2
    per_batch = max(1, BATCH_ELEMENTS // (ny * nx))
    out = torch.empty(2 * n_complex, ny, nx, dtype=torch.float64)
    for start in range(0, n_complex, per_batch):
        b = min(per_batch, n_complex - start)
        field = torch.fft.fft2(torch.complex(
            torch.randn(b, ny, nx, generator=generator, dtype=torch.float64).mul_(amp_main),
            torch.randn(b, ny, nx, generator=generator, dtype=torch.float64).mul_(amp_main)))
        c_sub = torch.complex(
            torch.randn(b, amp_sub.numel(), generator=generator, dtype=torch.float64).mul_(amp_sub),
            torch.randn(b, amp_sub.numel(), generator=generator, dtype=torch.float64).mul_(amp_sub))
        field += (c_sub[:, :, None] * ey[None]).transpose(1, 2) @ ex
        out[start:start + b] = field.real
        out[n_complex + start:n_complex + start + b] = field.imag
    return out[:count]


def von_karman_screens(n: int, pixel_scale: float, r0: float, L0: float, count: int, seed: int,
                       device="cpu", dtype: torch.dtype = torch.float64, oversample: float = 2) -> torch.Tensor:
    r"""Independent square Von Karman phase screens (rad), [count, n, n].

    Drawn like the initial layers of :class:`FrozenFlowAtmosphere`: an FFT
    screen on a periodic grid of ``N = fft_size(ceil(oversample * n))`` pixels
    per side plus 3 levels of Lane et al. (1992) / Johansson & Gavel (1994)
    subharmonics, cropped to its first n x n pixels.  Covariance of the
    generator (see :func:`periodic_screens`):
    :math:`E[\phi(\mathbf x)\phi(\mathbf x + \Delta)] = \sum_{\mathbf k}
    W(f_{\mathbf k})\Delta f^2 \cos(2\pi \mathbf f_{\mathbf k}\cdot\Delta)`.

    Generated on the CPU in float64 with ``torch.Generator().manual_seed(seed)``
    (same arguments and seed -> identical screens on every device), then
    moved to ``device`` / ``dtype``.

    Parameters
    ----------
    n : pixels per side.
    pixel_scale : pixel size (m).
    r0 : Fried parameter (m).
    L0 : outer scale (m).
    count : number of screens.
    seed : random seed.
    device, dtype : of the returned tensor.
    oversample : generation grid side / n (>= 1); 2 keeps the periodic
        image of the crop one crop-width away.

    Returns
    -------
    [count, n, n] tensor.
    """
    n = integer("n", n, 1)
    count = integer("count", count, 1)
    seed = integer("seed", seed, 0)
    pixel_scale = positive("pixel_scale", pixel_scale)
    r0 = positive("r0", r0)
    L0 = positive("L0", L0)
    if positive("oversample", oversample) < 1:
        raise ArgumentError("oversample", f"must be >= 1, got {oversample!r}")
    size = fft_size(math.ceil(oversample * n))
    generator = torch.Generator().manual_seed(seed)
    screens = periodic_screens(count, size, size, pixel_scale, r0, L0, generator)
    return screens[:, :n, :n].to(device=device, dtype=dtype).contiguous()
