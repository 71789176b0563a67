"""The stationary Kalman filter (aotorch.controllers.kalman) against independent truths.

Model (aotorch.estimation.models): x_k = [phi_k; phi_{k-1}], A1 = [[a I, 0], [I, 0]], Q_aug = blockdiag((1 - a^2)
Sigma, 0), C = [0 D], R = r I. The package solves the n_act-sized Riccati equation of P and claims that the
augmented 2 n_act DARE solution is Sigma_aug = [[a^2 P + Q, a P], [a P, P]] with gain H = [a K; K]. The truths
used here: scipy's DARE solver, the Riccati equation itself, an independent reimplementation of the prediction
recursion (numpy / scipy matrices), Monte-Carlo statistics of a linear-Gaussian system drawn from the filter's
own model (with a tolerance derived from the exact variance of the estimator), and the optimality of the Kalman
predictor among linear predictors (a two-frame-delay integrator family, empirically and by a Lyapunov equation).
"""

import math
import os

import numpy as np
import pytest
import scipy.linalg
import torch

from aotorch.config import ConfigError, parse_config
from aotorch.controllers.kalman import KalmanFilter, augmented_gain, reduced_riccati
from aotorch.geometry import build_geometry
from aotorch.riccati import RiccatiError
from aotorch.run import build_system, build_turbulence_model
from aotorch.turbulence import TurbulenceParams, von_karman_covariance
from aotorch.wfs import FriedModel

R0, L0, NOISE = 0.525, 25.0, 0.1

KF_CFG = {"name": "kf", "model_noise": 0.0, "mode": "stale", "retune_tolerance": 0.02, "tol": 1e-10, "max_iter": 60}
MODEL = {"driving_noise": "ar1", "ar1": 0.98, "horizon": 20, "sampler": "fft"}
MODEL_KEYS = set(MODEL)


def _run_config(noise_variance=NOISE, r0=R0, cache_dir=None, **fields):
    """A plain config dict of a small 4 m telescope; ``fields`` go to the model group (ar1, driving_noise, ...)
    or the controller."""
    ctrl = dict(KF_CFG)
    model = dict(MODEL)
    for key, value in fields.items():
        (model if key in MODEL_KEYS else ctrl)[key] = value
    return {
        "telescope": {"name": "t4", "diameter": 4.0, "n_subaps": 8, "pixels_per_subap": 10,
                      "transmission_threshold": 0.5},
        "atmosphere": {"name": "paper", "r0": r0, "L0": L0, "wavelength": 1.654e-6, "speeds": [7.5, 12.5, 15.0],
                       "directions": [0.0, 90.0, 45.0], "fractions": [0.5, 0.17, 0.33], "frequency": 500.0,
                       "change": None},
        "sim": {"steps": 10, "burn_in": 0, "seed": 0, "device": "cpu", "dtype": "float64", "log_interval": 100,
                "image_interval": 0, "progress": False, "cache_dir": cache_dir},
        "wfs": {"noise_variance": noise_variance, "model": "fried"},
        "dm": {"coupling": 0.3, "fit": None},
        "model": model,
        "controller": ctrl,
    }


def _system(**kw):
    return build_system(parse_config(_run_config(**kw)))


def _kf(system=None, **kw):
    """A KalmanFilter on ``system`` (default: the one of the config) for the config of ``kw``."""
    run = parse_config(_run_config(**kw))
    system = system or build_system(run)
    return KalmanFilter(system.plant, run.controller, model=build_turbulence_model(run, system.plant))


