"""Per-layer wind velocities and Cn2 fractions from one WFS (SLODAR-like): the kernels of the lagged
slope-difference maps and the fit of shifted kernels to them (:class:`LayerVelocityEstimator`)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.ndimage
import scipy.optimize
import torch

from ..arguments import ArgumentError
from ..geometry import Geometry
from ..turbulence import LayerProfile, TurbulencePrior, von_karman_covariance
from ..wfs import FRIED_CORNERS, FRIED_WEIGHTS_X, FRIED_WEIGHTS_Y
from .statistics import LaggedDifferenceMaps

__all__ = ["difference_kernels", "LayerVelocityEstimator", "LayerEstimate"]


@dataclass(frozen=True)
class LayerEstimate:
    """What :meth:`LayerVelocityEstimator.estimate` finds: per layer the speed (m/s), direction (deg from +x) and
    Cn2 fraction (sum 1, or all 0 where the maps hold no turbulence), and the fit's relative residual norm."""

    speeds: tuple[float, ...]
    directions: tuple[float, ...]
    fractions: tuple[float, ...]
    misfit: float

    def profile(self) -> LayerProfile | None:
        """The layers as a profile; None where the maps held no turbulence (every fraction 0)."""
        return LayerProfile(self.speeds, self.directions, self.fractions) if sum(self.fractions) > 0 else None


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
    geometry : the system geometry.
    prior : the configured turbulence: the outer scale L0 (m), the frame period dt (s) and the layers (their
        number is the number of layers fitted; they are start (ii)).
    forgetting : lambda of the maps.
    device, dtype : of the slopes.
    """

    def __init__(self, geometry: Geometry, prior: TurbulencePrior, forgetting: float, device="cpu",
                 dtype: torch.dtype = torch.float64):
        self.layers, self.dt, self.pitch = prior.layers, prior.dt, geometry.pitch
        v_max = max(self.layers.speeds)
        if v_max == 0:
            raise ArgumentError("speeds", "are all 0: a static profile has no wind to profile")
        if geometry.n_subaps < 6:
            raise ArgumentError("n_subaps", f"must be at least 6 for per-layer velocities, got {geometry.n_subaps}")
        tau = max(2, round(3 * self.pitch / (v_max * self.dt)))
        self.lags = ((tau + 1) // 2, tau)
        self.radius = min(7, geometry.n_subaps - 2)
        self.maps = LaggedDifferenceMaps(geometry, self.lags, forgetting, device, dtype)
        self._u, self._kernels = difference_kernels(prior.L0, self.pitch, 2 * self.radius + 2)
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

    def estimate(self, wind_scale: float = 1.0) -> LayerEstimate:
        """The layers from the frames since the last reset (host sync; needs more than tau_max frames).

        Returns a :class:`LayerEstimate`, each layer's entries in the order of the configured layers they are
        closest to (an assignment on the velocities at ``wind_scale``)."""
        maps, count = self.maps.maps(self.radius)
        cells = count >= self.min_pairs[:, None, None]
        data = np.concatenate([(m[cells[c]] - m[cells[c]].mean()) for lag in maps for c, m in enumerate(lag)])
        n_layers = len(self.layers)
        layers = self.layers
        prior = wind_scale * np.array([[v * math.sin(math.radians(t)), v * math.cos(math.radians(t))]
                                       for v, t in zip(layers.speeds, layers.directions)]) * self.dt / self.pitch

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
        return LayerEstimate(speeds=tuple(float(s) for s in np.hypot(v[:, 0], v[:, 1])),
                             directions=tuple(float(t) for t in np.degrees(np.arctan2(v[:, 0], v[:, 1]))),
                             fractions=tuple(float(f) for f in (a[order] / total if total > 0
                                                                else np.zeros(n_layers))),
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
