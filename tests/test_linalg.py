"""Tests of aotorch.linalg against independent truths (numpy Kalman update, scipy DARE)."""

import threading
import time

import numpy as np
import pytest
import scipy.linalg
import torch

from aotorch.linalg import (
    SOLVERS,
    analysis_flops,
    apply_transform,
    batched_eigh,
    etkf_analysis,
    etkf_weights,
    inverse_sqrt,
    newton_schulz_root,
)
from aotorch.riccati import RiccatiError, kalman_gain, solve_filter_dare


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


def _precision(HXf, r_inv, rho):
    """Oracle A = (m-1) I / rho + Y'^T R^-1 Y' over the rows r_inv > 0, [..., m, m] float64."""
    HXf, r_inv = (np.asarray(a, dtype=np.float64) for a in (HXf, r_inv))
    m = HXf.shape[-1]
    Yp = np.where((r_inv > 0)[..., None], HXf - HXf.mean(axis=-1, keepdims=True), 0.0)
    rho = np.asarray(rho, dtype=np.float64)[..., None, None]
    return (m - 1) / rho * np.eye(m) + np.swapaxes(Yp, -1, -2) @ (r_inv[..., None] * Yp)


def _assert_exact(Xa, Xf, H, y, r_inv, rho, tol=1e-10):
    """The analysis ensemble's mean and covariance equal the exact Kalman update's (relative error < tol)."""
    mean, cov = _ensemble_moments(Xa)
    mean_t, cov_t = _kalman_truth(Xf, H, y, r_inv, rho)
    assert _rel(mean, mean_t) < tol and _rel(cov, cov_t) < tol


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize("n,m,p", [(12, 5, 8), (4, 9, 6)])  # m-1 < n, m-1 > n
@pytest.mark.parametrize("rho", [1.0, 1.3])
@pytest.mark.parametrize("zero_frac", [0.0, 0.3])
def test_etkf_equals_kalman_update_float64(solver, batch, n, m, p, rho, zero_frac):
    rng = np.random.default_rng(hash((batch, n, m, p, rho, zero_frac)) % 2**32)
    Xf, H, y, r_inv = _linear_problem(rng, batch, n, m, p, torch.float64, zero_frac)
    # At least one observed row in each entry keeps the truth well defined.
    r_inv[..., 0] = 1.0
    Xa = etkf_analysis(Xf, H @ Xf, y, r_inv, inflation=rho, solver=solver)
    assert Xa.shape == Xf.shape and Xa.dtype == torch.float64
    _assert_exact(Xa, Xf, H, y, r_inv, rho)


@pytest.mark.parametrize("solver", SOLVERS)
def test_etkf_float32_well_conditioned(solver):
    rng = np.random.default_rng(1)
    Xf, H, y, r_inv = _linear_problem(rng, (3,), 10, 16, 7, torch.float32, zero_frac=0.2)
    r_inv[..., 0] = 1.0
    Xa = etkf_analysis(Xf, H @ Xf, y, r_inv, inflation=1.3, solver=solver)
    assert Xa.dtype == torch.float32
    _assert_exact(Xa, Xf, H, y, r_inv, 1.3, tol=1e-4)


@pytest.mark.parametrize("solver", SOLVERS)
def test_etkf_inflation_tensor_per_batch_entry(solver):
    rng = np.random.default_rng(2)
    Xf, H, y, r_inv = _linear_problem(rng, (3,), 6, 5, 4, torch.float64)
    rho = torch.tensor([1.0, 1.3, 2.0], dtype=torch.float64)
    mean, cov = _ensemble_moments(etkf_analysis(Xf, H @ Xf, y, r_inv, inflation=rho, solver=solver))
    mean_t, cov_t = _kalman_truth(Xf, H, y, r_inv, rho.numpy())
    assert _rel(mean, mean_t) < 1e-10
    assert _rel(cov, cov_t) < 1e-10


