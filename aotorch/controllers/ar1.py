"""The linear turbulence model shared by KF, ETKF and LETKF, its samplers, and pseudo-open-loop slopes.

State x_k = [phi_k; phi_{k-1}] on the valid actuators (n = 2 n_act), dynamics
    x_{k+1} = A1 x_k + v_k,   A1 = [[a I, 0], [I, 0]],   Cov v = blockdiag(Q, 0),
observation (pseudo-open-loop slopes of the two-frame-delay loop)
    y_pol_k = y_k + M_int u_{k-2} = [0 D] x_k + w_k,   w_k ~ N(0, sigma_w^2 I).
The driving noise Q (``controller.driving_noise``, see :class:`TurbulenceModel`) is either the paper's AR1 law
Q = (1 - a^2) Sigma_phi, Sigma_phi the Von Karman covariance between actuator positions (total r0), or the
frozen-flow increment law: the random walk whose ``horizon``-frame increments have the covariance of the
configured layers' frozen-flow increments. Both are stationary covariance functions of the actuator separation,
sampled exactly by circulant embedding; every law uses the same (a, Q) so that a loss against the KF measures
the ensemble approximation alone.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np
import torch

from ..atmosphere import fft_size, von_karman_covariance
from ..config import ConfigError, choice, number, require
from ..geometry import Geometry


CovarianceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def von_karman_fn(r0: float, L0: float) -> CovarianceFn:
    """c(dy, dx) = B_VK(|(dy, dx)|) (rad^2; separations in m): the covariance Sigma_phi of the phase."""
    return lambda dy, dx: von_karman_covariance(np.hypot(dy, dx), r0, L0)


def frozen_flow_increment_fn(r0: float, L0: float, speeds, directions_deg, fractions, dt: float, horizon: int,
                             wind_scale: float = 1.0) -> CovarianceFn:
    r"""Covariance function of the per-frame driving noise of the frozen-flow random walk (rad^2):

    .. math::
        Q(\Delta) = \frac{1}{N} \sum_l f_l \big[2 B(|\Delta|) - B(|\Delta - N s_l|) - B(|\Delta + N s_l|)\big],
        \qquad s_l = w\, v_l\, dt\, (\sin\theta_l, \cos\theta_l) \ \text{(row, col)},

    B the Von Karman covariance at the total r0, f_l the layers' Cn2 fractions, N = ``horizon`` (frames) and w the
    wind scale. For frozen flow phi_{k+N}(x) = sum_l sqrt(f_l) phi_l(x - N s_l), so N Q is exactly the covariance of
    the N-frame increment phi_{k+N} - phi_k (layers independent): a random walk driven by Q (a = 1) has the true
    N-frame increments (with a = 0.999 and N = 20 about 1 % fewer). Unlike (1 - a^2) Sigma_phi, whose spectrum is
    that of the phase (f^{-11/3}), its spectrum sum_l f_l 2 (1 - cos(2 pi N f.s_l)) W(f) / N puts the change where
    frozen flow puts it (high spatial frequencies move fastest).
    """
    layers = []
    for v, th, f in zip(speeds, directions_deg, fractions):
        t = math.radians(th)
        layers.append((f, horizon * wind_scale * v * dt * math.sin(t), horizon * wind_scale * v * dt * math.cos(t)))

    def fn(dy, dx):
        out = 2.0 * von_karman_covariance(np.hypot(dy, dx), r0, L0)
        q = np.zeros_like(out)
        for f, sy, sx in layers:
            q += f * (out - von_karman_covariance(np.hypot(dy - sy, dx - sx), r0, L0)
                      - von_karman_covariance(np.hypot(dy + sy, dx + sx), r0, L0))
        return q / horizon
    return fn


def torus_eigenvalues(T: int, pitch: float, fn: CovarianceFn) -> np.ndarray:
    """lambda = FFT2(c) [T, T] of the circulant embedding of c on a T x T torus (minimum-image separations)."""
    i = np.arange(T)
    i = pitch * np.where(i <= T // 2, i, i - T).astype(float)
    c = fn(i[:, None] + 0 * i[None, :], 0 * i[:, None] + i[None, :])
    c = 0.5 * (c + np.roll(np.flip(c, (0, 1)), 1, (0, 1)))        # c(-r) = c(r) exactly, also at T / 2
    return np.fft.fft2(c).real


def torus_size(n_side: int, pitch: float, L0: float, fn: CovarianceFn) -> tuple[int, np.ndarray]:
    """The smallest 5-smooth T >= max(2 n_side, 2.5 L0 / pitch) whose circulant embedding of c is non-negative
    (exact minimum-image separations for every actuator pair, no clipping; gives up after 4x and clips).
    Returns (T, eigenvalues lambda [T, T])."""
    need = max(2 * n_side, math.ceil(2.5 * L0 / pitch))
    T = fft_size(need)
    while True:
        lam = torus_eigenvalues(T, pitch, fn)
        if lam.min() >= -1e-12 * lam.max() or T >= 4 * need:
            return T, lam
        T = fft_size(T + 1)


class CirculantSampler:
    """Draws z ~ N(0, C) on the valid actuators, C_ij = c(x_i - x_j) a stationary covariance, by circulant
    embedding (Dietrich & Newsam 1997).

    On a T x T torus of pitch d the covariance c(minimum-image separation) is circulant with eigenvalues
    lambda = FFT2(c) (real, c even); e = FFT2(sqrt(lambda / T^2) (xi_1 + i xi_2)), xi iid N(0, 1), has real and
    imaginary parts that are two independent samples of covariance circ(c). Negative lambda (a too small torus)
    are clipped to 0 and :attr:`covariance` [n_act, n_act] is then the clipped embedding's covariance, computed
    exactly, never c silently.

    Cost per draw of m members: m T^2 / 2 normal draws and ceil(m/2) complex FFTs of T x T, about
    2.5 m T^2 log2(T^2) flop (40 m, T = 162, m = 197: 0.2 GFLOP), instead of 2 n_act^2 m = 10.6 GFLOP for a
    dense Cholesky factor.
    ``method="cholesky"`` draws L xi with L the Cholesky factor of :attr:`covariance` (same law, cheaper for
    small pupils: the FFT's cost is dominated by drawing T^2 normals per two members); ``auto`` takes Cholesky up
    to 1000 actuators (8 m, 16 m) and the FFT above (40 m).

    Args:
        geometry: actuator grid; fn: c(dy, dx) with separations in m (numpy, vectorised); L0 (m) sets the
        smallest torus; device, dtype of the samples; method: ``auto`` | ``fft`` | ``cholesky``; T: a torus
        size to use as is (None: :func:`torus_size`).
    """

    def __init__(self, geometry: Geometry, fn: CovarianceFn, L0: float, device, dtype, method: str = "auto",
                 T: int | None = None):
        if T is None:
            self.T, lam = torus_size(geometry.n_subaps + 1, geometry.pitch, L0, fn)
        else:
            self.T, lam = T, torus_eigenvalues(T, geometry.pitch, fn)
        self.clipped_fraction = float(np.clip(-lam, 0.0, None).sum() / max(np.abs(lam).sum(), np.finfo(float).tiny))
        lam = np.clip(lam, 0.0, None)
        self._c_emb = np.fft.ifft2(lam).real                       # covariance of the embedding (== c if lam >= 0)
        rc = self._rc = geometry.actuator_rc
        self._covariance = None
        self._sqrt_lam = torch.as_tensor(np.sqrt(lam / self.T ** 2), device=device,
                                         dtype=torch.float64 if dtype == torch.float64 else torch.float32)
        self._flat = torch.as_tensor(rc[:, 0] * self.T + rc[:, 1], device=device)
        self.device, self.dtype = torch.device(device), dtype
        n = geometry.n_actuators
        if method == "auto":      # measured on 2 CPU cores: Cholesky is faster up to 16 m (877 actuators)
            method = "cholesky" if n <= 1000 else "fft"
        if method not in ("fft", "cholesky"):
            raise ValueError(f"controller.sampler must be one of auto, fft, cholesky, got {method!r}")
        self.method = method
        if method == "cholesky":
            jitter = 1e-12 * float(self.covariance.diagonal().mean())
            eye = torch.eye(n, device=device, dtype=torch.float64)
            self._chol = torch.linalg.cholesky(self.covariance.double() + jitter * eye).to(dtype)

    @property
    def covariance(self) -> torch.Tensor:
        """The exact covariance of the draws between the actuators [n_act, n_act] (built on first use: the FFT
        draws do not need it, so a rebuilt sampler during a wind ramp costs one T x T FFT)."""
        if self._covariance is None:
            rc = self._rc
            dr = (rc[:, None, 0] - rc[None, :, 0]) % self.T
            dc = (rc[:, None, 1] - rc[None, :, 1]) % self.T
            self._covariance = torch.as_tensor(self._c_emb[dr, dc], device=self.device, dtype=self.dtype)
        return self._covariance

    def sample(self, m: int, generator: torch.Generator) -> torch.Tensor:
        """m independent draws of N(0, covariance) -> [n_act, m]."""
        if self.method == "cholesky":
            xi = torch.randn(self._chol.shape[0], m, generator=generator, device=self.device, dtype=self.dtype)
            return self._chol @ xi
        h = (m + 1) // 2
        xi = torch.randn(2, h, self.T, self.T, generator=generator, device=self.device, dtype=self._sqrt_lam.dtype)
        e = torch.fft.fft2(self._sqrt_lam * torch.complex(xi[0], xi[1]))
        fields = torch.cat([e.real, e.imag], dim=0).reshape(2 * h, -1)[:m]
        return fields[:, self._flat].T.to(self.dtype).contiguous()


class VonKarmanSampler(CirculantSampler):
    """:class:`CirculantSampler` of Sigma_phi, the Von Karman covariance B_VK(|x_i - x_j|) (r0, L0 in m)."""

    def __init__(self, geometry: Geometry, r0: float, L0: float, device, dtype, method: str = "auto"):
        super().__init__(geometry, von_karman_fn(r0, L0), L0, device, dtype, method)


def parse_ar1(cfg: Mapping[str, Any]) -> float:
    """controller.ar1: the AR1 coefficient a, in (0, 1)."""
    return number(cfg, "ar1", "controller", lo=0, hi=1, lo_open=True, hi_open=True)


DRIVING_NOISE = ("ar1", "frozen_flow")


def _from_model_group(key: str, read):
    """read() a controller field whose yaml default is ``model.<key>``; its ConfigError says so."""
    try:
        return read()
    except ConfigError as err:
        raise ConfigError(f"{err} (default: model.{key})") from None


class TurbulenceModel:
    """The model (a, Q) every Kalman-type law uses, and its update when the turbulence parameters change.

    ``controller.driving_noise``:

    * ``ar1`` (the paper's): Q = (1 - a^2) s Sigma_phi, so Cov phi = s Sigma_phi is stationary. A new r0 scales
      s = (r0 / r0_model)^(-5/3); a wind scale w maps a -> a^w (a = exp(-v dt / l) for frozen flow).
    * ``frozen_flow``: Q = s Q_N (:func:`frozen_flow_increment_fn`, N = ``controller.horizon`` frames, the
      configured layers' speeds, directions and fractions, wind scale w); a is kept (it only damps the random
      walk). The model knows the layers' velocities as it knows r0 and L0 (an ideal profiler).

    Attributes: a, scale, wind_scale (in force), ``sigma`` (sampler of Sigma_phi, for initial ensembles) and
    ``driving`` (sampler of Q / scale; Q itself is :meth:`driving_covariance`).
    """

    WIND_STEP = 0.01       # the frozen-flow Q follows the wind in steps of 1 % (a ramp rebuilds ~40, not 500, times)

    def __init__(self, system, cfg: Mapping[str, Any], device, dtype, method: str = "auto"):
        self.a0 = self.a = _from_model_group("ar1", lambda: parse_ar1(cfg))
        self.kind = _from_model_group("driving_noise",
                                      lambda: choice(cfg, "driving_noise", "controller", DRIVING_NOISE))
        self.horizon = _from_model_group("horizon", lambda: number(cfg, "horizon", "controller", int, lo=1))
        atm = system.config.atmosphere
        require(self.kind != "frozen_flow" or any(v * f > 0 for v, f in zip(atm.speeds, atm.fractions)),
                "model.driving_noise", "frozen_flow needs a moving layer (atmosphere.speeds > 0 with a fraction > 0); "
                "a static atmosphere has Q = 0: use model=ar1")
        self.atm, self.geometry = atm, system.geometry
        self.device, self.dtype, self.method = device, dtype, method
        self.r0_model = atm.r0
        self.sigma = VonKarmanSampler(system.geometry, atm.r0, atm.L0, device, dtype, method)
        self.scale, self.wind_scale = 1.0, 1.0
        self.driving = self.driving0 = self._driving_sampler(1.0)

    def _driving_sampler(self, wind_scale: float) -> CirculantSampler:
        if self.kind == "ar1":
            return self.sigma
        atm = self.atm
        fn = frozen_flow_increment_fn(atm.r0, atm.L0, atm.speeds, atm.directions, atm.fractions, atm.dt,
                                      self.horizon, wind_scale)
        return CirculantSampler(self.geometry, fn, atm.L0, self.device, self.dtype, self.method)

    def reset(self) -> bool:
        """Back to the model of the configured (initial) turbulence; True when that changed (a, Q)."""
        changed = (self.a, self.scale, self.wind_scale) != (self.a0, 1.0, 1.0)
        self.a, self.scale, self.wind_scale, self.driving = self.a0, 1.0, 1.0, self.driving0
        return changed

    @property
    def driving_factor(self) -> float:
        """Q = driving_factor * driving.covariance."""
        return self.scale * ((1.0 - self.a ** 2) if self.kind == "ar1" else 1.0)

    def driving_covariance(self) -> torch.Tensor:
        """Q [n_act, n_act] in force."""
        return self.driving_factor * self.driving.covariance

    def sample_driving(self, m: int, generator: torch.Generator) -> torch.Tensor:
        """V ~ N(0, Q) [n_act, m]."""
        return math.sqrt(self.driving_factor) * self.driving.sample(m, generator)

    def key(self) -> dict:
        """Everything Q and a depend on (for on-disk caches)."""
        atm = self.atm
        key = {"kind": self.kind, "a": self.a, "scale": self.scale, "r0": self.r0_model, "L0": atm.L0,
               "T": self.sigma.T}
        if self.kind == "frozen_flow":
            key.update(horizon=self.horizon, wind_scale=self.wind_scale, speeds=list(atm.speeds),
                       directions=list(atm.directions), fractions=list(atm.fractions), dt=atm.dt)
        return key

    def target(self, params: Mapping[str, float]) -> tuple[float, float, float]:
        """(a, scale, wind_scale) of the model for turbulence parameters {r0, wind_scale}."""
        scale = (params["r0"] / self.r0_model) ** (-5.0 / 3.0)
        w = max(params["wind_scale"], 1e-6)
        if self.kind == "frozen_flow":
            return self.a0, scale, w
        a = self.a0 ** w
        require(0.0 < a < 1.0, "controller.ar1", f"the wind change gives a = {a}, outside (0, 1)")
        return a, scale, w

    def moved(self, params: Mapping[str, float], tolerance: float) -> bool:
        """True when r0^(-5/3) or the decorrelation rate (1 - a for ar1, the wind scale for frozen_flow) moved
        by more than ``tolerance`` (relative) from the model in force."""
        a, scale, w = self.target(params)
        rate = (1 - a) / (1 - self.a) if self.kind == "ar1" else w / self.wind_scale
        return abs(scale / self.scale - 1) > tolerance or abs(rate - 1) > tolerance

    def update(self, params: Mapping[str, float]) -> None:
        """Put the model for ``params`` in force. frozen_flow: a new Q sampler once the wind moved by more than
        WIND_STEP (relative) from the one in force (``wind_scale`` is the wind of the Q in force)."""
        a, scale, w = self.target(params)
        if self.kind == "frozen_flow":
            if w == 1.0:
                self.driving, self.wind_scale = self.driving0, 1.0
            elif abs(w / self.wind_scale - 1) > self.WIND_STEP:
                self.driving, self.wind_scale = self._driving_sampler(w), w
        else:
            self.wind_scale = w
        self.a, self.scale = a, scale

    def summary(self) -> dict:
        return {"ar1": self.a0, "driving_noise": self.kind, "horizon": self.horizon,
                "sampler_clipped_fraction": max(self.sigma.clipped_fraction, self.driving.clipped_fraction)}
