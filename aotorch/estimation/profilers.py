"""The profilers: what the laws are told about the turbulence, and when.

:class:`OracleProfiler` reads the simulator's schedule (a comparison baseline no real system has);
:class:`EstimatedProfiler` forms the pseudo-open-loop slopes from what a real system has and runs the estimators
(:mod:`aotorch.estimation.estimators`, :mod:`aotorch.estimation.layers`) under a rate limit. Both return a
:class:`aotorch.turbulence.TurbulenceParams` from ``observe`` when the law should hear of a change, else None.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ..arguments import integer, non_negative
from ..turbulence import TurbulenceParams, TurbulencePrior, TurbulenceSchedule
from .estimators import SlopeEstimate, TurbulenceEstimator
from .layers import LayerEstimate, LayerVelocityEstimator

__all__ = ["OracleProfiler", "EstimatedProfiler", "ProfilerEstimate"]


@dataclass(frozen=True)
class ProfilerEstimate:
    """The estimated profiler's latest estimate: the frame, the slope estimate (r0, noise, wind scale), the layer
    estimate (the last one made; None before the first or without ``layers``) and the change detector's restarts
    so far."""

    frame: int
    slopes: SlopeEstimate
    layers: LayerEstimate | None
    restarts: int


class OracleProfiler:
    """The comparison baseline: the true turbulence parameters of the simulator (r0, wind scale, WFS noise
    variance at each frame), read from its schedule. The only profiler that sees the simulator's truth; no real
    system has it.

    Parameters
    ----------
    schedule : the simulated turbulence (:class:`aotorch.turbulence.TurbulenceSchedule`); its initial parameters
        are those the laws were built for.
    """

    name = "oracle"
    last = None                  # no estimates: the truth

    def __init__(self, schedule: TurbulenceSchedule):
        self.schedule = schedule
        self.reset()

    def reset(self) -> None:
        self.sent, self.updates = self.schedule.initial, 0

    def observe(self, k: int, y: torch.Tensor, u_delayed: torch.Tensor) -> TurbulenceParams | None:
        """The parameters in force at frame k when they differ from those last reported (else None)."""
        params = self.schedule.at(k)
        if params == self.sent:
            return None
        self.sent, self.updates = params, self.updates + 1
        return params

    def summary(self) -> dict:
        last = self.sent
        return {"profiler": self.name, "profiler_updates": self.updates, "r0_estimate": last.r0,
                "wind_scale_estimate": last.wind_scale, "noise_variance_estimate": last.noise_variance}


class EstimatedProfiler:
    """Online turbulence identification from what a real system has: y_pol_k = y_k + M_int u_{k-2} (formed here
    from the slopes, the delayed command and the known plant), a :class:`TurbulenceEstimator`, optionally a
    :class:`LayerVelocityEstimator`, and a rate limit.

    Every ``interval`` frames after ``warmup`` frames it estimates (r0, wind scale, noise variance and, with the
    layer estimator, each layer's speed, direction and Cn2 fraction) and reports them to the law when one moved
    by more than ``tolerance`` from what it last reported (relative; for the layers
    :meth:`aotorch.turbulence.LayerProfile.distance`), so that the noise of the estimate does not make a KF
    re-solve every time. A change the estimator detects (its ``restart``) also resets the layer maps, and the
    layers last reported are kept until the maps hold enough frames again.

    Parameters
    ----------
    plant : the known plant (geometry, Fried model, DM, WFS model); never the atmosphere.
    prior : the configured turbulence (the values reported before the first estimate).
    estimator : the r0 / noise / wind scale estimator.
    layers : the per-layer velocity estimator, or None.
    interval, warmup : frames between estimates, frames before the first one.
    tolerance : relative change that is reported.
    """

    name = "estimated"
    NOISE_FLOOR = 1e-6           # rad^2: an estimated noise of 0 would make R singular

    def __init__(self, plant, prior: TurbulencePrior, estimator: TurbulenceEstimator,
                 layers: LayerVelocityEstimator | None, interval: int, warmup: int, tolerance: float):
        self.plant, self.prior, self.estimator, self.layers = plant, prior, estimator, layers
        self.interval, self.warmup = integer("interval", interval, 1), integer("warmup", warmup, 1)
        self.tolerance = non_negative("tolerance", tolerance)
        self.warmup = max(self.warmup, self.estimator.lags + 2)
        if self.layers is not None:
            self.warmup = max(self.warmup, self.layers.lags[-1] + 2)
        self.reset()

    def reset(self) -> None:
        self.estimator.reset()
        if self.layers is not None:
            self.layers.reset()
        self.sent = TurbulenceParams(self.prior.r0, 1.0, self.plant.noise_variance,
                                     None if self.layers is None else self.prior.layers)
        self.last, self.history, self.updates = None, [], 0

    def observe(self, k: int, y: torch.Tensor, u_delayed: torch.Tensor) -> TurbulenceParams | None:
        """Add frame k's POL slopes; every ``interval`` frames (one host sync) the estimate, reported when it moved."""
        y_pol = y + self.plant.dm_slopes(u_delayed)
        self.estimator.update(y_pol)
        if self.layers is not None:
            self.layers.update(y_pol)
        if k + 1 < self.warmup or (k + 1) % self.interval:
            return None
        est = self.estimator.estimate()
        params = TurbulenceParams(est.r0, est.wind_scale, max(est.noise_variance, self.NOISE_FLOOR))
        entry = {"frame": k, "r0": est.r0, "wind_scale": est.wind_scale, "noise_variance": est.noise_variance}
        if est.restarted:
            entry["restarted"] = True
        sent = self.sent
        moved = any(abs(getattr(params, key) / getattr(sent, key) - 1) > self.tolerance
                    for key in ("r0", "wind_scale", "noise_variance"))
        lay = None if self.last is None else self.last.layers
        if self.layers is not None:
            layers = sent.layers            # until the maps hold enough frames: the layers last reported
            if est.restarted:               # the maps mix both sides of the change: start them again
                self.layers.reset()
            elif self.layers.maps.frames > max(self.layers.lags):
                lay = self.layers.estimate(est.wind_scale)
                entry.update(layer_speeds=list(lay.speeds), layer_directions=list(lay.directions),
                             layer_fractions=list(lay.fractions))
                if lay.profile() is not None:   # no turbulence in the maps: keep the layers last reported
                    layers = lay.profile()
                    moved = moved or layers.distance(sent.layers) > self.tolerance
            params = dataclasses.replace(params, layers=layers)
        self.last = ProfilerEstimate(k, est, lay, self.estimator.restarts)
        self.history.append(entry)
        if not moved:
            return None
        self.sent, self.updates = params, self.updates + 1
        return params

    def summary(self) -> dict:
        last = self.last
        out = {"profiler": self.name, "profiler_updates": self.updates, "profiler_restarts": self.estimator.restarts,
               "r0_estimate": last and last.slopes.r0, "wind_scale_estimate": last and last.slopes.wind_scale,
               "noise_variance_estimate": last and last.slopes.noise_variance, "profiler_history": self.history}
        if self.layers is not None:
            lay = last and last.layers
            out.update(layer_speeds_estimate=lay and list(lay.speeds),
                       layer_directions_estimate=lay and list(lay.directions),
                       layer_fractions_estimate=lay and list(lay.fractions))
        return out
