"""The turbulence model shared by the Kalman-type laws (aotorch.estimation.models), against independent truths.

* the frozen-flow driving noise Q_N against a direct 2-D quadrature of the Von Karman PSD times the frozen-flow
  increment filter 2 (1 - cos(2 pi N f.s)) (no Bessel functions, no covariance code);
* its circulant embedding on the default torus is exact, and its FFT draws have covariance Q (Wishart bounds);
* the KF built on it has the stationary gain of scipy's DARE for that Q, and retuning it for a new wind speed
  gives the filter built for the faster layers;
* the (a, Q) pair is one object, built once per run and handed to KF, ETKF and LETKF, and the config layer names
  bad values.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from conftest import load_run

from aotorch.config import ConfigError
from aotorch.estimation.models import frozen_flow_increment_fn
from aotorch.estimation.samplers import CirculantSampler
from aotorch.geometry import build_geometry
from aotorch.run import build_run
from aotorch.turbulence import LayerProfile, TurbulenceParams, von_karman_psd

R0, L0, DT = 0.525, 25.0, 0.002
SPEEDS, DIRECTIONS, FRACTIONS = (7.5, 12.5, 15.0), (0.0, 90.0, 45.0), (0.5, 0.17, 0.33)
F64 = torch.float64
T4 = ["telescope.name=t4", "telescope.diameter=4.0", "telescope.n_subaps=8", "telescope.pixels_per_subap=10",
      "telescope.transmission_threshold=0.5", "telescope.domains_per_side=2", "telescope.domain_margin=1",
      "telescope.domain_min_actuators=1"]



def tell(law, r0: float, wind_scale: float, layers: LayerProfile | None = None) -> None:
    """What a profiler tells ``law``: r0, the wind scale and the layers, the noise unchanged."""
    law.turbulence_changed(TurbulenceParams(r0, wind_scale, law.plant.noise_variance, layers))

def _psd_quadrature(dy, dx, horizon, f_max=60.0, df=2e-3, n_theta=256):
    """(1/N) sum_l f_l int W(f) 2 (1 - cos(2 pi f.(N s_l))) cos(2 pi f.Delta) d^2f on a polar grid (midpoint rule
    in f and theta), plus the analytic tail beyond f_max at Delta = 0, where the angular mean of the filter
    tends to 2: int_{f_max}^inf 2 pi f W 2 df = 4 pi c r0^(-5/3) (3/5) f_max^(-5/3) (W ~ c r0^(-5/3) f^(-11/3))."""
    f = (np.arange(int(f_max / df)) + 0.5) * df
    th = (np.arange(n_theta) + 0.5) * (2 * math.pi / n_theta)
    fy, fx = f[:, None] * np.sin(th)[None, :], f[:, None] * np.cos(th)[None, :]
    filt = np.zeros_like(fy)
    for v, d, frac in zip(SPEEDS, DIRECTIONS, FRACTIONS):
        t = math.radians(d)
        sy, sx = horizon * v * DT * math.sin(t), horizon * v * DT * math.cos(t)
        filt += frac * 2.0 * (1.0 - np.cos(2 * math.pi * (fy * sy + fx * sx)))
    w = von_karman_psd(f, R0, L0)[:, None]
    weights = f[:, None] * df * (2 * math.pi / n_theta)
    value = float(np.sum(w * filt * np.cos(2 * math.pi * (fy * dy + fx * dx)) * weights))
    if dy == 0 and dx == 0:
        c = von_karman_psd(1.0, R0, 1e12)                      # c r0^(-5/3) (L0 -> inf: the power law)
        value += 4 * math.pi * c * 0.6 * f_max ** (-5.0 / 3.0)
    return value / horizon


@pytest.mark.parametrize("horizon", [5, 20])
@pytest.mark.parametrize("dy, dx", [(0.0, 0.0), (0.0, 0.5), (0.5, 0.0), (0.5, -1.0)])
def test_increment_covariance_matches_the_psd(horizon, dy, dx):
    fn = frozen_flow_increment_fn(R0, L0, LayerProfile(SPEEDS, DIRECTIONS, FRACTIONS), DT, horizon)
    truth = _psd_quadrature(dy, dx, horizon)
    value = float(fn(np.array(dy), np.array(dx)))
    zero = _psd_quadrature(0.0, 0.0, horizon)
    assert abs(value - truth) < 2e-3 * zero, (value, truth, zero)


def test_increment_covariance_follows_the_wind_axis():
    """One layer blowing along +x (direction 0): the increments decorrelate faster along the wind than across
    it, and the same layer along +y is the transpose. A wind scale w is the speed w v."""
    one = lambda d, w=1.0, v=15.0: frozen_flow_increment_fn(R0, L0, LayerProfile([v], [d], [1.0]), DT, 20, w)  # noqa: E731
    along, across = float(one(0.0)(np.array(0.0), np.array(0.5))), float(one(0.0)(np.array(0.5), np.array(0.0)))
    assert along < across
    assert float(one(90.0)(np.array(0.5), np.array(0.0))) == pytest.approx(along, rel=1e-12)
    assert float(one(0.0, 1.5)(np.array(0.0), np.array(0.5))) == pytest.approx(
        float(one(0.0, 1.0, 22.5)(np.array(0.0), np.array(0.5))), rel=1e-12)
    # the random walk's N-frame increment, N Q, grows with N (no saturation before N v dt ~ L0)
    east = LayerProfile([15.0], [0.0], [1.0])
    q = [k * float(frozen_flow_increment_fn(R0, L0, east, DT, k)(np.array(0.0), np.array(0.0))) for k in (1, 5, 20, 80)]
    assert all(b > a for a, b in zip(q, q[1:]))


@pytest.fixture(scope="module")
def geom8():
    return build_geometry(8.0, 16, 10, 0.5)


def _q_matrix(geometry, horizon=20):
    xy = geometry.actuator_rc.astype(float) * geometry.pitch
    d = xy[:, None, :] - xy[None, :, :]
    fn = frozen_flow_increment_fn(R0, L0, LayerProfile(SPEEDS, DIRECTIONS, FRACTIONS), DT, horizon)
    return fn(d[..., 0], d[..., 1])


@pytest.mark.parametrize("diameter, n_subaps", [(8.0, 16), (16.0, 32)])
def test_increment_embedding_is_exact(diameter, n_subaps):
    g = build_geometry(diameter, n_subaps, 10, 0.5)
    fn = frozen_flow_increment_fn(R0, L0, LayerProfile(SPEEDS, DIRECTIONS, FRACTIONS), DT, 20)
    s = CirculantSampler(g, fn, L0, "cpu", F64, "fft")
    Q = _q_matrix(g)
    assert s.clipped_fraction < 1e-12
    assert np.abs(s.covariance().numpy() - Q).max() < 1e-9 * np.abs(Q).max()
    assert np.linalg.eigvalsh(Q)[0] > 0                      # a proper covariance between actuator positions


def test_increment_sampler_draws(geom8):
    fn = frozen_flow_increment_fn(R0, L0, LayerProfile(SPEEDS, DIRECTIONS, FRACTIONS), DT, 20)
    s = CirculantSampler(geom8, fn, L0, "cpu", F64, "fft")
    gen = torch.Generator().manual_seed(5)
    N = 4000
    X = torch.cat([s.sample(500, gen) for _ in range(N // 500)], dim=1).numpy()
    Q = s.covariance().numpy()
    S = X @ X.T / N
    d = np.diag(Q)
    sd = np.sqrt((Q ** 2 + d[:, None] * d[None, :]) / N)        # Wishart: Var S_ij = (Q_ij^2 + Q_ii Q_jj) / N
    assert np.all(np.abs(S - Q) < 6 * sd), float((np.abs(S - Q) / sd).max())
    # the mean of the diagonal: Var = 2 tr(Q^2) / (n^2 N)
    n = len(Q)
    assert abs(np.trace(S) - np.trace(Q)) / n < 5 * math.sqrt(2 * np.sum(Q * Q) / N) / n


# ------------------------------------------------------------------------------------------- the laws on it


def _law(tmp_path, name, *overrides, telescope=tuple(T4)):
    built = build_run(load_run(tmp_path, [f"controller={name}", *telescope, *overrides]))
    return built.system, built.controller


def test_default_model_is_frozen_flow_and_shared(tmp_path):
    run = load_run(tmp_path, T4)
    assert (run.model.driving_noise, run.model.ar1, run.model.horizon) == ("frozen_flow", 0.999, 20)
    built = {name: build_run(load_run(tmp_path, [f"controller={name}", *T4])) for name in ("kf", "etkf", "letkf")}
    for b in built.values():
        assert b.controller.model is b.model           # the law runs on the run's one model object
    laws = {name: b.controller for name, b in built.items()}
    Q = laws["kf"].model.driving_covariance()
    for name in ("etkf", "letkf"):
        assert laws[name].model.a == laws["kf"].a == 0.999
        torch.testing.assert_close(laws[name].model.driving_covariance(), Q, rtol=1e-12, atol=0)
    assert laws["kf"].summary()["driving_noise"] == "frozen_flow"
    # the paper's experiments pin the paper's AR1 model: Q = (1 - a^2) Sigma_phi
    paper = load_run(tmp_path, ["experiment=paper_8m"])
    assert paper.model.driving_noise == "ar1" and paper.model.ar1 == 0.995


def test_kf_gain_is_scipy_dare_of_the_frozen_flow_model(tmp_path):
    system, kf = _law(tmp_path, "kf", "model.ar1=0.99")
    a = kf.a
    Q = _q_matrix(system.plant.geometry)
    assert np.abs(kf.model.driving_covariance().numpy() - Q).max() < 1e-9 * np.abs(Q).max()
    D = system.plant.fried.dense().numpy()
    p, n = D.shape
    I, Z = np.eye(n), np.zeros((n, n))
    A1 = np.block([[a * I, Z], [I, Z]])
    C = np.hstack([np.zeros((p, n)), D])
    R = system.plant.noise_variance * np.eye(p)
    S = scipy.linalg.solve_discrete_are(A1.T, C.T, np.block([[Q, Z], [Z, Z]]), R)
    H = S @ C.T @ np.linalg.inv(C @ S @ C.T + R)
    ref = A1 @ H
    assert np.linalg.norm(kf.A1H.numpy() - ref) < 1e-8 * np.linalg.norm(ref)
    assert np.linalg.norm(kf.P.numpy() - S[n:, n:]) < 1e-8 * np.linalg.norm(S[n:, n:])


def test_kf_retune_follows_the_wind(tmp_path):
    """A wind scale of 1.5 re-solves for Q of the 1.5x faster layers (a unchanged); the gain equals that of a KF
    configured with those speeds. Within retune_tolerance nothing is re-solved."""
    _, kf = _law(tmp_path, "kf", "controller.mode=retune")
    before = kf.A1H.clone()
    tell(kf, R0, 1.01)
    assert kf.summary()["retunes"] == 0
    tell(kf, R0, 1.5)
    assert kf.summary()["retunes"] == 1 and kf.a == 0.999
    fast = [f"atmosphere.speeds=[{', '.join(str(1.5 * v) for v in SPEEDS)}]"]
    _, direct = _law(tmp_path, "kf", *fast)
    assert float((kf.A1H - direct.A1H).abs().max() / direct.A1H.abs().max()) < 1e-8
    assert float((kf.A1H - before).abs().max() / before.abs().max()) > 1e-3


def test_ensemble_driving_noise_follows_the_wind(tmp_path):
    _, etkf = _law(tmp_path, "etkf")
    tell(etkf, 0.35, 1.5)
    fast = [f"atmosphere.speeds=[{', '.join(str(1.5 * v) for v in SPEEDS)}]", "atmosphere.r0=0.35"]
    _, direct = _law(tmp_path, "etkf", *fast)
    torch.testing.assert_close(etkf.model.driving_covariance(), direct.model.driving_covariance(),
                               rtol=1e-10, atol=0)


@pytest.mark.parametrize("override, field", [
    ("model.driving_noise=fourier", "model.driving_noise"),
    ("model.horizon=0", "model.horizon"),
    ("model.horizon=2.5", "model.horizon"),
    ("model.ar1=1.0", "model.ar1"),
    ("controller.ar1=0.9", r"controller.ar1: unknown field \(it is model.ar1\)"),
])
def test_bad_model_values_name_the_field(tmp_path, override, field):
    for name in ("kf", "etkf"):
        with pytest.raises(ConfigError, match=f"^{field}"):
            _law(tmp_path, name, override)


@pytest.mark.parametrize("direction", [0.0, 90.0])
def test_increment_axis_is_that_of_the_simulated_flow(tmp_path, direction):
    """One layer at 15 m/s through the real FrozenFlowAtmosphere (2400 frames at 8 m, 72 m of flow: 600 frames
    are one realisation of two pupil crossings, too few for a 0.1 margin): the correlation of the 20-frame
    increments between neighbouring actuators along and across the wind is the model's (within 0.1; measured
    0.37 / 0.65 against 0.42 / 0.68), and far from the model with the axes swapped."""
    frames = 2400
    system, _ = _law(tmp_path, "none", f"sim.steps={frames}", "atmosphere.speeds=[15.0]",
                     f"atmosphere.directions=[{direction}]", "atmosphere.fractions=[1.0]", telescope=())
    g = system.plant.geometry
    wfs = system.plant.wfs
    phase = torch.stack([wfs.actuator_phase(system.atmosphere.step()) for _ in range(frames)]).double().numpy()
    inc = phase[20:] - phase[:-20]
    grid = g.actuator_index_grid

    def corr(dr, dc):
        a, b = grid[:grid.shape[0] - dr, :grid.shape[1] - dc], grid[dr:, dc:]
        keep = (a >= 0) & (b >= 0)
        return float(np.mean(inc[:, a[keep]] * inc[:, b[keep]])) / float(np.mean(inc ** 2))

    fn = frozen_flow_increment_fn(R0, L0, LayerProfile([15.0], [direction], [1.0]), DT, 20)
    q0 = float(fn(np.array(0.0), np.array(0.0)))
    model = lambda dr, dc: float(fn(np.array(dr * g.pitch), np.array(dc * g.pitch))) / q0  # noqa: E731
    for dr, dc in ((0, 1), (1, 0)):
        assert abs(corr(dr, dc) - model(dr, dc)) < 0.1, (dr, dc, corr(dr, dc), model(dr, dc))
        assert abs(corr(dr, dc) - model(dc, dr)) > 0.15                  # the swapped axes are told apart


def test_static_atmosphere_needs_the_ar1_model(tmp_path):
    for name in ("kf", "etkf"):
        with pytest.raises(ConfigError, match=r"^model.driving_noise: frozen_flow needs a moving layer"):
            _law(tmp_path, name, "atmosphere.speeds=[0.0, 0.0, 0.0]")
    _, kf = _law(tmp_path, "kf", "atmosphere.speeds=[0.0, 0.0, 0.0]", "model=ar1")      # the AR1 law is fine
    assert torch.isfinite(kf.A1H).all()


def test_bad_model_value_names_the_model_group(tmp_path):
    with pytest.raises(ConfigError, match=r"^model.horizon: must be in \[1, 100000\], got 0$"):
        _law(tmp_path, "kf", "model.horizon=0")


def test_wind_ramp_rebuilds_the_sampler_in_one_percent_steps(tmp_path, monkeypatch):
    """A 500-frame ramp of the wind from 1 to 1.5 rebuilds the frozen-flow Q ~ log(1.5) / log(1.01) = 41 times,
    and the Q in force stays within 1 % of the wind's."""
    _, etkf = _law(tmp_path, "etkf")
    model = etkf.model
    calls = []
    original = model._driving_sampler
    monkeypatch.setattr(model, "_driving_sampler", lambda w: calls.append(w) or original(w))
    for k in range(501):
        w = 1.0 + 0.5 * k / 500
        tell(etkf, R0, w)
        assert abs(model.wind_scale / w - 1) <= model.WIND_STEP + 1e-12
    assert 35 <= len(calls) <= 45, len(calls)


