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
        self.proposal = None                    # velocities [L, 2] a profiler proposed (with ``refine``)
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
        ``refine``, the velocities stay the refined ones and the new ones are a ``proposal`` that a layer takes
        when it predicts the slopes better (:class:`VelocityRefiner`)."""
        refined = self.velocity.copy()
        self._set(*self.target(params))
        if self.refine:
            self.proposal, self.velocity = self.velocity, refined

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

    def carry(self, X: torch.Tensor) -> torch.Tensor:
        """X [L N^2, m] one frame later without draws (in place): X <- A_k X, the boiling's sqrt(1 - b) and every
        whole-cell move of :meth:`plan` with its entering line A z; f_l += s_l. The forecast of a mean, and of a
        factor G of a covariance G G^T (A_k G G^T A_k^T = (A_k G)(A_k G)^T)."""
        if self.boiling > 0:
            X.mul_(math.sqrt(1.0 - self.boiling))
        for l, axis, toward in self.plan():
            self._move(X, l, axis, toward, None)
        self._step_shift()
        return X

    def _move(self, X: torch.Tensor, l: int, axis: int, toward: int, xi: torch.Tensor | None) -> None:
        """One whole-cell move of layer l's grid in X [L N^2, m] (in place): roll, then the entering line
        A z (+ sqrt(c_l) B xi)."""
        self._move_layer(X.view(self.n_layers, self.side ** 2, X.shape[1])[l], l, axis, toward, xi)

    def _move_layer(self, X: torch.Tensor, l: int, axis: int, toward: int, xi: torch.Tensor | None) -> None:
        """The same move of one layer's rows X [N^2, m] (in place)."""
        N, m = self.side, X.shape[1]
        grid = X.view(N, N, m)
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
        return torch.block_diag(*[self.layer_covariance(l) for l in range(self.n_layers)])

    def layer_covariance(self, l: int) -> torch.Tensor:
        """c_l Sigma_h [N^2, N^2]: layer l's block of :meth:`prior_covariance` (whatever the grid's shift: the
        prior is translation invariant)."""
        if self._unit is None:                                     # the grid sampler's exact covariance
            self._unit = self.sampler.covariance(self.dtype, self.device)
        return self.variance[l] * self._unit

    def propagate(self, x: torch.Tensor, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean and covariance one frame later, the forecast of a Kalman filter on the layered state:

            x <- A_k x,   P <- A_k P A_k^T + Q_k,

        A_k the frame's whole-cell moves (:meth:`plan`) and boiling, Q_k their draws' covariance: each move
        M (roll, entering line A z) maps P to M P M^T + c_l B B^T on the line's cells; boiling b maps P to
        (1 - b) P + b blockdiag(c_l Sigma_h). x [L N^2] and P [L N^2, L N^2] are updated in place; f_l += s_l."""
        n2 = self.side ** 2
        if self.boiling > 0:
            P.mul_(1.0 - self.boiling)
            for l in range(self.n_layers):
                P[l * n2:(l + 1) * n2, l * n2:(l + 1) * n2].add_(self.layer_covariance(l).to(P), alpha=self.boiling)
        for l, axis, toward in self.plan():
            self._congruence(P, l, axis, toward, l * n2)
        self.carry(x[:, None])                                                       # x <- A_k x; f_l += s_l
        return x, P

    def propagate_prior(self, C: torch.Tensor) -> torch.Tensor:
        """The prior's blocks C [L, N^2, N^2] one frame later (in place; the shifts are not stepped: call before
        :meth:`carry`): per layer C_l <- M C_l M^T + c_l B B^T for each whole-cell move of :meth:`plan` and
        C_l <- (1 - b) C_l + b c_l Sigma_h for the boiling; the layers stay independent. From C_l = c_l Sigma_h
        this is the prior the model's own forecast keeps, A_k C A_k^T + Q_k (:meth:`propagate` without the data),
        which the extrusion keeps equal to the Von Karman one only near the stencil (0.3 % of the actuators'
        largest covariance after 400 frames at 8 m, test_layered)."""
        if self.boiling > 0:
            for l in range(self.n_layers):
                C[l].mul_(1.0 - self.boiling).add_(self.layer_covariance(l).to(C), alpha=self.boiling)
        for l, axis, toward in self.plan():
            self._congruence(C[l], l, axis, toward, 0)
        return C

    def _congruence(self, P: torch.Tensor, l: int, axis: int, toward: int, offset: int) -> None:
        """P <- M P M^T + c_l B B^T for one whole-cell move M of layer l (in place): P square, symmetric and
        contiguous, layer l's N^2 rows and columns from ``offset`` on (the full covariance, or one layer's block)."""
        rows = P[offset:offset + self.side ** 2]                                     # layer l's rows (a view)
        self._move_layer(rows, l, axis, toward, None)                                # M P
        P.copy_(P.T.contiguous())                                                    # (M P)^T = P M^T
        self._move_layer(rows, l, axis, toward, None)                                # M P M^T
        new = offset + self._new[axis, toward]
        P[new[:, None], new[None, :]] += self.variance[l] * self._BBt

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

    def dwell(self) -> np.ndarray:
        """[L N^2] for every cell, the frames its content will spend at the pupil's actuators from this frame on:
        the content of cell q of layer l is at the actuator-grid point (q + f_l + t s_l - M) / g at frame t (s_l
        its move per frame, in cells); counted at the nearest valid actuator every t_l = floor(1 / |s_l|)
        frames (one cell's move; 1 at least) for the N samples of its crossing of the grid (a still layer: every
        N frames, N samples)."""
        N, g, M = self.side, self.oversample, self.margin
        A = self.geometry.n_subaps + 1
        valid = np.zeros((A, A), dtype=bool)
        valid[tuple(self.geometry.actuator_rc.T)] = True
        q = g * self._positions + M                                              # [N^2, 2] the cells' (row, col)
        out = []
        for l in range(self.n_layers):
            s = self.velocity[l]
            speed = math.hypot(*s)
            t = N if speed == 0 else max(1, math.floor(1.0 / speed))
            at = np.rint((q[None] + self.shift[l] + t * np.arange(N)[:, None, None] * s - M) / g).astype(int)
            inside = ((at >= 0) & (at < A)).all(-1)                              # [N, N^2]
            seen = np.zeros(inside.shape, dtype=bool)
            seen[inside] = valid[at[inside][:, 0], at[inside][:, 1]]
            out.append(t * seen.sum(0))
        return np.concatenate(out).astype(float)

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
    entered since are unknown to it); m_k(d), the mean of r_k^2 with layer l displaced by d, compared over the
    same slopes, is the criterion of four rules:

    - refinement: Gauss-Newton on the 2L velocity components (cells per frame), J_k = d(D W_j(s) x_{k-j}) / ds by
      finite differences (``STEP``), the normal equations forgotten over T = ``window`` frames, and each frame a
      1 / T share of the step:

          H <- (1 - 1/T) H + J_k^T J_k,   b <- (1 - 1/T) b + J_k^T r_k(s),   s <- s + H^-1 b / T;

    - detection (a layer that turned, beyond Gauss-Newton's reach): each frame one layer l (in turn) is read at
      every displacement d of a grid (half a subaperture apart, up to j ``SEARCH_SPEED`` x the fastest prior
      layer's move), the others at j s; a layer is detected when, at two searches of l in a row, the best d at
      least a subaperture from j s_l (with its parabola refinement, within a subaperture of the one before)
      predicts the slopes better than both j s_l and layer l left out (predicted 0: a displacement that reads
      cells the posterior hardly knows beats a wrong prediction, not the absence of one) by ``MARGIN``:
      m_k(d) < (1 - MARGIN) min(m_k(j s_l), m_k(0)), all over the same slopes. The search waits T frames: before
      the layers' relative motion has separated them, the posterior splits the observed sum between the layers
      loosely, and a layer read at another layer's velocity can predict better;
    - tracking: the snapshot of the detection (j frames old, taken before the turn it shows) is kept, and for
      ``TRACK`` x j frames more the best displacement d_a of layer l at its age a (the others at a s) is found
      the same way; after a turn d_a = d_0 + a v, so the least-squares slope of d_a against a is the new
      velocity, free of the bias of a posterior estimated at the old one (a search on the posterior of the
      frames after the turn finds about v + (a' / j) (v - s_l), a' the age of its information). A slope beyond
      the refinement's reach, within the searched speeds and with the d_a on its line to half a subaperture
      (rms) replaces s_l; then the normal equations start again, the law forgets layer l (``forget``: its
      cells, estimated at the old velocity, would carry the wrong displacement into the forecasts) and the
      searches wait j + T frames again (the snapshots refill; the forgotten layer's share of the slopes
      settles between the layers);
    - proposals (a profiler's estimate, :meth:`LayeredModel.update`): a layer's proposed velocity replaces s_l,
      as a tracked one does, when it lies beyond the refinement's reach (a subaperture of displacement over j
      frames; nearer, the refinement knows better than the profiler's maps) and passes the detection's test once.

    The lag j = round(3 d / (v_max dt)) (the fastest prior layer crosses 3 subapertures; at least 2 frames):
    the longer the lag, the larger the displacement a velocity error makes, as long as the moved layers stay
    in the pupil. The fixed point is the velocity that predicts the slopes best.

    Parameters
    ----------
    model : the layered model whose ``velocity`` [L, 2] it refines (clipped to the margin's limit).
    D : the Fried slopes of the actuator phases [p, n_act] (float64).
    window : T (frames).
    forget : called with l when a tracking or a proposal moves layer l (the law forgets that layer's
        estimate), or None.
    """

    STEP = 1e-3          # cells per frame: the finite-difference step of J
    MARGIN = 0.1         # the relative drop of the misfit m_k a displacement needs (twice in a row to detect)
    SEARCH_SPEED = 2.0   # the searched speeds: up to this times the fastest prior layer
    OVERLAP = 0.5        # a velocity is compared over at least this share of the slopes predicted at s
    TRACK = 0.5          # a detected layer is tracked over this times j frames more

    def __init__(self, model: LayeredModel, D: torch.Tensor, window: int, forget=None):
        self.model, self.D, self.window, self.forget = model, D, int(window), forget
        prior = model.prior
        fastest = max(prior.layers.speeds)
        self.lag = max(2, round(3 * model.geometry.pitch / max(fastest * prior.dt, 1e-12)))
        N = model.side
        known = np.zeros(model.n_layers * N * N, dtype=bool)
        known[model.analysed()] = True
        self._known = known.reshape(model.n_layers, N, N)
        self._support = (D != 0).cpu().numpy()                                  # [p, n_act]
        self._support_f = torch.as_tensor(self._support.T, dtype=torch.float32, device=D.device)   # [n_act, p]
        self._cells = model.margin + model.oversample * model.geometry.actuator_rc.astype(float)   # [n_act, 2]
        # the searched displacements: every half subaperture (g / 2 cells), within j SEARCH_SPEED v_max per j frames
        self._half = model.oversample / 2
        self._reach = min(self.SEARCH_SPEED * fastest * prior.dt / model.spacing, max_speed_cells(model.margin))
        self.moves = 0
        self.reset()

    def reset(self) -> None:
        L = self.model.n_layers
        self.snapshots: list = []
        self.H, self.b, self.frames = np.zeros((2 * L, 2 * L)), np.zeros(2 * L), 0
        self.seen, self.searches, self._found, self._track = 0, 0, [None] * L, None
        self.model.proposal = None

    def _disc(self, age: int) -> np.ndarray:
        """[C, 2] displacements (cells) every half subaperture within ``age`` frames at the searched speeds."""
        n = int(age * self._reach // self._half)
        d = np.arange(-n, n + 1) * self._half
        grid = np.stack(np.meshgrid(d, d, indexing="ij"), -1).reshape(-1, 2)
        return grid[np.hypot(grid[:, 0], grid[:, 1]) <= age * self._reach]

    def _read(self, x: torch.Tensor, l: int, origin: np.ndarray, shift: np.ndarray):
        """Layer l of snapshot x read at q = cells - origin - d for the displacements d [C, 2] (cells): the phases
        [C, n_act] and whether the four cells of each are known [C, n_act] (bilinear, in the snapshot's grid)."""
        N = self.model.side
        q = self._cells[None] - origin - np.atleast_2d(shift)[:, None, :]                 # [C, n_act, 2]
        i0 = np.floor(q).astype(np.int64)
        inside = (i0 >= 0).all(2) & (i0 <= N - 2).all(2)
        i0 = np.clip(i0, 0, N - 2)
        t = torch.as_tensor(q - i0, dtype=x.dtype, device=x.device)
        r, c = i0[..., 0], i0[..., 1]
        known = self._known[l]
        ok = inside & known[r, c] & known[r + 1, c] & known[r, c + 1] & known[r + 1, c + 1]
        grid = x[l * N * N:(l + 1) * N * N]
        base = torch.as_tensor(r * N + c, device=x.device)
        ty, tx = t[..., 0], t[..., 1]
        phase = ((1 - ty) * ((1 - tx) * grid[base] + tx * grid[base + 1])
                 + ty * ((1 - tx) * grid[base + N] + tx * grid[base + N + 1]))
        return phase, ok

    def _parts(self, snap, origin, age: int):
        """Every layer of a snapshot ``age`` frames old read at its displacement age s_l: (phases, known) lists."""
        read = [self._read(snap, l, origin[l], age * self.model.velocity[l]) for l in range(self.model.n_layers)]
        return [p[0] for p, _ in read], [o[0] for _, o in read]

    def _misfit(self, snap, origin, parts, oks, l: int, shifts: np.ndarray, y_pol: torch.Tensor):
        """(m_k(d) / m_k(s), m_k(d) / m_k(0)) [C] each: the mean squared residual of the slopes predicted with
        layer l at each displacement d of ``shifts`` [C, 2] and the others as read (``parts``, ``oks``), over the
        slopes of known actuators, against that of the parts as read and that of the others alone (layer l
        predicted 0) over the same slopes (inf: fewer than ``OVERLAP`` of the slopes the parts predict, where
        the comparison rests on too few)."""
        phase, ok = self._read(snap, l, origin[l], shifts)
        others = sum((parts[o] for o in range(self.model.n_layers) if o != l), torch.zeros_like(parts[l]))
        as_read = np.logical_and.reduce(oks)          # [n_act]: every layer known as read
        ok = ok & as_read                             # and known as read: the residuals over the same slopes
        bad = torch.as_tensor(~ok, dtype=torch.float32, device=self.D.device) @ self._support_f   # [C, p]
        rows = (bad == 0).to(phase.dtype)
        r2 = (y_pol[None] - (others + phase) @ self.D.T).square()                         # [C, p]
        zero = y_pol - self.D @ others
        r2_s, r2_0 = (zero - self.D @ parts[l]).square(), zero.square()                  # [p]
        at_s = ~self._support[:, ~as_read].any(axis=1)                                   # [p]: the rows as read
        count = rows.sum(1).cpu().numpy()
        enough = (count > 2 * self.model.n_layers) & (count >= self.OVERLAP * at_s.sum())
        tiny = torch.finfo(r2.dtype).tiny
        sums = (r2 * rows).sum(1)
        return tuple(np.where(enough, (sums / (rows @ r).clamp(min=tiny)).cpu().numpy(), np.inf) for r in (r2_s, r2_0))

    def _best(self, snap, origin, parts, oks, l: int, shifts: np.ndarray, y_pol, keep=None):
        """The displacement of ``shifts`` [C, 2] (among ``keep``) that predicts the slopes best, refined by a
        parabola through its grid neighbours per axis, if it beats both the parts as read and layer l left out
        by ``MARGIN`` (else None)."""
        m, m0 = self._misfit(snap, origin, parts, oks, l, shifts, y_pol)
        score = m if keep is None else np.where(keep, m, np.inf)
        best = int(np.argmin(score))
        if not max(m[best], m0[best]) < 1 - self.MARGIN:
            return None
        d = shifts[best].copy()
        for axis in (0, 1):
            near = [int(np.argmin(np.hypot(*(shifts - (shifts[best] + sign * self._half * np.eye(2)[axis])).T)))
                    for sign in (-1, 1)]
            lo, hi = m[near[0]], m[near[1]]
            curve = lo + hi - 2 * m[best]
            if np.isfinite(lo) and np.isfinite(hi) and curve > 0:
                d[axis] += self._half * 0.5 * (lo - hi) / curve
        return d

    def _search(self, snap, origin, parts, oks, y_pol: torch.Tensor) -> None:
        """One layer's detection (class docstring): twice in a row a displacement beyond the refinement's reach
        predicts the slopes better, and the layer's tracking starts from this snapshot."""
        model = self.model
        l = self.searches % model.n_layers
        self.searches += 1
        shifts = self._disc(self.lag)
        far = np.hypot(*(shifts - self.lag * model.velocity[l]).T) >= model.oversample
        d = self._best(snap, origin, parts, oks, l, shifts, y_pol, far) if far.any() else None
        found, self._found[l] = self._found[l], d
        if d is not None and found is not None and np.hypot(*(found - d)) < model.oversample:
            self._track = (l, snap, origin, self.lag, [])           # a clean snapshot: the change came since

    def _follow(self, y_pol: torch.Tensor) -> None:
        """One frame of a layer's tracking: the displacement d_k of layer l from the frozen snapshot that predicts
        frame k best; after ``TRACK`` x j frames the velocity is the least-squares slope of d_k against the age."""
        model = self.model
        l, snap, origin, age, samples = self._track
        age += 1
        parts, oks = self._parts(snap, origin, age)
        d = self._best(snap, origin, parts, oks, l, self._disc(age), y_pol)
        if d is not None:
            samples.append((age, d))
        self._track = (l, snap, origin, age, samples)
        if age < self.lag * (1 + self.TRACK):
            return
        self._track = None
        if len(samples) < 3:
            return
        ages = np.array([a for a, _ in samples], dtype=float)
        shifts = np.array([d for _, d in samples])
        fit, residual, *_ = np.polyfit(ages, shifts, 1, full=True)          # fit [2 (slope, offset), 2 axes]
        w = fit[0]
        straight = np.sqrt(residual.sum() / len(samples)) < self._half     # d_a on a line, to half a subaperture
        beyond = np.hypot(*(w - model.velocity[l])) * self.lag >= model.oversample    # the refinement's reach
        if straight and np.hypot(*w) <= self._reach and beyond:
            self._move(l, w)

    def _move(self, l: int, c: np.ndarray) -> None:
        """Layer l to the velocity c [2] (a tracking's or a proposal's): the normal equations start again, the law
        forgets the layer and the searches wait j + T frames (class docstring)."""
        model = self.model
        model.nudge(np.where(np.arange(model.n_layers)[:, None] == l, c - model.velocity[l], 0.0))
        self.H[:], self.b[:], self.frames = 0.0, 0.0, 0
        self._found, self.moves = [None] * model.n_layers, self.moves + 1
        if self.forget is not None:
            self.forget(l)
        self.snapshots, self.seen = [], 0                # the ring refills, then T frames before a search

    def _proposals(self, snap, origin, parts, oks, y_pol: torch.Tensor) -> None:
        """The layers whose proposed velocity (``model.proposal``) lies beyond the refinement's reach (a
        subaperture of displacement over j frames) and predicts the slopes better take it (the search's test)."""
        model = self.model
        proposal, model.proposal = model.proposal, None
        for l in range(model.n_layers):
            s = model.velocity[l]
            if np.hypot(*(proposal[l] - s)) * self.lag < model.oversample:
                continue
            m, m0 = self._misfit(snap, origin, parts, oks, l, self.lag * proposal[l][None], y_pol)
            if max(m[0], m0[0]) < 1 - self.MARGIN:
                self._move(l, proposal[l])

    def observe(self, x: torch.Tensor, y_pol: torch.Tensor) -> None:
        """Frame k's posterior mean x [L N^2] (at the model's current shifts) and POL slopes y_pol [p]: the
        proposals, one layer's search and one Gauss-Newton accumulation against the snapshot of j frames before,
        then the velocity step."""
        model = self.model
        if len(self.snapshots) == self.lag:
            snap, origin = self.snapshots.pop(0)
            before = model.velocity.copy()
            parts, oks = self._parts(snap, origin, self.lag)
            if model.proposal is not None:
                self._proposals(snap, origin, parts, oks, y_pol)
            self.seen += 1
            if self._track is not None:
                self._follow(y_pol)
            elif self.seen > self.window:              # the layers' split has settled (class docstring)
                self._search(snap, origin, parts, oks, y_pol)
            if not np.array_equal(before, model.velocity):    # a proposal or a tracking moved a layer
                parts, oks = self._parts(snap, origin, self.lag)
            s = model.velocity
            ok = np.logical_and.reduce(oks)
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
                        phase, _ = self._read(snap, l, origin[l], self.lag * moved)
                        J[:, 2 * l + axis] = (D @ (phase[0] - parts[l])).cpu().numpy() / self.STEP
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
