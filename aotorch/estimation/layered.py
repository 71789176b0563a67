r"""The layered frozen-flow model (``model=layered``): each layer's phase on its own grid, moved by its velocity.

State. For each of the L layers of the profile a square grid of N x N cells of spacing h = d / g (d the actuator
pitch, g = ``oversample``) covering the actuator grid plus M = ``margin`` cells on every side,
N = g n_subaps + 1 + 2 M, stacked layer by layer (row-major): X [L N^2, m] for an ensemble of m members.

Frozen flow. Layer l moves by s_l = v_l dt / h (sin theta_l, cos theta_l) cells per frame ((row, col), the
atmosphere's convention), so phi(x, t) = sum_l psi_l(x - S_l(t)), S_l(t) = t s_l. The grid holds psi_l at the
layer-frame cells of a window that follows the pupil in whole cells: with S_l = o_l + f_l, o_l integer and
f_l in [0, 1)^2, the actuator a = (r, c) sees the grid point

    q_l(a) = M + g a - f_l(t)        (row, col; cell units),

read by bilinear interpolation of the four cells around q (exact at f_l = 0, where q is a cell):

    phi_a(t) = sum_l sum_corners w_corner(q_l) X_l[corner]  =:  W(f) X          W(f): [n_act, L N^2].

Forecast (one frame). f_l += s_l; each time f_l leaves [0, 1) along an axis, the window moves one cell: the grid
is shifted by one cell (exact: no numerical diffusion, whatever the speed) and the line that enters on the
upwind side is drawn from the layer's Von Karman conditional law given the stencil of lines behind it, with the
streamed atmosphere's extrusion operators rebuilt on this grid (Assémat et al. 2006;
:func:`aotorch.atmosphere.extrusion_operators`, at r0 = 1 m):

    x_new = A z + sqrt(c_l) B xi,   xi ~ N(0, I_N),   c_l = f_l (r0 / 1 m)^(-5/3)  (the layer's share of B_VK).

Optional boiling b (``boiling``, per frame): X_l <- sqrt(1 - b) X_l + sqrt(b) Z_l, Z_l ~ N(0, c_l Sigma_h) the
layer's own prior on the grid, a stationary AR(1) on top of the flow (the truth is rarely perfectly frozen; it
also keeps the ensemble from trusting cells it has seen for hundreds of frames more than the model deserves).

Observation and command. The ensemble laws observe the slopes D W(f(k)) X of the frame the WFS saw and command
through the DM fit of W(f + s) mean(X), the sum of the layers predicted for the frame in which the command acts.

Margin. The interpolation reads the cells up to one cell upwind of q, the prediction one frame further
(|s_l| < 1 cell); the analysis updates the cells within one cell of an actuator (:meth:`LayeredModel.analysed`),
and the line that enters and the two behind it lie outside them, so M = 4 (every direction: a wind change may turn
a layer). A wider margin holds no more information: a cell outside the pupil is known only through its
conditional law given the cells inside, which the extrusion draws when it enters.

.. note:: The model assumes what the profile says: L frozen layers with these velocities and Cn2 fractions, the
   same outer scale, the grid's h resolving the phase that the actuators sample (the interpolation error of a cell
   halfway between grid points is part of the forecast's error: tests/test_layered.py states it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..arguments import ArgumentError
from ..atmosphere import extrusion_operators
from ..geometry import Geometry
from ..turbulence import LayerProfile, TurbulenceParams, TurbulencePrior, von_karman_covariance
from .samplers import CirculantSampler

# the axis / direction of each extruded line: (axis, toward) with toward = +1 when the grid content moves to
# higher indices (the new line enters at index 0) and -1 when it moves to lower ones (it enters at N - 1)
_LINES = ((0, 1), (0, -1), (1, 1), (1, -1))


@dataclass
class LayeredNoise:
    """The draws of one forecast: the innovations of the lines that enter, in order of :meth:`LayeredModel.plan`
    ([N, m] each), and the boiling draws [L N^2, m] (None without boiling)."""

    lines: list
    boiling: torch.Tensor | None


class LayeredModel:
    """The layered frozen-flow model shared by the ensemble laws (see the module docstring for the equations).

    Parameters
    ----------
    geometry : actuator grid (pitch d, n_subaps).
    prior : the configured turbulence (r0, L0, layers, dt); the layers' speeds, directions and Cn2 fractions are
        the model's until a profiler gives others (:meth:`update`).
    oversample : g, grid cells per actuator pitch (>= 1).
    margin : M, cells beyond the actuator grid on every side (>= 4: the line that enters and the two behind it
        outside the analysed cells, :meth:`analysed`).
    boiling : b, fraction of each layer's variance renewed per frame, in [0, 1).
    device, dtype : of the ensemble.
    method : sampler of the grid's prior (:class:`aotorch.estimation.samplers.CirculantSampler`).
    refine : the window T (frames) of the law's :class:`VelocityRefiner`, or None (the profile's velocities).

    Attributes: ``side`` N, ``spacing`` h (m), ``n_layers`` L, ``n_state`` L N^2, ``shift`` f [L, 2] (cells,
    float64), ``velocity`` s [L, 2] (cells per frame), ``layers`` (the profile in force), ``scale`` (r0 / r0_prior)
    ^(-5/3).
    """

    kind = "layered"
    layered = True
    a = 1.0          # no damping: the layers move, they do not decay (boiling aside)

    ACCEPT = 0.25        # a profiler's velocity this close (relative) to a refined one does not replace it

    def __init__(self, geometry: Geometry, prior: TurbulencePrior, oversample: int, margin: int, boiling: float,
                 device, dtype, method: str = "auto", refine: int | None = None):
        if oversample < 1:
            raise ArgumentError("oversample", f"must be >= 1, got {oversample}")
        if margin < 4:
            raise ArgumentError("margin", f"must be >= 4 cells (the analysed cells, then three lines), got {margin}")
        if not 0.0 <= boiling < 1.0:
            raise ArgumentError("boiling", f"must be in [0, 1), got {boiling}")
        self.geometry, self.prior = geometry, prior
        self.oversample, self.margin, self.boiling = int(oversample), int(margin), float(boiling)
        if refine is not None and refine < 10:
            raise ArgumentError("refine_window", f"must be >= 10 frames, got {refine}")
        self.refine = refine                    # the refiner's window T (frames), None: the profile's velocities
        self.device, self.dtype = torch.device(device), dtype
        g, M = self.oversample, self.margin
        self.side = N = grid_side(geometry.n_subaps, g, M)
        self.spacing = h = geometry.pitch / g
        self.n_layers = len(prior.layers)
        self.n_state = self.n_layers * N * N
        rc = np.stack(np.meshgrid(np.arange(N), np.arange(N), indexing="ij"), -1).reshape(-1, 2)
        self._positions = (rc - M) / g                                        # [N^2, 2], cell_positions
        L0 = prior.L0
        unit = lambda dy, dx: von_karman_covariance(np.hypot(dy, dx), 1.0, L0)     # noqa: E731 (B_VK at r0 = 1 m)
        self.sampler = CirculantSampler.on_grid(rc, h, unit, L0, device, dtype, method)
        stencil, A, B = extrusion_operators(N, h, prior.L0)
        self._A = A.to(device=self.device, dtype=dtype)                       # [N, s]
        self._B = B.to(device=self.device, dtype=dtype)                       # [N, N], r0 = 1 m
        self._BBt = self._B @ self._B.T                                       # an entering line's Q, r0 = 1 m
        self._unit = None                                                     # Sigma_h, for prior_covariance
        u, v = stencil[:, 0], stencil[:, 1]
        ar = np.arange(N)
        # flat indices within one layer's grid of the stencil z and of the new line, per (axis, toward)
        z = {(0, 1): u * N + v, (0, -1): (N - 1 - u) * N + v, (1, 1): v * N + u, (1, -1): v * N + (N - 1 - u)}
        new = {(0, 1): ar, (0, -1): (N - 1) * N + ar, (1, 1): ar * N, (1, -1): ar * N + N - 1}
        self._z = {k: torch.as_tensor(z[k], device=self.device) for k in _LINES}
        self._new = {k: torch.as_tensor(new[k], device=self.device) for k in _LINES}
        self._cells = torch.as_tensor(M + g * geometry.actuator_rc, device=self.device, dtype=torch.float64)
        self.reset()

    # ------------------------------------------------------------------------------------- the parameters

    def reset(self) -> bool:
        """Back to the prior's layers and r0, the window at f = 0; True when the parameters changed."""
        changed = hasattr(self, "layers") and (self.layers != self.prior.layers or self.scale != 1.0)
        self.shift = np.zeros((self.n_layers, 2))
        self._set(self.prior.layers, 1.0)
        return changed

    def _set(self, layers: LayerProfile, scale: float) -> None:
        if len(layers) != self.n_layers:
            raise ArgumentError("layers", f"the layered model carries {self.n_layers} layers, the profile has "
                                          f"{len(layers)}")
        self.layers, self.scale = layers, float(scale)
        step = self.prior.dt / self.spacing
        self.velocity = np.array([(step * vy, step * vx) for vx, vy in layers.velocities()])
        # a 90-degree direction gives cos = 6e-17, not 0: no drift along an axis the layer does not move on
        self.velocity[np.abs(self.velocity) < 1e-12] = 0.0
        # the margin holds one frame's move below margin - 1 cells (module docstring); a profiler's estimate
        # beyond is held at that speed (the configured layers are checked before: ModelConfig.check)
        limit = max_speed_cells(self.margin)
        self.velocity = np.clip(self.velocity, -limit, limit)
        c = np.asarray(layers.fractions) * self.scale * self.prior.r0 ** (-5.0 / 3.0)
        self.variance = c                                                        # c_l [L]
        self._amplitude = [math.sqrt(v) for v in c]

    def target(self, params: TurbulenceParams) -> tuple[LayerProfile, float]:
        """(layers, scale) of the model for ``params``: its layers (estimated, or the prior's at the wind scale)
        and (r0 / r0_prior)^(-5/3)."""
        return params.profile(self.prior.layers), (params.r0 / self.prior.r0) ** (-5.0 / 3.0)

    def moved(self, params: TurbulenceParams, tolerance: float) -> bool:
        layers, scale = self.target(params)
        return abs(scale / self.scale - 1) > tolerance or layers.distance(self.layers) > tolerance

    def update(self, params: TurbulenceParams) -> None:
        """The layers and r0 of ``params`` from the next frame on (the grid stays: the layers move at once). With
        ``refine``, a layer whose new velocity lies within ``ACCEPT`` (relative) of its refined one keeps the
        refined one (:class:`VelocityRefiner`: better than a profiler's estimate that has not moved)."""
        refined = self.velocity.copy()
        self._set(*self.target(params))
        if self.refine:
            new = self.velocity
            keep = np.linalg.norm(new - refined, axis=1) <= self.ACCEPT * np.linalg.norm(new, axis=1)
            self.velocity[keep] = refined[keep]

    def nudge(self, step: np.ndarray) -> None:
        """velocity += step [L, 2] (cells per frame), held within the margin's limit (:class:`VelocityRefiner`)."""
        limit = max_speed_cells(self.margin)
        self.velocity = np.clip(self.velocity + step, -limit, limit)

    def refined_layers(self) -> LayerProfile:
        """The layers at the model's velocities (refined or not): speeds (m/s) and directions (deg) of ``velocity``."""
        v = self.velocity * self.spacing / self.prior.dt                               # (v_y, v_x) m/s
        return LayerProfile(tuple(float(x) for x in np.hypot(v[:, 0], v[:, 1])),
                            tuple(float(x) for x in np.degrees(np.arctan2(v[:, 0], v[:, 1]))), self.layers.fractions)

    def summary(self) -> dict:
        out = {"driving_noise": self.kind, "oversample": self.oversample, "margin": self.margin,
               "boiling": self.boiling, "grid_side": self.side, "layered_state": self.n_state,
               "sampler_clipped_fraction": self.sampler.clipped_fraction, "refine_window": self.refine}
        if self.refine:
            layers = self.refined_layers()
            out.update(layer_speeds_model=list(layers.speeds), layer_directions_model=list(layers.directions))
        return out

    # ------------------------------------------------------------------------------------- the ensemble

    def initial(self, m: int, generator: torch.Generator) -> torch.Tensor:
        """X [L N^2, m]: each layer ~ N(0, c_l Sigma_h), independent (the prior of the layered state)."""
        return torch.cat([self.sampler.sample(m, generator, a) for a in self._amplitude])

    def plan(self) -> list[tuple[int, int, int]]:
        """The lines the next frame's window moves bring in: (layer, axis, toward) in order."""
        out = []
        for l in range(self.n_layers):
            for axis in (0, 1):
                f = self.shift[l, axis] + self.velocity[l, axis]
                out += [(l, axis, 1)] * max(0, math.floor(f)) + [(l, axis, -1)] * max(0, -math.floor(f))
        return out

    def draw(self, m: int, generator: torch.Generator) -> LayeredNoise:
        """The next forecast's draws from ``generator``: xi [N, m] per line of :meth:`plan`, then the boiling."""
        lines = [torch.randn(self.side, m, generator=generator, device=self.device, dtype=self.dtype)
                 for _ in self.plan()]
        boil = None
        if self.boiling > 0:
            boil = torch.cat([self.sampler.sample(m, generator, a) for a in self._amplitude])
        return LayeredNoise(lines, boil)

    def advance(self, X: torch.Tensor, noise: LayeredNoise) -> torch.Tensor:
        """X [L N^2, m] one frame later (in place): the boiling, then every whole-cell move of :meth:`plan` (the
        grid shifted by one cell, the entering line x_new = A z + sqrt(c_l) B xi); f_l += s_l."""
        if noise.boiling is not None:
            X.mul_(math.sqrt(1.0 - self.boiling)).add_(noise.boiling, alpha=math.sqrt(self.boiling))
        for (l, axis, toward), xi in zip(self.plan(), noise.lines):
            self._move(X, l, axis, toward, xi)
        self._step_shift()
        return X

    def _move(self, X: torch.Tensor, l: int, axis: int, toward: int, xi: torch.Tensor | None) -> None:
        """One whole-cell move of layer l's grid in X [L N^2, m] (in place): roll, then the entering line
        A z (+ sqrt(c_l) B xi)."""
        N, m = self.side, X.shape[1]
        grid = X.view(self.n_layers, N, N, m)[l]
        grid.copy_(torch.roll(grid, toward, dims=axis))
        flat = grid.view(N * N, m)
        z = flat.index_select(0, self._z[axis, toward])                               # [s, m]
        line = self._A @ z if xi is None else torch.addmm(self._A @ z, self._B, xi, alpha=self._amplitude[l])
        flat.index_copy_(0, self._new[axis, toward], line)

    def _step_shift(self) -> None:
        self.shift = self.shift + self.velocity
        self.shift -= np.floor(self.shift)

    def prior_covariance(self) -> torch.Tensor:
        """blockdiag(c_l Sigma_h) [L N^2, L N^2]: the layers independent, each the Von Karman covariance of its
        share of r0 on the grid (Sigma_h at r0 = 1 m, h |i - j| apart: the covariance the grid sampler draws,
        exact where it clips nothing, ``sampler_clipped_fraction`` in the summary)."""
        if self._unit is None:                                     # the grid sampler's exact covariance
            self._unit = self.sampler.covariance(self.dtype, self.device)
        return torch.block_diag(*[c * self._unit for c in self.variance])

    def propagate(self, x: torch.Tensor, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean and covariance one frame later, the forecast of a Kalman filter on the layered state:

            x <- A_k x,   P <- A_k P A_k^T + Q_k,

        A_k the frame's whole-cell moves (:meth:`plan`) and boiling, Q_k their draws' covariance: each move
        M (roll, entering line A z) maps P to M P M^T + c_l B B^T on the line's cells; boiling b maps P to
        (1 - b) P + b blockdiag(c_l Sigma_h). x [L N^2] and P [L N^2, L N^2] are updated in place; f_l += s_l."""
        if self.boiling > 0:
            x.mul_(math.sqrt(1.0 - self.boiling))
            P.mul_(1.0 - self.boiling).add_(self.prior_covariance(), alpha=self.boiling)
        for l, axis, toward in self.plan():
            self._move(x[:, None], l, axis, toward, None)
            self._move(P, l, axis, toward, None)                                     # M P
            P.copy_(P.T.contiguous())                                                # (M P)^T = P M^T
            self._move(P, l, axis, toward, None)                                     # M P M^T
            new = l * self.side ** 2 + self._new[axis, toward]
            P[new[:, None], new[None, :]] += self.variance[l] * self._BBt
        self._step_shift()
        return x, P

    def interpolation(self, ahead: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """W(f + ahead s) as flat cell indices [n_act, 4 L] and weights [n_act, 4 L] (bilinear, per layer): the
        actuator phase ``ahead`` frames after the grid's frame."""
        N = self.side
        idx, wts = [], []
        for l in range(self.n_layers):
            f = torch.as_tensor(self.shift[l] + ahead * self.velocity[l], device=self.device, dtype=torch.float64)
            q = self._cells - f                                                    # [n_act, 2]
            i0 = torch.floor(q).clamp(0, N - 2)
            t = (q - i0).clamp(0.0, 1.0)
            i0 = i0.long()
            base = l * N * N + i0[:, 0] * N + i0[:, 1]
            idx.append(torch.stack([base, base + 1, base + N, base + N + 1], 1))
            ty, tx = t[:, 0:1], t[:, 1:2]
            wts.append(torch.cat([(1 - ty) * (1 - tx), (1 - ty) * tx, ty * (1 - tx), ty * tx], 1))
        return torch.cat(idx, 1), torch.cat(wts, 1).to(self.dtype)

    def phase(self, X: torch.Tensor, ahead: float = 0.0) -> torch.Tensor:
        """W(f + ahead s) X: the actuator phase [n_act, m] (or [n_act] for X [L N^2]) of the layers."""
        idx, w = self.interpolation(ahead)
        vec = X.ndim == 1
        X2 = X[:, None] if vec else X
        out = (X2.index_select(0, idx.reshape(-1)).view(*idx.shape, X2.shape[1]) * w[..., None]).sum(1)
        return out[:, 0] if vec else out

    def cell_positions(self) -> np.ndarray:
        """[N^2, 2] (row, col) of each grid cell on the actuator grid, (i - M) / g (float): where it is seen."""
        return self._positions

    def analysed(self) -> np.ndarray:
        """Flat indices [n_a] (every layer, ascending) of the cells an analysis updates: those within one cell
        (Chebyshev) of a valid actuator's grid point, the cells the interpolation reads. The others (the margin,
        the corners outside the pupil) are the forecast's alone: their lines were drawn from the conditional law
        of the cells behind them, whose linear extrapolation (A z ~ 1.9 z_1 - 0.96 z_2 + ...) is a recurrence with
        roots of modulus 0.98 along the flow. Increments there (an ensemble's sampled correlations with slopes they
        do not touch) would feed it every frame and grow without bound; left alone they stay the prior's."""
        N, g, M = self.side, self.oversample, self.margin
        near = np.zeros((N, N), dtype=bool)
        rc = M + g * self.geometry.actuator_rc
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                near[rc[:, 0] + dr, rc[:, 1] + dc] = True
        one = np.flatnonzero(near.ravel())
        return np.concatenate([l * N * N + one for l in range(self.n_layers)])


class VelocityRefiner:
    r"""Each layer's velocity refined from the model's own forecasts (``model.refine``; the layered KF's).

    The layered KF trusts what it saw hundreds of frames ago, so it needs the velocities to about a degree (8 m,
    noise 1: 2 deg on the 12.5 m/s layer cost 2 % of E, the estimated profiler's 4-7 deg 12 %: docs/layered.md);
    the profiler's lagged slope maps do not give that. A posterior mean x_{k-j} moved j frames at the velocities s
    predicts the POL slopes of frame k:

        r_k(s) = y_pol_k - D W_j(s) x_{k-j},    W_j(s): layer l read at q_l(a) = M + g a - f_l(k-j) - j s_l,

    in the snapshot's own grid (q holds the j frames' whole-cell moves), over the slopes whose actuators read, on
    every layer, only cells the snapshot's analysis updated (:meth:`LayeredModel.analysed`: the cells that
    entered since are unknown to it). Gauss-Newton on the 2L velocity components (cells per frame), J_k =
    d(D W_j(s) x_{k-j}) / ds by finite differences (``STEP``), the normal equations forgotten over T = ``window``
    frames, and each frame a 1 / T share of the step:

        H <- (1 - 1/T) H + J_k^T J_k,   b <- (1 - 1/T) b + J_k^T r_k(s),   s <- s + H^-1 b / T.

    The lag j = round(3 d / (v_max dt)) (the fastest prior layer crosses 3 subapertures; at least 2 frames):
    the longer the lag, the larger the displacement a velocity error makes, as long as the moved layers stay
    in the pupil. The fixed point is the velocity that predicts the slopes best; a profiler's estimate within
    ``ACCEPT`` of the refined velocity does not replace it (:meth:`LayeredModel.update`).

    Parameters
    ----------
    model : the layered model whose ``velocity`` [L, 2] it refines (clipped to the margin's limit).
    D : the Fried slopes of the actuator phases [p, n_act] (float64).
    window : T (frames).
    """

    STEP = 1e-3          # cells per frame: the finite-difference step of J

    def __init__(self, model: LayeredModel, D: torch.Tensor, window: int):
        self.model, self.D, self.window = model, D, int(window)
        prior = model.prior
        fastest = max(prior.layers.speeds)
        self.lag = max(2, round(3 * model.geometry.pitch / max(fastest * prior.dt, 1e-12)))
        N = model.side
        known = np.zeros(model.n_layers * N * N, dtype=bool)
        known[model.analysed()] = True
        self._known = known.reshape(model.n_layers, N, N)
        self._support = (D != 0).cpu().numpy()                                  # [p, n_act]
        self._cells = model.margin + model.oversample * model.geometry.actuator_rc.astype(float)   # [n_act, 2]
        self.reset()

    def reset(self) -> None:
        L = self.model.n_layers
        self.snapshots: list = []
        self.H, self.b, self.frames = np.zeros((2 * L, 2 * L)), np.zeros(2 * L), 0

    def _layer_phase(self, x: torch.Tensor, l: int, origin: np.ndarray, s: np.ndarray):
        """Layer l of snapshot x read at q = cells - origin - j s: the phase [n_act] and whether its four cells
        are known [n_act]."""
        N = self.model.side
        q = self._cells - origin - self.lag * s
        i0 = np.floor(q).astype(np.int64)
        inside = (i0 >= 0).all(1) & (i0 <= N - 2).all(1)
        i0 = np.clip(i0, 0, N - 2)
        t = torch.as_tensor(q - i0, dtype=x.dtype, device=x.device)
        known = self._known[l]
        ok = inside & known[i0[:, 0], i0[:, 1]] & known[i0[:, 0] + 1, i0[:, 1]] & known[i0[:, 0], i0[:, 1] + 1] \
            & known[i0[:, 0] + 1, i0[:, 1] + 1]
        grid = x[l * N * N:(l + 1) * N * N].view(N, N)
        r, c = torch.as_tensor(i0[:, 0], device=x.device), torch.as_tensor(i0[:, 1], device=x.device)
        ty, tx = t[:, 0], t[:, 1]
        phase = ((1 - ty) * ((1 - tx) * grid[r, c] + tx * grid[r, c + 1])
                 + ty * ((1 - tx) * grid[r + 1, c] + tx * grid[r + 1, c + 1]))
        return phase, ok

    def observe(self, x: torch.Tensor, y_pol: torch.Tensor) -> None:
        """Frame k's posterior mean x [L N^2] (at the model's current shifts) and POL slopes y_pol [p]: one
        Gauss-Newton accumulation against the snapshot of j frames before, then the velocity step."""
        model = self.model
        if len(self.snapshots) == self.lag:
            snap, origin = self.snapshots.pop(0)
            s = model.velocity
            parts, ok = [], np.ones(len(self._cells), dtype=bool)
            for l in range(model.n_layers):
                phase, known = self._layer_phase(snap, l, origin[l], s[l])
                parts.append(phase)
                ok &= known
            rows = ~self._support[:, ~ok].any(axis=1)                # slopes of predicted actuators only
            if rows.sum() > 2 * model.n_layers:
                rows_t = torch.as_tensor(rows, device=x.device)
                D = self.D[rows_t]
                base = sum(parts)
                r = (y_pol[rows_t] - D @ base).cpu().numpy()
                J = np.empty((int(rows.sum()), 2 * model.n_layers))
                for l in range(model.n_layers):
                    for axis in (0, 1):
                        moved = s[l].copy()
                        moved[axis] += self.STEP
                        phase, _ = self._layer_phase(snap, l, origin[l], moved)
                        J[:, 2 * l + axis] = (D @ (phase - parts[l])).cpu().numpy() / self.STEP
                lam = 1.0 - 1.0 / self.window
                self.H = lam * self.H + J.T @ J
                self.b = lam * self.b + J.T @ r
                self.frames += 1
                if self.frames >= self.window // 4:
                    step = np.linalg.lstsq(self.H, self.b, rcond=None)[0].reshape(-1, 2)
                    model.nudge(step / self.window)
        self.snapshots.append((x.clone(), model.shift.copy()))


def max_speed_cells(margin: int) -> float:
    """The fastest move per frame (cells, per axis) a margin of M cells holds: M - 1 less a rounding guard (the
    entering line and the two behind it outside the analysed cells, one frame's move ahead: module docstring)."""
    return margin - 1 - 1e-9


def grid_side(n_subaps: int, oversample: int, margin: int) -> int:
    """N = g n_subaps + 1 + 2 M: the cells on a side of a layer's grid (the actuator grid at h = d / g, plus M)."""
    return oversample * n_subaps + 1 + 2 * margin


def layered_bytes(n_subaps: int, oversample: int, margin: int, n_layers: int, members: int, element: int) -> int:
    """The layered ensemble X, its forecast and its transform's temporaries (3 L N^2 m), the grid sampler's draws
    (a complex [m / 2, T, T] per layer, T <= 4 N) and the extrusion operators (N^2 + 3 N^2 per axis)."""
    N = grid_side(n_subaps, oversample, margin)
    return element * (3 * n_layers * N * N * members + 4 * N * N) + 16 * members * 16 * N * N // 2


__all__ = ["LayeredModel", "LayeredNoise", "VelocityRefiner", "grid_side", "layered_bytes", "max_speed_cells"]
