"""The local ETKF (LETKF): every domain's analysis in one batched eigendecomposition, plus piston removal."""
from __future__ import annotations

import numpy as np
import torch

from ..config import choice, number, require
from ..geometry import decompose
from ..linalg import etkf_analysis
from .etkf import ETKF


class LETKF(ETKF):
    """Domain-decomposed ETKF (Hunt et al. 2007, sec. 2.3; the paper's local ETKF).

    The actuators are split into B estimation domains (:func:`aotorch.geometry.decompose`); domain b analyses its
    local state (its actuators in both blocks of x) with the slopes of its observation region. All domains are
    padded to n_max / p_max and stacked:

        Xl = [X; 0][state_idx]  [B, n_max, m],   HXl = [HX; 0][obs_idx]  [B, p_max, m],
        yl = [y; 0][obs_idx],   r_inv_l = [r_inv; 0][obs_idx] * taper   [B, p_max],
        Xa_l = etkf_analysis(Xl, HXl, yl, r_inv_l, rho)     (one batched eigh of [B, m, m]),

    then the estimation-domain rows are scattered back (each actuator belongs to exactly one domain). Padded
    state rows are zero and padded observations have r_inv = 0, so padding changes nothing. With the ETKF's
    noise localisation (default) the rows transformed are the domain's phi_{k-1} block (n_max / 2 rows) and
    phi_k^a = a phi_{k-1}^a + V follows (see :class:`ETKF`); otherwise both blocks (n_max rows).

    Differential pistons (``piston=remove``): slopes inside a domain do not see its mean, so the reassembled
    mean has steps between domains. With E [n_act, B] the domain indicator and G = D E [p, B] (non-zero only on
    subapertures straddling a boundary), the offsets c = G^+ (y_pol - D phi_bar_{k-1}), the minimum-norm least
    squares solution (the unobservable global piston gets none), are added to the analysed mean: to every member
    (``piston_in_loop=true``, the ensemble itself is corrected) or only to the mean the command is computed from
    (``piston_in_loop=false``, a post-processing).

    ``partitions=2`` (the paper's perspective): a second partition shifted by half a domain is analysed in the
    same batch and each row's two analyses are averaged, so no boundary of one partition is a boundary of the
    other; the piston fit then uses both partitions' domain indicators, E = [E_1, E_2].

    Optional ``taper`` (subapertures): r_inv_l *= exp(-dist^2 / (2 taper^2)), dist the Chebyshev distance from
    the bounding box of the subapertures touching the domain to the subaperture centre (observation localisation, Hunt et al. 2007 sec. 2.3).
    """

    name = "letkf"
    extra_fields = ["domains_per_side", "margin", "min_actuators", "piston", "piston_in_loop", "taper", "partitions"]

    def __init__(self, system, cfg, *, seed=0, cache_dir=None):
        super().__init__(system, cfg, seed=seed, cache_dir=cache_dir)
        g = system.geometry
        dev, dt = system.device, system.dtype
        per_side = number(cfg, "domains_per_side", "controller", int, lo=1, hi=g.n_subaps + 1)
        margin = number(cfg, "margin", "controller", int, lo=0, hi=g.n_subaps)
        min_act = number(cfg, "min_actuators", "controller", int, lo=1)
        self.piston = choice(cfg, "piston", "controller", ("none", "remove"))
        require(isinstance(cfg.get("piston_in_loop"), bool), "controller.piston_in_loop", "must be true or false")
        self.piston_in_loop = cfg["piston_in_loop"]
        taper = cfg.get("taper")
        self.taper = None if taper is None else number(cfg, "taper", "controller", lo=0, lo_open=True)
        partitions = number(cfg, "partitions", "controller", int, lo=1, hi=2)
        self.decs = [decompose(g, per_side, margin, min_act, shifted=bool(j)) for j in range(partitions)]
        self.dec = self.decs[0]
        self.n_domains = sum(d.n_domains for d in self.decs)
        self.n_max, self.p_max = max(d.n_max for d in self.decs), max(d.p_max for d in self.decs)
        n = g.n_actuators
        self._layout = {}
        for blocks in (1, 2):     # x = [phi_k; phi_{k-1}] (2 n rows) or its observed block phi_{k-1} (n rows)
            pads = [d.padded_indices(n, g.n_valid_subaps, blocks, self.n_max, self.p_max) for d in self.decs]
            state_idx = torch.as_tensor(np.concatenate([s for s, _ in pads]), device=dev)
            self._layout[blocks * n] = self._scatter_plan(state_idx, blocks * n)
        self.obs_idx = torch.as_tensor(np.concatenate([o for _, o in pads]), device=dev)
        self.r_inv_local = torch.cat([self.r_inv, self.r_inv.new_zeros(1)])[self.obs_idx] * self._taper(dev, dt)
        E = torch.zeros(n, self.n_domains, device=dev, dtype=dt)
        labels = np.concatenate([d.domain_of_actuator + sum(e.n_domains for e in self.decs[:j])
                                 for j, d in enumerate(self.decs)])
        E[torch.arange(n, device=dev).repeat(partitions), torch.as_tensor(labels, device=dev)] = 1.0
        self.E = E
        G = system.fried.apply(E)                                # [p, B]: non-zero on boundary subapertures only
        # minimum-norm least squares: the global piston (G 1 = 0) gets no offset; one domain -> c = 0. Computed in
        # float64: in float32 the null singular value (~1e-7) would pass the cut and invert into a huge piston.
        self.piston_solve = torch.linalg.pinv(G.double(), rtol=1e-10).to(dt)     # [B, p]

    def reset(self) -> None:
        super().reset()
        self.offsets = self.zeros_command()      # post-processing piston offsets of the last analysis

    @staticmethod
    def _scatter_plan(idx: torch.Tensor, rows: int):
        """(gather index [B, r_max] with sentinel ``rows``, destination rows, source positions in [B * r_max])."""
        valid = idx < rows
        return idx, idx[valid], torch.nonzero(valid.flatten()).squeeze(1)

    def _taper(self, dev, dt) -> torch.Tensor:
        """[B, p_max] localisation weights (ones without a taper)."""
        ones = torch.ones(self.obs_idx.shape, device=dev, dtype=dt)
        if self.taper is None:
            return ones
        g = self.system.geometry
        rc = torch.as_tensor(g.subap_rc, device=dev, dtype=dt) + 0.5      # subap centres on the actuator grid
        rc = torch.cat([rc, rc, rc.new_zeros(1, 2)])[self.obs_idx]         # [B, p_max, 2]
        box = torch.as_tensor(np.concatenate([d.boxes for d in self.decs]), device=dev, dtype=dt)   # [B, 2, 2]
        # the box of the subapertures touching the domain: actuator box grown by half a subaperture
        centre, half = box.mean(dim=1)[:, None, :], (0.5 * (box[:, 1] - box[:, 0]) + 0.5)[:, None, :]
        dist = ((rc - centre).abs() - half).clamp(min=0).amax(dim=-1)    # Chebyshev distance beyond that box
        return torch.exp(-0.5 * (dist / self.taper) ** 2)

    def update(self, rows: torch.Tensor, HX: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Local transforms of ``rows`` [r, m] (r = 2 n_act for x, n_act for phi_{k-1}), one batched analysis."""
        m = rows.shape[1]
        idx, dst, src = self._layout[rows.shape[0]]
        Xl = torch.cat([rows, rows.new_zeros(1, m)])[idx]                      # [B, r_max, m]
        HXl = torch.cat([HX, HX.new_zeros(1, m)])[self.obs_idx]                # [B, p_max, m]
        yl = torch.cat([y, y.new_zeros(1)])[self.obs_idx]                      # [B, p_max]
        Xa_l = etkf_analysis(Xl, HXl, yl, self.r_inv_local, self.inflation, validate=False)
        # each row lies in one domain per partition: the partitions' analyses are averaged
        out = torch.zeros_like(rows).index_add_(0, dst, Xa_l.reshape(-1, m)[src])
        if len(self.decs) > 1:
            out = out / len(self.decs)
        if self.piston == "remove":
            n = self.n_act
            c = self.piston_solve @ (y - self.system.fried.apply(out[-n:].mean(dim=1)))
            shift = self.E @ c
            blocks = rows.shape[0] // n
            if self.piston_in_loop:
                out = out + shift.repeat(blocks)[:, None]
            else:
                # post-processing: phi_k^a carries the same offset as phi_{k-1}^a (times a in the localised form)
                self.offsets = shift * (self.a_forecast if blocks == 1 else 1.0)
        return out

    def prediction(self) -> torch.Tensor:
        mean = self.X[: self.n_act].mean(dim=1)
        if self.piston == "remove" and not self.piston_in_loop:
            mean = mean + self.a_forecast * self.offsets
        return mean

    def summary(self) -> dict:
        out = super().summary()
        out.update({"n_domains": self.n_domains, "n_max": self.n_max, "p_max": self.p_max, "partitions": len(self.decs),
                    "piston": self.piston, "piston_in_loop": self.piston_in_loop, "taper": self.taper})
        return out
