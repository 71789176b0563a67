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

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.special
import torch

from aotorch.atmosphere import (
    FrozenFlowAtmosphere,
    _screen_spectrum,
    fft_size,
    piston_removed_variance,
    von_karman_covariance,
    von_karman_psd,
    von_karman_screens,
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


def single_layer(speed, direction, n_pix=32, steps=60, dt=0.002, **kw):
    return FrozenFlowAtmosphere(n_pix, DX, R0, L0, [speed], [direction], [1.0], dt, steps, seed=11, **kw)


def frames(atm, count):
    return torch.stack([atm.step() for _ in range(count)])


@pytest.mark.parametrize("direction,dy,dx", [(0, 0, 1), (90, 1, 0), (180, 0, -1), (270, -1, 0)])
def test_frozen_flow_integer_shift(direction, dy, dx):
    # 15 m/s * 2 ms / 5 cm = 0.6 px per frame: 5 frames = 3 px exactly, while
    # the intermediate frames sit at fractional positions.
    atm = single_layer(15.0, direction)
    phi = frames(atm, 20)
    k, s = 7, 3
    a, b = phi[k], phi[k + 5]
    # Pattern moves along +v: b[y, x] = a[y - s dy, x - s dx].
    n = a.shape[0]
    ys, xs = slice(max(0, s * dy), n + min(0, s * dy)), slice(max(0, s * dx), n + min(0, s * dx))
    ya, xa = slice(max(0, -s * dy), n + min(0, -s * dy)), slice(max(0, -s * dx), n + min(0, -s * dx))
    torch.testing.assert_close(b[ys, xs], a[ya, xa], rtol=0, atol=1e-10)
    # ... and an intermediate, interpolated frame is not a whole-pixel copy.
    assert not torch.allclose(phi[k + 1][ys, xs], a[ya, xa], atol=1e-3)


def test_frozen_flow_static_layer_reset_and_exhaustion():
    atm = single_layer(0.0, 30.0, steps=5)
    phi = frames(atm, 5)
    assert atm.k == 5
    assert torch.equal(phi[0], phi[4])
    with pytest.raises(RuntimeError):
        atm.step()
    atm.reset()
    assert atm.k == 0
    assert torch.equal(atm.step(), phi[0])


def test_frozen_flow_no_repetition_over_long_run():
    # 14 m/s, 10 ms frames: 2.8 px per frame; 300 frames = 42 m of travel.
    # Frames more than L0 = 25 m apart must be uncorrelated.  The 5-point
    # Laplacian is used because its correlation length is about a pixel, so
    # the sample correlation of two independent 64 x 64 frames has a standard
    # deviation of ~1/62: a repeat (periodic screen) would give ~1.
    n, dt, speed = 64, 0.01, 14.0
    atm = single_layer(speed, 20.0, n_pix=n, steps=300, dt=dt)
    rows, cols = atm.layer_shapes[0]
    travel = speed * dt * 299 / DX
    assert cols >= n + travel * math.cos(math.radians(20)) and rows >= n + travel * math.sin(math.radians(20))
    phi = frames(atm, 300).numpy()
    lap = (phi[:, 1:-1, :-2] + phi[:, 1:-1, 2:] + phi[:, :-2, 1:-1] + phi[:, 2:, 1:-1] - 4 * phi[:, 1:-1, 1:-1])
    lap = lap.reshape(300, -1)
    lap = (lap - lap.mean(axis=1, keepdims=True)) / lap.std(axis=1, keepdims=True)
    corr = lap @ lap[0] / lap.shape[1]
    far = np.arange(300) * speed * dt > L0
    assert far.sum() > 100
    assert np.max(np.abs(corr[far])) < 0.15
    assert corr[0] == pytest.approx(1.0)


def test_schedule_r0_scales_variance():
    base = dict(n_pix=32, pixel_scale=DX, r0=R0, L0=L0, speeds=[7.5, 12.5, 15.0], directions_deg=[0, 45, 200],
                fractions=[0.5, 0.17, 0.33], dt=0.002, steps=40, seed=5)
    r0_new = 0.3
    sched = FrozenFlowAtmosphere(**base, schedule=dict(at_step=10, r0=r0_new, wind_scale=None, ramp_steps=10))
    plain = FrozenFlowAtmosphere(**base)
    a, b = frames(sched, 40), frames(plain, 40)
    for k in range(40):
        r0_k = R0 + min(max((k - 10) / 10, 0.0), 1.0) * (r0_new - R0)
        assert sched.params(k) == pytest.approx(dict(r0=r0_k, wind_scale=1.0))
        torch.testing.assert_close(a[k], b[k] * (r0_k / R0) ** (-5 / 6), rtol=1e-12, atol=1e-12)
    assert sched.r0 == R0
    # Variance ratio after the ramp is (r0_new / r0)^{-5/3}.
    ratio = a[25:].var() / b[25:].var()
    assert float(ratio) == pytest.approx((r0_new / R0) ** (-5 / 3), rel=1e-10)

    step_change = FrozenFlowAtmosphere(**base, schedule=dict(at_step=10, r0=r0_new))
    assert step_change.params(9)["r0"] == R0 and step_change.params(10)["r0"] == r0_new


def test_schedule_wind_scale_is_integrated():
    # 12.5 m/s * 2 ms / 5 cm = 0.5 px per frame, doubled from frame 10 on.
    atm = single_layer(12.5, 0.0, steps=40, schedule=dict(at_step=10, wind_scale=2.0))
    assert atm.params(9) == dict(r0=R0, wind_scale=1.0)
    assert atm.params(10) == dict(r0=R0, wind_scale=2.0)
    phi = frames(atm, 40)  # the layer is long enough for the faster wind
    # Position p(k) = 0.5 sum_{j<k} s(j) px: frames 8 -> 10 move 1 px (no jump
    # at the change), frames 10 -> 11 and 20 -> 21 move 1 px.
    for k0, k1 in [(8, 10), (10, 11), (20, 21)]:
        torch.testing.assert_close(phi[k1][:, 1:], phi[k0][:, :-1], rtol=0, atol=1e-10)


def test_paper_configuration_smoke():
    atm = FrozenFlowAtmosphere(160, DX, R0, L0, [7.5, 12.5, 15.0], [0.0, 0.0, 0.0], [0.5, 0.17, 0.33],
                               0.002, 100, seed=0, dtype=torch.float32)
    phi = atm.step()
    assert phi.shape == (160, 160) and phi.dtype == torch.float32 and atm.k == 1
    assert all(layer_rows == 163 for layer_rows, _ in atm.layer_shapes)
    assert atm.layer_shapes[2][1] == 160 + math.ceil(15 * 0.002 * 99 / DX) + 3


GOOD = dict(n_pix=16, pixel_scale=DX, r0=R0, L0=L0, speeds=[7.5, 15.0], directions_deg=[0.0, 90.0],
            fractions=[0.5, 0.5], dt=0.002, steps=10, seed=0)


@pytest.mark.parametrize("change,field", [
    (dict(r0=0.0), "r0"),
    (dict(r0=-0.5), "r0"),
    (dict(L0=0.0), "L0"),
    (dict(pixel_scale=-0.05), "pixel_scale"),
    (dict(speeds=[7.5, -1.0]), "speeds"),
    (dict(fractions=[1.2, -0.2]), "fractions"),
    (dict(fractions=[0.5, 0.49]), "fractions"),
    (dict(directions_deg=[0.0]), "directions_deg"),
    (dict(fractions=[1.0]), "fractions"),
    (dict(steps=0), "steps"),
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
