"""The stationary Kalman filter (KF): the optimal reference for the linear turbulence model of :mod:`.ar1`."""
from __future__ import annotations

import json
import time

import torch

from ..config import choice, number, reject_unknown
from ..linalg import RiccatiError, kalman_gain, solve_filter_dare
from ..system import cached
from .ar1 import TurbulenceModel
from .base import Controller, PseudoOpenLoop

CACHE_VERSION = 2


def reduced_riccati(a: float, D: torch.Tensor, Q: torch.Tensor, r_var: float, tol: float, max_iter: int):
    """P, the stationary prior covariance of phi_k given the slopes of phi_0 .. phi_{k-1}:

        P = a^2 (P - P D^T (D P D^T + R)^{-1} D P) + Q,   Q [n_act, n_act] (TurbulenceModel),  R = r_var I.

    The augmented DARE of x = [phi_k; phi_{k-1}] (A1, C = [0 D]) has the solution
    Sigma = [[a^2 P + Q, a P], [a P, P]] (the second block of x is the delayed copy the slopes see), so this
    n_act-sized equation replaces the 2 n_act one exactly. Returns (P, iterations).
    """
    if r_var <= 0.0:
        raise RiccatiError("kf: the innovation covariance D P D^T + R is singular: wfs.noise_variance + "
                           "controller.model_noise must be > 0")
    n, p = D.shape[1], D.shape[0]
    eye = torch.eye(n, device=D.device, dtype=torch.float64)
    R = r_var * torch.eye(p, device=D.device, dtype=torch.float64)
    try:
        return solve_filter_dare(a * eye, D.double(), Q.double(), R, tol=tol, max_iter=max_iter)
    except RiccatiError as err:
        raise RiccatiError(f"kf Riccati solve (controller.tol={tol}, controller.max_iter={max_iter}): {err}") from None


def augmented_gain(P: torch.Tensor, a: float, D: torch.Tensor, r_var: float) -> torch.Tensor:
    """H = Sigma C^T (C Sigma C^T + R)^{-1} = [a K; K], K = P D^T (D P D^T + R)^{-1}   [2 n_act, p]."""
    K = kalman_gain(P, D, r_var * torch.eye(D.shape[0], device=D.device, dtype=D.dtype))
    return torch.cat([a * K, K], dim=0)


