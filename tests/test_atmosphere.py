"""Von Karman theory, phase screens and frozen flow against their statistics.

The screen tests compare sample averages with two references:

* the *generator's exact expectation*, sum_k sigma_k^2 g(f_k) over its Fourier
  modes (from ``_screen_spectrum``), where the sample error is the only
  discrepancy, so the tolerance is 4 standard errors of the mean over
  independent screens;
* the *continuous Von Karman theory*, from which the generator departs by a
  deterministic discretisation bias (Nyquist cut-off, finite grid, coarse
  subharmonic quadrature, pixelated pupil), bounded with documented margins.
"""

import json
import math
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import scipy.integrate
import scipy.special
import torch

from aotorch.atmosphere import FrozenFlowAtmosphere, atmosphere_bytes, extrusion_operators
from aotorch.screens import _screen_spectrum, fft_size, von_karman_screens
from aotorch.turbulence import (
    LayerProfile,
    TurbulenceSchedule,
    piston_removed_variance,
    von_karman_covariance,
    von_karman_psd,
    von_karman_structure_function,
)

R0, L0 = 0.525, 25.0
DX = 0.05
N_PUPIL = 160  # 8 m
N_SCREENS = 800
FRIED = (24 / 5 * math.gamma(6 / 5)) ** (5 / 6)
C_PSD = FRIED * math.gamma(11 / 6) ** 2 / (2 * math.pi ** (11 / 3))


def hankel_covariance(r, r0, L0):
    """B(r) = int_0^inf 2 pi f W(f) J0(2 pi f r) df, by quadrature over
    half-periods of J0 up to f = 400 / r.  The partial sums oscillate about
    the limit, so the mean of the last two cancels the leading truncation
    error (1e-3 -> 3e-6 relative at r = 60 m, where B is 1e-6 B(0))."""
    def integrand(f):
        return 2 * math.pi * f * von_karman_psd(f, r0, L0) * scipy.special.j0(2 * math.pi * f * r)

    edges = np.concatenate([[0.0, 1.0 / L0], np.arange(1, 801) * 0.5 / r])
    edges = np.unique(edges)
    partial = np.cumsum([scipy.integrate.quad(integrand, a, b, epsabs=0, epsrel=1e-11, limit=200)[0]
                         for a, b in zip(edges[:-1], edges[1:])])
    return 0.5 * (partial[-1] + partial[-2])


def pupil_mask(n, dx, diameter):
    x = (np.arange(n) + 0.5 - n / 2) * dx
    return (x[None, :] ** 2 + x[:, None] ** 2) <= (diameter / 2) ** 2


@pytest.fixture(scope="module")
def screens():
    return von_karman_screens(N_PUPIL, DX, R0, L0, N_SCREENS, seed=2024)


@pytest.fixture(scope="module")
def spectrum():
    size = fft_size(2 * N_PUPIL)
    var_main, fx_sub, fy_sub, var_sub = (t.numpy() for t in _screen_spectrum(size, size, DX, R0, L0))
    return size, var_main, fx_sub, fy_sub, var_sub


# ---------------------------------------------------------------- theory


def test_psd_constant_and_types():
    f = torch.tensor([0.0, 0.1, 1.0], dtype=torch.float32)
    w = von_karman_psd(f, R0, L0)
    assert w.dtype == torch.float32 and w.shape == f.shape
    assert C_PSD == pytest.approx(0.022896, abs=1e-6)
    expected = C_PSD * R0 ** (-5 / 3) * (f.double() ** 2 + L0**-2) ** (-11 / 6)
    torch.testing.assert_close(w.double(), expected, rtol=1e-6, atol=0)


def test_covariance_at_zero_closed_form():
    c_b = math.gamma(11 / 6) / (2 ** (5 / 6) * math.pi ** (8 / 3)) * FRIED
    closed = (L0 / R0) ** (5 / 3) * c_b * 2 ** (-1 / 6) * math.gamma(5 / 6)
    # int_0^inf 2 pi f W df = (6/5) pi c r0^{-5/3} L0^{5/3}: ties B to the PSD.
    psd_integral = 6 / 5 * math.pi * C_PSD * R0 ** (-5 / 3) * L0 ** (5 / 3)
    b0 = float(von_karman_covariance(0.0, R0, L0))
    assert b0 == pytest.approx(closed, rel=1e-13)
    assert b0 == pytest.approx(psd_integral, rel=1e-13)
    assert b0 == pytest.approx(0.0863 * (L0 / R0) ** (5 / 3), rel=1e-3)
    # Continuous at 0: B(r) = B(0) - O(r^{5/3}).
    assert float(von_karman_covariance(1e-9, R0, L0)) == pytest.approx(b0, rel=1e-12)


@pytest.mark.parametrize("r", [0.05, 0.5, 2.0, 8.0, 25.0, 60.0])
def test_covariance_matches_hankel_transform_of_psd(r):
    assert float(von_karman_covariance(r, R0, L0)) == pytest.approx(hankel_covariance(r, R0, L0), rel=1e-5)