def test_etkf_r_inv_shared_across_batch():
    rng = np.random.default_rng(3)
    Xf, H, y, r_inv = _linear_problem(rng, (2, 3), 5, 7, 4, torch.float64)
    shared = r_inv[0, 0]
    Xa = etkf_analysis(Xf, H @ Xf, y, shared)
    torch.testing.assert_close(Xa, etkf_analysis(Xf, H @ Xf, y, shared.expand(2, 3, 4)))


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("pad_value", [7.5, float("nan"), float("inf")])
def test_etkf_padding_invariance(solver, pad_value):
    rng = np.random.default_rng(4)
    n, m, p, n_pad, p_pad = 6, 8, 5, 3, 4
    Xf, H, y, r_inv = _linear_problem(rng, (2,), n, m, p, torch.float64, zero_frac=0.2)
    HXf = H @ Xf
    Xa = etkf_analysis(Xf, HXf, y, r_inv, inflation=1.1, solver=solver)

    Xf_pad = torch.cat((Xf, torch.zeros(2, n_pad, m, dtype=Xf.dtype)), dim=-2)
    HXf_pad = torch.cat((HXf, torch.full((2, p_pad, m), pad_value, dtype=Xf.dtype)), dim=-2)
    HXf_pad[..., p:, 0] = -3.0  # non-constant padded rows
    y_pad = torch.cat((y, torch.full((2, p_pad), pad_value, dtype=Xf.dtype)), dim=-1)
    r_pad = torch.cat((r_inv, torch.zeros(2, p_pad, dtype=Xf.dtype)), dim=-1)
    Xa_pad = etkf_analysis(Xf_pad, HXf_pad, y_pad, r_pad, inflation=1.1, solver=solver)

    torch.testing.assert_close(Xa_pad[..., :n, :], Xa, rtol=1e-12, atol=1e-12)
    assert torch.equal(Xa_pad[..., n:, :], torch.zeros_like(Xa_pad[..., n:, :]))


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("rho", [1.0, 1.3])
def test_etkf_mean_preserved_and_square_root(solver, rho):
    rng = np.random.default_rng(5)
    Xf, H, y, r_inv = _linear_problem(rng, (4,), 9, 6, 12, torch.float64)
    HXf = H @ Xf
    w, W = etkf_weights(HXf, y, r_inv, inflation=rho, solver=solver)
    assert w.shape == (4, 6) and W.shape == (4, 6, 6)
    if solver != "cholesky":  # eigh and a cold Newton-Schulz give the symmetric root
        torch.testing.assert_close(W, W.mT, rtol=0, atol=1e-13)
    xm = Xf.mean(-1)
    Xa = etkf_analysis(Xf, HXf, y, r_inv, inflation=rho, solver=solver)
    expected_mean = xm + ((Xf - xm[..., None]) @ w[..., None])[..., 0]
    torch.testing.assert_close(Xa.mean(-1), expected_mean, rtol=1e-13, atol=1e-13)
    # P~a 1 = (rho/(m-1)) 1 and every solver's W maps 1 to sqrt(rho) 1.
    ones = torch.ones(4, 6, 1, dtype=torch.float64)
    torch.testing.assert_close(W @ ones, np.sqrt(rho) * ones, rtol=1e-13, atol=1e-13)
    # W W^T = (m-1) P~a and w = P~a C (y - ym), against the oracle A = P~a^-1.
    P = np.linalg.inv(_precision(HXf, r_inv, rho))
    np.testing.assert_allclose((W @ W.mT).numpy(), 5 * P, rtol=1e-12, atol=1e-13)
    Yp = (HXf - HXf.mean(-1, keepdim=True)).numpy()
    d = (y - HXf.mean(-1)).numpy()
    w_t = P @ (np.swapaxes(Yp, -1, -2) @ (r_inv.numpy() * d)[..., None])
    np.testing.assert_allclose(w.numpy(), w_t[..., 0], rtol=1e-12, atol=1e-13)


def test_etkf_cholesky_without_information_is_identity():
    # A = k I / rho: v = u, the rotation is I and W = sqrt(rho) I (a reflection would negate X').
    HXf = torch.randn(2, 3, 7, dtype=torch.float64)
    _, W = etkf_weights(HXf, torch.randn(2, 3, dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64),
                        inflation=1.2, solver="cholesky")
    torch.testing.assert_close(W, np.sqrt(1.2) * torch.eye(7, dtype=torch.float64).expand(2, 7, 7),
                               rtol=0, atol=1e-14)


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
        ("workers", dict(workers=0)),
        ("max_iter", dict(solver="newton_schulz", max_iter=-1)),
        ("tol", dict(solver="newton_schulz", tol=0.0)),
    ],
)
def test_etkf_bad_inputs(name, change):
    kwargs = _good_inputs() | change
    with pytest.raises(ValueError, match=name):
        etkf_analysis(**kwargs)


def test_etkf_bad_solver_names_the_choices():
    with pytest.raises(ValueError, match=r"solver.*'eigh', 'cholesky', 'newton_schulz'.*'svd'"):
        etkf_analysis(**_good_inputs(), solver="svd")
    with pytest.raises(ValueError, match=r"solver.*'eigh', 'cholesky', 'newton_schulz'"):
        analysis_flops(1, 2, 3, 4, solver="qr")