class KalmanFilter(Controller):
    """Prediction form of the paper's eq. (1) with the stationary gain H of the discrete algebraic Riccati
    equation:

        x_{k+1|k} = A1 x_{k|k-1} + A1 H (y_pol_k - [0 D] x_{k|k-1}),   u_k = F phi_{k+1|k},

    F = System.fit_matrix (``dm.fit``: the minimum-variance or the interpolating DM fit of the phase at the
    actuators), shared with the ensemble laws. Per step only matrix-vector work.
    The gain is cached on disk (``sim.cache_dir``) under a hash of everything it depends on.

    Config: ``ar1`` (a), ``driving_noise`` and ``horizon`` (Q, see :class:`.ar1.TurbulenceModel`),
    ``model_noise`` (variance added to R for aliasing/fitting model error, rad^2),
    ``mode`` (``stale``: keep the initial gain when the turbulence changes; ``retune``: re-solve the Riccati
    equation for the new r0 / wind, see :meth:`turbulence_changed`), ``retune_tolerance``, ``tol``, ``max_iter``
    of the doubling solver.
    """

    name = "kf"

    def __init__(self, system, cfg, *, seed=0, cache_dir=None):
        super().__init__(system, cfg)
        reject_unknown(cfg, "controller", ["name", "ar1", "driving_noise", "horizon", "model_noise", "mode",
                                           "retune_tolerance", "tol", "max_iter"])
        # the KF needs only Q, built on the CPU in float64 from the same samplers the ensembles draw from
        self.model = TurbulenceModel(system, cfg, "cpu", torch.float64, "fft")
        self.model_noise = number(cfg, "model_noise", "controller", lo=0)
        self.mode = choice(cfg, "mode", "controller", ("stale", "retune"))
        self.retune_tolerance = number(cfg, "retune_tolerance", "controller", lo=0)
        self.tol = number(cfg, "tol", "controller", lo=0, lo_open=True)
        self.max_iter = number(cfg, "max_iter", "controller", int, lo=1)
        self.cache_dir = cache_dir
        self.D = system.fried.dense()
        self.fit = system.fit_matrix
        self.r_var = system.noise_variance + self.model_noise
        self.retunes, self.retune_s = 0, 0.0
        self._set_gain()
        self.riccati_s0, self.cache_hit0 = self.riccati_s, self.cache_hit
        self.pol = PseudoOpenLoop(system)
        self.reset()

    def _solve(self) -> tuple[torch.Tensor, float, int, bool]:
        """P for the model in force, from the cache when possible. Returns (P, solve_s, iterations, hit)."""
        g, model = self.system.geometry, self.model
        key = json.dumps({"v": CACHE_VERSION, "D": g.diameter, "ns": g.n_subaps, "thr": g.threshold,
                          "model": model.key(), "r": self.r_var, "tol": self.tol}, sort_keys=True)

        def compute() -> dict:
            t0 = time.perf_counter()
            P, iterations = reduced_riccati(model.a, self.D.to("cpu", torch.float64), model.driving_covariance(),
                                            self.r_var, self.tol, self.max_iter)
            return {"P": P, "riccati_s": time.perf_counter() - t0, "iterations": iterations}

        blob, hit = cached(self.cache_dir, "kf", key, compute)
        return blob["P"], blob["riccati_s"], blob["iterations"], hit

    def _set_gain(self) -> None:
        P, self.riccati_s, self.riccati_iterations, self.cache_hit = self._solve()
        dev, dt = self.system.device, self.system.dtype
        a = self.a = self.model.a
        self.P = P.to(dev, dt)
        H = augmented_gain(P, a, self.D.to("cpu", torch.float64), self.r_var)
        n = self.n_act
        # A1 H = [[a I, 0], [I, 0]] [a K; K] = [a^2 K; a K]
        self.A1H = torch.cat([a * H[:n], H[:n]], dim=0).to(dev, dt)

    def reset(self) -> None:
        """Zero state; a retuned filter goes back to the gain of the configured turbulence (from the cache)."""
        if self.model.reset():
            self._set_gain()
        self.x = torch.zeros(2 * self.n_act, device=self.system.device, dtype=self.system.dtype)
        self.pol.reset()
        self.innovation_rms = torch.zeros((), device=self.system.device, dtype=self.system.dtype)

    def step(self, y: torch.Tensor) -> torch.Tensor:
        n = self.n_act
        y_pol = self.pol(y)
        innovation = y_pol - self.D @ self.x[n:]
        self.innovation_rms = innovation.square().mean().sqrt()
        x_pred = torch.cat([self.a * self.x[:n], self.x[:n]]) + self.A1H @ innovation
        self.x = x_pred
        u = self.fit @ x_pred[:n]
        self.pol.push(u)
        return u

    def prediction(self) -> torch.Tensor:
        return self.x[: self.n_act]

    def turbulence_changed(self, params) -> None:
        """``retune``: re-solve when r0^(-5/3) or the model's decorrelation rate moved by more than
        ``retune_tolerance`` (relative) since the last solve (:meth:`.ar1.TurbulenceModel.moved`), so a ramp costs
        a few solves, not one per frame."""
        if self.mode != "retune" or not self.model.moved(params, self.retune_tolerance):
            return
        t0 = time.perf_counter()
        self.model.update(params)
        self._set_gain()
        self.retunes += 1
        self.retune_s += time.perf_counter() - t0

    def scalars(self) -> dict:
        return {"innovation_rms": self.innovation_rms}

    def summary(self) -> dict:
        out = self.model.summary()
        out.update({"riccati_s": self.riccati_s0, "riccati_cache_hit": self.cache_hit0,
                    "riccati_iterations": self.riccati_iterations, "model_noise": self.model_noise,
                    "kf_mode": self.mode, "retunes": self.retunes, "retune_s": self.retune_s})
        return out
