"""The local ETKF (LETKF): every domain's analysis in one batched eigendecomposition, plus piston removal."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from ..geometry import Decomposition, decompose
from ..schema import bounded, described, one_of
from .base import Overlay
from .etkf import ETKF, EnsembleConfig, LocalProblem


@dataclass
class LETKFConfig(EnsembleConfig):
    """``controller=letkf``: the ETKF's fields plus the domain decomposition (defaults: the telescope's preset)."""

    name: str = "letkf"
    domains_per_side: int = bounded("${telescope.domains_per_side}", 1, 1000,
                                    doc="estimation domains per side of the actuator grid")
    margin: int = bounded("${telescope.domain_margin}", 0, 1000,
                          doc="observation region: subapertures around the domain")
    min_actuators: int = bounded("${telescope.domain_min_actuators}", 1, 1_000_000,
                                 doc="smaller domains merge into a neighbour")
    piston: str = one_of("remove", ("none", "remove"), doc="differential pistons between domains")
    piston_in_loop: bool = described(True, doc="true: correct the analysed ensemble; false: only the command")
    partitions: int = bounded(1, 1, 2, doc="2: add a partition shifted by half a domain, average the analyses")
    taper: Optional[float] = bounded(None, 0, None, lo_open=True,
                                     doc="Gaussian localisation of r_inv in subapertures (null: none)")

    def check(self, run) -> list[tuple[str, str]]:
        out = super().check(run)
        ns = run.telescope.n_subaps
        if self.domains_per_side > ns + 1:
            out.append(("controller.domains_per_side", f"must be <= {ns + 1} (actuators per side of "
                                                       f"telescope.n_subaps = {ns}), got {self.domains_per_side}"))
        if self.margin > ns:
            out.append(("controller.margin", f"must be <= telescope.n_subaps = {ns}, got {self.margin}"))
        return out


class LETKF(ETKF):
    """Domain-decomposed ETKF (Hunt et al. 2007, sec. 2.3; the paper's local ETKF).

    The actuators are split into B estimation domains (:func:`aotorch.geometry.decompose`); domain b analyses its
    local state (its actuators in both blocks of x) with the slopes of its observation region. All domains are
    padded to n_max / p_max and stacked:

        Xl = X[state_idx]  [B, n_max, m],   HXl = HX[obs_idx]  [B, p_max, m],   yl = y[obs_idx],
        r_inv_l = r_inv[obs_idx] * taper  (0 on padding)   [B, p_max],
        Xa_l = etkf_analysis(Xl, HXl, yl, r_inv_l, rho)     (one batched square root of [B, m, m]),

    (:meth:`local_problem`, :meth:`local_analysis`), then the estimation-domain rows are scattered back
    (:meth:`scatter`; each actuator belongs to exactly one domain). The padding indices point at row 0: padded
    observations have r_inv = 0 (the analysis masks them out) and padded state rows are never scattered back, so
    padding changes nothing and costs no copy. With the ETKF's noise localisation (default) the rows transformed
    are the domain's phi_{k-1} block (n_max / 2 rows) and phi_k^a = a phi_{k-1}^a + V follows (see :class:`ETKF`);
    otherwise both blocks (n_max rows). The layout is built once for the rows the configuration transforms.

    Differential pistons (``piston=remove``): slopes inside a domain do not see its mean, so the reassembled
    mean has steps between domains. With E [n_act, B] the domain indicator and G = D E [p, B] (non-zero only on
    subapertures straddling a boundary), the offsets c = G^+ (y_pol - D phi_bar_{k-1}), the minimum-norm least
    squares solution (the unobservable global piston gets none), are added to the analysed mean: to every member
    (``piston_in_loop=true``, the ensemble itself is corrected) or only to the mean the command is computed from
    (``piston_in_loop=false``, a post-processing: :attr:`offset`, the piston of phi_k^a, which the forecast
    carries as a times that offset into the command's mean).

    ``partitions=2`` (the paper's perspective): a second partition shifted by half a domain is analysed in the
    same batch and each row's two analyses are averaged, so no boundary of one partition is a boundary of the
    other; the piston fit then uses both partitions' domain indicators, E = [E_1, E_2].

    Optional ``taper`` (subapertures): r_inv_l *= exp(-dist^2 / (2 taper^2)), dist the Chebyshev distance from
    the bounding box of the subapertures touching the domain to the subaperture centre (observation localisation,
    Hunt et al. 2007 sec. 2.3).
    """

    name = "letkf"

    def __init__(self, plant, cfg: LETKFConfig, *, model, seed=0):
        super().__init__(plant, cfg, model=model, seed=seed)
        g = plant.geometry
        dev, dt = plant.device, plant.dtype
        self.decs = self.decompositions(cfg, g)
        self.n_domains = sum(d.n_domains for d in self.decs)
        self.n_max, self.p_max = max(d.n_max for d in self.decs), max(d.p_max for d in self.decs)
        # x = [phi_k; phi_{k-1}] (2 n rows) or, with noise localisation, its observed block phi_{k-1} (n rows)
        self.blocks = 1 if cfg.noise_localisation else 2
        n = g.n_actuators
        pads = [d.padded_indices(n, g.n_valid_subaps, self.blocks, self.n_max, self.p_max) for d in self.decs]
        state_idx = torch.as_tensor(np.concatenate([s for s, _ in pads]), device=dev)
        # padded state rows read row 0 and are never scattered back: any value they hold is harmless
        valid = state_idx < self.blocks * n
        self.state_gather = torch.where(valid, state_idx, 0)                        # [B, blocks n_max / 2]
        self.scatter_to, self.scatter_from = state_idx[valid], torch.nonzero(valid.flatten()).squeeze(1)
        self.n_rows = self.blocks * n                                             # rows the analysis returns
        self.domain_rows = tuple(self.blocks * len(a) for d in self.decs for a in d.actuators)
        self.domain_obs = tuple(2 * len(s) for d in self.decs for s in d.subaps)
        self.obs_idx = torch.as_tensor(np.concatenate([o for _, o in pads]), device=dev)
        padded = self.obs_idx >= g.n_slopes
        # padded observations read slope 0 and get r_inv = 0: etkf_weights masks them out whatever they hold
        self.obs_gather = torch.where(padded, 0, self.obs_idx)
        self.obs_weight = torch.where(padded, 0.0, self._taper(dev, dt))          # [B, p_max]
        E = torch.zeros(n, self.n_domains, device=dev, dtype=dt)
        labels = np.concatenate([d.domain_of_actuator + sum(e.n_domains for e in self.decs[:j])
                                 for j, d in enumerate(self.decs)])
        E[torch.arange(n, device=dev).repeat(cfg.partitions), torch.as_tensor(labels, device=dev)] = 1.0
        self.E = E
        G = plant.fried.apply(E)                                 # [p, B]: non-zero on boundary subapertures only
        # minimum-norm least squares: the global piston (G 1 = 0) gets no offset; one domain -> c = 0. Computed in
        # float64: in float32 the null singular value (~1e-7) would pass the cut and invert into a huge piston.
        self.piston_solve = torch.linalg.pinv(G.double(), rtol=1e-10).to(dt)     # [B, p]

    @staticmethod
    def decompositions(cfg: LETKFConfig, geometry) -> list[Decomposition]:
        """The partitions of ``cfg`` on ``geometry`` (the second one shifted by half a domain)."""
        return [decompose(geometry, cfg.domains_per_side, cfg.margin, cfg.min_actuators, shifted=bool(j))
                for j in range(cfg.partitions)]

    @classmethod
    def geometry_overlay(cls, cfg, geometry) -> Overlay:
        """The domains of every partition and their observation regions."""
        d = cfg.domains_per_side
        return Overlay(cls.decompositions(cfg, geometry), cfg.margin,
                       f"LETKF {d} x {d} blocks, {cfg.partitions} partition(s)")

    @classmethod
    def local_sizes(cls, run) -> tuple[int, int, int]:
        """(partitions x domains_per_side^2, n_max, p_max) of square domains, one actuator wider for the merged edge
        slivers, and their regions of ``margin`` subapertures."""
        c = run.controller
        side = math.ceil((run.telescope.n_subaps + 1) / c.domains_per_side) + 1
        return c.partitions * c.domains_per_side ** 2, 2 * side ** 2, 2 * (side + 1 + 2 * c.margin) ** 2

    @classmethod
    def stages(cls) -> dict[str, tuple[str, ...]]:
        etkf = super().stages()
        local = {**etkf, "gather": ("local_problem",), "scatter": ("scatter",), "piston": ("piston",)}
        order = ("pol", "fried", "gather", "gram", "sqrt", "transform", "scatter", "piston", "draw", "forecast", "fit")
        return {name: local[name] for name in order}

    def reset(self) -> None:
        """The ETKF's first ensemble; post-processing (``piston_in_loop=false``) starts from zero offsets."""
        super().reset()
        post = self.cfg.piston == "remove" and not self.cfg.piston_in_loop
        self.offset = self.zeros_command() if post else None

    def _taper(self, dev, dt) -> torch.Tensor:
        """[B, p_max] localisation weights (ones without a taper)."""
        ones = torch.ones(self.obs_idx.shape, device=dev, dtype=dt)
        if self.cfg.taper is None:
            return ones
        g = self.plant.geometry
        rc = torch.as_tensor(g.subap_rc, device=dev, dtype=dt) + 0.5      # subap centres on the actuator grid
        rc = torch.cat([rc, rc, rc.new_zeros(1, 2)])[self.obs_idx]         # [B, p_max, 2]
        box = torch.as_tensor(np.concatenate([d.boxes for d in self.decs]), device=dev, dtype=dt)   # [B, 2, 2]
        # the box of the subapertures touching the domain: actuator box grown by half a subaperture
        centre, half = box.mean(dim=1)[:, None, :], (0.5 * (box[:, 1] - box[:, 0]) + 0.5)[:, None, :]
        dist = ((rc - centre).abs() - half).clamp(min=0).amax(dim=-1)    # Chebyshev distance beyond that box
        return torch.exp(-0.5 * (dist / self.cfg.taper) ** 2)

    def local_problem(self, y: torch.Tensor) -> LocalProblem:
        """Every domain's rows Xl [B, r_max, m], slopes HXl [B, p_max, m], yl [B, p_max] and r_inv_l = taper /
        (noise_variance + model_noise), 0 on padding [B, p_max], gathered from the current forecast."""
        f = self.forecast
        rows = self.analysed_rows(f)
        m = rows.shape[1]
        # index_select of flat indices: the same rows as rows[gather], without advanced indexing's index broadcast
        obs = self.obs_gather.reshape(-1)
        X = rows.index_select(0, self.state_gather.reshape(-1)).reshape(*self.state_gather.shape, m)
        HX = f.HX.index_select(0, obs).reshape(*self.obs_gather.shape, m)
        yl = y.index_select(0, obs).reshape(self.obs_gather.shape)
        r_inv = (1.0 / self.r_var) * self.obs_weight
        return LocalProblem(X, HX, yl, r_inv, self.cfg.inflation, self.domain_rows, self.domain_obs)

    def update(self, y: torch.Tensor) -> torch.Tensor:
        """Every domain's analysis in one batch, scattered back, then the piston correction: the analysed rows
        [blocks n_act, m]. With ``piston_in_loop=false`` the rows stay as analysed and :attr:`offset` takes the
        piston of phi_k^a: that of phi_{k-1}^a, times a through the delay block with noise localisation."""
        out = self.scatter(self.local_analysis(self.local_problem(y)))
        if self.cfg.piston != "remove":
            return out
        shift = self.piston(out, y)
        if self.cfg.piston_in_loop:
            return out + shift.repeat(self.blocks)[:, None]
        self.offset = shift * self.forecast.a if self.blocks == 1 else shift
        return out

    def scatter(self, Xa_l: torch.Tensor) -> torch.Tensor:
        """The estimation-domain rows of the local analyses [B, r_max, m] in place [blocks n_act, m]; with two
        partitions each row is the mean of its two analyses."""
        m = Xa_l.shape[-1]
        analysed = Xa_l.reshape(-1, m).index_select(0, self.scatter_from)
        shape = (self.n_rows, m)
        if len(self.decs) == 1:        # each row lies in exactly one domain
            return Xa_l.new_empty(shape).index_copy_(0, self.scatter_to, analysed)
        return Xa_l.new_zeros(shape).index_add_(0, self.scatter_to, analysed) / len(self.decs)

    def piston(self, rows: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """E c [n_act], c = G^+ (y_pol - D phi_bar_{k-1}) of the analysed rows [blocks n_act, m]."""
        c = self.piston_solve @ (y - self.plant.fried.apply(rows[-self.n_act:].mean(dim=1)))
        return self.E @ c

    def prediction(self) -> torch.Tensor:
        """The forecast mean of phi_{k+1}, plus a times the command-only offset in post-processing."""
        mean = super().prediction()
        return mean if self.offset is None else mean + self.forecast.a * self.offset

    def summary(self) -> dict:
        out = super().summary()
        cfg = self.cfg
        out.update({"n_domains": self.n_domains, "n_max": self.n_max, "p_max": self.p_max,
                    "partitions": len(self.decs), "piston": cfg.piston, "piston_in_loop": cfg.piston_in_loop,
                    "taper": cfg.taper})
        return out
