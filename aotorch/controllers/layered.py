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

from ..estimation.layered import VelocityRefiner, grid_side
from ..turbulence import TurbulenceParams
from .base import Controller, PseudoOpenLoop
from .etkf import ETKF, Forecast
from .kalman import KalmanFilter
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


def layered_kf_bytes(n_subaps: int, oversample: int, margin: int, n_layers: int) -> int:
    """The layered KF's covariance P [n, n], n = L N^2, its transposed copy and the roll's (float64)."""
    n = n_layers * grid_side(n_subaps, oversample, margin) ** 2
    return 8 * 3 * n * n


class LayeredKF(Controller):
    """The Kalman filter on the layered state (``controller=kf model=layered``): the exact reference of the
    layered ensemble laws, with their timeline and command. The observation operator H_k = D W(f_k) changes
    every frame (the sub-cell offsets f_l), so the covariance is carried frame by frame, not solved once:

        innovation  d_k = y_pol_k - H_k x_k,   S_k = H_k P_k H_k^T + R,   R = (noise_variance + model_noise) I,
        update      x_k^a = x_k + P_k H_k^T S_k^-1 d_k,   P_k^a = P_k - P_k H_k^T S_k^-1 H_k P_k,
        forecast    x_{k+1} = A_k x_k^a,   P_{k+1} = A_k P_k^a A_k^T + Q_k   (LayeredModel.propagate),
        command     u_k = F W(f_{k+1} + s) x_{k+1},

    from x_0 = 0, P_0 = blockdiag(c_l Sigma_h) (LayeredModel.prior_covariance). H = D W reaches the state
    through the n_act actuator phases (W P: n_act rows, n_act < p), so the update is a rank-n_act one: with
    L L^T = S, G = L^-1 D and G^T G = D^T S^-1 D = E diag(lam) E^T, U = diag(lam)^1/2 E^T W P [n_act, n],

        P^a = P - U^T U,   x^a = x + (W P)^T G^T L^-1 d,

    per frame about 2 n^2 n_act flop (n = L N^2: 5043 at 8 m with three layers, 1.2e10 flop) and 3 n^2 float64
    numbers, which is what confines it to 8 m (and 16 m with fewer cells). The layers and r0 follow the
    turbulence parameters at once (a profiler's estimate moves the model; with ``model.refine`` its velocities
    are proposals the refiner tests, :class:`VelocityRefiner`; P stays)."""

    name = "kf"
    needs_model = True
    refines_velocities = True    # model.refine: the posterior mean's forecasts refine the velocities
    divergence_hint = "check wfs.noise_variance, controller.model_noise and the layered model (model.*)"

    def __init__(self, plant, cfg, *, model, seed=0):
        super().__init__(plant, cfg)
        self.model = model
        self.D = plant.fried.dense().to(plant.device, torch.float64)              # [p, n_act]
        self.pol = PseudoOpenLoop(plant)
        self.refiner = VelocityRefiner(model, self.D, model.refine, self.forget) if model.refine else None
        self.reset()

    @classmethod
    def memory_bytes(cls, run, sizes, element):
        t, mc = run.telescope, run.model
        layers = mc.carried_layers(run)
        return [("model.oversample", f"the layered KF's covariance ({layers} layers)",
                 layered_kf_bytes(t.n_subaps, mc.oversample, mc.margin, layers))]

    def set_noise_variance(self, noise_variance: float) -> None:
        self.r_var = noise_variance + self.cfg.model_noise

    def reset(self) -> None:
        """x_0 = 0, P_0 = the layered prior, the configured layers and noise."""
        self.model.reset()
        self.set_noise_variance(self.plant.noise_variance)
        dev = self.plant.device
        self.x = torch.zeros(self.model.n_state, device=dev, dtype=torch.float64)
        self.reset_covariance()
        self.pol.reset()
        if self.refiner is not None:
            self.refiner.reset()
        self.k = 0
        self.innovation_rms = torch.zeros((), device=dev, dtype=torch.float64)
        self.predicted_rms = torch.ones((), device=dev, dtype=torch.float64)

    def reset_covariance(self) -> None:
        """P_0 = the layered prior [n, n]."""
        self.P = self.model.prior_covariance().to(self.x.device, torch.float64)

    @classmethod
    def stages(cls) -> dict[str, tuple[str, ...]]:
        return {"pol": ("pseudo_open_loop",), "update": ("analysis",), "forecast": ("forecast",),
                "fit": ("command",)}

    def step(self, y: torch.Tensor) -> torch.Tensor:
        y_pol = self.pseudo_open_loop(y)
        self.analysis(y_pol)
        if self.refiner is not None:
            self.refiner.observe(self.x, y_pol)
        self.forecast()
        u = self.command()
        self.pol.push(u)
        self.k += 1
        return u

    def pseudo_open_loop(self, y: torch.Tensor) -> torch.Tensor:
        """y_pol = y + S N u_{k-2} [p], in float64."""
        return self.pol(y).double()

    def analysis(self, y_pol: torch.Tensor) -> None:
        """x_k^a, P_k^a from x_k, P_k and y_pol [p] (class docstring; in place)."""
        U = self.kalman_update(self.model.phase(self.P), y_pol)
        self.P.addmm_(U.T, U, alpha=-1.0)

    def kalman_update(self, V: torch.Tensor, y_pol: torch.Tensor) -> torch.Tensor:
        """x_k^a from x_k, V = W P [n_act, n] and y_pol [p] (in place); returns U [n_act, n], the square root of
        the update, U^T U = P H^T S^-1 H P (class docstring)."""
        D, phase = self.D, self.model.phase
        S = D @ phase(V.T.contiguous()) @ D.T                                      # D W P W^T D^T [p, p]
        S.diagonal().add_(self.r_var)
        L = torch.linalg.cholesky(S)
        G = torch.linalg.solve_triangular(L, D, upper=False)                       # L^-1 D [p, n_act]
        d = y_pol - D @ phase(self.x)
        e = torch.linalg.solve_triangular(L, d[:, None], upper=False)[:, 0]        # L^-1 d
        lam, E = torch.linalg.eigh(G.T @ G)                                        # D^T S^-1 D = E lam E^T
        U = (lam.clamp(min=0.0).sqrt()[:, None] * E.T) @ V                         # [n_act, n]: U^T U = P H^T S^-1 H P
        self.x.add_(V.T @ (G.T @ e))
        self.innovation_rms = d.square().mean().sqrt()
        self.predicted_rms = S.diagonal().mean().sqrt()
        return U

    def forget(self, l: int) -> None:
        """Layer l back to its prior: x_l = 0, P_ll = c_l Sigma_h, its covariances with the other layers 0 (the
        refiner moved its velocity: what it holds was estimated at the old one)."""
        n2 = self.model.side ** 2
        block = slice(l * n2, (l + 1) * n2)
        self.x[block] = 0.0
        self.P[block, :] = 0.0
        self.P[:, block] = 0.0
        self.P[block, block] = self.model.layer_covariance(l).to(self.P)

    def forecast(self) -> None:
        """x_{k+1}, P_{k+1} (LayeredModel.propagate; in place)."""
        self.model.propagate(self.x, self.P)

    def command(self) -> torch.Tensor:
        """u_k = F W(f + s) x [n_act]."""
        return self.plant.fit_matrix @ self.prediction()

    def prediction(self) -> torch.Tensor:
        """W(f + s) x: the layers' sum at the actuators in the frame the command acts."""
        return self.model.phase(self.x, 1.0).to(self.plant.dtype)

    def turbulence_changed(self, params: TurbulenceParams) -> None:
        self.model.update(params)
        self.set_noise_variance(params.noise_variance)

    def scalars(self) -> dict:
        out = {"innovation_rms": self.innovation_rms, "innovation_ratio": self.innovation_rms / self.predicted_rms}
        if self.refiner is not None:               # the refined velocities (TensorBoard controller/layer<l>_*)
            layers = self.model.refined_layers()
            for l, (v, d) in enumerate(zip(layers.speeds, layers.directions)):
                out[f"layer{l}_speed_model"], out[f"layer{l}_direction_model"] = v, d
        return out

    def summary(self) -> dict:
        out = {"model_noise": self.cfg.model_noise, **self.model.summary()}
        if self.refiner is not None:
            out["velocity_moves"] = self.refiner.moves      # the refiner's trackings and proposals that moved a layer
        return out


LAYERED_FORMS: dict[type, type] = {ETKF: LayeredETKF, LETKF: LayeredLETKF, KalmanFilter: LayeredKF}


def layered_form(cls: type) -> type | None:
    """The law class that runs ``cls``'s analysis on the layered state (None: it has none; a law that runs on the
    layered state only is its own form)."""
    return cls if getattr(cls, "layered_only", False) else LAYERED_FORMS.get(cls)
