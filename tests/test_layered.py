"""The layered frozen-flow model (model=layered) against independent truths: the translated layer, the Von Karman
covariance, the textbook Kalman update; and its config boundary."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import load_run

from aotorch.controllers.layered import LayeredETKF, LayeredLETKF
from aotorch.estimation.layered import LayeredModel
from aotorch.estimation.samplers import CirculantSampler
from aotorch.geometry import build_geometry
from aotorch.schema import ConfigError
from aotorch.turbulence import LayerProfile, TurbulencePrior, von_karman_covariance

F64 = torch.float64
R0, L0, DT = 0.525, 25.0, 0.002


def prior(speeds=(7.5, 12.5, 15.0), directions=(0.0, 90.0, 45.0), fractions=(0.5, 0.17, 0.33)):
    return TurbulencePrior(R0, L0, LayerProfile(speeds, directions, fractions), DT)


@pytest.fixture(scope="module")
def geom8():
    return build_geometry(8.0, 16, 10, 0.5)


def bilinear(grid: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of grid [N, N] at the points q [n, 2] (row, col; cell units)."""
    i0 = np.floor(q).astype(int)
    t = q - i0
    g = lambda di, dj: grid[i0[:, 0] + di, i0[:, 1] + dj]      # noqa: E731
    return ((1 - t[:, 0]) * (1 - t[:, 1]) * g(0, 0) + (1 - t[:, 0]) * t[:, 1] * g(0, 1)
            + t[:, 0] * (1 - t[:, 1]) * g(1, 0) + t[:, 0] * t[:, 1] * g(1, 1))


def bilinear_error_variance(t: tuple[float, float], h: float, r0: float) -> float:
    """E|psi(q) - bilinear(psi)(q)|^2 for a Von Karman field at the offset t (cells) inside a cell of side h:
    B(0) - 2 sum_i w_i B(|q - c_i|) + sum_ij w_i w_j B(|c_i - c_j|)."""
    corners = np.array([(0, 0), (0, 1), (1, 0), (1, 1)], float)
    w = np.array([(1 - t[0]) * (1 - t[1]), (1 - t[0]) * t[1], t[0] * (1 - t[1]), t[0] * t[1]])
    B = lambda d: von_karman_covariance(h * np.asarray(d), r0, L0)     # noqa: E731
    q = np.array(t)
    cross = B(np.hypot(*(corners - q).T))
    pair = B(np.hypot(*(corners[:, None] - corners[None]).transpose(2, 0, 1)))
    return float(B(0.0) - 2 * w @ cross + w @ pair @ w)


def test_a_layer_carried_1000_frames_is_the_translated_layer(geom8):
    """One layer moved by the model alone for 1000 frames (S = (10.25, 30.5) cells, both axes, 40 whole-cell
    moves) and read through the observation operator equals the frame-0 layer read at the translated points to
    rounding: the whole-cell moves are exact, no diffusion. Against the truly translated layer (a field 4x finer,
    of which the model holds every 4th point) the error is the bilinear interpolation's at the offset (0.25, 0.5):
    theory 0.054 rad^2 at h = 0.25 m, r0 = 0.525 m, 2.3 % of the structure function D(h); measured within 2x."""
    g, M, steps = 2, 40, 1000
    S = np.array([10.25, 30.5])                                          # cells, (row, col)
    h = geom8.pitch / g
    speed, direction = math.hypot(*S) * h / (steps * DT), math.degrees(math.atan2(S[0], S[1]))
    model = LayeredModel(geom8, prior((speed,), (direction,), (1.0,)), g, M, 0.0, "cpu", F64)
    N = model.side
    # the truth: a Von Karman layer on a grid 4x finer, the model's cells every 4th point
    fine = 4 * (N - 1) + 1
    rc = np.stack(np.meshgrid(np.arange(fine), np.arange(fine), indexing="ij"), -1).reshape(-1, 2)
    fn = lambda dy, dx: von_karman_covariance(np.hypot(dy, dx), R0, L0)     # noqa: E731
    psi = CirculantSampler.on_grid(rc, h / 4, fn, L0, "cpu", F64, "fft")
    psi = psi.sample(1, torch.Generator().manual_seed(3))[:, 0].reshape(fine, fine).numpy()
    X0 = psi[::4, ::4].copy()
    X = torch.as_tensor(X0.reshape(-1, 1).copy())
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        X = model.advance(X, model.draw(1, gen))
    carried = model.phase(X)[:, 0].numpy()
    q = M + g * geom8.actuator_rc - S                                     # the frame-0 cells the actuators see
    assert np.abs(carried - bilinear(X0, q)).max() < 1e-9
    truth = psi[(4 * q[:, 0]).round().astype(int), (4 * q[:, 1]).round().astype(int)]
    mse = float(np.mean((carried - truth) ** 2))
    theory = bilinear_error_variance((0.75, 0.5), h, R0)      # q = i0 + (1 - 0.25, 1 - 0.5) from its lower cell
    assert 0.5 * theory < mse < 2.0 * theory, (mse, theory)