@pytest.mark.parametrize("L0_", [25.0, 1e4])
def test_structure_function_small_r(L0_):
    # D(r) = 6.88 (r/r0)^{5/3} [1 - a (r/L0)^{1/3} + O((2 pi r/L0)^2)] with
    # a = (2 pi)^{1/3} 2^{5/3} Gamma(5/6) / (4 (1 - 5/6) |Gamma(-5/6)|) ~ 1.485,
    # from the small-x series of x^{5/6} K_{5/6}(x).  At L0 = 25 m the
    # Kolmogorov law is therefore 19 % (r = 5 cm) to 30 % (20 cm) too high:
    # not "within a few %"; only at L0 = 10 km is it within 5 % (4 % at 20 cm).
    # The neglected next order is 4e-4 relative at r = 20 cm.
    nu = 5 / 6
    a = (2 * math.pi) ** (1 / 3) * 2 ** (2 * nu) * math.gamma(nu) / (4 * (1 - nu) * abs(math.gamma(-nu)))
    assert a == pytest.approx(1.485, abs=1e-3)
    r = np.array([0.05, 0.1, 0.2])
    ratio = von_karman_structure_function(r, R0, L0_) / (2 * FRIED * (r / R0) ** (5 / 3))
    np.testing.assert_allclose(ratio, 1 - a * (r / L0_) ** (1 / 3), rtol=1e-3)
    if L0_ > 1e3:
        np.testing.assert_allclose(ratio, 1.0, atol=0.05)
    else:
        assert np.all(ratio < 0.82) and np.all(ratio > 0.69)


def test_covariance_input_types():
    r64 = torch.tensor([[0.0, 0.1], [1.0, 10.0]], dtype=torch.float64)
    b = von_karman_covariance(r64, R0, L0)
    assert isinstance(b, torch.Tensor) and b.dtype == torch.float64 and b.shape == (2, 2)
    b32 = von_karman_covariance(r64.float(), R0, L0)
    assert b32.dtype == torch.float32 and b32.device == r64.device
    b_np = von_karman_covariance(r64.numpy(), R0, L0)
    assert isinstance(b_np, np.ndarray) and b_np.shape == (2, 2)
    np.testing.assert_allclose(b.numpy(), b_np, rtol=0)
    np.testing.assert_allclose(b32.double().numpy(), b_np, rtol=1e-6)
    scalar = von_karman_covariance(1.0, R0, L0)
    assert isinstance(scalar, np.float64) and scalar == b_np[1, 0]
    assert von_karman_covariance(-1.0, R0, L0) == scalar  # even in r
    d = von_karman_structure_function(r64, R0, L0)
    assert isinstance(d, torch.Tensor) and float(d[0, 0]) == 0.0
    torch.testing.assert_close(d, 2 * (b[0, 0] - b), rtol=1e-14, atol=0)


def test_piston_removed_variance_value_and_direct_quadrature():
    value = piston_removed_variance(8.0, R0, L0)
    assert value == pytest.approx(21.8018, abs=1e-3)

    # Direct form int 2 pi f W (1 - [2 J1(u)/u]^2) df up to f = 2000 / D plus
    # the analytic tail of int 2 pi f W df, (6/5) pi c r0^{-5/3} (F^2 + L0^-2)^{-5/6}
    # (the Airy term beyond F is < 1e-10 of W).
    D = 8.0

    def integrand(f):
        u = math.pi * D * f
        airy = 2 * scipy.special.j1(u) / u if u > 0 else 1.0
        return 2 * math.pi * f * von_karman_psd(f, R0, L0) * (1 - airy * airy)

    F = 2000 / D
    body = sum(scipy.integrate.quad(integrand, k / D, (k + 1) / D, epsabs=0, epsrel=1e-10, limit=200)[0]
               for k in range(2000))
    tail = 6 / 5 * math.pi * C_PSD * R0 ** (-5 / 3) * (F**2 + L0**-2) ** (-5 / 6)
    assert value == pytest.approx(body + tail, rel=1e-6)


# ---------------------------------------------------------------- screens


def test_screens_piston_removed_variance(screens, spectrum):
    size, var_main, fx_sub, fy_sub, var_sub = spectrum
    mask = pupil_mask(N_PUPIL, DX, 8.0)
    m = mask.sum()
    # Exact generator expectation of the spatial variance over the pupil:
    # sum_k sigma_k^2 (1 - |mean_pupil e^{2 pi i f_k x}|^2).
    padded = np.zeros((size, size))
    padded[:N_PUPIL, :N_PUPIL] = mask
    mhat = np.fft.fft2(padded) / m
    grid = np.arange(N_PUPIL) * DX
    phase = np.exp(2j * np.pi * (fx_sub[:, None, None] * grid[None, None, :]
                                 + fy_sub[:, None, None] * grid[None, :, None]))
    mhat_sub = (phase * mask).sum(axis=(1, 2)) / m
    expected_gen = (var_main * (1 - np.abs(mhat) ** 2)).sum() + (var_sub * (1 - np.abs(mhat_sub) ** 2)).sum()

    per_screen = screens[:, torch.from_numpy(mask)].var(dim=1, unbiased=False).numpy()
    mean = per_screen.mean()
    sem = per_screen.std(ddof=1) / math.sqrt(len(per_screen))
    theory = piston_removed_variance(8.0, R0, L0)
    assert abs(mean - expected_gen) < 4 * sem
    # Discretisation bias of the generator: -0.4 % measured; allow 1.5 %.
    assert abs(expected_gen / theory - 1) < 0.015
    assert abs(mean - theory) < 4 * sem + 0.015 * theory
    assert sem / mean < 0.03  # the test has the power it claims