# ------------------------------------------------------------- Newton-Schulz


def _spd_problem(seed, batch=(4,), n=7, m=8, p=12):
    """Linear ETKF problem and its precision matrix A (rho = 1, float64); H is scaled for kappa(A) ~ 10-100."""
    rng = np.random.default_rng(seed)
    Xf, H, y, r_inv = _linear_problem(rng, batch, n, m, p, torch.float64)
    H = 3 * H
    return Xf, H, y, r_inv, torch.tensor(_precision(H @ Xf, r_inv, 1.0))


def test_inverse_sqrt_cold_start_is_symmetric_root():
    *_, A = _spd_problem(20)
    d, V = torch.linalg.eigh(A)
    assert (d[:, -1] / d[:, 0]).max() > 10
    S, iterations, converged = inverse_sqrt(A)
    assert converged.all() and (iterations >= 6).all() and (iterations <= 30).all()
    torch.testing.assert_close(S, (V * d.rsqrt()[..., None, :]) @ V.mT, rtol=1e-12, atol=1e-13)
    eye = torch.eye(8, dtype=torch.float64)
    torch.testing.assert_close(S.mT @ A @ S, eye.expand_as(A), rtol=0, atol=1e-12)


def test_inverse_sqrt_lower_bound_scaling():
    *_, A = _spd_problem(27)
    d, V = torch.linalg.eigh(A)
    exact = (V * d.rsqrt()[..., None, :]) @ V.mT
    _, plain, _ = inverse_sqrt(A)
    S, scaled, converged = inverse_sqrt(A, lower=7.0)  # lambda_min(A) = (m - 1) / rho, rho = 1
    assert converged.all() and (scaled < plain).all()
    torch.testing.assert_close(S, exact, rtol=1e-12, atol=1e-13)
    # a wrong bound only changes the speed: alpha_j in [1, 3) keeps the iteration convergent
    for lower in (1e-6, 0.0, torch.tensor([0.1, 50.0, 1e4, 7.0], dtype=torch.float64)):   # 0: alpha = 3 before
        S, _, converged = inverse_sqrt(A, lower=lower)
        assert converged.all()
        torch.testing.assert_close(S, exact, rtol=1e-12, atol=1e-13)


def test_newton_schulz_root_is_the_solvers_start():
    # the root the bench counts iterations of is the solver's: W = sqrt(m - 1) S with the lambda_min = prior
    # scaling, and S^T A S = I against the oracle A
    Xf, H, y, r_inv, _ = _spd_problem(23)
    HXf = H @ Xf
    A = torch.tensor(_precision(HXf, r_inv, 1.3))
    prior = 7 / 1.3
    eye = torch.eye(8, dtype=torch.float64).expand_as(A)
    S, cold, converged = newton_schulz_root(A, prior)
    _, plain, _ = inverse_sqrt(A)
    assert converged.all() and (cold < plain).all()
    torch.testing.assert_close(S.mT @ A @ S, eye, rtol=0, atol=1e-12)
    _, W = etkf_weights(HXf, y, r_inv, inflation=1.3, solver="newton_schulz")
    torch.testing.assert_close(W, np.sqrt(7) * S, rtol=1e-10, atol=1e-12)   # A: the oracle vs the solver Gram


def test_newton_schulz_entries_that_do_not_converge_fall_back_to_eigh():
    # a batch whose entries need different iteration counts, capped below what two of them need: those two are
    # eigh's symmetric root, the others Newton-Schulz's (the same root to the tolerance); the analysis stays exact
    Xf, H, y, r_inv, _ = _spd_problem(22)
    H = H * torch.tensor([1.0, 30.0, 1.0, 30.0], dtype=torch.float64)[:, None, None]     # kappa(A) much larger
    HXf = H @ Xf
    A = torch.tensor(_precision(HXf, r_inv, 1.3))
    _, its, _ = newton_schulz_root(A, 7 / 1.3)
    cap = int(its[[0, 2]].max())
    assert (its[[1, 3]] > cap).all()
    _, _, converged = newton_schulz_root(A, 7 / 1.3, max_iter=cap)
    assert converged.tolist() == [True, False, True, False]
    _, W_eigh = etkf_weights(HXf, y, r_inv, inflation=1.3)
    w, W = etkf_weights(HXf, y, r_inv, inflation=1.3, solver="newton_schulz", max_iter=cap)
    assert torch.isfinite(W).all()
    torch.testing.assert_close(W, W_eigh, rtol=1e-9, atol=1e-10)
    Xa = etkf_analysis(Xf, HXf, y, r_inv, inflation=1.3, solver="newton_schulz", max_iter=cap)
    _assert_exact(Xa, Xf, H, y, r_inv, 1.3)


