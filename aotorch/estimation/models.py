"""The linear turbulence model shared by the KF, the ETKF and the LETKF: (a, Q) and its exact samplers.

State x_k = [phi_k; phi_{k-1}] on the valid actuators (n = 2 n_act), dynamics
    x_{k+1} = A1 x_k + v_k,   A1 = [[a I, 0], [I, 0]],   Cov v = blockdiag(Q, 0),
observation (pseudo-open-loop slopes of the two-frame-delay loop)
    y_pol_k = y_k + M_int u_{k-2} = [0 D] x_k + w_k,   w_k ~ N(0, sigma_w^2 I).

Two driving-noise laws, one class each behind the interface of :class:`TurbulenceModel`:

* :class:`AR1Model` (the paper's): Q = (1 - a^2) s Sigma_phi, Sigma_phi the Von Karman covariance between the
  actuator positions (total r0), so Cov phi = s Sigma_phi is stationary.
* :class:`FrozenFlowModel`: Q = s Q_N, the covariance of the configured layers' N-frame frozen-flow increments
  divided by N (:func:`frozen_flow_increment_fn`): a random walk whose N-frame increments are those of frozen flow.

Both Q are stationary covariance functions of the actuator separation, sampled exactly by circulant embedding
(:mod:`aotorch.estimation.samplers`). The app builds one model per run (:func:`build_model`) and hands it to every
Kalman-type law, so a loss against the KF measures the ensemble approximation alone.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from ..arguments import ArgumentError
from ..geometry import Geometry
from ..turbulence import LayerProfile, TurbulenceParams, TurbulencePrior, von_karman_covariance
from .layered import LayeredModel
from .samplers import CirculantSampler, CovarianceFn

DRIVING_NOISE = ("ar1", "frozen_flow", "layered")


@dataclass(frozen=True)
class ModelState:
    """Everything (a, Q) depend on: the kind, the configured a0 and horizon N, the prior, the torus T of the
    Sigma_phi sampler, and the state in force (a, r0 scale s, wind scale w). Cache keys hash this object."""

    kind: str
    a0: float
    horizon: int
    prior: TurbulencePrior
    T: int
    a: float
    scale: float = 1.0
    wind_scale: float = 1.0


def von_karman_fn(r0: float, L0: float) -> CovarianceFn:
    """c(dy, dx) = B_VK(|(dy, dx)|) (rad^2; separations in m): the covariance Sigma_phi of the phase."""
    return lambda dy, dx: von_karman_covariance(np.hypot(dy, dx), r0, L0)


def frozen_flow_increment_fn(r0: float, L0: float, layers: LayerProfile, dt: float, horizon: int,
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
    shifts = []
    for v, th, f in layers.rows():
        t = math.radians(th)
        shifts.append((f, horizon * wind_scale * v * dt * math.sin(t), horizon * wind_scale * v * dt * math.cos(t)))

    def fn(dy, dx):
        out = 2.0 * von_karman_covariance(np.hypot(dy, dx), r0, L0)
        q = np.zeros_like(out)
        for f, sy, sx in shifts:
            q += f * (out - von_karman_covariance(np.hypot(dy - sy, dx - sx), r0, L0)
                      - von_karman_covariance(np.hypot(dy + sy, dx + sx), r0, L0))
        return q / horizon
    return fn


class TurbulenceModel:
    """(a, Q) of the Kalman-type laws and its update when the turbulence parameters change.

    A new r0 scales Q by s = (r0 / r0_prior)^(-5/3) (Sigma_phi scales exactly so at fixed L0); what a wind scale
    w does is the subclass's. Attributes: ``a`` (in force), ``scale`` s, ``wind_scale`` w (of the Q in force),
    ``sigma`` (sampler of Sigma_phi at the prior r0, for initial ensembles), ``driving`` (sampler of Q / factor).

    Parameters
    ----------
    geometry : actuator grid.
    prior : the configured turbulence.
    ar1 : the AR1 coefficient a0, in (0, 1).
    horizon : N (frames, >= 1), used by the frozen-flow law.
    device, dtype : of the samples.
    method : sampler method (``auto`` | ``fft`` | ``cholesky``, see
        :class:`aotorch.estimation.samplers.CirculantSampler`).
    """

    kind = "base"

    def __init__(self, geometry: Geometry, prior: TurbulencePrior, ar1: float, horizon: int, device, dtype,
                 method: str = "auto"):
        if not 0.0 < ar1 < 1.0:
            raise ArgumentError("ar1", f"must be in (0, 1), got {ar1}")
        if horizon < 1:
            raise ArgumentError("horizon", f"must be >= 1, got {horizon}")
        self.geometry, self.prior, self.a0, self.horizon = geometry, prior, float(ar1), int(horizon)
        self.device, self.dtype, self.method = device, dtype, method
        self.sigma = CirculantSampler(geometry, von_karman_fn(prior.r0, prior.L0), prior.L0, device, dtype, method)
        self.a, self.scale, self.wind_scale = self.a0, 1.0, 1.0
        self.layers: LayerProfile | None = None        # the layers in force when a profiler gave them
        self.driving = self.driving0 = self._driving_sampler(1.0)

    def _driving_sampler(self, wind_scale: float, layers: LayerProfile | None = None) -> CirculantSampler:
        raise NotImplementedError

    @property
    def driving_factor(self) -> float:
        """Q = driving_factor * driving.covariance()."""
        raise NotImplementedError

    def target(self, params: TurbulenceParams) -> tuple[float, float, float]:
        """(a, scale, wind_scale) of the model for the turbulence parameters (their r0 and wind scale)."""
        raise NotImplementedError

    def rate_change(self, a: float, w: float) -> float:
        """Relative change of the decorrelation rate the model would see for a target (a, w) (1 = none)."""
        raise NotImplementedError

    def state(self) -> ModelState:
        """The model in force, as a hashable description (for caches). With estimated layers in force (frozen
        flow) the prior's speeds, directions and fractions are replaced by them (and w = 1), so a model of the
        configured layers keeps its key."""
        prior = self.prior
        if self.layers is not None:
            prior = dataclasses.replace(prior, layers=self.layers)
        return ModelState(self.kind, self.a0, self.horizon, prior, self.sigma.T, self.a, self.scale,
                          self.wind_scale)

    def reset(self) -> bool:
        """Back to the model of the configured (initial) turbulence; True when that changed (a, Q)."""
        changed = (self.a, self.scale, self.wind_scale) != (self.a0, 1.0, 1.0) or self.layers is not None
        self.a, self.scale, self.wind_scale, self.driving = self.a0, 1.0, 1.0, self.driving0
        self.layers = None
        return changed

    def driving_covariance(self) -> torch.Tensor:
        """Q [n_act, n_act] in force (float64, CPU)."""
        return self.driving_factor * self.driving.covariance()

    def sample_driving(self, m: int, generator: torch.Generator) -> torch.Tensor:
        """V ~ N(0, Q) [n_act, m]."""
        return self.driving.sample(m, generator, math.sqrt(self.driving_factor))

    def _scale(self, params: TurbulenceParams) -> tuple[float, float]:
        return (params.r0 / self.prior.r0) ** (-5.0 / 3.0), max(params.wind_scale, 1e-6)

    def moved(self, params: TurbulenceParams, tolerance: float) -> bool:
        """True when r0^(-5/3) or the decorrelation rate moved by more than ``tolerance`` (relative) from the
        model in force."""
        a, scale, w = self.target(params)
        return abs(scale / self.scale - 1) > tolerance or abs(self.rate_change(a, w) - 1) > tolerance

    def update(self, params: TurbulenceParams) -> None:
        """Put the model for ``params`` in force."""
        raise NotImplementedError

    def summary(self) -> dict:
        return {"ar1": self.a0, "driving_noise": self.kind, "horizon": self.horizon,
                "sampler_clipped_fraction": max(self.sigma.clipped_fraction, self.driving.clipped_fraction)}


class AR1Model(TurbulenceModel):
    """The paper's AR1 law: Q = (1 - a^2) s Sigma_phi; a wind scale w maps a -> a0^w (a = exp(-v dt / l) for a
    frozen-flow decorrelation length l). Per-layer velocities (``params.layers``) have no place in it: it
    follows the wind scale alone."""

    kind = "ar1"

    def _driving_sampler(self, wind_scale: float, layers: LayerProfile | None = None) -> CirculantSampler:
        return self.sigma

    @property
    def driving_factor(self) -> float:
        return self.scale * (1.0 - self.a ** 2)

    def target(self, params):
        scale, w = self._scale(params)
        a = self.a0 ** w
        if not 0.0 < a < 1.0:
            raise ArgumentError("wind_scale", f"{w} gives a = {a}, outside (0, 1)")
        return a, scale, w

    def rate_change(self, a, w):
        return (1 - a) / (1 - self.a)

    def update(self, params):
        self.a, self.scale, self.wind_scale = self.target(params)


class FrozenFlowModel(TurbulenceModel):
    """Q = s Q_N (:func:`frozen_flow_increment_fn`, N = ``horizon`` frames, the prior's layer velocities times the
    wind scale w); a = a0 is kept (it only damps the random walk). Q follows the wind in steps of ``WIND_STEP``
    (relative), so a ramp rebuilds the sampler about 40 times, not once per frame. Estimated layers
    (``params.layers``, from ``profiler.layers=true``) replace the prior's layers in Q_N (with w = 1); they move
    the model when their :meth:`~aotorch.turbulence.LayerProfile.distance` from the layers in force exceeds
    ``WIND_STEP``.

    .. note:: The model knows the layers' velocities as it knows r0 and L0 (from the prior or a profiler); it
       is a random walk, not a predictor of the flow (a shift operator in A1 would be)."""

    kind = "frozen_flow"
    WIND_STEP = 0.01

    def __init__(self, geometry, prior, ar1, horizon, device, dtype, method="auto"):
        if not prior.layers.moving:
            raise ArgumentError("driving_noise", "frozen_flow needs a moving layer (a static atmosphere has Q = 0)")
        super().__init__(geometry, prior, ar1, horizon, device, dtype, method)

    def _driving_sampler(self, wind_scale: float, layers: LayerProfile | None = None) -> CirculantSampler:
        p = self.prior
        fn = frozen_flow_increment_fn(p.r0, p.L0, layers if layers is not None else p.layers, p.dt, self.horizon,
                                      wind_scale)
        return CirculantSampler(self.geometry, fn, p.L0, self.device, self.dtype, self.method)

    @property
    def driving_factor(self) -> float:
        return self.scale

    def target(self, params):
        scale, w = self._scale(params)
        return self.a0, scale, w

    def rate_change(self, a, w):
        return w / self.wind_scale

    def profile(self) -> LayerProfile:
        """The layers in force: the estimated ones, or the prior's at the wind scale."""
        return self.layers if self.layers is not None else self.prior.layers.scaled(self.wind_scale)

    def moved(self, params, tolerance):
        if params.layers is None:
            return super().moved(params, tolerance)
        a, scale, w = self.target(params)
        return abs(scale / self.scale - 1) > tolerance or params.layers.distance(self.profile()) > tolerance

    def update(self, params):
        a, scale, w = self.target(params)
        layers = params.layers
        if layers is not None:
            # the estimated layers replace the prior's (w = 1 relative to them); rebuilt in WIND_STEP steps
            if self.layers is None or layers.distance(self.profile()) > self.WIND_STEP:
                self.layers = layers
                self.driving, self.wind_scale = self._driving_sampler(1.0, self.layers), 1.0
        elif self.layers is not None or (w != 1.0 and abs(w / self.wind_scale - 1) > self.WIND_STEP):
            self.layers = None
            self.driving, self.wind_scale = (self.driving0, 1.0) if w == 1.0 else (self._driving_sampler(w), w)
        elif w == 1.0:
            self.driving, self.wind_scale = self.driving0, 1.0
        self.a, self.scale = a, scale