# Allowed |generator / theory - 1| per separation: the Nyquist cut-off at
# 1 / (2 dx) removes power that matters at 1-2 pixels (-8.9 % measured at
# 1 px); from 5 px on the bias is below 1 % (-0.65 %, -0.04 %, -0.16 %).
@pytest.mark.parametrize("sep,bias", [(1, 0.10), (5, 0.015), (20, 0.01), (60, 0.01)])
@pytest.mark.parametrize("axis", ["x", "y"])
def test_screens_structure_function(screens, spectrum, sep, bias, axis):
    size, var_main, fx_sub, fy_sub, var_sub = spectrum
    f_main = np.fft.fftfreq(size, DX)
    if axis == "x":
        f_main, f_sub = f_main[None, :], fx_sub
        diff = screens[:, :, sep:] - screens[:, :, :-sep]
    else:
        f_main, f_sub = f_main[:, None], fy_sub
        diff = screens[:, sep:, :] - screens[:, :-sep, :]
    r = sep * DX
    # E[(phi(x + r) - phi(x))^2] = sum_k 2 sigma_k^2 (1 - cos(2 pi f_k r)).
    expected_gen = ((2 * var_main * (1 - np.cos(2 * np.pi * f_main * r))).sum()
                    + (2 * var_sub * (1 - np.cos(2 * np.pi * f_sub * r))).sum())
    per_screen = (diff**2).mean(dim=(1, 2)).numpy()
    mean = per_screen.mean()
    sem = per_screen.std(ddof=1) / math.sqrt(len(per_screen))
    theory = float(von_karman_structure_function(r, R0, L0))
    assert abs(mean - expected_gen) < 4 * sem
    assert abs(expected_gen / theory - 1) < bias
    assert abs(mean - theory) < 4 * sem + bias * theory


def test_screens_seed_reproducibility_and_dtype():
    a = von_karman_screens(32, DX, R0, L0, 3, seed=7)
    b = von_karman_screens(32, DX, R0, L0, 3, seed=7)
    c = von_karman_screens(32, DX, R0, L0, 3, seed=8)
    assert a.shape == (3, 32, 32) and a.dtype == torch.float64
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    # Real and imaginary parts of one FFT are distinct screens.
    assert not torch.allclose(a[0], a[1])
    f32 = von_karman_screens(32, DX, R0, L0, 3, seed=7, dtype=torch.float32)
    assert f32.dtype == torch.float32 and f32.is_contiguous()
    torch.testing.assert_close(f32, a.float())


# ---------------------------------------------------------------- frozen flow


def single_layer(speed, direction, n_pix=32, dt=0.002, **kw):
    return FrozenFlowAtmosphere(n_pix, DX, R0, L0, [speed], [direction], [1.0], dt, seed=11, **kw)


def frames(atm, count):
    return torch.stack([atm.step() for _ in range(count)])


def tilt_variance(D, r0, L0):
    """Noll: variance of one Zernike tilt coefficient, int 2 pi f W(f) 2 [2 J2(pi D f)/(pi D f)]^2 df."""
    def integrand(f):
        u = math.pi * D * f
        z = 2 * scipy.special.jv(2, u) / u if u > 0 else 0.0
        return 2 * math.pi * f * von_karman_psd(f, r0, L0) * 2 * z * z

    return sum(scipy.integrate.quad(integrand, k / D, (k + 1) / D, points=[1 / L0] if k == 0 else None,
                                    epsabs=0, epsrel=1e-10, limit=200)[0] for k in range(400))


def tilt_projector(n, dx):
    """Rows [3, m] of the least-squares projection of the pupil pixels (mask order) on piston, Z2, Z3."""
    mask = pupil_mask(n, dx, n * dx)
    x = (np.arange(n) + 0.5 - n / 2) * dx
    radius = n * dx / 2
    basis = np.stack([np.ones(mask.sum()), 2 * np.broadcast_to(x[None, :], mask.shape)[mask] / radius,
                      2 * np.broadcast_to(x[:, None], mask.shape)[mask] / radius], axis=1)
    return mask, np.linalg.pinv(basis)


def batch_mean(samples, block):
    """Mean of [count] samples and its standard error from the spread of means over blocks."""
    m = len(samples) // block
    means = samples[:m * block].reshape(m, block).mean(axis=1)
    return samples.mean(), means.std(ddof=1) / math.sqrt(m)


@pytest.mark.parametrize("direction,dy,dx", [(0, 0, 1), (90, 1, 0), (180, 0, -1), (270, -1, 0),
                                             (45, 1, 1), (135, 1, -1), (225, -1, -1)])