def test_the_analysis_is_the_weights_transform():
    rng = np.random.default_rng(25)
    Xf, H, y, r_inv = _linear_problem(rng, (2,), 5, 6, 4, torch.float64)
    for solver in SOLVERS:
        w, W = etkf_weights(H @ Xf, y, r_inv, solver=solver)
        assert torch.equal(etkf_analysis(Xf, H @ Xf, y, r_inv, solver=solver), apply_transform(Xf, w, W))


# ------------------------------------------------------------- threaded eigh


def test_threaded_eigh_equals_single_call(monkeypatch):
    A = torch.randn(7, 30, 30, dtype=torch.float32)
    A = A @ A.mT + torch.eye(30)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one LAPACK thread, as in the workers: then the results are bitwise equal
    try:
        d0, V0 = torch.linalg.eigh(A)
        for workers in (1, 2, 3, 8):
            d, V = batched_eigh(A, workers)
            assert torch.equal(d, d0) and torch.equal(V, V0)
        d, V = batched_eigh(A.reshape(7, 1, 30, 30), 2)
        assert d.shape == (7, 1, 30) and torch.equal(V[:, 0], V0)
        rng = np.random.default_rng(26)
        Xf, H, y, r_inv = _linear_problem(rng, (5,), 6, 12, 9, torch.float32)
        w0, W0 = etkf_weights(H @ Xf, y, r_inv)
        w, W = etkf_weights(H @ Xf, y, r_inv, workers=2)
        assert torch.equal(w, w0) and torch.equal(W, W0)

        seen = []
        eigh = torch.linalg.eigh

        def spy(a, **kwargs):
            seen.append(torch.get_num_threads())
            return eigh(a, **kwargs)

        monkeypatch.setattr(torch.linalg, "eigh", spy)
        torch.set_num_threads(2)  # restored after the section (the workers compute on one thread)
        batched_eigh(A, 2)
        assert seen == [1] * 7 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("workers", [1, 2, 3])
@pytest.mark.parametrize("delays", [False, True])
def test_threaded_eigh_is_the_one_thread_call_bit_for_bit(dtype, workers, delays, monkeypatch):
    # whichever thread takes a matrix, and in whatever order (random delays injected into the workers), each
    # matrix must come out as in the one-thread call on the whole batch: its slot fixes the bits (LAPACK's kernels
    # may depend on a matrix's address; on some CPUs they do, on others not: the promise holds on both)
    import random

    import aotorch.linalg as linalg
    X = torch.randn(25, 197, 240, generator=torch.Generator().manual_seed(5), dtype=dtype)
    A = X @ X.mT / 240 + torch.eye(197, dtype=dtype)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        d0, V0 = torch.linalg.eigh(A)
    finally:
        torch.set_num_threads(threads)
    if delays:
        solve, pause, taken = linalg._eigh_into, random.Random(workers), []

        def slow(a, d, V):
            time.sleep(pause.uniform(0, 0.004))
            taken.append(threading.get_ident())
            solve(a, d, V)

        monkeypatch.setattr(linalg, "_eigh_into", slow)
    d, V = batched_eigh(A, workers)
    assert torch.equal(d, d0) and torch.equal(V, V0) and V.stride() == V0.stride()
    if delays:
        assert len(taken) == 25 and len(set(taken)) == workers       # every worker took matrices
    atol = 1e-4 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(V @ torch.diag_embed(d) @ V.mT, A, rtol=0, atol=atol)


def _thread_counters():
    """(MKL's, OpenMP's) max threads of the calling thread, read without torch (whose get_num_threads would itself
    set them); None where this torch build has no MKL / libgomp to ask."""
    import ctypes
    import os
    lib = os.path.join(os.path.dirname(torch.__file__), "lib")
    try:
        mkl = ctypes.CDLL(os.path.join(lib, "libtorch_cpu.so")).mkl_get_max_threads
        omp = ctypes.CDLL(os.path.join(lib, "libgomp.so.1")).omp_get_max_threads
    except (OSError, AttributeError):
        return None
    return lambda: (mkl(), omp())


