r"""Turbulence profiling from pseudo-open-loop slopes: the WFS noise variance, r0, the wind speed scale and,
optionally, each layer's velocity and Cn2 fraction (:class:`aotorch.estimation.layers.LayerVelocityEstimator`).

A real AO system does not know the turbulence; it sees the pseudo-open-loop (POL) slopes

    y_pol_k = y_k + M_int u_{k-2} = D phi_{k-1} + w_k    [p],   w_k ~ N(0, sigma_w^2 I), white in space and time,

the plant (geometry, the Fried model D) and its configured priors: the outer scale L0 and the layer profile
(speeds v_l, directions theta_l, Cn2 fractions f_l, frame period dt). From these alone it estimates r0 (at fixed
L0), sigma_w^2 and a wind scale w (the layers move at w v_l). Frozen flow of independent Von Karman layers gives
every lagged slope covariance as r0^(-5/3) times a function known from the geometry and the profile, so each
estimate is a small 1-D problem on a few running moments:

    C_c(tau) = <(F_c y_pol_k)_r (F_c y_pol_{k-tau})_r>  =  r0^(-5/3) M_c(w tau) + sigma_w^2 nu_c [tau = 0],
    M_c(u)   = sum_l f_l (1/n_c) sum_r sum_{j,j'} G_rj G_rj' B_1(|x_j - x_j' + u v_l dt (cos theta_l, sin theta_l)|),

with G = F_c D [n_c, n_act], x_j the actuator positions, B_1 the Von Karman covariance at r0 = 1 m and the
configured L0 (so that B scales exactly as r0^(-5/3)), nu_c = (1/n_c) sum_r |F_c,r|^2 and <.> the exponentially
forgotten mean over frames and over the channel's n_c rows. Two channels c: the slopes themselves (F = I, nu = 1)
and the differences of the slopes of horizontally or vertically neighbouring subapertures (x and y components,
nu = 2; the differential image motion of a DIMM). The differences carry the same information on r0 with about half
the sampling error: the slope variance is spread over all spatial scales (spectrum f^(-5/3)), and the scales of the
pupil, which the wind renews only slowly, make up about half of it; the differences suppress them.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from numbers import Real

import numpy as np
import scipy.optimize
import scipy.sparse
import torch

from ..arguments import ArgumentError, integer, non_negative
from ..geometry import Geometry
from ..turbulence import TurbulencePrior, von_karman_covariance
from ..wfs import FriedModel
from .statistics import DIFFERENCES, SLOPES, SlopeStatistics, neighbour_differences

__all__ = ["TurbulenceEstimator", "SlopeEstimate", "DEFAULT_WINDOW"]

DEFAULT_WINDOW = 500                 # frames (1 s at 500 Hz); lambda = 1 - 1 / window


@dataclass(frozen=True)
class SlopeEstimate:
    """What :meth:`TurbulenceEstimator.estimate` finds: r0 (m), the WFS noise variance (rad^2 per slope), the wind
    scale, r0_trace (m, the slopes channel's check), the frames of the long window (before a restart) and whether
    this call detected a change (``restarted``)."""

    r0: float
    noise_variance: float
    wind_scale: float
    r0_trace: float
    frames: int
    restarted: bool = False


class TurbulenceEstimator:
    r"""Estimates r0, the WFS noise variance and the wind scale from POL slopes alone (no atmosphere object).

    With the channel moments C_c(tau) of :class:`SlopeStatistics` (the slopes s and their neighbour differences
    Delta, see the module docstring) and the models M_c(u) precomputed from the geometry and the priors:

    1. Turbulent lag-0 moment, extrapolated from the noise-free lags 1, 2, 3 by the local power law
       C(0) - C(tau) = a tau^beta:

           C^t(0) = C(1) + (C(1) - C(2)) / (2^beta - 1),
           (C(1) - C(2)) / (C(2) - C(3)) = (2^beta - 1) / (3^beta - 2^beta),

       beta clipped to [1, 2]. beta = 5/3 for point phase differences of a Kolmogorov phase (Fried slopes,
       v tau dt << d); beta = 2 where the phase is smooth on the scale of the shift (a real, subaperture-averaging
       Shack-Hartmann; a simulated phase below its grid scale); the data choose. A straight line through lags 1, 2
       (beta = 1) would over-estimate C^t(0) by (2^beta - 2) (C(0) - C(1)) = 0.59 D_s(1) for beta = 5/3, D_s(1) the
       lag-1 temporal structure function of the slopes; a fixed beta = 2 on a 5/3 law would under-estimate it by
       0.14 D_s(1) (0.18 D_s(1) on the model curve of the paper's profile).
    2. Noise variance: sigma_w^2 = (C_Delta(0) - C^t_Delta(0)) / nu_Delta (white noise adds to lag 0 only),
       clipped at 0.
    3. Wind scale: the r0-free, noise-free ratio of two lags tau_a = round(L / 3) and tau_b = L,

           C_Delta(tau_b) / C_Delta(tau_a) = M_Delta(w tau_b) / M_Delta(w tau_a),

       solved for w in ``wind_range`` (the first crossing of the model ratio, which falls from 1 as w grows);
       an observed ratio outside the model's range gives the nearest end of ``wind_range``.
    4. r0 (L0 fixed): the noise-free lag-tau_a covariance against its Von Karman model (F D Sigma_phi(r0, shift)
       D^T F^T scales exactly as r0^(-5/3)),

           r0 = (C_Delta(tau_a) / M_Delta(w tau_a))^(-3/5);

       at a shift of tau_a frames the model's smallest scales (which a simulated or real phase never quite follows)
       have decorrelated, and the wind enters weakly (M_Delta(w tau_a) / M_Delta(0) = 0.91 for the paper's profile).
       ``r0_trace`` = (C^t_s(0) / M_s(0))^(-3/5), the trace of D Sigma_phi D^T from the slopes channel at lag 0:
       about twice the sampling error (the slowly renewed pupil-scale modes), kept as a check of the low orders
       (tip-tilt vibrations raise it and leave the differences alone).

    Parameters
    ----------
    geometry : the system geometry.
    fried : its Fried model D (the slopes' device and dtype are its own).
    prior : the configured turbulence: the outer scale L0 (m), the layers and the frame period dt (s).
    window : forgetting time in frames, lambda = 1 - 1 / window (math.inf: no forgetting).
    lags : L, the largest lag kept (frames, >= 3). None: the round(0.55 tau_c) of the configured profile,
        tau_c = d / (v_bar dt) the frames the wind takes to cross a subaperture d,
        v_bar = (sum_l f_l v_l^(5/3))^(3/5).
    wind_range : (low, high) of the wind scale solution, 0 < low < 1 < high.
    restart : change detection, a relative threshold > 0 (0: off). A second set of moments with the short
        forgetting time ``restart_window`` runs beside the first; when its estimate of r0, the wind scale or the
        noise variance differs from the long window's by more than ``restart`` (relative), the turbulence has
        changed: both windows forget every frame (:meth:`SlopeStatistics.reset`; the short one too, or its frames
        from before the change would set off another restart) and this estimate is the short window's. A
        forgetting window of W frames follows a step with a lag of about W frames (docs/profiler.md); after a
        restart the next estimates average only frames after the change. Its cost: O(p L) more work per frame.
    restart_window : forgetting time of the short window (frames, >= 1; checked with ``restart`` > 0); None:
        window / 5.

    Raises
    ------
    ArgumentError naming the argument, for an invalid argument.

    .. note::
        The estimates assume frozen flow of the configured layers up to one common speed scale: a layer profile
        that is wrong in its relative speeds, directions or fractions biases w. r0 depends on the profile only
        through M_Delta(w tau_a), 9 % below M_Delta(0) for the paper's profile, and sigma_w^2 not at all (the
        extrapolation is fitted to the data).
    """

    def __init__(self, geometry: Geometry, fried: FriedModel, prior: TurbulencePrior, window: float = DEFAULT_WINDOW,
                 lags: int | None = None, wind_range: tuple[float, float] = (0.05, 5.0), restart: float = 0.0,
                 restart_window: float | None = None):
        if not isinstance(geometry, Geometry):
            raise ValueError(f"geometry must be a Geometry, got {type(geometry).__name__}")
        if not isinstance(fried, FriedModel) or fried.shape != (geometry.n_slopes, geometry.n_actuators):
            shape = (geometry.n_slopes, geometry.n_actuators)
            raise ValueError(f"fried must be the FriedModel of geometry (shape {shape}), got {fried!r}")
        if not isinstance(prior, TurbulencePrior):
            raise ArgumentError("prior", f"must be a TurbulencePrior, got {type(prior).__name__}")
        self.L0, self.dt, self.layers = prior.L0, prior.dt, prior.layers
        if not isinstance(window, Real) or isinstance(window, bool) or math.isnan(window) or window < 1:
            raise ArgumentError("window", f"must be a number of frames >= 1 (math.inf: no forgetting), got {window!r}")
        low, high = _wind_range(wind_range)
        self.wind_range = (low, high)
        v_bar = self.layers.v_bar
        if lags is None:
            if v_bar == 0:
                raise ArgumentError("lags", "must be given for a static profile (all speeds 0: no crossing time)")
            lags = max(3, round(0.55 * geometry.pitch / (v_bar * self.dt)))
        self.lags = integer("lags", lags, 3)
        self.wind_lags = (max(1, round(self.lags / 3)), self.lags)
        self.window = float(window)
        first, second = neighbour_differences(geometry)
        self.statistics = SlopeStatistics(geometry.n_slopes, first, second, self.lags, 1.0 - 1.0 / self.window,
                                          fried.device, fried.dtype)
        self.restart = non_negative("restart", restart)
        self.restart_window, self.short = None, None       # the short window and its moments (change detection)
        if self.restart > 0:
            if restart_window is None:
                restart_window = self.window / 5
            if not isinstance(restart_window, Real) or isinstance(restart_window, bool) \
                    or not 1 <= restart_window < math.inf:
                raise ArgumentError("restart_window", f"must be a finite number of frames >= 1, got {restart_window!r}")
            self.restart_window = float(restart_window)
            self.short = SlopeStatistics(geometry.n_slopes, first, second, self.lags, 1.0 - 1.0 / self.restart_window,
                                         fried.device, fried.dtype)
        self.restarts, self._held = 0, None
        d = _sparse_rows(fried)
        diff = scipy.sparse.csr_matrix((np.r_[np.ones(first.size), -np.ones(first.size)],
                                        (np.r_[np.arange(first.size), np.arange(first.size)], np.r_[first, second])),
                                       shape=(first.size, geometry.n_slopes))
        self._terms = [_separation_terms(g, geometry) for g in (d, diff @ d)]            # per channel
        self._noise_gain = float(diff.multiply(diff).sum() / first.size)                # nu_Delta = 2
        step = [(w * self.dt * math.cos(math.radians(t)), w * self.dt * math.sin(math.radians(t)))
                for w, t in zip(self.layers.speeds, self.layers.directions)]
        self._steps = np.array(step)                                                      # [layers, 2] m / frame

    def reset(self) -> None:
        """Forget every frame."""
        self.statistics.reset()
        if self.short is not None:
            self.short.reset()
        self.restarts, self._held = 0, None

    def update(self, y_pol: torch.Tensor) -> None:
        """Add one frame of POL slopes y_pol [p] (the device and dtype of ``fried``); no host synchronisation."""
        self.statistics.update(y_pol)
        if self.short is not None:
            self.short.update(y_pol)

    def model(self, channel: int, u) -> np.ndarray:
        """M_c(u) (rad^2 at r0 = 1 m): the model lag covariance of channel SLOPES | DIFFERENCES at u frames of the
        configured (w = 1) flow; u [k] -> [k] (numpy float64)."""
        offsets, weights = self._terms[channel]
        u = np.asarray(u, dtype=float).reshape(-1)
        out = np.zeros(u.shape)
        for step, f in zip(self._steps, self.layers.fractions):
            shifted = offsets[None, :, :] + u[:, None, None] * step[None, None, :]         # [k, T, 2]
            out += f * (von_karman_covariance(np.hypot(shifted[..., 0], shifted[..., 1]), 1.0, self.L0) @ weights)
        return out

    def estimate(self) -> SlopeEstimate:
        """The estimates from the frames since the last reset (needs more than ``lags`` frames; host sync).

        With ``restart`` > 0 the long window's estimate is compared with the short window's first (see the class
        doc): on a change both windows are reset and the short window's estimate is returned, and returned again
        until the windows hold more than ``lags`` frames.

        Returns a :class:`SlopeEstimate`.
        """
        if self.statistics.frames <= self.lags and self._held is not None:
            return self._held                              # just restarted: the estimate of the restart holds
        long = self._estimate(self.statistics.moments())
        if self.short is None:
            return long
        short = self._estimate(self.short.moments())
        if any(abs(getattr(short, key) / getattr(long, key) - 1) > self.restart
               for key in ("r0", "wind_scale", "noise_variance")
               if getattr(long, key) > 0 and math.isfinite(getattr(long, key))):
            self.statistics.reset()                        # both windows forget the frames before the change, so
            self.short.reset()                             # that they compare frames after it from now on
            self.restarts += 1
            self._held = dataclasses.replace(short, frames=long.frames)
            return dataclasses.replace(self._held, restarted=True)
        return long

    def _estimate(self, c: np.ndarray) -> SlopeEstimate:
        """The estimates from the channel moments c [2, L+1] of a :class:`SlopeStatistics` (steps 1-4 above)."""
        a, b = self.wind_lags
        wind = self._wind_scale(c[DIFFERENCES, b] / c[DIFFERENCES, a])
        noise = (c[DIFFERENCES, 0] - _turbulent_lag0(c[DIFFERENCES])) / self._noise_gain
        return SlopeEstimate(r0=_r0(c[DIFFERENCES, a], self.model(DIFFERENCES, [wind * a])[0]),
                             noise_variance=max(0.0, float(noise)), wind_scale=wind,
                             r0_trace=_r0(_turbulent_lag0(c[SLOPES]), self.model(SLOPES, [0.0])[0]),
                             frames=self.statistics.frames)

    def _wind_scale(self, ratio: float) -> float:
        """w with M_Delta(w tau_b) / M_Delta(w tau_a) = ratio: the first crossing on a log grid, then Brent."""
        a, b = self.wind_lags
        low, high = self.wind_range

        def model_ratio(w):
            m = self.model(DIFFERENCES, np.atleast_1d(w)[:, None] * np.array([a, b]))
            return m[1::2] / m[0::2]

        grid = np.geomspace(low, high, 200)
        below = np.flatnonzero(model_ratio(grid) <= ratio)
        if below.size == 0:
            return high
        if below[0] == 0:
            return low
        lo, hi = grid[below[0] - 1], grid[below[0]]
        return float(scipy.optimize.brentq(lambda w: model_ratio(w)[0] - ratio, lo, hi, xtol=1e-10))


def _turbulent_lag0(c: np.ndarray) -> float:
    """C^t(0) = C(1) + (C(1) - C(2)) / (2^beta - 1), beta in [1, 2] from the lags 1, 2, 3 (see the class doc)."""
    d12, d23 = c[1] - c[2], c[2] - c[3]
    if d12 <= 0:                                         # no measurable decorrelation: nothing to extrapolate
        return float(c[1])

    def shape(beta):                                     # (2^b - 1) / (3^b - 2^b): 1 at b = 1, 0.6 at b = 2
        return (2 ** beta - 1) / (3 ** beta - 2 ** beta)

    ratio = d12 / d23 if d23 > 0 else math.inf
    if ratio >= shape(1.0):
        beta = 1.0
    elif ratio <= shape(2.0):
        beta = 2.0
    else:
        beta = scipy.optimize.brentq(lambda b: shape(b) - ratio, 1.0, 2.0, xtol=1e-12)
    return float(c[1] + d12 / (2 ** beta - 1))


def _r0(covariance: float, model: float) -> float:
    """r0 = (C / M)^(-3/5) (m) from a noise-free covariance and its r0 = 1 model; inf without turbulence."""
    return float((covariance / model) ** -0.6) if covariance > 0 and model > 0 else math.inf


def _sparse_rows(fried: FriedModel, chunk: int = 256) -> scipy.sparse.csr_matrix:
    """D [p, n_act] as a scipy CSR matrix, from ``fried.apply`` on identity columns (no dense D at 40 m)."""
    n = fried.shape[1]
    blocks = []
    for start in range(0, n, chunk):
        cols = torch.arange(start, min(start + chunk, n), device=fried.device)
        probe = torch.zeros(n, cols.numel(), device=fried.device, dtype=torch.float64)
        probe[cols, torch.arange(cols.numel(), device=fried.device)] = 1
        blocks.append(scipy.sparse.csr_matrix(fried.apply(probe).cpu().numpy()))
    return scipy.sparse.hstack(blocks).tocsr()


def _separation_terms(g: scipy.sparse.spmatrix, geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """(offsets [T, 2] in m as (x, y), weights [T]) with (1/n_rows) sum_r sum_{j,j'} G_rj G_rj' B(x_j - x_j' + s)
    = sum_t weights_t B(|offsets_t + s|): G^T G grouped by the actuator-grid offset of (j, j')."""
    gram = (g.T @ g).tocoo()
    rc = geometry.actuator_rc
    drc = rc[gram.row] - rc[gram.col]                                            # [nnz, 2] (row, col) offsets
    unique, inverse = np.unique(drc, axis=0, return_inverse=True)
    weights = np.bincount(inverse.reshape(-1), gram.data) / g.shape[0]
    return unique[:, ::-1] * geometry.pitch, weights


def _wind_range(wind_range) -> tuple[float, float]:
    try:
        low, high = (float(x) for x in wind_range)
    except (TypeError, ValueError):
        raise ArgumentError("wind_range", f"must be a pair (low, high), got {wind_range!r}") from None
    if not (0 < low < 1 < high < math.inf):
        raise ArgumentError("wind_range", f"must satisfy 0 < low < 1 < high < inf, got {wind_range!r}")
    return low, high