def test_frozen_flow_integer_shift(direction, dy, dx):
    # 0.6 px per frame along each moving axis: 5 frames = 3 px exactly, while
    # the intermediate frames sit at fractional positions.  300 frames move
    # 180 px, many times the 34-px stored layer: every line but the first
    # ones is extruded, and rows and columns are both extruded diagonally.
    speed = 15.0 * (math.sqrt(2) if dx and dy else 1.0)
    atm = single_layer(speed, direction)
    phi = frames(atm, 300)
    s, n = 3, phi.shape[1]
    # Pattern moves along +v: b[y, x] = a[y - s dy, x - s dx].
    ys, xs = slice(max(0, s * dy), n + min(0, s * dy)), slice(max(0, s * dx), n + min(0, s * dx))
    ya, xa = slice(max(0, -s * dy), n + min(0, -s * dy)), slice(max(0, -s * dx), n + min(0, -s * dx))
    torch.testing.assert_close(phi[5::5][:, ys, xs], phi[:-5:5][:, ya, xa], rtol=0, atol=1e-10)
    # ... an intermediate, interpolated frame is not a whole-pixel copy.
    assert not torch.allclose(phi[8][ys, xs], phi[7][ya, xa], atol=1e-3)
    assert atm.size == n + 2


def test_frozen_flow_static_layer_never_runs_out_and_reset_replays():
    atm = single_layer(0.0, 30.0)
    phi = frames(atm, 5)
    assert atm.k == 5 and torch.equal(phi[0], phi[4])
    atm.reset()
    assert atm.k == 0 and torch.equal(atm.step(), phi[0])

    moving = FrozenFlowAtmosphere(24, DX, R0, L0, [15.0, 40.0], [200.0, 70.0], [0.4, 0.6], 0.002, seed=4)
    first = frames(moving, 400)          # 400 frames: many lines extruded on each layer
    moving.reset()
    assert moving.k == 0
    torch.testing.assert_close(frames(moving, 400), first, rtol=0, atol=0)


def test_frozen_flow_no_repetition_over_long_run():
    # 14 m/s, 10 ms frames: 2.8 px per frame; 300 frames = 42 m of travel on
    # a stored layer of 66 px = 3.3 m.  Frames more than L0 = 25 m apart must
    # be uncorrelated.  The 5-point Laplacian is used because its correlation
    # length is about a pixel, so the sample correlation of two independent
    # 64 x 64 frames has a standard deviation of ~1/62: a repeat would give ~1.
    n, dt, speed = 64, 0.01, 14.0
    atm = single_layer(speed, 20.0, n_pix=n, dt=dt)
    phi = frames(atm, 300).numpy()
    lap = (phi[:, 1:-1, :-2] + phi[:, 1:-1, 2:] + phi[:, :-2, 1:-1] + phi[:, 2:, 1:-1] - 4 * phi[:, 1:-1, 1:-1])
    lap = lap.reshape(300, -1)
    lap = (lap - lap.mean(axis=1, keepdims=True)) / lap.std(axis=1, keepdims=True)
    corr = lap @ lap[0] / lap.shape[1]
    far = np.arange(300) * speed * dt > L0
    assert far.sum() > 100
    assert np.max(np.abs(corr[far])) < 0.15
    assert corr[0] == pytest.approx(1.0)


def test_frames_do_not_depend_on_the_run_length():
    base = dict(n_pix=16, pixel_scale=DX, r0=R0, L0=L0, speeds=[12.5, 45.0], directions_deg=[0, 135],
                fractions=[0.4, 0.6], dt=0.002, seed=9)
    short, longer = FrozenFlowAtmosphere(**base), FrozenFlowAtmosphere(**base)
    torch.testing.assert_close(frames(short, 300), frames(longer, 301)[:300], rtol=0, atol=0)
    # 45 m/s = 1.8 px per frame, 1.27 px on each axis: one or two rows and
    # columns per frame, 12700 px of each in 10000 frames.
    stream = FrozenFlowAtmosphere(**base)
    head = frames(stream, 1000)
    for _ in range(9000):
        stream.step()
    torch.testing.assert_close(frames(FrozenFlowAtmosphere(**base), 1000), head, rtol=0, atol=0)
    assert stream.k == 10000


