"""Batched linear-algebra kernels: the ETKF analysis and the filtering Riccati equation.

References
----------
Hunt, Kostelich & Szunyogh (2007), "Efficient data assimilation for spatiotemporal
chaos: a local ensemble transform Kalman filter", Physica D 230, 112-126.
Chu, Fan & Lin (2005), "A structure-preserving doubling algorithm for
continuous-time algebraic Riccati equations", Linear Algebra Appl. 396, 55-80;
Anderson (1978), "Second-order convergent algorithms for the steady-state Riccati
equation", Int. J. Control 28, 295-306.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "RiccatiError",
    "etkf_weights",
    "etkf_analysis",
    "solve_filter_dare",
    "kalman_gain",
]


class RiccatiError(RuntimeError):
    """The Riccati equation could not be solved (singular innovation, no convergence)."""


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


def etkf_weights(
    HXf: torch.Tensor,
    y: torch.Tensor,
    r_inv: torch.Tensor,
    inflation: float | torch.Tensor = 1.0,
    validate: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ensemble-space ETKF weights (Hunt et al. 2007, eqs. 20-24).

    With ym the member mean of HXf, Y' = HXf - ym, C = Y'^T R^-1 and k = m - 1:

        P~a = [k I / rho + C Y']^-1
        w   = P~a C (y - ym)
        W   = [k P~a]^(1/2)          (symmetric square root)

    so that the analysis of any state block Xf with the same members is
    Xa = xm + X' (w 1^T + W).  A single ``eigh`` of the symmetric [m, m] matrix
    A = k I / rho + C Y' = V diag(d) V^T gives both P~a = V diag(1/d) V^T and
    W = V diag(sqrt(k / d)) V^T.  Y' 1 = 0 makes 1 an eigenvector of A with
    eigenvalue k / rho, hence W 1 = sqrt(rho) 1 (= 1 without inflation) and
    X' W 1 = 0: the analysis ensemble mean is xm + X' w.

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

    Leading batch dims of all arguments broadcast together.

    Returns
    -------
    w : [..., m] mean-update weights.
    W : [..., m, m] symmetric perturbation transform.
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

    observed = r_inv > 0
    ym = HXf.mean(dim=-1)
    # Masking (rather than relying on 0 * value) keeps non-finite padding out.
    Yp = torch.where(observed[..., None], HXf - ym[..., None], 0.0)
    innovation = torch.where(observed, y - ym, 0.0)
    C = Yp.mT * r_inv[..., None, :]

    k = m - 1
    eye = torch.eye(m, dtype=HXf.dtype, device=HXf.device)
    A = C @ Yp + (prior if prior is not None else (k / rho)[..., None, None]) * eye
    d, V = torch.linalg.eigh(0.5 * (A + A.mT))

    w = V @ ((V.mT @ (C @ innovation[..., None])) / d[..., None])
    W = (V * torch.sqrt(k / d)[..., None, :]) @ V.mT
    return w[..., 0], W


def etkf_analysis(
    Xf: torch.Tensor,
    HXf: torch.Tensor,
    y: torch.Tensor,
    r_inv: torch.Tensor,
    inflation: float | torch.Tensor = 1.0,
    validate: bool = True,
) -> torch.Tensor:
    """ETKF analysis ensemble (Hunt et al. 2007, eq. 25).

        Xa = xm + X' (w 1^T + W)

    with xm the member mean of Xf, X' = Xf - xm, and (w, W) from
    :func:`etkf_weights`.  For a linear H with HXf = H Xf this is the exact
    Kalman update of the Gaussian (xm, B = rho X' X'^T / (m - 1)) by the rows
    with r_inv > 0: mean xm + K (y - H xm) and covariance
    (1 / (m - 1)) Xa' Xa'^T = (I - K H) B, K = B H^T (H B H^T + R)^-1,
    for any m (also m - 1 < n).  State rows that are zero in Xf stay zero.

    Parameters
    ----------
    Xf : [..., n, m] forecast ensemble, members in columns.
    HXf : [..., p, m] the same members in observation space.
    y : [..., p] observations.
    r_inv : [..., p] diagonal of R^-1, >= 0 (0 ignores the row).
    inflation : rho >= 1, float or tensor broadcastable to the batch dims.
    validate : see :func:`etkf_weights`.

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
    w, W = etkf_weights(HXf, y, r_inv, inflation, validate)
    _batch_shape([("HXf, y, r_inv, inflation", W.shape[:-2]), ("Xf", Xf.shape[:-2])])
    xm = Xf.mean(dim=-1, keepdim=True)
    return xm + (Xf - xm) @ (w[..., :, None] + W)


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
