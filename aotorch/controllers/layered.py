"""The ensemble laws on the layered frozen-flow state (``model=layered``): the ETKF and the LETKF, predictive.

The analysis is the ETKF's and the LETKF's, unchanged (Hunt et al. 2007; every domain in one batched
eigendecomposition); only the state and its forecast differ. With :class:`aotorch.estimation.layered.LayeredModel`
the members are the layers' grids X [L N^2, m] (no [phi_k; phi_{k-1}] blocks: frozen layers are the same
numbers one frame later, moved):

    forecast  X_{k+1|k} = advance(X_{k|k})       (whole-cell moves, the entering lines drawn, optional boiling),
    observe   HX = D W(f_k) X                    (the slopes of the sum of the layers at the frame y_{k+1} sees),
    command   u_k = F W(f_k + s) mean(X_{k+1|k})  (the layers predicted for the frame in which u_k acts),

so the command is a two-frame prediction of the flow, where the random-walk laws hold the last estimate.
The LETKF's domain b holds the cells of every layer whose position on the actuator grid is nearest an actuator of
b (each cell in exactly one domain, so the scatter is a partition), with its observation region, taper and
padding as for the actuator state; the differential-piston step adds c_b f_l to the cells of layer l in domain b,
so the sum of the layers moves by c_b there.
"""
from __future__ import annotations

import numpy as np
import scipy.spatial
import torch

from .etkf import ETKF, Forecast
from .letkf import LETKF


class LayeredETKF(ETKF):
    """:class:`ETKF` on the layered state (module docstring); built for ``controller=etkf model=layered``."""

    def reset(self) -> None:
        """Initial ensemble: every layer from its prior on the grid, aligned with the frame y_0 sees."""
        self.model.reset()
        self.set_noise_variance(self.plant.noise_variance)
        self.generator.manual_seed(self.seed + 7_919)
        X = self.model.initial(self.m, self.generator)
        self.forecast = Forecast(X, None, 1.0, self.observe(X))
        self.pol.reset()
        self.offset = None
        self.spread0 = float(self.spread())
        self.k = 0
        self._innovation = None

    def forecast_from(self, X: torch.Tensor) -> Forecast:
        """X_{k+1|k} = advance(X_{k|k}) and its slopes."""
        X = self.forecast_ensemble(X, self.draw())
        return Forecast(X, None, 1.0, self.observe(X))

    def draw(self):
        """The forecast's draws (entering lines, boiling) from the law's generator."""
        return self.model.draw(self.m, self.generator)

    def forecast_ensemble(self, X: torch.Tensor, noise) -> torch.Tensor:
        return self.model.advance(X, noise)

    def observe(self, X: torch.Tensor) -> torch.Tensor:
        """HX = D W(f) X [p, m]."""
        return self.plant.fried.apply(self.model.phase(X))

    @property
    def rows(self) -> torch.Tensor:
        """Flat indices of the analysed cells (:meth:`aotorch.estimation.layered.LayeredModel.analysed`)."""
        if getattr(self, "_rows", None) is None:
            self._rows = torch.as_tensor(self.model.analysed(), device=self.plant.device)
        return self._rows

    def analysed_rows(self, f: Forecast) -> torch.Tensor:
        """The analysed cells' rows of the forecast [n_a, m]."""
        return f.X.index_select(0, self.rows)

    def analysis(self, y: torch.Tensor) -> torch.Tensor:
        """X_{k|k} [L N^2, m]: the forecast with its analysed cells updated."""
        return self.forecast.X.index_copy(0, self.rows, self.update(y))

    def state_mean(self) -> torch.Tensor:
        """mean(X_{k+1|k}) [L N^2], plus the command-only piston offset where there is one."""
        mean = self.forecast.X.mean(dim=1)
        return mean if self.offset is None else mean + self.offset

    def prediction(self) -> torch.Tensor:
        """W(f + s) mean(X): the layers' sum at the actuators in the frame the command acts."""
        return self.model.phase(self.state_mean(), 1.0)

    def spread(self) -> torch.Tensor:
        return self.model.phase(self.forecast.X, 1.0).std(dim=1).mean()

    def summary(self) -> dict:
        return {"members": self.m, "inflation": self.cfg.inflation, "model_noise": self.cfg.model_noise,
                "solver": self.cfg.solver, "sampler": self.model.sampler.method,
                "sampler_torus": self.model.sampler.T, **self.model.summary()}