def extruded_stationary_covariance(n, dx, lines):
    """Covariance [M, M, M, M] of a stored layer after ``lines`` extrusions along +y, exactly.

    The oracle propagates Sigma <- F Sigma F^T + B B^T through the linear
    map of one extrusion (rows shift back by one, row 0 = A Z + B b), from
    the exact Von Karman covariance of the M x M grid; row 0 is the front.
    """
    size = n + 2
    stencil, a, b = extrusion_operators(size, dx, L0)
    a, bb = a.numpy(), (b @ b.T).numpy() * R0 ** (-5 / 3)
    zi, zj = stencil[:, 0] - 1, stencil[:, 1]
    i, j = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    d = np.hypot(i.ravel()[:, None] - i.ravel()[None, :], j.ravel()[:, None] - j.ravel()[None, :]) * dx
    exact = von_karman_covariance(d, R0, L0).reshape(size, size, size, size)
    sigma = exact
    for _ in range(lines):
        cross = np.tensordot(a, sigma[zi, zj], axes=(1, 0))  # cov(new line, old state) [M, M, M]
        new = np.empty_like(sigma)
        new[1:, :, 1:, :] = sigma[:-1, :, :-1, :]
        new[0, :, 1:, :] = cross[:, :-1, :]
        new[1:, :, 0, :] = np.transpose(cross[:, :-1, :], (1, 2, 0))
        new[0, :, 0, :] = a @ cross[:, zi, zj].T + bb
        # Symmetrise: round-off in the one-sided cross block would otherwise grow by |A| ~ 3 per line.
        sigma = 0.5 * (new + new.transpose(2, 3, 0, 1))
    return exact, sigma


def structure_from_covariance(cov, rows, cols, sep, axis):
    """Mean of E[(phi(p + sep e_axis) - phi(p))^2] over the pixels p of rows x cols, from cov [M, M, M, M]."""
    r, c = np.meshgrid(rows, cols, indexing="ij")
    r2, c2 = (r + sep, c) if axis == 0 else (r, c + sep)
    return np.mean(cov[r, c, r, c] + cov[r2, c2, r2, c2] - 2 * cov[r, c, r2, c2])


def test_extrusion_keeps_von_karman_statistics_exactly():
    # An 8 m pupil of 24 px (1/3 m): after 3 M lines the stored layer holds
    # only extruded lines, in their stationary state (no sampling noise).
    # Measured (and at 40 px of 20 cm): tilt -0.25 % (-0.34 %), piston-
    # removed variance -0.05 % (-0.17 %), structure function within 0.65 %
    # (0.53 %) at 1-20 px; a stencil without the far lines loses 1-1.2 % of
    # tilt and is 2.6-4.4 % high at 10 px, one with a single full line loses 12 %.
    n, dx = 24, 8.0 / 24
    exact, sigma = extruded_stationary_covariance(n, dx, 3 * (n + 2))
    mask, proj = tilt_projector(n, dx)
    keep = mask.ravel()
    m = keep.sum()
    centre = np.eye(m) - 1.0 / m

    def pupil(cov, col):
        w = cov[:n, col:col + n, :n, col:col + n].reshape(n * n, n * n)[np.ix_(keep, keep)]
        return np.trace(centre @ w @ centre) / m, np.trace(proj[1:] @ w @ proj[1:].T) / 2

    var_exact, tilt_exact = pupil(exact, 0)
    for col in (0, 1, 2):        # the window's columns in the 26-px line
        var, tilt = pupil(sigma, col)
        assert var / var_exact == pytest.approx(1.0, abs=0.005)
        assert tilt / tilt_exact == pytest.approx(1.0, abs=0.01)
    for sep in (1, 2, 5, 10, 20):
        for axis in (0, 1):
            rows = np.arange(n - sep if axis == 0 else n)
            cols = np.arange(1, n + 1) if axis == 0 else np.arange(n + 2 - sep)
            ratio = (structure_from_covariance(sigma, rows, cols, sep, axis)
                     / structure_from_covariance(exact, rows, cols, sep, axis))
            assert ratio == pytest.approx(1.0, abs=0.01)


