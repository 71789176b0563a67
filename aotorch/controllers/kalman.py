"""The stationary Kalman filter (KF): the optimal reference for the shared linear turbulence model."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Optional

import torch

from ..cache import announced, fingerprint
from ..riccati import RiccatiError, flush_tiny, kalman_gain, solve_filter_dare
from ..schema import bounded, one_of
from ..turbulence import TurbulenceParams
from .base import Controller, KalmanTypeConfig, PseudoOpenLoop

CACHE_VERSION = 3


@dataclass
class KFConfig(KalmanTypeConfig):
    """``controller=kf``."""

    name: str = "kf"
    mode: str = one_of("stale", ("stale", "retune"),
                       doc="non-stationary turbulence: stale keeps the first gain, retune re-solves the Riccati "
                           "equation for the new model")
    retune_tolerance: float = bounded(0.02, 0, 10, doc="retune: re-solve once r0^(-5/3) or the model's rate moved "
                                                       "by more than this (relative)")
    tol: float = bounded(1e-10, 0, 1, lo_open=True, hi_open=True,
                         doc="relative convergence of the doubling Riccati solver")
    max_iter: int = bounded(60, 1, 1000, doc="doubling iterations at most")
    retune_latency: Optional[int] = bounded(0, 0, 10**9, doc="retune: frames before a re-solved gain is used (null: "
                                                             "the measured solve time at the frame rate)")


def kf_bytes(s) -> int:
    """Dense D [p, n_act], Q, the doubling iterates (A_k, G_k, H_k, the [n, 2n] solve and products: ~10 n^2),
    the innovation covariance [p, p] and the gain [2 n_act, p] (float64); ``s``: the
    :class:`aotorch.memory.Sizes` of the system."""
    return 8 * (2 * s.p * s.n_act + 10 * s.n_act ** 2 + s.p ** 2 + 3 * s.p * s.n_act)


def reduced_riccati(a: float, D: torch.Tensor, Q: torch.Tensor, r_var: float, tol: float, max_iter: int):
    """P, the stationary prior covariance of phi_k given the slopes of phi_0 .. phi_{k-1}:

        P = a^2 (P - P D^T (D P D^T + R)^{-1} D P) + Q,   Q [n_act, n_act] (TurbulenceModel),  R = r_var I.

    The augmented DARE of x = [phi_k; phi_{k-1}] (A1, C = [0 D]) has the solution
    Sigma = [[a^2 P + Q, a P], [a P, P]] (the second block of x is the delayed copy the slopes see), so this
    n_act-sized equation replaces the 2 n_act one exactly. Returns (P, iterations).
    """
    if r_var <= 0.0:
        raise RiccatiError("the innovation covariance D P D^T + R is singular: r_var must be > 0")
    n, p = D.shape[1], D.shape[0]
    eye = torch.eye(n, device=D.device, dtype=torch.float64)
    R = r_var * torch.eye(p, device=D.device, dtype=torch.float64)
    return solve_filter_dare(a * eye, D.double(), Q.double(), R, tol=tol, max_iter=max_iter)


def augmented_gain(P: torch.Tensor, a: float, D: torch.Tensor, r_var: float) -> torch.Tensor:
    """H = Sigma C^T (C Sigma C^T + R)^{-1} = [a K; K], K = P D^T (D P D^T + R)^{-1}   [2 n_act, p]."""
    K = kalman_gain(P, D, r_var * torch.eye(D.shape[0], device=D.device, dtype=D.dtype))
    return torch.cat([a * K, K], dim=0)


class KalmanFilter(Controller):
    """Prediction form of the paper's eq. (1) with the stationary gain H of the discrete algebraic Riccati
    equation:

        x_{k+1|k} = A1 x_{k|k-1} + A1 H (y_pol_k - [0 D] x_{k|k-1}),   u_k = F phi_{k+1|k},

    (a, Q) from the run's shared :class:`aotorch.estimation.models.TurbulenceModel`, R = (noise_variance +
    ``model_noise``) I, F = Plant.fit_matrix (``dm.fit``), shared with the ensemble laws. Per step only
    matrix-vector work. P (the Riccati solution) and the gain formed from it (40 m: 3e12 flop) are cached on
    disk under a fingerprint of the geometry, the model state, R and the solver settings. ``mode=retune`` re-solves
    when the turbulence parameters change (:meth:`turbulence_changed`).
    """

    name = "kf"
    needs_model = True
    divergence_hint = "check wfs.noise_variance, controller.model_noise and the turbulence model (model=...)"

    def __init__(self, plant, cfg: KFConfig, *, model, seed=0):
        super().__init__(plant, cfg)
        self.model = model
        self.D = plant.fried.dense().to("cpu", torch.float64)     # [p, n_act], for the offline solves only
        self.noise_variance = plant.noise_variance
        self.retunes, self.retune_s, self.retune_latency_frames = 0, 0.0, None
        self._apply(self._gain())
        self.riccati_s0, self.cache_hit0 = self.riccati_s, self.cache_hit
        self.pol = PseudoOpenLoop(plant)
        self.reset()

    @classmethod
    def memory_bytes(cls, run, sizes, element):
        return [("telescope.n_subaps", "the KF Riccati solve", kf_bytes(sizes))]

    @property
    def r_var(self) -> float:
        """R / I = noise variance in force + model_noise."""
        return self.noise_variance + self.cfg.model_noise

    def cache_key(self) -> str:
        """Fingerprint of everything P depends on: the geometry, the model in force, R and the solver settings."""
        cfg = self.cfg
        return fingerprint("kf", CACHE_VERSION, self.plant.geometry, self.model.state(), self.r_var, cfg.tol,
                           cfg.max_iter)

    def _solve(self) -> tuple[torch.Tensor, float, int, bool]:
        """P for the model in force, from the cache when possible. Returns (P, solve_s, iterations, hit)."""
        cfg, model = self.cfg, self.model

        def compute() -> dict:
            t0 = time.perf_counter()
            try:
                P, iterations = reduced_riccati(model.a, self.D, model.driving_covariance(),
                                                self.r_var, cfg.tol, cfg.max_iter)
            except RiccatiError as err:
                raise RiccatiError(f"kf Riccati solve (controller.tol={cfg.tol}, controller.max_iter="
                                   f"{cfg.max_iter}): {err}") from None
            return {"P": P, "riccati_s": time.perf_counter() - t0, "iterations": iterations}

        n = self.n_act
        if n > 1000:                       # ~13 doubling steps of ~12 n^3 flop
            flop = 13 * 12 * n ** 3
            compute = announced(f"solving the Riccati equation of {n} actuators (doubling, about {flop:.1e} flop, "
                                f"a {n} x {n} float64 P of {8 * n * n / 1e9:.2g} GB; cached)", compute)
        blob, hit = self.plant.cache.get("kf", self.cache_key(), compute)
        return blob["P"], blob["riccati_s"], blob["iterations"], hit

    def _gain(self) -> dict:
        """The stationary gain of the model and R in force: a, P, A1 H [2 n_act, p], and how it was obtained."""
        P, solve_s, iterations, hit = self._solve()
        dev, dt = self.plant.device, self.plant.dtype
        a = self.model.a
        n, p = self.n_act, self.D.shape[0]

        def compute() -> dict:
            aK = augmented_gain(flush_tiny(P), a, self.D, self.r_var)[:n]      # a K, K = P D^T (D P D^T + R)^-1
            # A1 H = [[a I, 0], [I, 0]] [a K; K] = [a^2 K; a K], in the step's dtype without subnormals
            return {"A1H": flush_tiny(torch.cat([a * aK, aK], dim=0).to(dt))}

        if n > 1000:                       # D P D^T, a p x p Cholesky and n_act solves: 40 m 3e12 flop
            flop = 2 * n * n * p + 4 * p * p * n + p ** 3 / 3
            compute = announced(f"forming the Kalman gain of {n} actuators from P (about {flop:.1e} flop; cached)",
                                compute)
        A1H = self.plant.cache.get("kfgain", fingerprint(self.cache_key(), str(dt)), compute)[0]["A1H"].to(dev)
        return {"a": a, "P": P.to(dev, dt), "A1H": A1H,
                "riccati_s": solve_s, "iterations": iterations, "hit": hit}

    def _apply(self, gain: dict) -> None:
        self.a, self.P, self.A1H = gain["a"], gain["P"], gain["A1H"]
        self.riccati_s, self.riccati_iterations, self.cache_hit = gain["riccati_s"], gain["iterations"], gain["hit"]

    def reset(self) -> None:
        """Zero state; a retuned filter goes back to the gain of the configured turbulence and noise."""
        changed = self.model.reset() or self.noise_variance != self.plant.noise_variance
        self.noise_variance = self.plant.noise_variance
        if changed:
            self._apply(self._gain())
        self.pending = None                    # (frame, gain) of a re-solve still "running" (retune_latency)
        self.k = 0
        self.x = torch.zeros(2 * self.n_act, device=self.plant.device, dtype=self.plant.dtype)
        self.pol.reset()
        self.innovation_rms = torch.zeros((), device=self.plant.device, dtype=self.plant.dtype)

    def step(self, y: torch.Tensor) -> torch.Tensor:
        if self.pending is not None and self.k >= self.pending[0]:
            self._apply(self.pending[1])
            self.pending = None
        n = self.n_act
        y_pol = self.pol(y)
        innovation = y_pol - self.plant.fried.apply(self.x[n:])       # sparse D: 4 p flop, not 2 p n_act
        self.innovation_rms = innovation.square().mean().sqrt()
        x_pred = torch.cat([self.a * self.x[:n], self.x[:n]]) + self.A1H @ innovation
        self.x = x_pred
        u = self.plant.fit_matrix @ x_pred[:n]
        self.pol.push(u)
        self.k += 1
        return u

    def prediction(self) -> torch.Tensor:
        return self.x[: self.n_act]

    def turbulence_changed(self, params: TurbulenceParams) -> None:
        """``retune``: re-solve when r0^(-5/3), the model's decorrelation rate (:meth:`TurbulenceModel.moved`) or
        the noise variance moved by more than ``retune_tolerance`` (relative) since the last solve, so a ramp or a
        noisy estimate costs a few solves, not one per frame. The new gain is used ``retune_latency`` frames
        later (null: the solve's own time at the frame rate; a gain from the cache keeps the time it took when
        it was computed), the old one until then."""
        cfg = self.cfg
        noise = params.noise_variance
        noise_moved = abs(noise / self.noise_variance - 1) > cfg.retune_tolerance
        if cfg.mode != "retune" or not (noise_moved or self.model.moved(params, cfg.retune_tolerance)):
            return
        t0 = time.perf_counter()
        self.model.update(params)
        self.noise_variance = noise
        gain = self._gain()
        latency = cfg.retune_latency if cfg.retune_latency is not None else \
            math.ceil(gain["riccati_s"] / self.model.prior.dt)
        if latency == 0:
            self._apply(gain)
        else:
            self.pending = (self.k + latency, gain)
        self.retunes += 1
        self.retune_s += time.perf_counter() - t0
        self.retune_latency_frames = latency

    def scalars(self) -> dict:
        return {"innovation_rms": self.innovation_rms}

    def summary(self) -> dict:
        out = self.model.summary()
        out.update({"riccati_s": self.riccati_s0, "riccati_cache_hit": self.cache_hit0,
                    "riccati_iterations": self.riccati_iterations, "model_noise": self.cfg.model_noise,
                    "kf_mode": self.cfg.mode, "retunes": self.retunes, "retune_s": self.retune_s,
                    "retune_latency_frames": self.retune_latency_frames})
        return out