def test_prior_at_the_actuators_is_the_von_karman_covariance(geom8):
    """Cov(W(0) X) = sum_l c_l Sigma_h[a, a] = B_VK(|x_a - x_b|; r0) (fractions sum to 1) at f = 0, where W reads
    the cells under the actuators; and with the window moved by a fraction of a cell the interpolation only
    smooths: its variance stays below B(0)."""
    model = LayeredModel(geom8, prior(), 2, 4, 0.0, "cpu", F64, "fft")
    cov = model.sampler.covariance()                                      # [N^2, N^2], r0 = 1 m
    idx, w = model.interpolation()
    N2 = model.side ** 2
    at = [torch.zeros(geom8.n_actuators, N2, dtype=F64) for _ in range(model.n_layers)]
    for l in range(model.n_layers):
        sel = (idx // N2) == l
        rows = torch.arange(geom8.n_actuators)[:, None].expand_as(idx)[sel]
        at[l].index_put_((rows, idx[sel] % N2), w[sel], accumulate=True)
    C = sum(c * W @ cov @ W.T for c, W in zip(model.variance, at))
    xy = geom8.actuator_xy
    truth = von_karman_covariance(np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)), R0, L0)
    assert model.sampler.clipped_fraction == 0.0
    np.testing.assert_allclose(C.numpy(), truth, rtol=1e-9, atol=1e-9 * truth.max())
    model.shift[:] = 0.5
    idx, w = model.interpolation()
    assert torch.allclose(w.sum(1), torch.full((geom8.n_actuators,), float(model.n_layers), dtype=F64))


def small_case(members, seed=0, controller="etkf", extra=()):
    """A 2 m telescope (4 x 4 subapertures), two layers on the actuator-pitch grid: a state of 338 cells."""
    from aotorch.config import compose, parse_config
    from aotorch.run import build_run
    run = parse_config(compose(["telescope.diameter=2", "telescope.n_subaps=4", "telescope.domains_per_side=1",
                                "atmosphere.speeds=[10,5]", "atmosphere.directions=[0,60]",
                                "atmosphere.fractions=[0.6,0.4]", "model=layered", "model.oversample=1",
                                f"controller={controller}", f"sim.seed={seed}", "sim.cache_dir=null",
                                *([f"controller.members={members}"] if members else []), *extra]))
    return build_run(run)


def kalman_mean(law, X, y):
    """x_a = x + P H^T (H P H^T + R)^-1 (y - H x) of the analysed cells, P the sample covariance of X."""
    H = law.plant.fried.dense() @ dense_interpolation(law.model)
    Xp = X - X.mean(1, keepdim=True)
    P = Xp @ Xp.T / (X.shape[1] - 1)
    R = law.r_var * torch.eye(H.shape[0], dtype=F64)
    gain = P @ H.T @ torch.linalg.inv(H @ P @ H.T + R)
    return (X.mean(1) + gain @ (y - H @ X.mean(1)))[law.rows]


def dense_interpolation(model):
    idx, w = model.interpolation()
    W = torch.zeros(idx.shape[0], model.n_state, dtype=F64)
    W.index_put_((torch.arange(idx.shape[0])[:, None].expand_as(idx), idx), w, accumulate=True)
    return W