def streamed_frames(n, dx, px_per_frame, count, every, seed=21):
    """Frames [count // every, n, n] of one layer moving px_per_frame whole pixels along +x, after a warm-up
    that flushes the initial FFT screen, keeping one frame in ``every``."""
    atm = FrozenFlowAtmosphere(n, dx, R0, L0, [px_per_frame * dx / 0.01], [0.0], [1.0], 0.01, seed=seed)
    for _ in range(2 * atm.size // px_per_frame):
        atm.step()
    return torch.stack([phi for k, phi in enumerate(atm.step() for _ in range(count)) if k % every == 0])


def test_streamed_layer_piston_removed_and_tilt_variance():
    # 8 m pupil in 40 px of 20 cm, 1 m per frame over 6 km; one frame in 4
    # (4 m apart), standard errors from the spread of 100 m block means.
    # Reference: the exact expectation of the same pixel estimators under the
    # Von Karman covariance of the grid, E = tr(P C P^T); the extrusion's own
    # bias is 0.3 % (test_extrusion_keeps_von_karman_statistics_exactly), the
    # pixel grid's departure from the continuous theory is bounded below.
    n, dx = 40, 0.2
    phi = streamed_frames(n, dx, 5, 6000, 4).numpy()
    mask, proj = tilt_projector(n, dx)
    pupil = phi[:, mask]
    var = pupil.var(axis=1)
    coef = pupil @ proj.T
    tilt = 0.5 * (coef[:, 1] ** 2 + coef[:, 2] ** 2)

    iy, ix = np.nonzero(mask)
    cov = von_karman_covariance(dx * np.hypot(iy[:, None] - iy[None, :], ix[:, None] - ix[None, :]), R0, L0)
    m = mask.sum()
    centre = np.eye(m) - 1.0 / m
    exact_var = np.trace(centre @ cov @ centre) / m
    exact_tilt = np.trace(proj[1:] @ cov @ proj[1:].T) / 2
    # 40 px pupil vs continuous theory: -0.2 % (variance) and +1.5 % (tilt) measured.
    assert exact_var / piston_removed_variance(8.0, R0, L0) == pytest.approx(1.0, abs=0.01)
    assert exact_tilt / tilt_variance(8.0, R0, L0) == pytest.approx(1.0, abs=0.03)
    for samples, exact in ((var, exact_var), (tilt, exact_tilt)):
        mean, sem = batch_mean(samples, 25)
        assert sem / exact < 0.06                       # the test has the power it claims
        assert abs(mean - exact) < 4 * sem + 0.01 * exact


def test_streamed_layer_structure_function():
    # 96 px of 5 cm, 8 px per frame along x (extruded columns) over 1.2 km,
    # 2 m between the kept frames, 20 m blocks.  Extruded pixels are exact
    # point samples of the Von Karman covariance: no Nyquist deficit at 1-2 px,
    # unlike the FFT screens (-9 % at 1 px).
    phi = streamed_frames(96, DX, 8, 3000, 5)
    for sep, power in ((1, 0.02), (2, 0.02), (5, 0.03), (10, 0.03), (30, 0.05), (60, 0.06)):
        theory = float(von_karman_structure_function(sep * DX, R0, L0))
        for diff in (phi[:, :, sep:] - phi[:, :, :-sep], phi[:, sep:, :] - phi[:, :-sep, :]):
            mean, sem = batch_mean((diff**2).mean(dim=(1, 2)).numpy(), 10)
            assert sem / theory < power
            assert abs(mean - theory) < 4 * sem + 0.01 * theory, (sep, mean / theory, sem / theory)


PAPER = dict(pixel_scale=DX, r0=R0, L0=L0, speeds=[7.5, 12.5, 15.0], directions_deg=[0.0, 90.0, 45.0],
             fractions=[0.5, 0.17, 0.33], dt=0.002, seed=0, dtype=torch.float32)

MEMORY_PROBE = """
import json, sys, time
import torch
torch.set_num_threads(1)
from aotorch.atmosphere import FrozenFlowAtmosphere
def status(field):
    # VmHWM, not ru_maxrss: Linux carries the parent's peak into ru_maxrss across fork + exec.
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(field + ":"))
def rss():
    return status("VmRSS")
kw = json.loads(sys.argv[1])
kw["dtype"] = getattr(torch, kw["dtype"])
before = rss()
start = time.perf_counter()
atm = FrozenFlowAtmosphere(160, **kw)
build = time.perf_counter() - start
for _ in range(100):
    atm.step()
early = rss()
for _ in range(4900):
    atm.step()
print(json.dumps(dict(build=build, before=before, early=early, late=rss(), k=atm.k,
                      peak=status("VmHWM"))))
"""


def test_memory_is_constant_in_the_run_length():
    # An 8 m atmosphere needs no run length (the app once asked for 10^6
    # frames): it builds in under 5 s and 1 GB of resident memory (measured:
    # 0.3 s, 330 MB peak, most of it torch itself), and 5000 frames (150 m of
    # the fastest layer) leave the resident size where 100 frames had it.
    kw = {**PAPER, "dtype": "float32"}
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, "-c", MEMORY_PROBE, json.dumps(kw)], env=env, check=True,
                         capture_output=True, text=True, timeout=120).stdout
    got = json.loads(out)
    assert got["k"] == 5000
    assert got["build"] < 5.0
    assert got["peak"] < 2**30
    assert got["late"] - got["early"] < 8 * 2**20
    assert got["late"] - got["before"] < atmosphere_bytes(160, 3, torch.float32) + 32 * 2**20


def test_atmosphere_bytes_counts_the_kept_tensors():
    for n, dtype, oversample in ((160, torch.float32, 1.0), (50, torch.float64, 1.5)):
        atm = FrozenFlowAtmosphere(n, **{**PAPER, "dtype": dtype, "oversample": oversample})
        kept = (sum(layer.screen.nbytes + layer.innovations.nbytes for layer in atm._layers)
                + atm._a.nbytes + atm._b.nbytes + sum(flat.nbytes for flat in atm._stencil.values()))
        assert atmosphere_bytes(n, 3, dtype, oversample, transients=False) == kept
        assert atmosphere_bytes(n, 3, dtype, oversample) > kept
    # Constant in the run length, quadratic in the pupil: 40 m costs ~25 x 8 m.
    assert atmosphere_bytes(800, 3) < 30 * atmosphere_bytes(160, 3)