def test_eigh_workers_run_one_lapack_thread_at_every_size(monkeypatch):
    # A worker thread takes torch's thread count only at its first torch.get_num_threads(); eigh calls it only to
    # copy more than 32768 elements, so small matrices ran on MKL's default count (2 here, 4 threads on 2 cores)
    from threadpoolctl import threadpool_limits
    counters = _thread_counters()
    if counters is None:
        pytest.skip("no MKL / libgomp in this torch build to read the thread counts from")
    seen = []
    eigh = torch.linalg.eigh

    def spy(a, **kwargs):
        seen.append(counters())
        return eigh(a, **kwargs)

    threads = torch.get_num_threads()
    monkeypatch.setattr(torch.linalg, "eigh", spy)
    try:
        with threadpool_limits(limits=2):        # the session's limit of 1 (conftest) would hide it
            torch.set_num_threads(2)
            for m in (30, 64, 197):
                A = torch.randn(4, m, m, dtype=torch.float64)
                batched_eigh(A @ A.mT + torch.eye(m, dtype=torch.float64), 2)
    finally:
        torch.set_num_threads(threads)
    assert len(seen) == 12 and set(seen) == {(1, 1)}


def test_threaded_eigh_single_matrix_and_complex_input():
    A = torch.randn(1, 40, 40, dtype=torch.float64)
    A = A @ A.mT + torch.eye(40, dtype=torch.float64)
    d0, V0 = torch.linalg.eigh(A)
    d, V = batched_eigh(A, 2)                    # one matrix: one call on the caller's threads
    assert torch.equal(d, d0) and torch.equal(V, V0)
    B = torch.randn(3, 20, 20, dtype=torch.complex128)
    B = B @ B.mH + torch.eye(20, dtype=torch.complex128)
    d, V = batched_eigh(B, 2)                    # Hermitian: real eigenvalues
    assert d.dtype == torch.float64
    torch.testing.assert_close(V @ torch.diag_embed(d).to(V.dtype) @ V.mH, B, rtol=0, atol=1e-10)


# ------------------------------------------------------------- cost model


def test_analysis_flops():
    B, n, p, m = 3, 10, 20, 8
    common = 2 * p * m * m + 2 * p * m + 2 * n * m * m
    assert analysis_flops(B, n, p, m) == B * (common + 11 * m**3 + 4 * m * m)
    assert analysis_flops(B, n, p, m, "cholesky") == pytest.approx(B * (common + 4 / 3 * m**3 + 2 * m * m))
    cold = [analysis_flops(B, n, p, m, "newton_schulz", iterations=j) for j in (0, 1, 2, 3)]
    # the Newton-Schulz line against the [m, m] products inverse_sqrt really does, j iterations forced (tol 0)
    A = _spd(B, m, torch.Generator().manual_seed(0))
    for j in (0, 1, 2, 3):
        with _CountMatmul() as count:
            _, its, _ = inverse_sqrt(A, tol=1e-300, max_iter=j, lower=0.5)
        assert int(its.max()) == j
        assert count.flops == cold[j] - cold[0], (j, count.flops, cold[j] - cold[0])


class _CountMatmul(torch.overrides.TorchFunctionMode):
    """Flops of the batched matrix products (2 r k c per [r, k] @ [k, c] entry of the batch) run inside."""

    def __enter__(self):
        self.flops = 0
        return super().__enter__()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in (torch.matmul, torch.Tensor.matmul, torch.Tensor.__matmul__, torch.bmm):
            a, b = args[0], args[1]
            batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2]).numel()
            self.flops += 2 * batch * a.shape[-2] * a.shape[-1] * b.shape[-1]
        return func(*args, **(kwargs or {}))


def _spd(B, m, gen):
    X = torch.randn(B, m, m, generator=gen, dtype=torch.float64)
    return X @ X.mT / m + torch.eye(m, dtype=torch.float64)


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


def test_flush_tiny_zeroes_only_negligible_entries():
    from aotorch.riccati import flush_tiny

    t = torch.tensor([1.0, -1e-31, 1e-20, 5e-324, -2.0], dtype=torch.float64)
    assert flush_tiny(t).tolist() == [1.0, 0.0, 1e-20, 0.0, -2.0]


def test_dm_fit_has_no_subnormal_entries_and_inverts_the_influence():
    from aotorch.dm import DeformableMirror
    from aotorch.geometry import build_geometry

    dm = DeformableMirror(build_geometry(16.0, 32), 0.3)
    F = dm.fit_matrix()
    tiny = torch.finfo(F.dtype).tiny
    assert int(((F != 0) & (F.abs() < tiny)).sum()) == 0
    M = dm.influence_at_actuators().double()
    assert torch.allclose(F.double() @ M, torch.eye(M.shape[0], dtype=torch.float64), atol=1e-10)
