"""Batched linear-algebra kernels of the ensemble laws: the ETKF analysis and its square roots.

References
----------
Hunt, Kostelich & Szunyogh (2007), "Efficient data assimilation for spatiotemporal
chaos: a local ensemble transform Kalman filter", Physica D 230, 112-126.
Sakov & Oke (2008), "Implications of the form of the ensemble transformation in the
ensemble square root filters", Mon. Weather Rev. 136, 1042-1053.
Higham (1997), "Stable iterations for the matrix square root", Numer. Algorithms 15,
227-242 (the coupled Newton-Schulz iteration).
"""

from __future__ import annotations

import itertools
import math
from concurrent.futures import ThreadPoolExecutor

import torch

__all__ = [
    "SOLVERS",
    "analysis_flops",
    "batched_eigh",
    "get_workers",
    "etkf_weights",
    "etkf_analysis",
    "inverse_sqrt",
    "newton_schulz_root",
    "set_workers",
]

SOLVERS = ("eigh", "cholesky", "newton_schulz")
_WORKERS = [1]                     # threads of batched_eigh's default (set_workers): a process setting, like torch's
NEWTON_SCHULZ_MAX_ITER = 30        # the iteration cap of every Newton-Schulz entry point


def _batch_shape(named: list[tuple[str, torch.Size]]) -> torch.Size:
    """Broadcast the batch shapes in order, naming the first argument that does not fit."""
    shape = torch.Size()
    for name, batch in named:
        try:
            shape = torch.broadcast_shapes(shape, batch)
        except RuntimeError:
            raise ValueError(
                f"{name} batch shape {tuple(batch)} does not broadcast with {tuple(shape)}"
            ) from None
    return shape


def set_workers(workers: int) -> None:
    """The threads a batched analysis may spread its eigendecompositions over (:func:`get_workers`), >= 1. Unlike
    torch's intra-op threads they never change a bit of the result (:func:`batched_eigh`)."""
    _check_workers(workers)
    _WORKERS[0] = workers


def get_workers() -> int:
    """The threads set by :func:`set_workers` (1 until then)."""
    return _WORKERS[0]