def test_layered_etkf_analysis_is_the_kalman_update_of_its_ensemble():
    """The ETKF's analysis mean of the analysed cells is the textbook Kalman update with the ensemble's own
    covariance (Hunt et al. 2007: exact for any m), and as m grows it converges to the update with the model's
    true prior covariance (block diagonal, c_l Sigma_h per layer) for slopes of a state drawn from that prior:
    relative error 0.78 / 0.22 / 0.12 at m = 250 / 1000 / 4000 with one seed, 0.35 at m = 2000 with this one,
    about 1 / sqrt(m)."""
    built = small_case(60)
    law = built.controller
    assert isinstance(law, LayeredETKF)
    y = torch.randn(law.p, generator=torch.Generator().manual_seed(1), dtype=F64)
    torch.testing.assert_close(law.update(y).mean(1), kalman_mean(law, law.forecast.X, y), rtol=1e-8, atol=1e-8)
    errors = []
    for m in (250, 2000):
        big = small_case(m).controller
        model = big.model
        gen = torch.Generator().manual_seed(11)
        truth = model.initial(1, gen)[:, 0]
        cov = model.sampler.covariance()
        P = torch.block_diag(*[c * cov for c in model.variance])
        H = big.plant.fried.dense() @ dense_interpolation(model)
        y = H @ truth + math.sqrt(big.r_var) * torch.randn(big.p, generator=gen, dtype=F64)
        Xm = big.forecast.X.mean(1)
        R = big.r_var * torch.eye(H.shape[0], dtype=F64)
        exact = (P @ H.T @ torch.linalg.solve(H @ P @ H.T + R, y - H @ Xm))[big.rows]
        increment = big.update(y).mean(1) - Xm[big.rows]
        errors.append(float((increment - exact).norm() / exact.norm()))
    assert errors[1] < 0.45 and errors[1] < 0.6 * errors[0], errors


class _Identity:
    """A pseudo-open loop that passes the slopes through (the textbook filter below sees the same y)."""

    def __call__(self, y):
        return y

    def push(self, u):
        pass


def test_layered_kf_is_the_dense_textbook_kalman_filter():
    """The layered KF (covariance carried by whole-cell moves, update through the Cholesky factor of S) equals the
    textbook filter with explicit matrices over 60 frames (3 whole-cell moves, boiling 0.01): K = P H^T S^-1,
    x <- A (x + K (y - H x)), P <- A (I - K H) P A^T + Q, where H_k = D W(f_k) is built dense, A_k is the
    model's forecast of the identity with no draws, and Q_k = sum_j G_j G_j^T + b / (1 - b) A_k Sigma A_k^T with
    G_j the forecast of a zero state whose j-th entering line draws the identity (boiling b enters before the
    moves)."""
    import copy

    from aotorch.estimation.layered import LayeredNoise
    built = small_case(None, controller="kf", extra=("model.boiling=0.01",))
    law = built.controller
    law.pol = _Identity()
    model = copy.deepcopy(law.model)                                      # the textbook's copy, same frame
    n, N = model.n_state, model.side
    D = law.plant.fried.dense().double()
    x, P = torch.zeros(n, dtype=F64), model.prior_covariance()
    b = model.boiling
    sigma = P.clone()
    gen = torch.Generator().manual_seed(5)
    moves = 0
    for _ in range(60):
        y = 3.0 * torch.randn(law.p, generator=gen, dtype=F64)
        law.step(y)
        H = D @ dense_interpolation(model)
        K = P @ H.T @ torch.linalg.inv(H @ P @ H.T + law.r_var * torch.eye(law.p, dtype=F64))
        x, P = x + K @ (y - H @ x), (torch.eye(n, dtype=F64) - K @ H) @ P
        plan = model.plan()
        moves += len(plan)
        zeros = LayeredNoise([torch.zeros(N, n, dtype=F64)] * len(plan), torch.zeros(n, n, dtype=F64) if b else None)
        A = copy.deepcopy(model).advance(torch.eye(n, dtype=F64), zeros)
        Q = b / (1 - b) * A @ sigma @ A.T
        for j in range(len(plan)):
            lines = [torch.eye(N, dtype=F64) if i == j else torch.zeros(N, N, dtype=F64) for i in range(len(plan))]
            boil = torch.zeros(n, N, dtype=F64) if b else None
            G = copy.deepcopy(model).advance(torch.zeros(n, N, dtype=F64), LayeredNoise(lines, boil))
            Q = Q + G @ G.T
        model.advance(torch.zeros(n, 1, dtype=F64), LayeredNoise([torch.zeros(N, 1, dtype=F64)] * len(plan), None))
        x, P = A @ x, A @ P @ A.T + Q
    assert moves >= 3
    torch.testing.assert_close(law.x, x, rtol=1e-8, atol=1e-8 * float(x.abs().max()))
    torch.testing.assert_close(law.P, P, rtol=1e-8, atol=1e-8 * float(P.abs().max()))


