r"""Turbulence profiling from pseudo-open-loop slopes: the WFS noise variance, r0, the wind speed scale and,
optionally, each layer's velocity and Cn2 fraction (:class:`LayerVelocityEstimator`, below).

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

import math
from numbers import Real

import numpy as np
import scipy.ndimage
import scipy.optimize
import scipy.sparse
import torch

from .arguments import integer, non_negative, positive
from .atmosphere import von_karman_covariance
from .geometry import Geometry
from .turbulence_model import layer_change
from .wfs import FRIED_CORNERS, FRIED_WEIGHTS_X, FRIED_WEIGHTS_Y, FriedModel

__all__ = ["neighbour_differences", "SlopeStatistics", "TurbulenceEstimator", "difference_kernels",
           "LaggedDifferenceMaps", "LayerVelocityEstimator", "OracleProfiler", "EstimatedProfiler"]

SLOPES, DIFFERENCES = 0, 1           # channel rows of SlopeStatistics.moments()
DEFAULT_WINDOW = 500                 # frames (1 s at 500 Hz); lambda = 1 - 1 / window


def neighbour_differences(geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """Slope index pairs (first, second) [q] of the neighbour-difference channel z = y[first] - y[second].

    For every pair of valid subapertures (i, i') adjacent along x, then along y (row-major order of i): the x-slope
    pair (i, i') and then, after all x pairs, the y-slope pairs (i + n_sub, i' + n_sub), n_sub the number of valid
    subapertures; q = 2 x the number of adjacent pairs.
    """
    valid = geometry.valid_subaps
    index = -np.ones(valid.shape, dtype=np.int64)
    index[valid] = np.arange(geometry.n_valid_subaps)
    first, second = [], []
    for a, b in ((index[:, :-1], index[:, 1:]), (index[:-1, :], index[1:, :])):
        both = (a >= 0) & (b >= 0)
        first.append(a[both])
        second.append(b[both])
    first, second = np.concatenate(first), np.concatenate(second)
    n_sub = geometry.n_valid_subaps
    return np.concatenate([first, first + n_sub]), np.concatenate([second, second + n_sub])


class _ForgottenLaggedSums:
    """What the lagged running sums share: a ring of past frames (``_ring``), the sums (``_sums``), the frame count
    and the forgetting factor lambda; subclasses set them and ``_lag_values`` (the lags tau of the sums)."""

    @staticmethod
    def _forgetting(forgetting) -> float:
        """lambda, checked: a number in (0, 1]."""
        if not isinstance(forgetting, Real) or isinstance(forgetting, bool) or not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        return float(forgetting)

    def reset(self) -> None:
        """Forget every frame."""
        self._ring.zero_()
        self._sums.zero_()
        self.frames = 0

    def weights(self) -> np.ndarray:
        """W_k(tau) = sum_{j=tau}^{k-1} lambda^(k-1-j) per lag (k - tau for lambda = 1): the forgotten count of the
        frames that entered each lag's sum."""
        n = np.clip(self.frames - np.asarray(self._lag_values), 0, None).astype(float)
        lam = self.forgetting
        return n if lam == 1.0 else -np.expm1(n * math.log(lam)) / (1.0 - lam)


class SlopeStatistics(_ForgottenLaggedSums):
    r"""Lagged second moments of the POL slopes and of their neighbour differences, with exponential forgetting.

    Per frame k (counted from 0 since the last reset), with z_k = [y_k; y_k[first] - y_k[second]] [p + q]:

        S_c(tau) <- lambda S_c(tau) + sum_{r in c} z_{k,r} z_{k-tau,r},    tau = 0..L,  c = slopes | differences,
        W_k(tau) = sum_{j=tau}^{k-1} lambda^(k-1-j)   (frames that have a lag-tau partner; k - tau for lambda = 1),
        C_c(tau) = S_c(tau) / (n_c W_k(tau)),

    i.e. the lag-tau autocovariance averaged over the channel's n_c rows (p slopes, q differences) and over the
    frames with weights lambda^age: a sliding window of about 1 / (1 - lambda) frames (mean age; the variance of a
    forgotten mean of independent frames is that of (1 + lambda) / (1 - lambda) frames). Zero-mean slopes are
    assumed (reference slopes subtracted): a window mean would remove the slowly renewed large scales and bias C.

    Work per frame: O((p + q) (L + 1)) (one gather of the L + 1 ring rows and one [L+1, p+q] x [p+q, 2] product),
    on the device of the slopes and with no host synchronisation; :meth:`moments` synchronises.

    Parameters
    ----------
    n_slopes : p.
    first, second : [q] slope indices of the difference channel (:func:`neighbour_differences`).
    max_lag : L >= 0 (frames).
    forgetting : lambda in (0, 1] (1: no forgetting).
    device, dtype : of the slopes fed to :meth:`update` and of the running sums.
    """

    def __init__(self, n_slopes: int, first, second, max_lag: int, forgetting: float, device="cpu",
                 dtype: torch.dtype = torch.float64):
        self.n_slopes = integer("n_slopes", n_slopes, 1)
        self.max_lag = integer("max_lag", max_lag, 0)
        self.forgetting = self._forgetting(forgetting)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a real floating torch dtype, got {dtype!r}")
        first, second = np.asarray(first), np.asarray(second)
        if first.ndim != 1 or first.shape != second.shape or first.size == 0:
            raise ValueError(f"first and second must be equal non-empty 1-D index arrays, got shapes "
                             f"{first.shape} and {second.shape}")
        if min(first.min(), second.min()) < 0 or max(first.max(), second.max()) >= self.n_slopes:
            raise ValueError(f"first and second must index the {self.n_slopes} slopes")
        self.device, self.dtype = torch.device(device), dtype
        self.rows = np.array([self.n_slopes, first.size])                           # n_c
        self._pairs = torch.as_tensor(np.concatenate([first, second]), device=self.device)
        width = self.n_slopes + first.size
        channel = torch.zeros(width, 2, device=self.device, dtype=dtype)
        channel[:self.n_slopes, SLOPES] = 1
        channel[self.n_slopes:, DIFFERENCES] = 1
        self._channel = channel                                                     # [p + q, 2] one-hot
        ring = self.max_lag + 1
        slot = torch.arange(ring, device=self.device)
        self._lagged_slots = (slot[:, None] - slot[None, :]) % ring                # [ring, L+1]: slot of z_{k-tau}
        self._ring = torch.zeros(ring, width, device=self.device, dtype=dtype)
        self._sums = torch.zeros(self.max_lag + 1, 2, device=self.device, dtype=dtype)
        self._lag_values = np.arange(self.max_lag + 1)
        self.frames = 0

    def update(self, y_pol: torch.Tensor) -> None:
        """Add the POL slopes y_pol [p] of one frame (on ``device``, in ``dtype``)."""
        if not isinstance(y_pol, torch.Tensor) or y_pol.shape != (self.n_slopes,):
            raise ValueError(f"y_pol must be a tensor of shape ({self.n_slopes},), got "
                             f"{tuple(y_pol.shape) if isinstance(y_pol, torch.Tensor) else type(y_pol).__name__}")
        if y_pol.device != self.device or y_pol.dtype != self.dtype:
            raise ValueError(f"y_pol must be {self.dtype} on {self.device}, got {y_pol.dtype} on {y_pol.device}")
        slot = self.frames % (self.max_lag + 1)
        z = self._ring[slot]
        z[:self.n_slopes] = y_pol
        pairs = y_pol.index_select(0, self._pairs)                                  # [2q]: y[first]; y[second]
        torch.sub(pairs[:self._pairs.numel() // 2], pairs[self._pairs.numel() // 2:], out=z[self.n_slopes:])
        lagged = self._ring.index_select(0, self._lagged_slots[slot])             # [L+1, p+q]: z_{k-tau}
        self._sums.addmm_(lagged, z[:, None] * self._channel, beta=self.forgetting)
        self.frames += 1

    def moments(self) -> np.ndarray:
        """C [2, L+1] (float64, host): row SLOPES and row DIFFERENCES of C_c(tau), tau = 0..L; needs > L frames."""
        if self.frames <= self.max_lag:
            raise RuntimeError(f"moments need more than max_lag = {self.max_lag} frames, got {self.frames}")
        sums = self._sums.detach().to("cpu", torch.float64).numpy().T                # [2, L+1]
        return sums / (self.rows[:, None] * self.weights()[None, :])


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
    L0 : outer scale (m).
    speeds, directions_deg, fractions : the configured layers (m/s >= 0, deg, >= 0 summing to 1).
    dt : frame period (s).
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
        forgetting window of W frames follows a step with a lag of about W frames (the seed-mean r0
        error of a 500-frame window settles within 5 % some 850 frames after the README's step); after a restart
        the next estimates average only frames after the change. Its cost: O(p L) more work per frame.
    restart_window : forgetting time of the short window (frames, >= 1; checked with ``restart`` > 0); None:
        window / 5.

    Raises
    ------
    ValueError naming the argument, for an invalid argument.

    .. note::
        The estimates assume frozen flow of the configured layers up to one common speed scale: a layer profile
        that is wrong in its relative speeds, directions or fractions biases w. r0 depends on the profile only
        through M_Delta(w tau_a), 9 % below M_Delta(0) for the paper's profile, and sigma_w^2 not at all (the
        extrapolation is fitted to the data).
    """

    def __init__(self, geometry: Geometry, fried: FriedModel, L0: float, speeds, directions_deg, fractions,
                 dt: float, window: float = DEFAULT_WINDOW, lags: int | None = None,
                 wind_range: tuple[float, float] = (0.05, 5.0), restart: float = 0.0,
                 restart_window: float | None = None):
        if not isinstance(geometry, Geometry):
            raise ValueError(f"geometry must be a Geometry, got {type(geometry).__name__}")
        if not isinstance(fried, FriedModel) or fried.shape != (geometry.n_slopes, geometry.n_actuators):
            shape = (geometry.n_slopes, geometry.n_actuators)
            raise ValueError(f"fried must be the FriedModel of geometry (shape {shape}), got {fried!r}")
        self.L0 = positive("L0", L0)
        self.dt = positive("dt", dt)
        self.speeds, self.directions_deg, self.fractions = _layers(speeds, directions_deg, fractions)
        if not isinstance(window, Real) or isinstance(window, bool) or math.isnan(window) or window < 1:
            raise ValueError(f"window must be a number of frames >= 1 (math.inf: no forgetting), got {window!r}")
        low, high = _wind_range(wind_range)
        self.wind_range = (low, high)
        v_bar = sum(f * v ** (5.0 / 3.0) for v, f in zip(self.speeds, self.fractions)) ** 0.6
        if lags is None:
            if v_bar == 0:
                raise ValueError("lags: a static profile (all speeds 0) has no crossing time; give lags")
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
                raise ValueError(f"restart_window must be a finite number of frames >= 1, got {restart_window!r}")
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
        step = [(w * dt * math.cos(math.radians(t)), w * dt * math.sin(math.radians(t)))
                for w, t in zip(self.speeds, self.directions_deg)]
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
        for step, f in zip(self._steps, self.fractions):
            shifted = offsets[None, :, :] + u[:, None, None] * step[None, None, :]         # [k, T, 2]
            out += f * (von_karman_covariance(np.hypot(shifted[..., 0], shifted[..., 1]), 1.0, self.L0) @ weights)
        return out

    def estimate(self) -> dict:
        """The estimates from the frames since the last reset (needs more than ``lags`` frames; host sync).

        With ``restart`` > 0 the long window's estimate is compared with the short window's first (see the class
        doc): on a change both windows are reset and the short window's estimate is returned, and returned again
        until the windows hold more than ``lags`` frames.

        Returns
        -------
        dict(r0 (m), noise_variance (rad^2 per slope), wind_scale, r0_trace (m), frames (int: of the long window,
        before a restart), restarted (bool: this call detected a change and reset the windows)).
        """
        if self.statistics.frames <= self.lags and self._held is not None:
            return dict(self._held, restarted=False)       # just restarted: the estimate of the restart holds
        long = dict(self._estimate(self.statistics.moments()), restarted=False)
        if self.short is None:
            return long
        short = self._estimate(self.short.moments())
        if any(abs(short[key] / long[key] - 1) > self.restart
               for key in ("r0", "wind_scale", "noise_variance") if long[key] > 0 and math.isfinite(long[key])):
            self.statistics.reset()                        # both windows forget the frames before the change, so
            self.short.reset()                             # that they compare frames after it from now on
            self.restarts += 1
            self._held = dict(short, frames=long["frames"])
            return dict(self._held, restarted=True)
        return long

    def _estimate(self, c: np.ndarray) -> dict:
        """The estimates from the channel moments c [2, L+1] of a :class:`SlopeStatistics` (steps 1-4 above)."""
        a, b = self.wind_lags
        wind = self._wind_scale(c[DIFFERENCES, b] / c[DIFFERENCES, a])
        noise = (c[DIFFERENCES, 0] - _turbulent_lag0(c[DIFFERENCES])) / self._noise_gain
        return dict(r0=_r0(c[DIFFERENCES, a], self.model(DIFFERENCES, [wind * a])[0]),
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


def _layers(speeds, directions_deg, fractions) -> tuple[tuple, tuple, tuple]:
    """The configured layer profile, checked: equal lengths, speeds >= 0, finite directions, fractions sum 1."""
    try:
        speeds, directions, fractions = (tuple(float(v) for v in x) for x in (speeds, directions_deg, fractions))
    except (TypeError, ValueError):
        raise ValueError("speeds, directions_deg and fractions must be sequences of numbers") from None
    if not speeds:
        raise ValueError("speeds must list at least one layer")
    if len(directions) != len(speeds):
        raise ValueError(f"directions_deg has {len(directions)} entries, speeds has {len(speeds)}")
    if len(fractions) != len(speeds):
        raise ValueError(f"fractions has {len(fractions)} entries, speeds has {len(speeds)}")
    if any(not math.isfinite(v) or v < 0 for v in speeds):
        raise ValueError(f"speeds must be finite and >= 0, got {speeds}")
    if any(not math.isfinite(d) for d in directions):
        raise ValueError(f"directions_deg must be finite, got {directions}")
    if any(not math.isfinite(f) or f < 0 for f in fractions) or abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError(f"fractions must be >= 0 and sum to 1 within 1e-6, got {fractions}")
    return speeds, directions, fractions


def _wind_range(wind_range) -> tuple[float, float]:
    try:
        low, high = (float(x) for x in wind_range)
    except (TypeError, ValueError):
        raise ValueError(f"wind_range must be a pair (low, high), got {wind_range!r}") from None
    if not (0 < low < 1 < high < math.inf):
        raise ValueError(f"wind_range must satisfy 0 < low < 1 < high < inf, got {wind_range!r}")
    return low, high


# ----------------------------------------------------------------------------------------------------------------
# Per-layer wind velocities (SLODAR-like wind profiling with one WFS)

def _difference_taps() -> tuple[list, list]:
    """The corner taps ((row, col) offset in subapertures, weight) of the two longitudinal difference channels:
    x-slopes differenced along x (col), y-slopes along y (row), each the difference of two Fried slopes (the
    stencil of :class:`FriedModel`: ``FRIED_CORNERS``, ``FRIED_WEIGHTS_X``, ``FRIED_WEIGHTS_Y``)."""
    corners = np.array(FRIED_CORNERS, float)

    def differenced(weights, along):          # the slope at the next subaperture along ``along`` minus this one
        return [(c + along, w) for c, w in zip(corners, weights)] + [(c, -w) for c, w in zip(corners, weights)]

    return differenced(FRIED_WEIGHTS_X, (0, 1)), differenced(FRIED_WEIGHTS_Y, (1, 0))


def difference_kernels(L0: float, pitch: float, extent: float, step: float = 0.125) -> tuple[np.ndarray, np.ndarray]:
    r"""K_c(u) (rad^2 at r0 = 1 m) of the two difference channels c on a square grid of separations u (in
    subapertures, row and col in [-extent, extent], spacing ``step``):

        K_c(u) = sum_{j, j'} t_j t_j' B_1(d |u + o_j' - o_j|),

    (o_j, t_j) the channel's corner taps (:func:`_difference_taps`), d the pitch, B_1 the Von Karman covariance at
    r0 = 1 m. Returns (u [G], K [2, G, G] as cubic-spline coefficients for ``scipy.ndimage.map_coordinates``
    with ``prefilter=False``)."""
    u = np.arange(-extent, extent + step / 2, step)
    out = []
    for taps in _difference_taps():
        weights: dict = {}
        for oi, ti in taps:
            for oj, tj in taps:
                key = (oj[0] - oi[0], oj[1] - oi[1])
                weights[key] = weights.get(key, 0.0) + ti * tj
        k = np.zeros((u.size, u.size))
        for (dr, dc), w in weights.items():
            if abs(w) > 1e-12:
                k += w * von_karman_covariance(pitch * np.hypot(u[:, None] + dr, u[None, :] + dc), 1.0, L0)
        out.append(scipy.ndimage.spline_filter(k, order=3))
    return u, np.stack(out)


class LaggedDifferenceMaps(_ForgottenLaggedSums):
    r"""Spatio-temporal cross-covariance maps of the longitudinal slope differences, with exponential forgetting.

    z_k^c [n, n]: channel c of frame k on the n x n subaperture grid, z^x(r, j) = s_x(r, j+1) - s_x(r, j) and
    z^y(r, j) = s_y(r+1, j) - s_y(r, j) where both subapertures are valid (mask m_c), 0 elsewhere. For the lags
    tau in ``lags`` and every offset delta = (row, col) in subapertures:

        S_tau^c(delta) <- lambda S_tau^c(delta) + sum_x z_{k-tau}^c(x) z_k^c(x + delta),
        C_tau^c(delta)  = S_tau^c(delta) / (N_c(delta) W_k(tau)),     N_c(delta) = sum_x m_c(x) m_c(x + delta),

    W_k(tau) as in :class:`SlopeStatistics`. The sums are kept in Fourier space on the (2n)^2 zero-padded grid
    (no wrap-around): FFT(S_tau) <- lambda FFT(S_tau) + conj(Z_{k-tau}) Z_k, one real 2-D FFT of [2, 2n, 2n] per
    frame and a ring of the last max(lags) + 1 transforms; :meth:`maps` inverts them (host sync). Frozen flow at
    velocity v puts the peak of a layer at delta = v tau dt / d (the phase at x + v tau dt now is the phase at x
    tau frames ago).

    Parameters
    ----------
    geometry : the subaperture grid (``valid_subaps``; slopes ordered x then y, valid subapertures row-major).
    lags : the lags tau >= 1 (frames).
    forgetting : lambda in (0, 1].
    device, dtype : of the slopes fed to :meth:`update`.
    """

    def __init__(self, geometry: Geometry, lags, forgetting: float, device="cpu", dtype: torch.dtype = torch.float64):
        self.lags = tuple(integer("lags", t, 1) for t in lags)
        if not self.lags:
            raise ValueError("lags must list at least one lag")
        self.forgetting = self._forgetting(forgetting)
        self.n = n = geometry.n_subaps
        self.size = 2 * n
        self.device, self.dtype = torch.device(device), dtype
        valid = geometry.valid_subaps
        mx, my = np.zeros_like(valid), np.zeros_like(valid)
        mx[:, :-1] = valid[:, :-1] & valid[:, 1:]
        my[:-1, :] = valid[:-1, :] & valid[1:, :]
        self._mask = torch.as_tensor(np.stack([mx, my]), device=self.device, dtype=dtype)          # [2, n, n]
        self._flat = torch.as_tensor(np.flatnonzero(valid.reshape(-1)), device=self.device)
        self.n_valid = int(valid.sum())
        complex_dtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        spectrum = (2, self.size, self.size // 2 + 1)
        self._ring = torch.zeros((max(self.lags) + 1, *spectrum), device=self.device, dtype=complex_dtype)
        self._sums = torch.zeros((len(self.lags), *spectrum), device=self.device, dtype=complex_dtype)
        self._grid = torch.zeros(2, n * n, device=self.device, dtype=dtype)
        self._z = torch.zeros(2, n, n, device=self.device, dtype=dtype)
        self._lags = torch.as_tensor(self.lags, device=self.device)
        m = np.fft.rfft2(np.stack([mx, my]).astype(float), s=(self.size, self.size))
        self.count = np.rint(np.fft.irfft2(np.conj(m) * m, s=(self.size, self.size)))                # N_c [2, 2n, 2n]
        self._lag_values = np.array(self.lags)
        self.frames = 0

    def update(self, y_pol: torch.Tensor) -> None:
        """Add one frame of slopes y_pol [p] (no host synchronisation)."""
        n = self.n
        self._grid[:, self._flat] = y_pol.view(2, self.n_valid)
        g, z = self._grid.view(2, n, n), self._z
        torch.sub(g[0, :, 1:], g[0, :, :-1], out=z[0, :, :-1])
        torch.sub(g[1, 1:, :], g[1, :-1, :], out=z[1, :-1, :])
        z.mul_(self._mask)
        spectrum = torch.fft.rfft2(z, s=(self.size, self.size))
        ring = self._ring.shape[0]
        slot = self.frames % ring
        self._ring[slot] = spectrum
        lagged = self._ring.index_select(0, (slot - self._lags) % ring)
        self._sums.mul_(self.forgetting).add_(lagged.conj_physical() * spectrum)
        self.frames += 1

    def maps(self, radius: int) -> tuple[np.ndarray, np.ndarray]:
        """(C [lags, 2, 2R+1, 2R+1], N [2, 2R+1, 2R+1]): the maps and pair counts at offsets -R..R (row, col),
        float64 on the host; needs more than max(lags) frames."""
        if self.frames <= max(self.lags):
            raise RuntimeError(f"maps need more than {max(self.lags)} frames, got {self.frames}")
        sums = torch.fft.irfft2(self._sums, s=(self.size, self.size)).to("cpu", torch.float64).numpy()
        order = np.r_[np.arange(-radius, 0), np.arange(radius + 1)] % self.size
        sums = sums[:, :, order][:, :, :, order]
        count = self.count[:, order][:, :, order]
        return sums / (np.maximum(count, 1.0)[None] * self.weights()[:, None, None, None]), count


class LayerVelocityEstimator:
    r"""Per-layer wind velocities and Cn2 fractions from the lagged difference maps of one WFS (SLODAR-like).

    Frozen flow of independent layers l (velocity v_l, Cn2 weight a_l = f_l r0^(-5/3)) gives the maps of
    :class:`LaggedDifferenceMaps` as shifted copies of one known kernel (:func:`difference_kernels`):

        C_tau^c(delta) = sum_l a_l K_c(delta - tau s_l) + b_tau^c,     s_l = v_l dt / d  (subapertures per frame),

    (b_tau^c: a constant per map that takes up what the finite pupil and the forgetting leave of the largest
    scales). The fit minimises the squared misfit summed over the lags, the channels and the offsets that have at
    least a quarter of the pairs of offset 0. For given s_l the a_l >= 0 and the b are linear (a non-negative
    least-squares problem once the per-map means are removed: variable projection); the s_l are a bounded
    nonlinear least-squares problem (|tau_max s_l| <= R per component: the peak inside the map), started from
    (i) a stagewise CLEAN of the maps: add the integer map offset whose kernel most reduces the misfit, refit
    all layers so far, repeat per layer (needs no prior); (ii) the configured profile at the scalar wind scale;
    (iii) the previous estimate. The best fit wins. Differencing the slopes suppresses the slowly renewed large
    scales, so each layer is a peak about one subaperture wide.

    The lags are tau_max = round(3 d / (v_max dt)) (the fastest configured layer moves 3 subapertures) and
    tau_max / 2 (rounded up), the map radius R = min(7, n - 2) subapertures.

    Parameters
    ----------
    geometry, L0, dt : the system geometry, the outer scale (m), the frame period (s).
    speeds, directions_deg, fractions : the configured layers (the number of layers fitted and start (ii)).
    forgetting : lambda of the maps.
    device, dtype : of the slopes.
    """

    def __init__(self, geometry: Geometry, L0: float, speeds, directions_deg, fractions, dt: float,
                 forgetting: float, device="cpu", dtype: torch.dtype = torch.float64):
        self.speeds, self.directions_deg, self.fractions = _layers(speeds, directions_deg, fractions)
        self.dt, self.pitch = positive("dt", dt), geometry.pitch
        v_max = max(self.speeds)
        if v_max == 0:
            raise ValueError("speeds: a static profile (all speeds 0) has no wind to profile")
        if geometry.n_subaps < 6:
            raise ValueError(f"per-layer velocities need at least 6 subapertures across, got {geometry.n_subaps}")
        tau = max(2, round(3 * self.pitch / (v_max * self.dt)))
        self.lags = ((tau + 1) // 2, tau)
        self.radius = min(7, geometry.n_subaps - 2)
        self.maps = LaggedDifferenceMaps(geometry, self.lags, forgetting, device, dtype)
        self._u, self._kernels = difference_kernels(L0, self.pitch, 2 * self.radius + 2)
        self._bound = self.radius / tau                                          # subapertures per frame
        grid = np.arange(-self.radius, self.radius + 1)
        self._dr, self._dc = np.meshgrid(grid, grid, indexing="ij")
        self.min_pairs = 0.25 * self.maps.count.max(axis=(1, 2))                  # per channel
        self.last = None

    def reset(self) -> None:
        self.maps.reset()
        self.last = None

    def update(self, y_pol: torch.Tensor) -> None:
        self.maps.update(y_pol)

    def _columns(self, shifts: np.ndarray, cells) -> np.ndarray:
        """[cells, L]: the map model sum over (lag, channel, offset) of K_c(delta - tau s_l) for shifts [L, 2]
        (row, col; subapertures per frame), each map's mean removed; rows ordered (lag, channel, offset)."""
        step, origin = self._u[1] - self._u[0], self._u[0]
        shifts = np.atleast_2d(shifts)
        tau = np.asarray(self.lags, dtype=float)
        blocks = [[None, None] for _ in self.lags]
        for c in range(2):
            keep = cells[c]
            rows = self._dr[keep][None, None, :] - tau[:, None, None] * shifts[None, :, 0, None]  # [lags, L, cells_c]
            cols = self._dc[keep][None, None, :] - tau[:, None, None] * shifts[None, :, 1, None]
            k = scipy.ndimage.map_coordinates(self._kernels[c], np.stack([(rows - origin) / step,
                                                                          (cols - origin) / step]),
                                              order=3, prefilter=False, mode="nearest")
            k -= k.mean(axis=2, keepdims=True)
            for i in range(len(self.lags)):
                blocks[i][c] = k[i]                                                        # [L, cells_c]
        return np.concatenate([b for lag in blocks for b in lag], axis=1).T

    def estimate(self, wind_scale: float = 1.0) -> dict:
        """The layers from the frames since the last reset (host sync; needs more than tau_max frames).

        Returns dict(speeds (m/s), directions (deg from +x), fractions (sum 1), misfit (relative residual norm)),
        each layer's entries in the order of the configured layers they are closest to (an assignment on the
        velocities at ``wind_scale``)."""
        maps, count = self.maps.maps(self.radius)
        cells = count >= self.min_pairs[:, None, None]
        data = np.concatenate([(m[cells[c]] - m[cells[c]].mean()) for lag in maps for c, m in enumerate(lag)])
        n_layers = len(self.speeds)
        prior = wind_scale * np.array([[v * math.sin(math.radians(t)), v * math.cos(math.radians(t))]
                                       for v, t in zip(self.speeds, self.directions_deg)]) * self.dt / self.pitch

        def fit(x0):
            def residual(x):
                cols = self._columns(x.reshape(-1, 2), cells)
                a, _ = scipy.optimize.nnls(cols, data)
                return cols @ a - data
            bound = 0.999 * self._bound
            return scipy.optimize.least_squares(residual, np.clip(np.ravel(x0), -bound, bound),
                                                bounds=(-self._bound, self._bound), x_scale=0.01, diff_step=1e-3)

        # (i) stagewise pursuit: add the best integer-offset layer to those fitted so far, refit them all
        tau = self.lags[-1]
        candidates = np.stack([self._dr.ravel(), self._dc.ravel()], axis=1) / tau
        candidate_columns = self._columns(candidates, cells)
        pursuit = np.zeros((0, 2))
        for _ in range(n_layers):
            peak = self._next_peak(data, cells, pursuit, candidates, candidate_columns)
            pursuit = fit(np.vstack([pursuit, peak])).x.reshape(-1, 2)
        best = fit(pursuit)
        for x0 in [prior] + ([self.last] if self.last is not None else []):
            candidate = fit(x0)
            if candidate.cost < best.cost:
                best = candidate
        shifts = best.x.reshape(-1, 2)
        a, _ = scipy.optimize.nnls(self._columns(shifts, cells), data)
        self.last = shifts
        # the configured layer each estimate stands for
        rows, cols = scipy.optimize.linear_sum_assignment(
            np.linalg.norm(shifts[:, None, :] - prior[None, :, :], axis=2))
        order = rows[np.argsort(cols)]
        v = shifts[order] * self.pitch / self.dt                                  # (vy, vx) m/s
        total = a.sum()
        return dict(speeds=[float(s) for s in np.hypot(v[:, 0], v[:, 1])],
                    directions=[float(t) for t in np.degrees(np.arctan2(v[:, 0], v[:, 1]))],
                    fractions=[float(f) for f in (a[order] / total if total > 0 else np.zeros(n_layers))],
                    misfit=float(np.sqrt(2 * best.cost) / max(np.linalg.norm(data), np.finfo(float).tiny)))

    def _next_peak(self, data: np.ndarray, cells, shifts: np.ndarray, candidates: np.ndarray,
                   cols: np.ndarray) -> np.ndarray:
        """The candidate shift (an integer map offset / tau_max) [1, 2] whose kernel (column of ``cols`` [cells, K])
        most reduces the least-squares misfit left by the layers at ``shifts`` [k, 2] (positive amplitude
        only): one step of a CLEAN."""
        r, c = data, cols
        if len(shifts):
            basis, _ = np.linalg.qr(self._columns(shifts, cells))
            r, c = data - basis @ (basis.T @ data), cols - basis @ (basis.T @ cols)
        norm = np.einsum("ij,ij->j", c, c)
        proj = c.T @ r
        gain = np.where((proj > 0) & (norm > 1e-12 * norm.max()), proj ** 2 / np.maximum(norm, 1e-300), -np.inf)
        return candidates[int(np.argmax(gain))][None, :]

class OracleProfiler:
    """The comparison baseline: the true turbulence parameters of the simulator (r0, wind scale, WFS noise
    variance at each frame), read from the atmosphere's schedule. The only profiler that sees the atmosphere;
    no real system has it.

    Parameters
    ----------
    atmosphere : the simulated atmosphere (its ``params(k)``: r0, wind_scale at frame k; ``r0``: the configured).
    noise_variance : callable k -> the true WFS noise variance at frame k.
    nominal_noise : the configured noise variance, the laws' starting value.
    """

    name = "oracle"

    def __init__(self, atmosphere, noise_variance, nominal_noise: float):
        self.atmosphere, self.noise_variance, self.nominal_noise = atmosphere, noise_variance, float(nominal_noise)
        self.reset()

    def reset(self) -> None:
        # what the laws were built for: the configured turbulence and noise
        self.sent = dict(r0=self.atmosphere.r0, wind_scale=1.0, noise_variance=self.nominal_noise)
        self.updates = 0

    def observe(self, k: int, y: torch.Tensor, u_delayed: torch.Tensor) -> dict | None:
        """The parameters in force at frame k when they differ from those last reported (else None)."""
        params = dict(self.atmosphere.params(k), noise_variance=float(self.noise_variance(k)))
        if params == self.sent:
            return None
        self.sent, self.updates = params, self.updates + 1
        return params

    def summary(self) -> dict:
        last = self.sent
        return {"profiler": self.name, "profiler_updates": self.updates, "r0_estimate": last["r0"],
                "wind_scale_estimate": last["wind_scale"], "noise_variance_estimate": last["noise_variance"]}


class EstimatedProfiler:
    """Online turbulence identification from what a real system has: y_pol_k = y_k + M_int u_{k-2} (formed here
    from the slopes, the delayed command and the known plant), a :class:`TurbulenceEstimator`, optionally a
    :class:`LayerVelocityEstimator`, and a rate limit.

    Every ``interval`` frames after ``warmup`` frames it estimates (r0, wind scale, noise variance and, with
    ``layers``, each layer's speed, direction and Cn2 fraction) and reports them to the law when one moved by
    more than ``tolerance`` from what it last reported (relative; for the layers
    :func:`aotorch.turbulence_model.layer_change`), so that the noise of the estimate does not
    make a KF re-solve every time.

    Parameters
    ----------
    plant : the known plant (geometry, Fried model, DM, WFS model); never the atmosphere.
    prior : the configured turbulence (aotorch.turbulence_model.TurbulencePrior): L0 and the layer profile the
        estimator scales, and the values reported before the first estimate.
    window, lags : of the TurbulenceEstimator (frames); the window is also the layer maps' forgetting time.
    interval, warmup : frames between estimates, frames before the first one.
    tolerance : relative change that is reported.
    layers : also estimate the per-layer velocities (reported as ``params["layers"]``).
    restart, restart_window : the TurbulenceEstimator's change detection (0: off); a detected change also resets
        the layer maps, and the layers last reported are kept until the next estimate.
    """

    name = "estimated"
    NOISE_FLOOR = 1e-6           # rad^2: an estimated noise of 0 would make R singular

    def __init__(self, plant, prior, window: float, interval: int, warmup: int, tolerance: float,
                 lags: int | None = None, layers: bool = False, restart: float = 0.0,
                 restart_window: float | None = None):
        self.plant, self.prior = plant, prior
        self.interval, self.warmup = integer("interval", interval, 1), integer("warmup", warmup, 1)
        if not isinstance(layers, bool):
            raise ValueError(f"layers must be true or false, got {layers!r}")
        self.tolerance = non_negative("tolerance", tolerance)
        self.estimator = TurbulenceEstimator(plant.geometry, plant.fried, prior.L0, prior.speeds, prior.directions,
                                             prior.fractions, prior.dt, window=window, lags=lags, restart=restart,
                                             restart_window=restart_window)
        self.warmup = max(self.warmup, self.estimator.lags + 2)
        self.layers = None
        if layers:
            try:
                self.layers = LayerVelocityEstimator(plant.geometry, prior.L0, prior.speeds, prior.directions,
                                                     prior.fractions, prior.dt, self.estimator.statistics.forgetting,
                                                     plant.fried.device, plant.fried.dtype)
            except ValueError as err:
                raise ValueError(f"layers: {err}") from None
            self.warmup = max(self.warmup, self.layers.lags[-1] + 2)
        self.reset()

    def reset(self) -> None:
        self.estimator.reset()
        self.sent = dict(r0=self.prior.r0, wind_scale=1.0, noise_variance=self.plant.noise_variance)
        if self.layers is not None:
            self.layers.reset()
            self.sent["layers"] = tuple(zip(self.prior.speeds, self.prior.directions, self.prior.fractions))
        self.last, self.history, self.updates = None, [], 0

    def observe(self, k: int, y: torch.Tensor, u_delayed: torch.Tensor) -> dict | None:
        """Add frame k's POL slopes; every ``interval`` frames (one host sync) the estimate, reported when it moved."""
        y_pol = y + self.plant.dm_slopes(u_delayed)
        self.estimator.update(y_pol)
        if self.layers is not None:
            self.layers.update(y_pol)
        if k + 1 < self.warmup or (k + 1) % self.interval:
            return None
        est = self.estimator.estimate()
        params = dict(r0=est["r0"], wind_scale=est["wind_scale"],
                      noise_variance=max(est["noise_variance"], self.NOISE_FLOOR))
        entry = {"frame": k, **{key: est[key] for key in ("r0", "wind_scale", "noise_variance")}}
        if est["restarted"]:
            entry["restarted"] = True
        moved = any(abs(params[key] / self.sent[key] - 1) > self.tolerance for key in params)
        if self.layers is not None and (est["restarted"] or self.layers.maps.frames <= max(self.layers.lags)):
            if est["restarted"]:                     # the maps mix both sides of the change: start them again
                self.layers.reset()
            params["layers"] = self.sent["layers"]   # until the maps hold enough frames: the layers last reported
            est.update({key: value for key, value in (self.last or {}).items() if key.startswith("layer_")})
        elif self.layers is not None:
            lay = self.layers.estimate(est["wind_scale"])
            est.update(layer_speeds=lay["speeds"], layer_directions=lay["directions"],
                       layer_fractions=lay["fractions"], layer_misfit=lay["misfit"])
            entry.update({key: est[key] for key in ("layer_speeds", "layer_directions", "layer_fractions")})
            if sum(lay["fractions"]) > 0:            # no turbulence in the maps: keep the layers last reported
                params["layers"] = tuple(zip(lay["speeds"], lay["directions"], lay["fractions"]))
                moved = moved or layer_change(params["layers"], self.sent["layers"]) > self.tolerance
            else:
                params["layers"] = self.sent["layers"]
        est["restarts"] = self.estimator.restarts
        self.last = est
        self.history.append(entry)
        if not moved:
            return None
        self.sent, self.updates = params, self.updates + 1
        return params

    def summary(self) -> dict:
        last = self.last or {}
        out = {"profiler": self.name, "profiler_updates": self.updates, "profiler_restarts": self.estimator.restarts,
               "r0_estimate": last.get("r0"),
               "wind_scale_estimate": last.get("wind_scale"), "noise_variance_estimate": last.get("noise_variance"),
               "profiler_history": self.history}
        if self.layers is not None:
            out.update(layer_speeds_estimate=last.get("layer_speeds"),
                       layer_directions_estimate=last.get("layer_directions"),
                       layer_fractions_estimate=last.get("layer_fractions"))
        return out