def batched_eigh(A: torch.Tensor, workers: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenpairs of a batch of symmetric matrices, the batch optionally spread over threads.

        A = V diag(d) V^T,   d ascending

    ``torch.linalg.eigh`` (which reads the lower triangle) on the whole batch when ``workers`` is None or
    the batch holds fewer than two matrices.

    With ``workers`` = t the matrices are handed out one at a time to t Python threads of one LAPACK thread
    each, every thread taking the next matrix as soon as it is free (a thread slowed by other work, of this
    process or another, takes fewer), and each matrix is solved into its slot of one batched column-major
    result, as the one-call ``torch.linalg.eigh`` on one thread lays it out. LAPACK's kernels may depend on
    a matrix's address modulo 64 bytes, so the slot, not the thread, fixes the bits: the result is that
    one-thread call's, bit for bit, for every t and every order in which the threads take the matrices.
    ``torch.set_num_threads(1)`` holds for the whole parallel section and the previous count is restored
    after it. The count is process-global, so other Python threads computing with torch meanwhile run on
    one thread too. CPU tensors only: on another device the batch goes to one call.

    Parameters
    ----------
    A : [..., m, m] symmetric.
    workers : None (one call) or the number of threads, >= 1.

    Returns
    -------
    d : [..., m] eigenvalues, ascending.
    V : [..., m, m] orthonormal eigenvectors in columns.
    """
    _check_workers(workers)
    batch = A.shape[:-2]
    flat = A.reshape(-1, *A.shape[-2:])
    if workers is None or A.device.type != "cpu" or flat.shape[0] < 2:
        return torch.linalg.eigh(A)
    n, m = flat.shape[0], flat.shape[-1]
    real = flat.real.dtype if flat.is_complex() else flat.dtype                 # eigenvalues are real
    d = flat.new_empty(n, m, dtype=real)
    V = flat.new_empty(n, m, m).mT                                              # batched column-major, as eigh's
    order = itertools.count()                                                   # next() is atomic under the GIL

    def solve() -> None:
        # A new thread takes the process's thread count (1, set below) for OpenMP and MKL at its first
        # torch.get_num_threads(); eigh calls it only to copy more than 32768 elements, so without this call
        # matrices up to 181 x 181 would be solved on LAPACK's default thread count (tests/test_linalg.py)
        torch.get_num_threads()
        while (g := next(order)) < n:
            _eigh_into(flat[g], d[g], V[g])

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(min(workers, n)) as pool:
            for future in [pool.submit(solve) for _ in range(min(workers, n))]:
                future.result()
    finally:
        torch.set_num_threads(threads)
    return d.reshape(*batch, -1), V.reshape(A.shape)


def _eigh_into(a: torch.Tensor, d: torch.Tensor, V: torch.Tensor) -> None:
    """One matrix's eigenpairs written into the given slots (a [m, m], d [m], V [m, m] column-major)."""
    torch.linalg.eigh(a, out=(d, V))


def inverse_sqrt(
    A: torch.Tensor,
    tol: float | None = None,
    max_iter: int = NEWTON_SCHULZ_MAX_ITER,
    lower: float | torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The inverse square root S = A^-1/2 of SPD matrices (symmetric, S^T A S = I) by GEMMs only.

    The scaled coupled Newton-Schulz iteration (Higham 1997) runs on the normalised matrix M:

        M   = A / c,              c = min(||A||_F, ||A||_inf) >= lambda_max
        Y_0 = M,  Z_0 = I,        T_j = (3 I - alpha_j Z_j Y_j) / 2,
        Y_{j+1} = sqrt(alpha_j) Y_j T_j,    Z_{j+1} = sqrt(alpha_j) T_j Z_j
        S   = Z / sqrt(c)                               (Z_j -> M^-1/2, Y_j -> M^1/2)

    Three GEMMs per iteration (two in the first, Z_0 = I) and two passes over [m, m] (the residual and T_j);
    converged entries cost two more (frozen by ``where``) while others still iterate.  Y_j = M Z_j throughout,
    and the eigenvalues t of Z_j Y_j stay
    in (0, 1]: each step maps t to g(alpha_j t), g(t) = t (3 - t)^2 / 4, which is positive and
    at most 1 for 0 < t < 3.  So for every SPD A and alpha_j in [1, 3) the iteration
    converges, quadratically at the end.  alpha_j only sets the speed: with a lower
    bound ``lower`` <= lambda_min(A), the spectrum of Z_j Y_j lies in [l_j, 1],
    l_0 = lower / c (taken as at least the dtype's eps: a bound of 0 would give alpha = 3), and

        alpha_j = 3 / (1 + sqrt(l_j) + l_j),    l_{j+1} = g(alpha_j l_j)

    balances g(alpha_j l_j) = g(alpha_j) (the same as 3 (1 - sqrt l) / (1 - l^(3/2)), without
    its 0 / 0 at l = 1).  Small eigenvalues then grow by about 6.75 rather than 2.25 per step.
    Without ``lower``, alpha_j = 1.  Each entry stops at the first j with residual

        r_j = ||I - Z_j Y_j||_F <= tol

    (r_j = ||I - S_j^T A S_j||_F in exact arithmetic, and it costs no extra product) and is
    frozen there, so its result does not depend on the rest of the batch.

    Why the coupled form: the uncoupled X_{j+1} = X_j (3 I - A X_j^2) / 2 multiplies an error
    component on the eigenvector pair (i, j) of A (rounding breaks the commutation) by
    (1 - sqrt(d_i / d_j)) / 2, so it diverges once kappa(A) > 9.

    Parameters
    ----------
    A : [..., m, m] symmetric positive definite.
    tol : residual tolerance; None = 100 sqrt(m) eps (dtype's eps).
    max_iter : most iterations, >= 0.
    lower : lower bound of the eigenvalues of A, a float or a tensor broadcastable to the batch
        dims; None = no scaling.

    Returns
    -------
    S : [..., m, m] with S^T A S = I where converged.
    iterations : [...] int64, iterations taken (max_iter where not converged).
    converged : [...] bool, r <= tol reached.  Non-finite inputs never converge.

    One host sync per iteration (the stopping test).
    """
    m = A.shape[-1]
    if tol is None:
        tol = 100 * math.sqrt(m) * torch.finfo(A.dtype).eps
    M = 0.5 * (A + A.mT)
    c = torch.minimum(torch.linalg.matrix_norm(M), torch.linalg.matrix_norm(M, ord=math.inf))[..., None, None]
    eye = torch.eye(m, dtype=A.dtype, device=A.device)
    Y, Z = M / c, None                                  # Z = None: the identity (Z_0), never multiplied
    D = Y - eye                                         # D_j = Z_j Y_j - I = -(I - Z_j Y_j)
    low = None if lower is None else torch.as_tensor(lower, dtype=A.dtype, device=A.device)[..., None, None] / c
    batch = M.shape[:-2]
    iterations = torch.zeros(batch, dtype=torch.int64, device=A.device)
    converged = torch.zeros(batch, dtype=torch.bool, device=A.device)
    for j in range(max_iter + 1):
        newly = ~converged & (torch.linalg.matrix_norm(D) <= tol)
        iterations = torch.where(newly, j, iterations)
        converged = converged | newly
        done = int(converged.sum())                     # the one host sync of the iteration
        if j == max_iter or done == converged.numel():
            break
        # g T_j = g ((3 - alpha) / 2 I - alpha / 2 D_j) with g = sqrt(alpha): one pass over D_j
        if low is None:
            alpha = gain = 1.0
        else:
            low = low.clamp(torch.finfo(A.dtype).eps, 1)   # l_j > 0 keeps alpha_j < 3 (3 maps t = 1 to 0)
            sl = low.sqrt()
            alpha = 3 / (1 + sl + sl * sl)
            gain = alpha.sqrt()
            t = alpha * low
            low = t * (3 - t) ** 2 / 4
        gT = D * (-0.5 * gain * alpha)
        diag = 0.5 * gain * (3 - alpha)
        gT.diagonal(dim1=-2, dim2=-1).add_(diag if isinstance(diag, float) else diag[..., 0])
        Y_next = Y @ gT
        Z_next = gT if Z is None else gT @ Z             # Z_0 = I: the first iteration has two GEMMs
        if done:                                        # entries that converged stay frozen
            keep = converged[..., None, None]
            Y_next = torch.where(keep, Y, Y_next)
            Z_next = torch.where(keep, eye if Z is None else Z, Z_next)
        Y, Z = Y_next, Z_next
        D = Z @ Y
        D.diagonal(dim1=-2, dim2=-1).sub_(1)
    if Z is None:
        Z = eye.expand_as(M)
    iterations = torch.where(converged, iterations, max_iter)
    return Z / c.sqrt(), iterations, converged


def _check_workers(workers) -> None:
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be None or an int >= 1, got {workers!r}")


def _check_solver_options(solver, tol, max_iter, workers) -> None:
    """The solver name, workers, and the Newton-Schulz options where that solver uses them."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    _check_workers(workers)
    if solver != "newton_schulz":
        return
    if tol is not None and not tol > 0:
        raise ValueError(f"tol must be > 0 or None, got {tol!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 0:
        raise ValueError(f"max_iter must be an int >= 0, got {max_iter!r}")


def etkf_weights(
    HXf: torch.Tensor,
    y: torch.Tensor,
    r_inv: torch.Tensor,
    inflation: float | torch.Tensor = 1.0,
    validate: bool = True,
    *,
    solver: str = "eigh",
    tol: float | None = None,
    max_iter: int = NEWTON_SCHULZ_MAX_ITER,
    workers: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ensemble-space ETKF weights (Hunt et al. 2007, eqs. 20-24).

    With ym the member mean of HXf, Y' = HXf - ym, C = Y'^T R^-1 and k = m - 1:

        A   = k I / rho + C Y'   [..., m, m],    P~a = A^-1
        w   = P~a C (y - ym)
        W W^T = k P~a,   W 1 = sqrt(rho) 1

    so that the analysis of any state block Xf with the same members is
    Xa = xm + X' (w 1^T + W), with mean xm + X' w and covariance X' P~a X'^T.  Y' 1 = 0 makes
    1 an eigenvector of A with eigenvalue k / rho, the one that fixes W 1.  The square root
    W is chosen by ``solver`` (Sakov & Oke 2008: every W = (k P~a)^(1/2) U, U orthogonal with
    U 1 = 1, gives the same mean and covariance):

    ``"eigh"`` (default), the symmetric root: A = V diag(d) V^T,

        w = V diag(1/d) V^T C (y - ym),    W = V diag(sqrt(k / d)) V^T.

    ``"cholesky"``, a mean-preserving Cholesky root: A = L L^T, u = 1 / sqrt(m),
    v = L^T 1 / |L^T 1|, c = u^T v,

        w = L^-T L^-1 C (y - ym)                                  (cholesky_solve)
        W = sqrt(k) L^-T R,   R = I + K + K^2 / (1 + c),   K = v u^T - u v^T

    R is the rotation of the (u, v) plane taking u to v (identity on its complement):
    W W^T = k L^-T L^-1 = k A^-1, and |L^T 1|^2 = 1^T A 1 = m k / rho gives
    W 1 = sqrt(k m) L^-T v = sqrt(rho) 1.  c > -1 always ((L^T 1)_m = L_mm > 0, so
    1 + c >= 1 / (2 m)).  A rotation rather than the Householder reflection taking u to v:
    with no information (A = k I / rho, v = u) the reflection I - 2 z z^T / |z|^2, z = u - v,
    is 0 / 0, and its stable-sign variant negates every perturbation, while R = I.  One
    Cholesky, one triangular solve with m right-hand sides, O(m^2) besides.

    ``"newton_schulz"``, GEMMs only (batched eigh on CUDA runs one matrix at a time for
    m > 32): S from :func:`inverse_sqrt`, S^T A S = I, then

        W = sqrt(k) S,    w = S S^T C (y - ym).

    S = A^-1/2, so W is the symmetric root (the eigh result, to the tolerance); the iteration is
    scaled by the known lambda_min(A) = k / rho.  Entries that do not converge within
    ``max_iter`` are recomputed by eigh (symmetric root); one host sync decides which.

    Parameters
    ----------
    HXf : [..., p, m] forecast members in observation space (m >= 2 columns).
    y : [..., p] observations.
    r_inv : [..., p] diagonal of R^-1, >= 0; a zero drops that row entirely, so
        padded rows of HXf and y may hold any value, even non-finite.
    inflation : rho >= 1, a float or a tensor broadcastable to the batch dims;
        the prior covariance is rho X' X'^T / (m - 1).
    validate : check the values of r_inv and inflation (two host syncs on a GPU); a control loop that
        checked them once passes False.
    solver : one of :data:`SOLVERS`: "eigh", "cholesky" or "newton_schulz".
    tol, max_iter : residual tolerance (None = 100 sqrt(m) eps) and iteration cap of
        "newton_schulz", see :func:`inverse_sqrt`; ignored by the other solvers.
    workers : split every eigh of this call (solver "eigh", the Newton-Schulz fallback) over
        this many threads, see :func:`batched_eigh`; None = one call.

    Leading batch dims of all arguments broadcast together.

    Returns
    -------
    w : [..., m] mean-update weights.
    W : [..., m, m] perturbation transform (symmetric for "eigh").

    Raises
    ------
    ValueError
        Shapes, dtypes or options do not fit, or (with ``validate``) r_inv < 0 or rho < 1.
    torch.linalg.LinAlgError
        "cholesky" only: A is not positive definite in working precision (A >= k I / rho, so only
        for kappa(A) near 1 / eps).
    """
    if HXf.ndim < 2:
        raise ValueError(f"HXf must be [..., p, m], got shape {tuple(HXf.shape)}")
    p, m = HXf.shape[-2:]
    if m < 2:
        raise ValueError(f"HXf needs at least 2 ensemble members (columns), got m={m}")
    if not HXf.is_floating_point():
        raise ValueError(f"HXf must be a floating-point tensor, got {HXf.dtype}")
    for name, t in (("y", y), ("r_inv", r_inv)):
        if t.ndim < 1 or t.shape[-1] != p:
            raise ValueError(f"{name} must be [..., p] with p={p}, got shape {tuple(t.shape)}")
        if t.dtype != HXf.dtype:
            raise ValueError(f"{name} dtype {t.dtype} does not match HXf dtype {HXf.dtype}")
    _check_solver_options(solver, tol, max_iter, workers)
    if isinstance(inflation, (int, float)):
        # a Python number stays on the host: no per-call host-to-device copy (a sync on a GPU)
        rho = torch.tensor(float(inflation), dtype=torch.float64)
        prior = (m - 1) / float(inflation)
    else:
        rho = torch.as_tensor(inflation, dtype=HXf.dtype, device=HXf.device)
        prior = None
    _batch_shape(
        [
            ("HXf", HXf.shape[:-2]),
            ("y", y.shape[:-1]),
            ("r_inv", r_inv.shape[:-1]),
            ("inflation", rho.shape),
        ]
    )
    # Negated comparisons so that NaN is rejected as well.
    if validate and not bool((rho >= 1).all()):
        raise ValueError("inflation must be >= 1")
    if validate and not bool((r_inv >= 0).all()):
        raise ValueError("r_inv must be non-negative (0 marks an ignored row)")

    A, Cd = ensemble_gram(HXf, y, r_inv, prior if prior is not None else (m - 1) / rho)
    return square_root(A, Cd, prior if prior is not None else (m - 1) / rho, solver=solver, tol=tol,
                       max_iter=max_iter, workers=workers)


def ensemble_gram(HXf: torch.Tensor, y: torch.Tensor, r_inv: torch.Tensor,
                  prior: float | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The ensemble-space precision and right-hand side of :func:`etkf_weights` (no checks):

        A = prior I + C Y'   [..., m, m],   Cd = C (y - ym)   [..., m, 1],   C = Y'^T R^-1,

    prior = (m - 1) / rho, a float or a batch-shaped tensor; rows with r_inv = 0 are masked out of Y' and y.
    """
    observed = r_inv > 0
    ym = HXf.mean(dim=-1)
    # Masking (rather than relying on 0 * value) keeps non-finite padding out.
    Yp = (HXf - ym[..., None]).masked_fill_(~observed[..., None], 0.0)
    innovation = torch.where(observed, y - ym, 0.0)
    # C^T = R^-1 Y' [..., p, m] in Y''s layout: the GEMM C Y' reads both operands the same way (no transposed copy
    # of C as [..., m, p]; the same products and sums, bit for bit)
    Ct = Yp * r_inv[..., :, None]
    A = Ct.mT @ Yp
    if isinstance(prior, float):
        A.diagonal(dim1=-2, dim2=-1).add_(prior)
    else:                                      # a batch of priors may broadcast A to more batch dims
        A = A + prior[..., None, None] * torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    return A, Ct.mT @ innovation[..., None]


def square_root(A: torch.Tensor, Cd: torch.Tensor, prior: float | torch.Tensor, *, solver: str = "eigh",
                tol: float | None = None, max_iter: int = NEWTON_SCHULZ_MAX_ITER,
                workers: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(w [..., m], W [..., m, m]) of :func:`etkf_weights` from its Gram stage (A, Cd) and prior = (m - 1) / rho,
    by ``solver`` (no checks)."""
    k = A.shape[-1] - 1
    if solver == "eigh":
        w, W = _eigh_weights(A, Cd, k, workers)
    elif solver == "cholesky":
        w, W = _cholesky_weights(A, Cd, k)
    else:
        w, W = _newton_schulz_weights(A, Cd, k, prior, tol, max_iter, workers)
    return w[..., 0], W


def apply_transform(Xf: torch.Tensor, w: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """Xa = xm + X' (w 1^T + W) for Xf [..., n, m], w [..., m], W [..., m, m] (no checks)."""
    xm = Xf.mean(dim=-1, keepdim=True)
    return xm + (Xf - xm) @ (w[..., :, None] + W)


def _eigh_weights(A, Cd, k, workers):
    """Symmetric root: A = V diag(d) V^T, w = V diag(1/d) V^T Cd, W = V diag(sqrt(k/d)) V^T."""
    d, V = batched_eigh(0.5 * (A + A.mT), workers)
    w = V @ ((V.mT @ Cd) / d[..., None])
    W = (V * torch.sqrt(k / d)[..., None, :]) @ V.mT
    return w, W


def _cholesky_weights(A, Cd, k):
    """Cholesky root: A = L L^T, w = A^-1 Cd, W = sqrt(k) L^-T R (R rotates u = 1/sqrt(m) to v = L^T 1 / |L^T 1|).

    R = I + K + K^2 / (1 + c) with K = v u^T - u v^T, c = u^T v, is the rank-2 update R = I + v p^T + u q^T,
    p = (1 + c / (1 + c)) u - v / (1 + c), q = -(u + v) / (1 + c), so W = sqrt(k) (L^-T + (L^-T v) p^T +
    (L^-T u) q^T): one triangular inverse and two rank-1 updates, no m x m assembly of R.
    """
    m = A.shape[-1]
    L = torch.linalg.cholesky(A)
    w = torch.cholesky_solve(Cd, L)
    v = L.sum(dim=-2)[..., :, None]                   # L^T 1 (column sums)
    v = v / torch.linalg.vector_norm(v, dim=-2, keepdim=True)
    u = torch.full_like(v, 1 / math.sqrt(m))
    alpha = 1 / (1 + (u * v).sum(dim=-2, keepdim=True))
    eye = torch.eye(m, dtype=A.dtype, device=A.device).expand_as(A)
    LiT = torch.linalg.solve_triangular(L.mT, eye, upper=True)
    p = (2 - alpha) * u - alpha * v                   # 1 + c / (1 + c) = 2 - 1 / (1 + c)
    W = torch.baddbmm(LiT.reshape(-1, m, m), (LiT @ v).reshape(-1, m, 1), p.reshape(-1, 1, m))
    W = torch.baddbmm(W, (LiT @ u).reshape(-1, m, 1), (-alpha * (u + v)).reshape(-1, 1, m))
    return w, math.sqrt(k) * W.reshape(A.shape)


def newton_schulz_root(A: torch.Tensor, prior: float | torch.Tensor, tol: float | None = None,
                       max_iter: int = NEWTON_SCHULZ_MAX_ITER) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """S = A^-1/2 [..., m, m] for the ensemble transform's A = (m - 1) / rho I + Y'^T R^-1 Y', by
    :func:`inverse_sqrt` as the ``newton_schulz`` solver runs it; (S, iterations, converged) as there: the known
    lambda_min(A) = prior = (m - 1) / rho (a float or a batch-shaped tensor; on the eigenvector 1, since
    Y'^T R^-1 Y' >= 0 and Y' 1 = 0) sets the step scaling."""
    return inverse_sqrt(A, tol, max_iter, lower=prior)


def _newton_schulz_weights(A, Cd, k, prior, tol, max_iter, workers):
    """W = sqrt(k) S, w = S S^T Cd with S^T A S = I from :func:`newton_schulz_root`; eigh where it fails."""
    S, _, converged = newton_schulz_root(A, prior, tol, max_iter)
    failed = ~converged
    if bool(failed.any()):
        idx = failed.nonzero(as_tuple=True)
        Af = A.expand(S.shape)[idx]
        d, V = batched_eigh(0.5 * (Af + Af.mT), workers)
        S = S.index_put(idx, (V * d.rsqrt()[..., None, :]) @ V.mT)
    w = S @ (S.mT @ Cd)
    return w, math.sqrt(k) * S


def etkf_analysis(
    Xf: torch.Tensor,
    HXf: torch.Tensor,
    y: torch.Tensor,
    r_inv: torch.Tensor,
    inflation: float | torch.Tensor = 1.0,
    validate: bool = True,
    *,
    solver: str = "eigh",
    tol: float | None = None,
    max_iter: int = NEWTON_SCHULZ_MAX_ITER,
    workers: int | None = None,
) -> torch.Tensor:
    """ETKF analysis ensemble (Hunt et al. 2007, eq. 25).

        Xa = xm + X' (w 1^T + W)

    with xm the member mean of Xf, X' = Xf - xm, and (w, W) from
    :func:`etkf_weights`.  For a linear H with HXf = H Xf this is the exact
    Kalman update of the Gaussian (xm, B = rho X' X'^T / (m - 1)) by the rows
    with r_inv > 0: mean xm + K (y - H xm) and covariance
    (1 / (m - 1)) Xa' Xa'^T = (I - K H) B, K = B H^T (H B H^T + R)^-1,
    for any m (also m - 1 < n) and every solver.  State rows that are zero in Xf stay zero.

    Parameters
    ----------
    Xf : [..., n, m] forecast ensemble, members in columns.
    HXf : [..., p, m] the same members in observation space.
    y : [..., p] observations.
    r_inv : [..., p] diagonal of R^-1, >= 0 (0 ignores the row).
    inflation : rho >= 1, float or tensor broadcastable to the batch dims.
    validate, solver, tol, max_iter, workers : see :func:`etkf_weights`.

    Returns
    -------
    Xa : [..., n, m] analysis ensemble (batch dims broadcast over the inputs).
    """
    if Xf.ndim < 2:
        raise ValueError(f"Xf must be [..., n, m], got shape {tuple(Xf.shape)}")
    if HXf.ndim < 2 or HXf.shape[-1] != Xf.shape[-1]:
        raise ValueError(
            f"HXf must be [..., p, m] with m={Xf.shape[-1]} members like Xf, "
            f"got shape {tuple(HXf.shape)}"
        )
    if Xf.dtype != HXf.dtype:
        raise ValueError(f"Xf dtype {Xf.dtype} does not match HXf dtype {HXf.dtype}")
    w, W = etkf_weights(HXf, y, r_inv, inflation, validate, solver=solver, tol=tol, max_iter=max_iter,
                        workers=workers)
    _batch_shape([("HXf, y, r_inv, inflation", W.shape[:-2]), ("Xf", Xf.shape[:-2])])
    return apply_transform(Xf, w, W)


def analysis_flops(
    B: int, n: int, p: int, m: int, solver: str = "eigh", iterations: int = 0
) -> float:
    """Cost model (flop) of B ETKF analyses of n state rows, p observations and m members.

    Common to all solvers: Gram C Y' 2 p m^2, C (y - ym) 2 p m, update X' (w 1^T + W) 2 n m^2.
    Per solver, the products the code does (O(m^2) elementwise work and masks left out):

        eigh            eigh with vectors ~9 m^3, W = (V diag) V^T 2 m^3, w = V (V^T Cd / d) 4 m^2
        cholesky        Cholesky m^3 / 3, L^-T (triangular solve, m right-hand sides) m^3, the rank-2 update
                        of L^-T 4 m^2 (left out), w by two triangular solves 2 m^2
        newton_schulz   3 GEMMs per iteration, 2 in the first: (6 iterations - 2) m^3, w = S (S^T Cd) 4 m^2

    ``iterations`` is the number of Newton-Schulz iterations the batch ran (the slowest entry:
    frozen entries still go through the batched GEMMs); entries that fall back to eigh add the
    eigh cost, not counted here.  The eigh line forms W only, never P~a.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    common = 2 * p * m * m + 2 * p * m + 2 * n * m * m
    if solver == "eigh":
        own = 9 * m**3 + 2 * m**3 + 4 * m * m
    elif solver == "cholesky":
        own = m**3 / 3 + m**3 + 2 * m * m
    else:
        own = (6 * iterations - 2 if iterations else 0) * m**3 + 4 * m * m
    return float(B * (common + own))
