"""Tests of aotorch.linalg against independent truths (numpy Kalman update, scipy DARE)."""

import numpy as np
import pytest
import scipy.linalg
import torch

from aotorch.linalg import (
    RiccatiError,
    etkf_analysis,
    etkf_weights,
    kalman_gain,
    solve_filter_dare,
)


def _rel(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def _linear_problem(rng, batch, n, m, p, dtype, zero_frac=0.0):
    """Random ensemble, linear H, observations and r_inv (some rows zeroed)."""
    Xf = rng.standard_normal((*batch, n, m)) + rng.standard_normal((*batch, n, 1))
    H = rng.standard_normal((*batch, p, n)) / np.sqrt(n)
    y = rng.standard_normal((*batch, p))
    r_inv = rng.uniform(0.5, 2.0, size=(*batch, p))
    r_inv[rng.uniform(size=r_inv.shape) < zero_frac] = 0.0
    t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    return t(Xf), t(H), t(y), t(r_inv)


def _kalman_truth(Xf, H, y, r_inv, rho):
    """Exact KF update of (xm, B = rho X'X'^T/(m-1)), per batch entry, on rows r_inv > 0."""
    Xf, H, y, r_inv = (np.asarray(a, dtype=np.float64) for a in (Xf, H, y, r_inv))
    batch, (n, m) = Xf.shape[:-2], Xf.shape[-2:]
    rho = np.broadcast_to(np.asarray(rho, dtype=np.float64), batch)
    means, covs = np.empty((*batch, n)), np.empty((*batch, n, n))
    for idx in np.ndindex(*batch):
        xm = Xf[idx].mean(axis=1)
        Xp = Xf[idx] - xm[:, None]
        B = rho[idx] * Xp @ Xp.T / (m - 1)
        keep = r_inv[idx] > 0
        Ho, yo, Ro = H[idx][keep], y[idx][keep], np.diag(1.0 / r_inv[idx][keep])
        K = np.linalg.solve(Ho @ B @ Ho.T + Ro, Ho @ B).T
        means[idx] = xm + K @ (yo - Ho @ xm)
        covs[idx] = (np.eye(n) - K @ Ho) @ B
    return means, covs


def _ensemble_moments(Xa):
    Xa = Xa.double().numpy()
    m = Xa.shape[-1]
    mean = Xa.mean(axis=-1)
    Ap = Xa - mean[..., None]
    return mean, Ap @ np.swapaxes(Ap, -1, -2) / (m - 1)


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize("n,m,p", [(12, 5, 8), (4, 9, 6)])  # m-1 < n, m-1 > n
@pytest.mark.parametrize("rho", [1.0, 1.3])
@pytest.mark.parametrize("zero_frac", [0.0, 0.3])
def test_etkf_equals_kalman_update_float64(batch, n, m, p, rho, zero_frac):
    rng = np.random.default_rng(hash((batch, n, m, p, rho, zero_frac)) % 2**32)
    Xf, H, y, r_inv = _linear_problem(rng, batch, n, m, p, torch.float64, zero_frac)
    # At least one observed row in each entry keeps the truth well defined.
    r_inv[..., 0] = 1.0
    Xa = etkf_analysis(Xf, H @ Xf, y, r_inv, inflation=rho)
    assert Xa.shape == Xf.shape and Xa.dtype == torch.float64
    mean, cov = _ensemble_moments(Xa)
    mean_t, cov_t = _kalman_truth(Xf, H, y, r_inv, rho)
    assert _rel(mean, mean_t) < 1e-10
    assert _rel(cov, cov_t) < 1e-10


def test_etkf_float32_well_conditioned():
    rng = np.random.default_rng(1)
    Xf, H, y, r_inv = _linear_problem(rng, (3,), 10, 16, 7, torch.float32, zero_frac=0.2)
    r_inv[..., 0] = 1.0
    Xa = etkf_analysis(Xf, H @ Xf, y, r_inv, inflation=1.3)
    assert Xa.dtype == torch.float32
    mean, cov = _ensemble_moments(Xa)
    mean_t, cov_t = _kalman_truth(Xf, H, y, r_inv, 1.3)
    assert _rel(mean, mean_t) < 1e-4
    assert _rel(cov, cov_t) < 1e-4


def test_etkf_inflation_tensor_per_batch_entry():
    rng = np.random.default_rng(2)
    Xf, H, y, r_inv = _linear_problem(rng, (3,), 6, 5, 4, torch.float64)
    rho = torch.tensor([1.0, 1.3, 2.0], dtype=torch.float64)
    mean, cov = _ensemble_moments(etkf_analysis(Xf, H @ Xf, y, r_inv, inflation=rho))
    mean_t, cov_t = _kalman_truth(Xf, H, y, r_inv, rho.numpy())
    assert _rel(mean, mean_t) < 1e-10
    assert _rel(cov, cov_t) < 1e-10


def test_etkf_r_inv_shared_across_batch():
    rng = np.random.default_rng(3)
    Xf, H, y, r_inv = _linear_problem(rng, (2, 3), 5, 7, 4, torch.float64)
    shared = r_inv[0, 0]
    Xa = etkf_analysis(Xf, H @ Xf, y, shared)
    torch.testing.assert_close(Xa, etkf_analysis(Xf, H @ Xf, y, shared.expand(2, 3, 4)))


@pytest.mark.parametrize("pad_value", [7.5, float("nan"), float("inf")])
def test_etkf_padding_invariance(pad_value):
    rng = np.random.default_rng(4)
    n, m, p, n_pad, p_pad = 6, 8, 5, 3, 4
    Xf, H, y, r_inv = _linear_problem(rng, (2,), n, m, p, torch.float64, zero_frac=0.2)
    HXf = H @ Xf
    Xa = etkf_analysis(Xf, HXf, y, r_inv, inflation=1.1)

    Xf_pad = torch.cat((Xf, torch.zeros(2, n_pad, m, dtype=Xf.dtype)), dim=-2)
    HXf_pad = torch.cat((HXf, torch.full((2, p_pad, m), pad_value, dtype=Xf.dtype)), dim=-2)
    HXf_pad[..., p:, 0] = -3.0  # non-constant padded rows
    y_pad = torch.cat((y, torch.full((2, p_pad), pad_value, dtype=Xf.dtype)), dim=-1)
    r_pad = torch.cat((r_inv, torch.zeros(2, p_pad, dtype=Xf.dtype)), dim=-1)
    Xa_pad = etkf_analysis(Xf_pad, HXf_pad, y_pad, r_pad, inflation=1.1)

    torch.testing.assert_close(Xa_pad[..., :n, :], Xa, rtol=1e-12, atol=1e-12)
    assert torch.equal(Xa_pad[..., n:, :], torch.zeros_like(Xa_pad[..., n:, :]))


@pytest.mark.parametrize("rho", [1.0, 1.3])
def test_etkf_mean_preserved_and_ones_eigenvector(rho):
    rng = np.random.default_rng(5)
    Xf, H, y, r_inv = _linear_problem(rng, (4,), 9, 6, 12, torch.float64)
    HXf = H @ Xf
    w, W = etkf_weights(HXf, y, r_inv, inflation=rho)
    assert w.shape == (4, 6) and W.shape == (4, 6, 6)
    torch.testing.assert_close(W, W.mT, rtol=0, atol=1e-14)
    xm = Xf.mean(-1)
    Xa = etkf_analysis(Xf, HXf, y, r_inv, inflation=rho)
    expected_mean = xm + ((Xf - xm[..., None]) @ w[..., None])[..., 0]
    torch.testing.assert_close(Xa.mean(-1), expected_mean, rtol=1e-13, atol=1e-13)
    # W = [(m-1) P~a]^(1/2) and P~a 1 = (rho/(m-1)) 1, hence W 1 = sqrt(rho) 1.
    ones = torch.ones(4, 6, 1, dtype=torch.float64)
    torch.testing.assert_close(W @ ones, np.sqrt(rho) * ones, rtol=1e-13, atol=1e-13)


def test_etkf_weights_match_analysis():
    rng = np.random.default_rng(6)
    Xf, H, y, r_inv = _linear_problem(rng, (), 5, 4, 3, torch.float64)
    w, W = etkf_weights(H @ Xf, y, r_inv)
    xm = Xf.mean(-1, keepdim=True)
    torch.testing.assert_close(etkf_analysis(Xf, H @ Xf, y, r_inv), xm + (Xf - xm) @ (w[:, None] + W))


def _good_inputs():
    Xf = torch.randn(2, 5, 4, dtype=torch.float64)
    HXf = torch.randn(2, 3, 4, dtype=torch.float64)
    return dict(Xf=Xf, HXf=HXf, y=torch.randn(2, 3, dtype=torch.float64),
                r_inv=torch.ones(2, 3, dtype=torch.float64))


@pytest.mark.parametrize(
    "name,change",
    [
        ("Xf", dict(Xf=torch.randn(5, dtype=torch.float64))),
        ("HXf", dict(HXf=torch.randn(2, 3, 5, dtype=torch.float64))),
        ("y", dict(y=torch.randn(2, 4, dtype=torch.float64))),
        ("r_inv", dict(r_inv=torch.ones(2, 2, dtype=torch.float64))),
        ("r_inv", dict(r_inv=torch.tensor([[1.0, -0.1, 1.0]] * 2, dtype=torch.float64))),
        ("y", dict(y=torch.randn(4, 3, dtype=torch.float64))),
        ("Xf", dict(Xf=torch.randn(3, 5, 4, dtype=torch.float64))),
        ("HXf", dict(Xf=torch.randn(2, 5, 1, dtype=torch.float64),
                     HXf=torch.randn(2, 3, 1, dtype=torch.float64))),
        ("y", dict(y=torch.randn(2, 3, dtype=torch.float32))),
        ("inflation", dict(inflation=0.9)),
        ("inflation", dict(inflation=torch.tensor([1.0, 0.5], dtype=torch.float64))),
        ("inflation", dict(inflation=torch.ones(3, dtype=torch.float64))),
    ],
)
def test_etkf_bad_inputs(name, change):
    kwargs = _good_inputs() | change
    with pytest.raises(ValueError, match=name):
        etkf_analysis(**kwargs)


# --------------------------------------------------------------------------- DARE


def _riccati_residual(S, A, C, Q, R):
    S, A, C, Q, R = (np.asarray(a) for a in (S, A, C, Q, R))
    rhs = A @ S @ A.T + Q - A @ S @ C.T @ np.linalg.solve(C @ S @ C.T + R, C @ S @ A.T)
    return np.linalg.norm(S - rhs) / np.linalg.norm(S)


def _random_system(rng, n, p, radius):
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    C = rng.standard_normal((p, n))
    Lq = rng.standard_normal((n, n))
    Lr = rng.standard_normal((p, p))
    return A, C, Lq @ Lq.T / n + 0.1 * np.eye(n), Lr @ Lr.T / p + 0.5 * np.eye(p)


def _ao_system(rng, k, p, a=0.98):
    """Delayed-measurement AO model: state [phi_{t+1}; phi_t], y = D phi_t."""
    Ls = rng.standard_normal((k, k))
    S = Ls @ Ls.T / k + 0.05 * np.eye(k)
    Z, I = np.zeros((k, k)), np.eye(k)
    A = np.block([[a * I, Z], [I, Z]])
    Q = np.block([[(1 - a**2) * S, Z], [Z, Z]])
    C = np.hstack([np.zeros((p, k)), rng.standard_normal((p, k))])
    return A, C, Q, 1e-2 * np.eye(p)


def _check_dare(A, C, Q, R):
    t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    Sigma, iterations = solve_filter_dare(t(A), t(C), t(Q), t(R))
    assert isinstance(iterations, int) and 1 <= iterations <= 60
    assert torch.equal(Sigma, Sigma.mT)
    truth = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
    assert _rel(Sigma, truth) < 1e-9
    assert _riccati_residual(Sigma.numpy(), A, C, Q, R) < 1e-11
    return Sigma


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("n,p,radius", [(6, 2, 0.9), (8, 3, 1.3), (5, 5, 1.05)])
def test_dare_matches_scipy(seed, n, p, radius):
    _check_dare(*_random_system(np.random.default_rng(seed), n, p, radius))


@pytest.mark.parametrize("k,p", [(4, 6), (6, 3)])
def test_dare_adaptive_optics_singular_q(k, p):
    A, C, Q, R = _ao_system(np.random.default_rng(10 + k), k, p)
    Sigma = _check_dare(A, C, Q, R)
    # The delayed block is known only through the measurements: Sigma stays PSD.
    assert np.linalg.eigvalsh(Sigma.numpy()).min() > -1e-12


def test_dare_zero_measurement_noise_raises():
    A, C, Q, _ = _random_system(np.random.default_rng(0), 4, 2, 0.9)
    t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    with pytest.raises(RiccatiError, match=r"innovation covariance.*\bR\b"):
        solve_filter_dare(t(A), t(C), t(Q), torch.zeros(2, 2, dtype=torch.float64))


def test_dare_no_convergence_raises():
    A, C, Q, R = (torch.tensor(a) for a in _ao_system(np.random.default_rng(1), 4, 4))
    with pytest.raises(RiccatiError, match=r"1 iteration.*relative change"):
        solve_filter_dare(A, C, Q, R, max_iter=1)


def test_dare_unobservable_unstable_mode_raises():
    # An unstable mode the sensor cannot see has no stationary covariance.
    A = torch.diag(torch.tensor([1.2, 0.5], dtype=torch.float64))
    C = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    with pytest.raises(RiccatiError):
        solve_filter_dare(A, C, torch.eye(2, dtype=torch.float64), torch.eye(1, dtype=torch.float64))


def test_kalman_gain():
    A, C, Q, R = _random_system(np.random.default_rng(7), 6, 3, 1.1)
    t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    Sigma, _ = solve_filter_dare(t(A), t(C), t(Q), t(R))
    K = kalman_gain(Sigma, t(C), t(R))
    S = Sigma.numpy()
    truth = S @ C.T @ np.linalg.inv(C @ S @ C.T + R)
    assert K.shape == (6, 3)
    assert _rel(K, truth) < 1e-12
    # Stationary predictor: A (I - K C) is stable.
    assert np.max(np.abs(np.linalg.eigvals(A @ (np.eye(6) - K.numpy() @ C)))) < 1


def test_kalman_gain_singular_innovation_raises():
    with pytest.raises(RiccatiError, match="innovation covariance"):
        kalman_gain(torch.zeros(3, 3), torch.ones(2, 3), torch.zeros(2, 2))
