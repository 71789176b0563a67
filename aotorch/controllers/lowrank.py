"""``controller=lrkf``: the Kalman filter on the layered state with a low-rank posterior (``model=layered``).

The layered KF (:class:`LayeredKF`) carries its covariance P [n, n] frame by frame; this law carries the prior
minus a correction of rank r,

    P_k = C_k - G_k G_k^T,   C_k = blockdiag(C_k,l) [n, n] the prior the model's forecast carries,  G_k [n, r],

with the layered KF's update, forecast and command:

    update      V = W P = W C_k - (W G) G^T [n_act, n];  x^a = x + V^T D^T S^-1 d  and  U [n_act, n] with
                U^T U = P H^T S^-1 H P  (LayeredKF.kalman_update),  so  P^a = C_k - G^a G^a^T,  G^a = [G, U^T];
    truncation  B = G^a^T Omega G^a = E diag(beta) E^T,  G <- G^a E_r  (the r largest beta),
                Omega = diag(1 + tau_c): tau_c the frames cell c's content will spend at the pupil's actuators
                (LayeredModel.dwell): what the correction knows of cells that leave is dropped first;
    forecast    x <- A_k x,  G <- A_k G  (LayeredModel.carry: the whole-cell moves, the entering lines A z,
                the boiling's sqrt(1 - b)),  C_k,l <- M C_k,l M^T + c_l B B^T per move of layer l
                (LayeredModel.propagate_prior; C_0,l = c_l Sigma_h): the forecast of C_k - G G^T is then
                A_k (C_k - G G^T) A_k^T + Q_k, the layered KF's. The Von Karman C_0 is not kept by the
                extrusion far from its stencil (0.3 % of the actuators' largest covariance after 400 frames at
                8 m): subtracting G G^T from it instead breaks P's positive definiteness at noise 0.01;
    command     u_k = F W(f_{k+1} + s) x.

Whatever the r, C_k - G G^T >= C_k - G^a G^a^T = P^a (the dropped columns G^a e_i (G^a e_i)^T are positive
semidefinite): the carried covariance stays above the exact posterior of every frame's own prior, so the gain is
a conservative one and, with the model right, the error covariance it leaves stays below C_k - G G^T <= C_k (the
Joseph form: (I - K H) Pi (I - K H)^T + K R K^T <= P^a for Pi <= P and K the gain of P). The ensemble laws on
the same state, whose sampled P can fall below the error's, diverge at m = 64-200 (docs/layered.md). At r >=
the rank of every frame's G^a the law is the layered KF.

Per frame: the Gram B and G^a E_r, n (r + n_act)^2 flop each, and an eigh of r + n_act; V, n n_act r; memory
n (r + n_act) for G^a and the prior's L blocks [N^2, N^2] (L N^4: the layers stay independent in it; the
layered KF's P has L^2 N^4).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..estimation.layered import grid_side
from ..schema import bounded
from ..turbulence import TurbulenceParams
from .base import KalmanTypeConfig
from .layered import LayeredKF


@dataclass
class LRKFConfig(KalmanTypeConfig):
    """``controller=lrkf`` (with ``model=layered``)."""

    name: str = "lrkf"
    rank: int = bounded(197, 1, 10**6, doc="r, the columns of the posterior's correction G (P = C_k - G G^T)")

    def check(self, run) -> list[tuple[str, str]]:
        if run.model.driving_noise != "layered":
            return [("model", f"controller=lrkf runs on the layered state: model=layered, got "
                              f"model={run.model.driving_noise}")]
        return super().check(run)


def lrkf_bytes(n_subaps: int, oversample: int, margin: int, n_layers: int, n_act: int, rank: int) -> int:
    """G^a and its product [n, r + n_act] (x 3), V [n_act, n] (x 2), the prior's blocks [L, N^2, N^2] and a
    block's transposed copy (float64)."""
    N2 = grid_side(n_subaps, oversample, margin) ** 2
    n = n_layers * N2
    return 8 * (3 * n * (rank + n_act) + 2 * n_act * n + (n_layers + 1) * N2 * N2)