def _rel(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def _vk_sigma(geometry, r0=R0):
    """Von Karman covariance between the actuator positions (independent of the package's sampler)."""
    xy = geometry.actuator_xy
    dist = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    return von_karman_covariance(dist, r0, L0)


def _augmented(a, D, Sigma, r):
    """A1, C, Q_aug, R of the augmented model, numpy."""
    p, n = D.shape
    I, Z = np.eye(n), np.zeros((n, n))
    A1 = np.block([[a * I, Z], [I, Z]])
    C = np.hstack([np.zeros((p, n)), D])
    Qa = np.block([[(1 - a * a) * Sigma, Z], [Z, Z]])
    return A1, C, Qa, r * np.eye(p)


def _scipy_sigma_gain(a, D, Sigma, r):
    A1, C, Qa, R = _augmented(a, D, Sigma, r)
    S = scipy.linalg.solve_discrete_are(A1.T, C.T, Qa, R)
    S = 0.5 * (S + S.T)
    H = S @ C.T @ np.linalg.inv(C @ S @ C.T + R)
    return S, H


@pytest.fixture(scope="module")
def geom():
    return build_geometry(4.0, 8, 10, 0.5)


@pytest.fixture(scope="module")
def D(geom):
    return FriedModel(geom).dense().numpy()


@pytest.fixture(scope="module")
def system():
    return _system()


# ---------------------------------------------------------------------------------------------------------------
# 1. the augmented claim
# ---------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("a", [0.98, 0.9])
def test_augmented_solution_and_gain(geom, D, a):
    Sigma = _vk_sigma(geom)
    n = geom.n_actuators
    Q = (1 - a * a) * Sigma
    P, iterations = reduced_riccati(a, torch.tensor(D), torch.tensor(Q), NOISE, 1e-12, 60)
    assert 1 <= iterations <= 60
    P = P.numpy()
    assert P.shape == (n, n)
    Sa = np.block([[a * a * P + Q, a * P], [a * P, P]])

    # Sigma_aug solves the augmented prediction Riccati equation
    A1, C, Qa, R = _augmented(a, D, Sigma, NOISE)
    S = C @ Sa @ C.T + R
    rhs = A1 @ Sa @ A1.T + Qa - A1 @ Sa @ C.T @ np.linalg.solve(S, C @ Sa @ A1.T)
    assert np.linalg.norm(rhs - Sa) / np.linalg.norm(Sa) < 1e-10
    # and is scipy's stabilising solution
    S_ref, H_ref = _scipy_sigma_gain(a, D, Sigma, NOISE)
    assert _rel(Sa, S_ref) < 1e-8
    # the reduced equation itself
    K = P @ D.T @ np.linalg.inv(D @ P @ D.T + R)
    assert _rel(a * a * (P - K @ D @ P) + Q, P) < 1e-10
    # the gain: Sigma_aug C^T (C Sigma_aug C^T + R)^{-1} = [a K; K]
    H_code = augmented_gain(torch.tensor(P), a, torch.tensor(D), NOISE).numpy()
    assert H_code.shape == (2 * n, D.shape[0])
    assert _rel(H_code, Sa @ C.T @ np.linalg.inv(S)) < 1e-8
    assert _rel(H_code, H_ref) < 1e-8
    assert _rel(H_code, np.vstack([a * K, K])) < 1e-10


def test_controller_gain_matches_scipy(system, geom, D):
    """The controller's stored A1 H and P equal those of the scipy DARE of its own model."""
    a = 0.98
    kf = _kf(system)
    Sigma = kf.model.sigma.covariance().numpy()
    assert _rel(Sigma, _vk_sigma(geom)) < 1e-10     # the sampler is exact here (clipped_fraction 0)
    assert _rel(kf.D.numpy(), D) == 0.0
    S_ref, H_ref = _scipy_sigma_gain(a, D, Sigma, NOISE)
    A1, *_ = _augmented(a, D, Sigma, NOISE)
    n = geom.n_actuators
    assert _rel(kf.P.numpy(), S_ref[n:, n:]) < 1e-8
    assert _rel(kf.A1H.numpy(), A1 @ H_ref) < 1e-8


# ---------------------------------------------------------------------------------------------------------------
# 2./3. a linear-Gaussian system drawn from the filter's own model
# ---------------------------------------------------------------------------------------------------------------

A_SIM = 0.98
N_STEPS, BURN_IN = 10000, 1000
CHAINS = 128            # independent chains for the Kalman statistics (chain 0 also drives the real controller)
INT_CHAINS = 16         # chains the integrators run on
GAINS = np.linspace(0.05, 1.45, 15)
BLOCK = 500             # steps of random numbers drawn at once


def _error_trace_sd(Sa, F, n_steps, chains):
    """Exact standard deviation of the Monte-Carlo estimate mean_k |e_k|^2 of trace(Sigma_aug).

    e_k is a stationary Gaussian process e_{k+1} = F e_k + noise with Cov(e_{k+h}, e_k) = F^h Sigma_aug = G_h, so
    Cov(|e_{k+h}|^2, |e_k|^2) = 2 tr(G_h G_h^T) and
    Var(mean over n_steps frames of `chains` independent chains) = (2 / (N M)) sum_{|h| < N} (1 - |h|/N) tr(G_h G_h^T).
    """
    G = Sa.copy()
    total = np.sum(G * G)
    ref = total
    for h in range(1, n_steps):
        G = F @ G
        t = np.sum(G * G)
        total += 2.0 * (1.0 - h / n_steps) * t
        if t < 1e-14 * ref:
            break
    return math.sqrt(2.0 * total / (n_steps * chains))


@pytest.fixture(scope="module", params=["ar1", "frozen_flow"])
def lg_run(system, request):
    """Simulate phi_{k+1} = a phi_k + v_k from the stationary law, y_k = D phi_{k-1} + w_k; run an independent
    reimplementation (the oracle) of the prediction recursion on CHAINS chains, the real KalmanFilter on chain 0
    (fed y_k - M_int u_{k-2}) and the integrators phi_hat_{k+1} = phi_hat_k + g Rec (y_k - D phi_hat_{k-1}) on
    INT_CHAINS chains. The oracle's matrices come from numpy / scipy, the loop runs in float64 torch."""
    a = A_SIM
    kf = _kf(system, ar1=a, driving_noise=request.param)
    D = kf.D.numpy()
    p, n = D.shape
    # both models are x_{k+1} = a x_k + v, Cov v = Q: with Sigma = Q / (1 - a^2) (the stationary covariance;
    # Sigma_phi itself for ar1) every formula below holds for either
    Sigma = kf.model.driving_covariance().numpy() / (1 - a * a)
    r = system.plant.noise_variance
    A1, C, _, _ = _augmented(a, D, Sigma, r)
    Sa, H = _scipy_sigma_gain(a, D, Sigma, r)
    Rec = np.linalg.pinv(D, rcond=1e-10)
    t = lambda m: torch.tensor(m, dtype=torch.float64)  # noqa: E731
    A1_t, C_t, A1H_t, D_t, Rec_t = t(A1), t(C), t(A1 @ H), t(D), t(Rec)   # oracle gain: scipy's, not the package's
    L_t = t(np.linalg.cholesky(Sigma))
    F_fit = system.plant.fit_matrix
    M_int = system.plant.interaction_matrix
    sq_q, sq_r = math.sqrt(1 - a * a), math.sqrt(r)

    rng = np.random.default_rng(20240611)
    G, MI = len(GAINS), INT_CHAINS
    gains = t(np.tile(GAINS, MI))                                      # column chain * G + i has gain GAINS[i]
    sq_err = torch.zeros(2 * n, CHAINS, dtype=torch.float64)
    int_err = torch.zeros(MI * G, dtype=torch.float64)
    zero = torch.zeros((), dtype=torch.float64)
    max_dx, max_du, max_x = zero, zero, zero
    total = BURN_IN + N_STEPS
    phi_prev = L_t @ t(rng.standard_normal((n, CHAINS)))                      # phi_{-1} ~ N(0, Sigma)
    phi = a * phi_prev + sq_q * (L_t @ t(rng.standard_normal((n, CHAINS))))   # phi_0
    x = torch.zeros(2 * n, CHAINS, dtype=torch.float64)                       # x_{0|-1}
    h_k = torch.zeros(n, MI * G, dtype=torch.float64)                         # phi_hat_k
    h_km1 = torch.zeros(n, MI * G, dtype=torch.float64)                       # phi_hat_{k-1}
    kf.reset()
    u_hist = [kf.zeros_command(), kf.zeros_command()]                         # u_{k-2}, u_{k-1}
    for start in range(0, total, BLOCK):
        m = min(BLOCK, total - start)
        w_blk = sq_r * t(rng.standard_normal((m, p, CHAINS)))
        v_blk = sq_q * (L_t @ t(rng.standard_normal((m, n, CHAINS))))
        for j in range(m):
            k = start + j
            y = D_t @ phi_prev + w_blk[j]                             # y_k = D phi_{k-1} + w_k
            # oracle: x_{k+1|k} = A1 x_{k|k-1} + A1 H (y_k - C x_{k|k-1})
            x = A1_t @ x + A1H_t @ (y - C_t @ x)
            # the real controller on chain 0, in closed loop: it adds M_int u_{k-2} back
            u = kf.step(y[:, 0] - M_int @ u_hist[0])
            u_hist = [u_hist[1], u]
            max_dx = torch.maximum(max_dx, (kf.x - x[:, 0]).abs().max())
            max_du = torch.maximum(max_du, (u - F_fit @ x[:n, 0]).abs().max())
            max_x = torch.maximum(max_x, x[:, 0].abs().max())
            # integrators (unstable gains overflow to inf / nan, handled below)
            h_new = h_k + gains * (Rec_t @ (y[:, :MI].repeat_interleave(G, dim=1) - D_t @ h_km1))
            h_km1, h_k = h_k, h_new
            # the truth advances: phi <- phi_{k+1}
            phi_prev, phi = phi, a * phi + v_blk[j]
            if k >= BURN_IN:
                e = torch.cat([phi, phi_prev]) - x                    # x_{k+1} - x_{k+1|k}
                sq_err += e * e
                ei = phi[:, :MI].repeat_interleave(G, dim=1) - h_k    # phi_{k+1} - phi_hat_{k+1}
                int_err += (ei * ei).sum(dim=0)
    sq_err = (sq_err / N_STEPS).numpy()
    int_mse = (int_err / N_STEPS).numpy().reshape(MI, G).mean(axis=0)
    int_mse = np.where(np.isfinite(int_mse), int_mse, np.inf)             # diverged (unstable) gains
    return {"a": a, "n": n, "D": D, "Sigma": Sigma, "r": r, "Sa": Sa, "H": H, "A1": A1, "C": C, "Rec": Rec,
            "sq_err": sq_err, "int_mse": int_mse, "max_dx": float(max_dx), "max_du": float(max_du),
            "max_x": float(max_x)}


def test_real_controller_equals_oracle(lg_run):
    """KalmanFilter.step, driven in closed loop on the synthetic slopes, reproduces the prediction recursion."""
    scale = max(1.0, lg_run["max_x"])
    assert lg_run["max_dx"] <= 1e-9 * scale, lg_run["max_dx"]
    # the command is the DM fit of the predicted phase phi_{k+1|k}
    assert lg_run["max_du"] <= 1e-9 * scale, lg_run["max_du"]


def test_empirical_prediction_error_matches_sigma_aug(lg_run):
    """Mean |x_{k+1} - x_{k+1|k}|^2 over 10000 frames x 128 chains equals trace(Sigma_aug).

    Tolerance: 4.5 times the exact standard deviation of the estimator (see _error_trace_sd). The unobservable
    piston / waffle error decorrelates only as 0.98^h, so one chain gives ~7 % standard deviation; 128 chains bring
    it to < 1 %, i.e. a tolerance of a few per cent. The seed is fixed, so the test is deterministic.
    """
    Sa, A1, H, C = lg_run["Sa"], lg_run["A1"], lg_run["H"], lg_run["C"]
    n = lg_run["n"]
    F = A1 @ (np.eye(2 * n) - H @ C)                   # error dynamics e_{k+1} = F e_k + ...
    assert np.abs(np.linalg.eigvals(F)).max() < 1.0
    sd = _error_trace_sd(Sa, F, N_STEPS, CHAINS)
    tr = np.trace(Sa)
    assert sd / tr < 0.012                             # the test is sharp: a few per cent at 4.5 sd
    emp = lg_run["sq_err"].sum(axis=0).mean()
    assert abs(emp - tr) < 4.5 * sd, (emp, tr, sd / tr)
    # the two blocks: phi_{k+1} (trace(a^2 P + Q)) and phi_k (trace P), each within 5 %
    emp_top = lg_run["sq_err"][:n].sum(axis=0).mean()
    emp_bot = lg_run["sq_err"][n:].sum(axis=0).mean()
    assert abs(emp_top / np.trace(Sa[:n, :n]) - 1) < 0.05
    assert abs(emp_bot / np.trace(Sa[n:, n:]) - 1) < 0.05


def _integrator_mse(a, D, Sigma, r, Rec, g):
    """Steady-state E|phi_{k+1} - phi_hat_{k+1}|^2 of the delayed integrator, from a Lyapunov equation.

    phi_hat stays in range(Rec) = range(D^T) (it starts at 0), so with an orthonormal basis V of that range,
    phi_hat = V c and z_k = [phi_{k+1}, phi_k, c_{k+1}, c_k] evolves as z_{k+1} = T z_k + B [v; w].
    Returns inf when T is not stable.
    """
    p, n = D.shape
    U, s, Vt = np.linalg.svd(D, full_matrices=False)
    V = Vt[s > 1e-10 * s[0]].T
    m = V.shape[1]
    VR = V.T @ Rec                                      # c_{k+2} = c_{k+1} + g VR (D phi_k + w - D V c_k)
    I_n, I_m = np.eye(n), np.eye(m)
    Z = np.zeros
    T = np.block([[a * I_n, Z((n, n)), Z((n, m)), Z((n, m))],
                  [I_n, Z((n, n)), Z((n, m)), Z((n, m))],
                  [Z((m, n)), g * VR @ D, I_m, -g * VR @ D @ V],
                  [Z((m, n)), Z((m, n)), I_m, Z((m, m))]])
    if np.abs(np.linalg.eigvals(T)).max() >= 1.0:
        return np.inf
    B = np.block([[np.eye(n), Z((n, p))], [Z((n, n)), Z((n, p))], [Z((m, n)), g * VR], [Z((m, n)), Z((m, p))]])
    W = scipy.linalg.block_diag((1 - a * a) * Sigma, r * np.eye(p))
    X = scipy.linalg.solve_discrete_lyapunov(T, B @ W @ B.T)
    E = np.hstack([I_n, Z((n, n)), -V, Z((n, m))])     # phi_{k+1} - V c_{k+1}
    return float(np.trace(E @ X @ E.T))


def test_kalman_beats_every_delayed_integrator(lg_run):
    """The KF's one-step-ahead prediction of phi_{k+1} has a smaller error than phi_hat_{k+1} of every integrator
    phi_hat_{k+1} = phi_hat_k + g Rec (y_k - D phi_hat_{k-1}), g in (0, 1.5), on the same frames and chains."""
    n = lg_run["n"]
    kf_mse = lg_run["sq_err"][:n, :INT_CHAINS].sum(axis=0).mean()
    int_mse = lg_run["int_mse"]
    assert np.isfinite(int_mse[GAINS < 0.9]).all()     # the stable integrators did run
    assert (kf_mse < int_mse).all(), (kf_mse, dict(zip(GAINS.round(2), int_mse)))
    # theory: the Kalman predictor is the MMSE predictor, below every linear one (Lyapunov equation)
    kf_theory = np.trace(lg_run["Sa"][:n, :n])
    a, D, Sigma, r, Rec = (lg_run[k] for k in ("a", "D", "Sigma", "r", "Rec"))
    theory = np.array([_integrator_mse(a, D, Sigma, r, Rec, g) for g in GAINS])
    assert np.isfinite(theory[GAINS < 0.9]).all() and np.isinf(theory[GAINS > 1.0]).all()
    assert (kf_theory < theory).all()
    # and the simulated integrators agree with their theory (stable gains with a margin; 8 chains only)
    stable = GAINS < 0.9
    assert np.all(np.abs(int_mse[stable] / theory[stable] - 1) < 0.1), (int_mse[stable], theory[stable])


# ---------------------------------------------------------------------------------------------------------------
# 4. the on-disk cache
# ---------------------------------------------------------------------------------------------------------------

def test_riccati_cache(tmp_path):
    system = _system(cache_dir=str(tmp_path))
    assert system.plant.cache.directory == str(tmp_path)
    first = _kf(system, cache_dir=str(tmp_path))
    assert first.summary()["riccati_cache_hit"] is False
    files = sorted(f.split("-")[0] for f in os.listdir(tmp_path) if f.endswith(".pt"))
    assert files == ["kf", "kfgain"]                   # P and the gain formed from it
    second = _kf(system, cache_dir=str(tmp_path))
    summary = second.summary()
    assert summary["riccati_cache_hit"] is True
    assert torch.equal(first.A1H, second.A1H)
    # the cached gain is K = P D^T (D P D^T + R)^{-1}, here by a dense solve; A1 H = [a^2 K; a K]
    P, D, a, r = second.P.double(), second.D, second.a, second.r_var
    K = torch.linalg.solve(D @ P @ D.T + r * torch.eye(D.shape[0], dtype=D.dtype), D @ P).T
    torch.testing.assert_close(second.A1H, torch.cat([a * a * K, a * K]).to(second.A1H.dtype), rtol=1e-9,
                               atol=1e-12)
    assert torch.equal(first.P, second.P)
    assert summary["riccati_s"] > 0
    assert summary["ar1"] == 0.98
    assert first.summary()["riccati_s"] > 0
    # a different model is a different entry
    third = _kf(system, cache_dir=str(tmp_path), ar1=0.9)
    assert third.summary()["riccati_cache_hit"] is False
    assert not torch.equal(third.A1H, first.A1H)


def test_integrator_reconstructor_cache(tmp_path):
    """The integrator's reconstructor is an offline result: cached, read back equal, and equal to the Tikhonov
    least squares R = (M^T M + alpha s_max I)^{-1} M^T (piston removed) computed here with numpy."""
    from aotorch.controllers.integrator import reconstructor

    system = _system(cache_dir=str(tmp_path))
    plant = system.plant
    first = reconstructor(plant, 1e-3)
    assert [f.split("-")[0] for f in os.listdir(tmp_path) if f.endswith(".pt")] == ["rec"]
    torch.testing.assert_close(reconstructor(plant, 1e-3), first, rtol=0, atol=0)
    M = plant.interaction_matrix.double().numpy()
    mtm = M.T @ M
    ref = np.linalg.solve(mtm + 1e-3 * np.linalg.eigvalsh(mtm)[-1] * np.eye(len(mtm)), M.T)
    np.testing.assert_allclose(first.double().numpy(), ref - ref.mean(axis=0), rtol=0, atol=1e-9)
    assert not torch.equal(reconstructor(plant, 1e-2), first)        # another alpha, another entry
    assert len([f for f in os.listdir(tmp_path) if f.endswith(".pt")]) == 2


# ---------------------------------------------------------------------------------------------------------------
# 5. errors
# ---------------------------------------------------------------------------------------------------------------

def test_zero_noise_is_a_config_error_naming_the_noise():
    with pytest.raises(ConfigError, match=r"wfs\.noise_variance"):
        _kf(noise_variance=0.0, model_noise=0.0)
    # model noise alone makes R positive definite
    kf = _kf(noise_variance=0.0, model_noise=0.1)
    assert torch.isfinite(kf.A1H).all()
    # the solver itself refuses R = 0
    with pytest.raises(RiccatiError, match="singular"):
        reduced_riccati(0.98, kf.D, torch.eye(kf.n_act, dtype=torch.float64), 0.0, 1e-10, 60)


@pytest.mark.parametrize("ar1", [1.0, 1.5, 0.0, -0.5])
def test_ar1_out_of_range(ar1):
    with pytest.raises(ConfigError, match=r"model\.ar1"):
        _kf(ar1=ar1)


def test_max_iter_too_small(system):
    with pytest.raises(RiccatiError, match=r"controller\.max_iter=1"):
        _kf(system, max_iter=1)


def test_bad_mode():
    with pytest.raises(ConfigError, match=r"controller\.mode"):
        _kf(mode="foo")


def test_unknown_field():
    with pytest.raises(ConfigError, match=r"controller\.gain: unknown field"):
        _kf(gain=0.5)


# ---------------------------------------------------------------------------------------------------------------
# 6. retune
# ---------------------------------------------------------------------------------------------------------------

def _max_rel(a, b):
    return float((a - b).abs().max() / b.abs().max())


def test_retune_changes_gain_to_the_new_model(system):
    kf = _kf(system, mode="retune")
    before = kf.A1H.clone()
    kf.turbulence_changed(TurbulenceParams(0.3, 1.0, kf.plant.noise_variance))
    assert kf.summary()["retunes"] == 1
    assert _max_rel(kf.A1H, before) > 1e-3
    direct = _kf(r0=0.3, mode="stale")
    assert _max_rel(kf.A1H, direct.A1H) < 1e-8
    # back to the initial parameters: the initial gain again
    kf.turbulence_changed(TurbulenceParams(R0, 1.0, kf.plant.noise_variance))
    assert _max_rel(kf.A1H, before) < 1e-10


def test_retune_wind_scales_ar1(system):
    """A wind change maps a -> a^wind_scale (frozen flow); the retuned gain is that of a filter built with it."""
    kf = _kf(system, mode="retune")
    kf.turbulence_changed(TurbulenceParams(R0, 2.0, kf.plant.noise_variance))
    assert kf.a == pytest.approx(0.98 ** 2)
    direct = _kf(system, ar1=0.98 ** 2)
    assert _max_rel(kf.A1H, direct.A1H) < 1e-8


def test_stale_keeps_gain(system):
    kf = _kf(system, mode="stale")
    before = kf.A1H.clone()
    kf.turbulence_changed(TurbulenceParams(0.3, 1.0, kf.plant.noise_variance))
    assert torch.equal(kf.A1H, before)
    assert kf.a == 0.98
    assert kf.summary()["retunes"] == 0