def test_the_law_sees_the_statistics_never_the_atmosphere():
    """Tripwire: the layered law and its model hold no reference to the simulator's atmosphere, screens or
    random stream (only its statistics: r0, L0, the layers, dt)."""
    built = small_case(8)
    atm = built.system.atmosphere
    seen, stack = set(), [built.controller]
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, (str, bytes, int, float, torch.Tensor, np.ndarray)):
            continue
        seen.add(id(obj))
        assert obj is not atm and obj is not built.system and obj is not getattr(atm, "_layers", None)
        if isinstance(obj, dict):
            stack += list(obj.values())
        elif isinstance(obj, (list, tuple, set)):
            stack += list(obj)
        elif hasattr(obj, "__dict__") and not isinstance(obj, type):
            stack += list(vars(obj).values())


def test_letkf_domains_partition_the_analysed_cells(cache_dir):
    run = load_run(cache_dir, ["model=layered", "controller=letkf", "controller.members=8", "sim.steps=2"])
    from aotorch.run import build_run
    law = build_run(run).controller
    assert isinstance(law, LayeredLETKF)
    covered = torch.sort(law.scatter_to).values
    assert torch.equal(covered, torch.arange(len(law.rows)))
    assert sum(law.domain_rows) == len(law.rows) and law.n_max == max(law.domain_rows)


@pytest.mark.parametrize("overrides, field", [
    (["controller=letkf", "model=layered", "model.margin=3"], "model.margin"),
    (["controller=kf", "model=layered", "model.layers=4"], "model.layers"),
    (["controller=kf", "model=layered", "model.layers=2", "profiler=estimated", "profiler.layers=true"],
     "model.layers"),
    (["controller=letkf", "model=layered", "model.oversample=8", "atmosphere.speeds=[7.5,12.5,100]"], "model.margin"),
    # the estimated profiler fits each layer by default with model=layered; a change's speeds count for the margin
    (["controller=kf", "model=layered", "model.layers=2", "profiler=estimated"], "model.layers"),
    (["controller=letkf", "model=layered", "model.oversample=8",
      "atmosphere.change={at_step:10,speeds:[7.5,12.5,100]}"], "model.margin"),
    (["controller=kf", "model=layered", "model.layers=2", "atmosphere.change={at_step:10,directions:[0,180,45]}"],
     "model.layers"),
    (["controller=letkf", "model=layered", "model.refine=true"], "model.refine"),
])
def test_bad_layered_configs_name_the_field(cache_dir, overrides, field):
    with pytest.raises(ConfigError, match=rf"^{field}"):
        load_run(cache_dir, overrides)


def test_a_model_with_fewer_layers_keeps_the_strongest():
    """model.layers = k: the k largest Cn2 fractions, in the profile's order, rescaled to sum 1 (same total r0)."""
    profile = LayerProfile((5.0, 10.0, 15.0, 20.0), (0.0, 30.0, 60.0, 90.0), (0.2, 0.4, 0.1, 0.3))
    two = profile.strongest(2)
    assert two.speeds == (10.0, 20.0) and two.directions == (30.0, 90.0)
    assert two.fractions == pytest.approx((0.4 / 0.7, 0.3 / 0.7))
    with pytest.raises(Exception, match="layers"):
        profile.strongest(5)


def test_memory_estimate_of_the_layered_kf_is_its_covariance(cache_dir):
    """controller=kf model=layered is estimated as the law that runs: 3 n^2 float64 for n = L N^2 (8 m,
    oversample 1: n = 3 x 25^2 = 1875), not the random-walk KF's Riccati solve."""
    from aotorch.memory import run_estimate
    run = load_run(cache_dir, ["controller=kf", "model=layered", "model.oversample=1", "sim.steps=2"])
    parts = {what: size for _, what, size in run_estimate(run)}
    assert parts["the layered KF's covariance (3 layers)"] == 3 * 8 * 1875 ** 2
    assert "the KF Riccati solve" not in parts
    two = load_run(cache_dir, ["controller=kf", "model=layered", "model.oversample=1", "model.layers=2",
                               "sim.steps=2"])                   # the model's two layers, not the atmosphere's three
    parts = {what: size for _, what, size in run_estimate(two)}
    assert parts["the layered KF's covariance (2 layers)"] == 3 * 8 * (2 * 625) ** 2