class LowRankKF(LayeredKF):
    """The layered Kalman filter with P = C_k - G G^T, G [n, r] (module docstring)."""

    name = "lrkf"
    layered_only = True                 # its own form on the layered state (controllers.layered.layered_form)

    @classmethod
    def memory_bytes(cls, run, sizes, element):
        t, mc, c = run.telescope, run.model, run.controller
        layers = mc.carried_layers(run)
        r = min(c.rank, layers * grid_side(t.n_subaps, mc.oversample, mc.margin) ** 2)
        return [("controller.rank", f"the correction G [n, {r} + n_act] and its truncation",
                 lrkf_bytes(t.n_subaps, mc.oversample, mc.margin, layers, sizes.n_act, r))]

    def reset_covariance(self) -> None:
        """G_0 = [] and C_0,l = c_l Sigma_h: P_0 = C_0 = blockdiag(c_l Sigma_h)."""
        dev = self.x.device
        self.C = torch.stack([self.model.layer_covariance(l) for l in range(self.model.n_layers)]).to(
            dev, torch.float64)                                                    # C_k,l [L, N^2, N^2]
        self.G = torch.zeros(self.model.n_state, 0, device=dev, dtype=torch.float64)

    def rows(self) -> torch.Tensor:
        """V = W P = W C_k - (W G) G^T [n_act, n]: W C_k per layer, the bilinear read of C_k,l's rows."""
        m = self.model
        idx, w = m.interpolation()                                                 # [n_act, 4 L]
        n2, n_act = m.side ** 2, idx.shape[0]
        V = torch.empty(n_act, m.n_state, device=self.x.device, dtype=torch.float64)
        for l in range(m.n_layers):
            cells = idx[:, 4 * l:4 * l + 4] - l * n2
            read = self.C[l].index_select(0, cells.reshape(-1)).view(n_act, 4, n2)
            V[:, l * n2:(l + 1) * n2] = (read * w[:, 4 * l:4 * l + 4, None]).sum(1)
        return V.addmm_(m.phase(self.G), self.G.T, alpha=-1.0)

    def analysis(self, y_pol: torch.Tensor) -> None:
        """x_k^a from y_pol [p], then G <- the r leading columns of [G, U^T] in the dwell metric (in place)."""
        U = self.kalman_update(self.rows(), y_pol)
        Ga = torch.cat([self.G, U.T], 1)                                           # [n, r + n_act]
        r = min(self.cfg.rank, self.model.n_state)                                # rank n: nothing dropped
        if Ga.shape[1] > r:
            omega = 1.0 + torch.as_tensor(self.model.dwell(), device=Ga.device, dtype=Ga.dtype)
            _, E = torch.linalg.eigh(Ga.T @ (omega[:, None] * Ga))
            Ga = Ga @ E[:, -r:]
        self.G = Ga.contiguous()

    def covariance(self) -> torch.Tensor:
        """P = C_k - G G^T [n, n] (dense: for tests and diagnostics)."""
        return torch.block_diag(*self.C) - self.G @ self.G.T

    def forget(self, l: int) -> None:
        """Layer l back to its prior: x_l = 0, its rows of G 0 and C_k,l = c_l Sigma_h (no covariance with the
        other layers)."""
        n2 = self.model.side ** 2
        self.x[l * n2:(l + 1) * n2] = 0.0
        self.G[l * n2:(l + 1) * n2] = 0.0
        self.C[l] = self.model.layer_covariance(l).to(self.C)

    def forecast(self) -> None:
        """C_k,l <- M C_k,l M^T + c_l B B^T, then x <- A_k x, G <- A_k G (LayeredModel.propagate_prior, carry)."""
        self.model.propagate_prior(self.C)
        XG = self.model.carry(torch.cat([self.x[:, None], self.G], 1))
        self.x, self.G = XG[:, 0].contiguous(), XG[:, 1:].contiguous()

    def turbulence_changed(self, params: TurbulenceParams) -> None:
        """The model follows the parameters; a layer whose variance c_l changes scales C_k,l by c_l' / c_l and its
        rows of G by sqrt(c_l' / c_l): P' = Lambda (C_k - G G^T) Lambda stays positive semidefinite."""
        before = [float(v) for v in self.model.variance]
        super().turbulence_changed(params)
        n2 = self.model.side ** 2
        for l, (old, new) in enumerate(zip(before, self.model.variance)):
            if new != old and old > 0:
                self.G[l * n2:(l + 1) * n2] *= math.sqrt(float(new) / old)
                self.C[l] *= float(new) / old

    def summary(self) -> dict:
        return {**super().summary(), "rank": self.cfg.rank}