def test_reset_restores_the_configured_model(tmp_path):
    _, kf = _law(tmp_path, "kf", "controller.mode=retune")
    before = kf.A1H.clone()
    tell(kf, 0.35, 1.5)
    assert float((kf.A1H - before).abs().max()) > 0
    kf.reset()
    torch.testing.assert_close(kf.A1H, before, rtol=1e-12, atol=0)
    _, etkf = _law(tmp_path, "etkf")
    Q0 = etkf.model.driving_covariance().clone()
    tell(etkf, 0.35, 1.5)
    etkf.reset()
    assert etkf.model.wind_scale == 1.0 and etkf.model.scale == 1.0
    torch.testing.assert_close(etkf.model.driving_covariance(), Q0, rtol=0, atol=0)


# ------------------------------------------------------------------- estimated layers (profiler.layers=true)


def test_layer_distance_is_the_largest_velocity_or_fraction_step():
    rows = LayerProfile.from_rows
    ref = rows(((10.0, 0.0, 0.5), (10.0, 90.0, 0.5)))
    assert ref.distance(ref) == 0
    # a quarter turn of layer 0: |dv| = sqrt(2) 10 m/s against v_bar = 10 m/s
    assert rows(((10.0, 90.0, 0.5), (10.0, 90.0, 0.5))).distance(ref) == pytest.approx(math.sqrt(2))
    assert rows(((10.0, 0.0, 0.3), (10.0, 90.0, 0.7))).distance(ref) == pytest.approx(0.2)
    assert rows(((10.0, 0.0, 1.0),)).distance(ref) == math.inf