def test_the_refiner_finds_the_velocity_the_model_was_told_wrong():
    """One 12.5 m/s layer at 90 deg, the model told 97 deg (the estimated profiler's error on the weak layer at
    8 m): the velocity refiner (Gauss-Newton on the 60-frame forecast of the slopes from the posterior mean) brings
    the model's velocity to the truth (measured: 0.3 deg after 550 frames) without a move (7 deg is within the
    refinement's reach: no detection); truth: the atmosphere's velocity. Without it the model keeps 97 deg."""
    import dataclasses

    from aotorch.config import compose, parse_config
    from aotorch.loop import run_loop
    from aotorch.run import build_run

    def run(refine):
        cfg = parse_config(compose(["telescope.diameter=4", "telescope.n_subaps=8", "telescope.domains_per_side=1",
                                    "atmosphere.speeds=[12.5]", "atmosphere.directions=[90]",
                                    "atmosphere.fractions=[1]", "model=layered", "model.oversample=1",
                                    "controller=kf", "noise=mid", f"model.refine={refine}",
                                    "model.refine_window=100", "sim.cache_dir=null"]))
        built = build_run(cfg)
        model = built.model
        model.prior = dataclasses.replace(model.prior, layers=LayerProfile((12.5,), (97.0,), (1.0,)))
        run_loop(built.system, built.controller, 550)
        truth = np.array([12.5 * DT / model.spacing, 0.0])               # (row, col) cells per frame: +y
        return np.linalg.norm(model.velocity[0] - truth) / np.linalg.norm(truth), built.controller

    told = 2 * math.sin(math.radians(7 / 2))                           # |v(97 deg) - v(90 deg)| / v: 0.122
    error, law = run("false")
    assert error == pytest.approx(told, rel=1e-9)
    error, law = run("true")
    assert law.refiner.lag == 60 and error < 0.03, error                # within 1.7 deg and 3 %
    assert law.refiner.moves == 0


def test_the_refiner_finds_the_velocity_of_a_layer_that_turned():
    """One 12.5 m/s layer at 90 deg that turns to 18.75 m/s at 180 deg at frame 180 (8 m, noise 0.1; far beyond the
    Gauss-Newton refinement's reach): the refiner detects it (a displacement of the layer beyond the refinement's
    reach predicts the 60-frame forecast of the slopes better), tracks its displacement from the snapshot before
    the turn and moves the layer (measured: 0.4 % off 80 frames after the turn, 0.7 % after 420 frames); truth:
    the atmosphere's velocity after the change. Without the refiner the model keeps 90 deg (the estimated
    profiler's first estimate comes at frame 500)."""
    from aotorch.config import compose, parse_config
    from aotorch.loop import run_loop
    from aotorch.run import build_profiler, build_run

    def run(refine, frames):
        cfg = parse_config(compose(["telescope.domains_per_side=1", "atmosphere.speeds=[12.5]",
                                    "atmosphere.directions=[90]", "atmosphere.fractions=[1]", "model=layered",
                                    "model.oversample=1", "controller=kf", "noise=mid", f"model.refine={refine}",
                                    "model.refine_window=100", "sim.cache_dir=null", "profiler=estimated",
                                    "atmosphere.change={at_step:180,speeds:[18.75],directions:[180]}"]))
        built = build_run(cfg)
        run_loop(built.system, built.controller, frames, profiler=build_profiler(cfg, built.system))
        model = built.model
        truth = np.array([0.0, -18.75 * DT / model.spacing])             # (row, col) cells per frame: -x
        return np.linalg.norm(model.velocity[0] - truth) / np.linalg.norm(truth), built.controller

    error, law = run("false", 190)
    assert error == pytest.approx(math.hypot(12.5, 18.75) / 18.75, rel=1e-9)     # v(90 deg, 12.5 m/s) kept
    error, law = run("true", 260)
    assert law.refiner.lag == 60 and law.refiner.moves == 1 and error < 0.03, (error, law.refiner.moves)