MODELS: dict[str, type[TurbulenceModel]] = {"ar1": AR1Model, "frozen_flow": FrozenFlowModel}


def build_model(driving_noise: str, geometry: Geometry, prior: TurbulencePrior, ar1: float, horizon: int, device,
                dtype, sampler: str = "auto", *, oversample: int = 2, margin: int = 2,
                boiling: float = 0.0, refine: int | None = None) -> TurbulenceModel | LayeredModel:
    """The model ``driving_noise`` (``ar1`` | ``frozen_flow`` | ``layered``) for ``prior`` on ``geometry``;
    ``oversample``, ``margin``, ``boiling`` and ``refine`` are the layered model's (:class:`LayeredModel`),
    ``ar1`` and ``horizon`` the random walks'."""
    if driving_noise == "layered":
        return LayeredModel(geometry, prior, oversample, margin, boiling, device, dtype, sampler, refine)
    if driving_noise not in MODELS:
        raise ArgumentError("driving_noise", f"must be one of {', '.join(DRIVING_NOISE)}, got {driving_noise!r}")
    return MODELS[driving_noise](geometry, prior, ar1, horizon, device, dtype, sampler)


__all__ = ["ModelState", "TurbulenceModel", "AR1Model", "FrozenFlowModel", "build_model",
           "von_karman_fn", "frozen_flow_increment_fn", "DRIVING_NOISE"]
