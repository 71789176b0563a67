"""The Kalman filter's offline linear algebra: the filtering Riccati equation and the gain.

References
----------
Chu, Fan & Lin (2005), "A structure-preserving doubling algorithm for
continuous-time algebraic Riccati equations", Linear Algebra Appl. 396, 55-80;
Anderson (1978), "Second-order convergent algorithms for the steady-state Riccati
equation", Int. J. Control 28, 295-306.
"""

from __future__ import annotations

import math

import torch

__all__ = ["RiccatiError", "solve_filter_dare", "kalman_gain", "flush_tiny"]


class RiccatiError(RuntimeError):
    """The Riccati equation could not be solved (singular innovation, no convergence)."""


def solve_filter_dare(
    A: torch.Tensor,
    C: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    tol: float = 1e-12,
    max_iter: int = 60,
) -> tuple[torch.Tensor, int]:
    """Stationary one-step prediction error covariance of a linear-Gaussian system.

    For x_{k+1} = A x_k + v_k, y_k = C x_k + w_k, Cov v = Q (PSD, may be
    singular), Cov w = R (positive definite), solves the filtering DARE

        Sigma = A Sigma A^T + Q - A Sigma C^T (C Sigma C^T + R)^-1 C Sigma A^T

    (the control DARE of the dual pair (A^T, C^T), i.e.
    ``scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)``) with the
    structure-preserving doubling algorithm: G = C^T R^-1 C, A_0 = A^T,
    G_0 = G, H_0 = Q and

        A_{k+1} = A_k (I + G_k H_k)^-1 A_k
        G_{k+1} = G_k + A_k (I + G_k H_k)^-1 G_k A_k^T
        H_{k+1} = H_k + A_k^T H_k (I + G_k H_k)^-1 A_k

    H_k converges quadratically to Sigma when (A, C) is detectable and
    (A, Q^(1/2)) stabilizable.  Iteration stops once
    ||H_{k+1} - H_k||_F <= tol ||H_{k+1}||_F; the default tol suits float64,
    float32 needs about 1e-6.

    Parameters
    ----------
    A : [n, n], C : [p, n], Q : [n, n], R : [p, p], one floating dtype and device.

    Returns
    -------
    Sigma : [n, n] symmetric solution.
    iterations : number of doubling steps taken.

    Raises
    ------
    RiccatiError
        R is not positive definite, an iterate is singular or non-finite, or
        the iteration has not converged after max_iter steps.
    """
    n = A.shape[-1]
    if A.ndim != 2 or A.shape[0] != n:
        raise ValueError(f"A must be [n, n], got shape {tuple(A.shape)}")
    if C.ndim != 2 or C.shape[1] != n:
        raise ValueError(f"C must be [p, n] with n={n}, got shape {tuple(C.shape)}")
    p = C.shape[0]
    if Q.shape != (n, n):
        raise ValueError(f"Q must be [n, n] with n={n}, got shape {tuple(Q.shape)}")
    if R.shape != (p, p):
        raise ValueError(f"R must be [p, p] with p={p}, got shape {tuple(R.shape)}")
    for name, t in (("C", C), ("Q", Q), ("R", R)):
        if t.dtype != A.dtype:
            raise ValueError(f"{name} dtype {t.dtype} does not match A dtype {A.dtype}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")

    L, info = torch.linalg.cholesky_ex(0.5 * (R + R.mT))
    if int(info) != 0:
        raise RiccatiError(
            "innovation covariance is singular: R is not positive definite "
            "(zero or negative measurement-noise variance)"
        )
    Rc = torch.linalg.solve_triangular(L, C, upper=False)
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    Ak, Gk, Hk = A.mT, Rc.mT @ Rc, 0.5 * (Q + Q.mT)

    rel = float("nan")
    for it in range(1, max_iter + 1):
        # One factorization of I + G_k H_k serves both right-hand sides.
        Z, info = torch.linalg.solve_ex(eye + Gk @ Hk, torch.cat((Ak, Gk @ Ak.mT), dim=-1))
        if int(info) != 0:
            raise RiccatiError(
                f"I + G_k H_k is singular at iteration {it} "
                f"(last relative change {rel:.3e})"
            )
        ZA, ZG = Z[:, :n], Z[:, n:]
        H_next = Hk + Ak.mT @ Hk @ ZA
        # The doubling keeps G_k, H_k symmetric in exact arithmetic; enforcing it
        # stops rounding asymmetry from being squared at every step.
        H_next = 0.5 * (H_next + H_next.mT)
        G_next = Gk + Ak @ ZG
        Gk = 0.5 * (G_next + G_next.mT)
        Ak = Ak @ ZA
        rel = float(torch.linalg.matrix_norm(H_next - Hk) / torch.linalg.matrix_norm(H_next))
        Hk = H_next
        # An inf or NaN anywhere in H_{k+1} makes rel NaN.
        if not math.isfinite(rel):
            raise RiccatiError(
                f"non-finite iterate at iteration {it} (last relative change {rel:.3e})"
            )
        if rel <= tol:
            return Hk, it
    raise RiccatiError(
        f"no convergence after {max_iter} iterations (last relative change {rel:.3e}, tol {tol:.1e})"
    )


def flush_tiny(t: torch.Tensor, rel: float = 1e-30) -> torch.Tensor:
    """t with the entries |t_ij| < rel * max |t| set to 0 (same shape and dtype).

    Gaussian influence functions and Kalman gains decay like c^(r^2) with the distance r, so far entries of
    40 m matrices are subnormal numbers (below 2.2e-308 in float64, 1.2e-38 in float32) for which x86 CPUs take
    a slow path, 10-40x slower per operation. At rel = 1e-30 the change is far below the rounding of any
    product (float64 eps 2.2e-16).
    """
    if t.numel() == 0:
        return t
    return torch.where(t.abs() < rel * t.abs().max(), torch.zeros((), dtype=t.dtype, device=t.device), t)


def kalman_gain(Sigma: torch.Tensor, C: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Kalman gain of a prediction error covariance.

        K = Sigma C^T (C Sigma C^T + R)^-1

    solved with a Cholesky factor of the innovation covariance S = C Sigma C^T + R.
    Shapes: Sigma [..., n, n], C [..., p, n], R [..., p, p] -> K [..., n, p].

    Raises
    ------
    RiccatiError
        The innovation covariance S is not positive definite.
    """
    S = C @ Sigma @ C.mT + R
    L, info = torch.linalg.cholesky_ex(0.5 * (S + S.mT))
    if bool((info != 0).any()):
        raise RiccatiError(
            "innovation covariance C Sigma C^T + R is singular (check R is positive definite)"
        )
    # S symmetric: K^T = S^-1 (Sigma C^T)^T.
    return torch.cholesky_solve(C @ Sigma.mT, L).mT