class LayeredLETKF(LayeredETKF, LETKF):
    """:class:`LETKF` on the layered state (module docstring); built for ``controller=letkf model=layered``."""

    def __init__(self, plant, cfg, *, model, seed=0):
        super().__init__(plant, cfg, model=model, seed=seed)
        dev = plant.device
        rows = model.analysed()
        N2 = model.side ** 2
        # each analysed cell belongs to the domain of the actuator nearest its position on the actuator grid
        nearest = scipy.spatial.cKDTree(plant.geometry.actuator_rc).query(model.cell_positions()[rows % N2])[1]
        offset, domain_of, members = 0, [], []
        for d in self.decs:
            dom = d.domain_of_actuator[nearest]                                    # [n_a]
            order = np.argsort(dom, kind="stable")
            counts = np.bincount(dom, minlength=d.n_domains)
            members += [order[a:b] for a, b in zip(np.cumsum(counts) - counts, np.cumsum(counts))]
            domain_of.append(dom + offset)
            offset += d.n_domains
        n_a, n_max = len(rows), max(len(r) for r in members)
        state_idx = np.full((len(members), n_max), n_a, dtype=np.int64)          # sentinel: one past the end
        for b, r in enumerate(members):
            state_idx[b, :len(r)] = r
        state_idx = torch.as_tensor(state_idx, device=dev)
        valid = state_idx < n_a
        self.state_gather = torch.where(valid, state_idx, 0)
        self.scatter_to, self.scatter_from = state_idx[valid], torch.nonzero(valid.flatten()).squeeze(1)
        self.n_rows, self.n_max, self.blocks = n_a, n_max, 1
        self.domain_rows = tuple(len(r) for r in members)
        self.cell_domain = torch.as_tensor(np.stack(domain_of), device=dev)           # [partitions, n_a]
        self.cell_layer = torch.as_tensor(rows // N2, device=dev)                     # [n_a]

    def reset(self) -> None:
        super().reset()
        post = self.cfg.piston == "remove" and not self.cfg.piston_in_loop
        self.offset = self.forecast.X.new_zeros(self.model.n_state) if post else None

    def update(self, y: torch.Tensor) -> torch.Tensor:
        """The LETKF's update of the analysed cells [n_a, m]; without the piston in the loop the offset stays in
        cell space (no a: the layers are frozen)."""
        out = self.scatter(self.local_analysis(self.local_problem(y)))
        if self.cfg.piston != "remove":
            return out
        shift = self.piston(out, y)
        if self.cfg.piston_in_loop:
            return out + shift[:, None]
        self.offset = torch.zeros_like(self.offset).index_copy_(0, self.rows, shift)
        return out

    def piston(self, rows: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """c = G^+ (y_pol - D W(f) mean(X^a)) [B] of the analysed cells' rows [n_a, m], put on them: c_b f_l for
        layer l's cells in domain b [n_a] (summed over the partitions, as the LETKF's E c is)."""
        mean = self.forecast.X.mean(dim=1).index_copy(0, self.rows, rows.mean(dim=1))
        c = self.piston_solve @ (y - self.plant.fried.apply(self.model.phase(mean)))
        fractions = torch.as_tensor(self.model.layers.fractions, device=c.device, dtype=c.dtype)
        return fractions[self.cell_layer] * c[self.cell_domain].sum(dim=0)


LAYERED_FORMS: dict[type, type] = {ETKF: LayeredETKF, LETKF: LayeredLETKF}


def layered_form(cls: type) -> type | None:
    """The law class that runs ``cls``'s analysis on the layered state (None: it has none)."""
    return LAYERED_FORMS.get(cls)