def test_schedule_r0_scales_variance():
    base = dict(n_pix=32, pixel_scale=DX, r0=R0, L0=L0, speeds=[7.5, 12.5, 15.0], directions_deg=[0, 45, 200],
                fractions=[0.5, 0.17, 0.33], dt=0.002, seed=5)
    r0_new = 0.3
    sched = FrozenFlowAtmosphere(**base, schedule=dict(at_step=10, r0=r0_new, wind_scale=None, ramp_steps=10))
    plain = FrozenFlowAtmosphere(**base)
    a, b = frames(sched, 40), frames(plain, 40)
    for k in range(40):
        r0_k = R0 + min(max((k - 10) / 10, 0.0), 1.0) * (r0_new - R0)
        truth = sched.schedule.at(k)
        assert (truth.r0, truth.wind_scale) == pytest.approx((r0_k, 1.0))
        torch.testing.assert_close(a[k], b[k] * (r0_k / R0) ** (-5 / 6), rtol=1e-12, atol=1e-12)
    assert sched.r0 == R0
    # Variance ratio after the ramp is (r0_new / r0)^{-5/3}.
    ratio = a[25:].var() / b[25:].var()
    assert float(ratio) == pytest.approx((r0_new / R0) ** (-5 / 3), rel=1e-10)

    step_change = FrozenFlowAtmosphere(**base, schedule=dict(at_step=10, r0=r0_new))
    assert step_change.schedule.at(9).r0 == R0 and step_change.schedule.at(10).r0 == r0_new


def test_schedule_wind_scale_is_integrated():
    # 12.5 m/s * 2 ms / 5 cm = 0.5 px per frame, doubled from frame 10 on.
    atm = single_layer(12.5, 0.0, schedule=dict(at_step=10, wind_scale=2.0))
    assert (atm.schedule.at(9).r0, atm.schedule.at(9).wind_scale) == (R0, 1.0)
    assert (atm.schedule.at(10).r0, atm.schedule.at(10).wind_scale) == (R0, 2.0)
    phi = frames(atm, 40)
    # Position p(k) = 0.5 sum_{j<k} s(j) px: frames 8 -> 10 move 1 px (no jump
    # at the change), frames 10 -> 11 and 20 -> 21 move 1 px.
    for k0, k1 in [(8, 10), (10, 11), (20, 21)]:
        torch.testing.assert_close(phi[k1][:, 1:], phi[k0][:, :-1], rtol=0, atol=1e-10)


@pytest.mark.parametrize("turn,dy,dx", [(90, 1, 0), (180, 0, -1), (-45, -1, 1)])
def test_a_layer_that_turns_moves_along_its_new_velocity(turn, dy, dx):
    # Layer 0 moves 1 px per frame along +x (25 m/s * 2 ms / 5 cm), then from frame 40 on along its turned
    # direction (the speed sqrt 2 larger on a diagonal: 1 px per frame on each axis); layer 1 has Cn2 fraction 0
    # and the wind scale of the second layer would be wrong for it if the change were scalar. Truth: from
    # frame 40 on, b[y, x] = a[y - j dy, x - j dx] for frame 40 + j against frame 40, new lines entering on the
    # side the layer now moves from, and the frames before the change those of the atmosphere without it.
    speed = 25.0 * (math.sqrt(2) if dx and dy else 1.0)
    base = dict(n_pix=32, pixel_scale=DX, r0=R0, L0=L0, speeds=[25.0, 5.0], directions_deg=[0.0, 0.0],
                fractions=[1.0, 0.0], dt=0.002, seed=11)
    atm = FrozenFlowAtmosphere(**base, schedule=dict(at_step=40, speeds=[speed, 5.0], directions=[turn, 0.0]))
    plain = FrozenFlowAtmosphere(**base)
    phi, ref = frames(atm, 680), frames(plain, 41)
    assert torch.equal(phi[:41], ref)                    # bit for bit before the change (frame 40 moves after)
    assert atm.schedule.at(39).layers.directions == (0.0, 0.0) and atm.schedule.at(40).layers.directions[0] == turn
    n = phi.shape[1]
    for j in (1, 7, 30):                                  # 30 px: most of the window has entered since the turn
        ys, xs = slice(max(0, j * dy), n + min(0, j * dy)), slice(max(0, j * dx), n + min(0, j * dx))
        ya, xa = slice(max(0, -j * dy), n + min(0, -j * dy)), slice(max(0, -j * dx), n + min(0, -j * dx))
        torch.testing.assert_close(phi[40 + j][ys, xs], phi[40][ya, xa], rtol=0, atol=1e-10)
    # from 36 frames after the turn on every pixel of the window was extruded along the new direction, and the
    # structure function at 1 px (exact for extruded pixels) stays the theory's on both axes: 600 frames, about
    # 19 independent windows of 32 px (one window's D(1 px) scatters by about 25 %; seeds 11-12 give 0.94-1.05)
    late = phi[80::4]
    for d in ((late[:, 1:] - late[:, :-1]) ** 2).mean(), ((late[:, :, 1:] - late[:, :, :-1]) ** 2).mean():
        assert float(d) == pytest.approx(von_karman_structure_function(DX, R0, L0), rel=0.15)