def test_kf_retune_follows_estimated_layers(tmp_path):
    """Layers turned by 30 deg and re-weighted re-solve once, for the gain of a KF configured with them; the
    configured layers themselves move nothing; the model's cache state names them and reset restores it."""
    _, kf = _law(tmp_path, "kf", "controller.mode=retune")
    state0, before = kf.model.state(), kf.A1H.clone()
    tell(kf, R0, 1.0, LayerProfile(SPEEDS, DIRECTIONS, FRACTIONS))
    assert kf.summary()["retunes"] == 0 and kf.model.state() == state0
    turned, fractions = [d + 30.0 for d in DIRECTIONS], (0.4, 0.3, 0.3)
    tell(kf, R0, 1.3, LayerProfile(SPEEDS, turned, fractions))
    assert kf.summary()["retunes"] == 1
    assert kf.model.state().prior.layers.directions == tuple(turned) and kf.model.state().wind_scale == 1.0
    _, direct = _law(tmp_path, "kf", f"atmosphere.directions=[{', '.join(map(str, turned))}]",
                     f"atmosphere.fractions=[{', '.join(map(str, fractions))}]")
    assert float((kf.A1H - direct.A1H).abs().max() / direct.A1H.abs().max()) < 1e-8
    kf.reset()
    assert kf.model.state() == state0
    torch.testing.assert_close(kf.A1H, before, rtol=1e-12, atol=0)


def test_ensemble_driving_noise_follows_estimated_layers_and_ar1_ignores_them(tmp_path):
    turned = [d + 30.0 for d in DIRECTIONS]
    layers = LayerProfile(SPEEDS, turned, FRACTIONS)
    _, etkf = _law(tmp_path, "etkf")
    tell(etkf, 0.35, 1.5, layers)      # the layers win over w
    _, direct = _law(tmp_path, "etkf", f"atmosphere.directions=[{', '.join(map(str, turned))}]", "atmosphere.r0=0.35")
    torch.testing.assert_close(etkf.model.driving_covariance(), direct.model.driving_covariance(),
                               rtol=1e-10, atol=0)
    _, ar1 = _law(tmp_path, "etkf", "model=ar1")
    _, ar1_w = _law(tmp_path, "etkf", "model=ar1")
    tell(ar1, R0, 1.5, layers)
    tell(ar1_w, R0, 1.5)
    assert ar1.model.a == ar1_w.model.a and ar1.model.layers is None