def test_boiling_renews_each_pixel_as_an_ar1_and_keeps_the_spatial_statistics():
    # A static layer boiling at b = 0.1 per frame: phi_{k+j} = a^j phi_k + (independent of phi_k), a = sqrt(1 - b),
    # so the regression of the 1-px differences g_{k+j} on g_k (small scales: many independent pixels; seeds 11-13
    # within 0.008) is (1 - b)^(j / 2) (0.949, 0.768, 0.349 at j = 1, 5, 20). The fresh screens are FFT screens,
    # whose structure function at 1 px is low by about 9 % (the Nyquist cut, class note): after 1200 frames the
    # boiled screen has it too (0.91-0.92 of the theory, seeds 11-12). b = 0 draws nothing (the frozen frames).
    b = 0.1
    atm = single_layer(0.0, 0.0, boiling=[b])
    phi = frames(atm, 1200)
    g = phi[:, 1:] - phi[:, :-1]
    for j in (1, 5, 20):
        assert float((g[:-j] * g[j:]).sum() / (g[:-j] ** 2).sum()) == pytest.approx((1 - b) ** (j / 2), abs=0.02)
    assert 0.85 < float((g ** 2).mean()) / von_karman_structure_function(DX, R0, L0) < 1.0
    frozen, plain = single_layer(5.0, 30.0, boiling=[0.0]), single_layer(5.0, 30.0)
    assert torch.equal(frames(frozen, 20), frames(plain, 20))
    with pytest.raises(ValueError, match="boiling"):
        single_layer(5.0, 30.0, boiling=[1.0])


def test_a_per_layer_change_needs_the_configured_layers_and_keeps_the_fractions():
    layers = LayerProfile([7.5, 15.0], [0.0, 90.0], [0.5, 0.5])
    with pytest.raises(ValueError, match="speeds"):
        TurbulenceSchedule.from_mapping(R0, 0.0, dict(at_step=2, speeds=[1.0]), layers)
    with pytest.raises(ValueError, match="layers"):
        TurbulenceSchedule.from_mapping(R0, 0.0, dict(at_step=2, directions=[0.0, 0.0]))
    with pytest.raises(ValueError, match="wind_scale"):
        TurbulenceSchedule.from_mapping(R0, 0.0, dict(at_step=2, wind_scale=2.0, speeds=[1.0, 2.0]), layers)
    with pytest.raises(ValueError, match="fractions"):
        FrozenFlowAtmosphere(**GOOD, schedule=TurbulenceSchedule.change(
            R0, 0.0, 2, layers=layers, new_layers=LayerProfile([7.5, 15.0], [0.0, 90.0], [0.4, 0.6])))
    # a ramp turns each velocity vector along the straight line: halfway from (7.5, 0) to (0, 7.5) m/s
    ramp = TurbulenceSchedule.from_mapping(R0, 0.0, dict(at_step=10, directions=[90.0, 90.0], ramp_steps=10), layers)
    half = ramp.at(15).layers
    assert half.speeds[0] == pytest.approx(7.5 / math.sqrt(2)) and half.directions[0] == pytest.approx(45.0)
    assert half.speeds[1] == 15.0 and half.directions[1] == pytest.approx(90.0)


def test_paper_configuration_smoke():
    atm = FrozenFlowAtmosphere(160, DX, R0, L0, [7.5, 12.5, 15.0], [0.0, 0.0, 0.0], [0.5, 0.17, 0.33],
                               0.002, seed=0, dtype=torch.float32)
    phi = atm.step()
    assert phi.shape == (160, 160) and phi.dtype == torch.float32 and atm.k == 1
    assert atm.size == 162


GOOD = dict(n_pix=16, pixel_scale=DX, r0=R0, L0=L0, speeds=[7.5, 15.0], directions_deg=[0.0, 90.0],
            fractions=[0.5, 0.5], dt=0.002, seed=0)


@pytest.mark.parametrize("change,field", [
    (dict(r0=0.0), "r0"),
    (dict(r0=-0.5), "r0"),
    (dict(L0=0.0), "L0"),
    (dict(pixel_scale=-0.05), "pixel_scale"),
    (dict(speeds=[7.5, -1.0]), "speeds"),
    (dict(fractions=[1.2, -0.2]), "fractions"),
    (dict(fractions=[0.5, 0.49]), "fractions"),
    (dict(directions_deg=[0.0]), "directions"),
    (dict(fractions=[1.0]), "fractions"),
    (dict(oversample=0.5), "oversample"),
    (dict(schedule=dict(at_step=2, r0=-1.0)), "r0"),
    (dict(schedule=dict(at_step=2, ramp_steps=-1)), "ramp_steps"),
    (dict(schedule=dict(at_step=2, wind_scale=-2.0)), "wind_scale"),
    (dict(schedule=dict(at_step=2, speed=3.0)), "speed"),
])
def test_bad_inputs_raise(change, field):
    with pytest.raises(ValueError, match=field):
        FrozenFlowAtmosphere(**{**GOOD, **change})


def test_bad_theory_inputs_raise():
    with pytest.raises(ValueError, match="r0"):
        von_karman_screens(16, DX, 0.0, L0, 1, seed=0)
    with pytest.raises(ValueError, match="pixel_scale"):
        von_karman_screens(16, 0.0, R0, L0, 1, seed=0)
    with pytest.raises(ValueError, match="L0"):
        piston_removed_variance(8.0, R0, -1.0)
