"""The global Ensemble Transform Kalman Filter (ETKF) control law, and the ensemble machinery LETKF reuses."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..linalg import SOLVERS, apply_transform, ensemble_gram, get_workers, square_root
from ..schema import bounded, described, one_of
from ..turbulence import TurbulenceParams
from .base import Controller, DivergenceError, KalmanTypeConfig, PseudoOpenLoop

PARALLEL_EIGH_WORK = 2 ** 22       # batch m^3 from which the eigendecompositions go to worker threads


@dataclass
class EnsembleConfig(KalmanTypeConfig):
    """Fields of the ensemble laws (etkf, letkf)."""

    members: int = bounded(64, 2, 1_000_000, doc="ensemble size m")
    inflation: float = bounded(1.0, 1, 10, doc="prior multiplicative inflation rho")
    collapse_ratio: float = bounded(1e-3, 0, 1, hi_open=True,
                                    doc="stop if the spread falls below this fraction of its start")
    divergence_ratio: float = bounded(100.0, 1, None, lo_open=True,
                                      doc="stop if innovations exceed this multiple of the ensemble's own prediction")
    noise_localisation: bool = described(True, doc="keep the driving noise V_{k-1}, independent of y_k, out of "
                                                   "the transform (see ETKF)")
    solver: str = one_of("eigh", SOLVERS, doc="square root of the ensemble transform (aotorch.linalg.etkf_weights)")


@dataclass
class ETKFConfig(EnsembleConfig):
    """``controller=etkf``."""

    name: str = "etkf"


@dataclass
class Forecast:
    """The forecast x_{k+1|k} and what its analysis needs.

    Attributes
    ----------
    X : [2 n_act, m] members of x = [phi_{k+1}; phi_k].
    V : [n_act, m] the driving noise in phi_{k+1} = a phi_k + V (noise localisation keeps it out of the transform).
    a : the AR1 coefficient of that forecast.
    offset : [n_act] command-only piston offset of phi_k from the last analysis (LETKF ``piston_in_loop=false``),
        carried into phi_{k+1} as a * offset; None when the law applies none.
    """

    X: torch.Tensor
    V: torch.Tensor
    a: float
    offset: torch.Tensor | None = None


class ETKF(Controller):
    """ETKF on the shared linear model (Hunt et al. 2007 analysis, :func:`aotorch.linalg.etkf_analysis`).

    Per frame k, with the forecast ensemble X_{k|k-1} [n, m] of x = [phi_k; phi_{k-1}]:
        y_pol_k = y_k + M_int u_{k-2},   HX = D X[phi_{k-1}] (Fried model on every member),
        X_{k|k} = analysis(X_{k|k-1}, HX, y_pol_k, r_inv = 1 / (noise_variance + model_noise), rho),
        X_{k+1|k} = A1 X_{k|k} + [V_k; 0],  V_k ~ N(0, Q) (TurbulenceModel.sample_driving, m columns),
        u_k = F mean(phi_{k+1|k}),
    Q and a follow the turbulence parameters (TurbulenceModel.update) without any Riccati solve.

    Noise localisation (``noise_localisation=true``, default): the forecast block phi_k = a phi_{k-1} + V_{k-1}
    holds the driving noise V_{k-1}, independent of y_k by construction (y_k sees phi_{k-1} only). The exact
    Kalman update leaves V_{k-1} untouched, so the analysis computes the ensemble transform T = (w, W) from the
    observed block, applies it to phi_{k-1}, and sets phi_k^a = a T(phi_{k-1}) + V_{k-1}: the sampled,
    spurious cross-covariance between V_{k-1} and the slopes is replaced by its true value 0 (a Schur
    localisation in time). With ``false`` the transform is applied to the whole x (the textbook augmented
    update), whose spurious V-slope correlations degrade small ensembles and make the mean error grow
    exponentially at a = 0.98 (see the README).

    Divergence is checked at each log interval (no per-frame host sync): the run stops with DivergenceError
    when the ensemble is not finite, when its spread falls below ``collapse_ratio`` times its initial value, or
    when the innovation RMS exceeds ``divergence_ratio`` times what the ensemble itself predicts,
    sqrt(mean var(HX) + R) (a filter that has lost the turbulence: typical of too few members without
    localisation).
    """

    name = "etkf"
    needs_model = True
    divergence_hint = "use more controller.members (or raise controller.inflation or controller.model_noise)"

    def __init__(self, plant, cfg: EnsembleConfig, *, model, seed=0):
        super().__init__(plant, cfg)
        self.model = model
        self.m = cfg.members
        dev = plant.device
        self.set_noise_variance(plant.noise_variance)
        # every draw of the law (first ensemble, driving noise) comes from this one generator, in order
        self.generator = torch.Generator(device=dev)
        self.seed = seed
        self.pol = PseudoOpenLoop(plant)
        self.reset()

    def set_noise_variance(self, noise_variance: float) -> None:
        """R = (noise_variance + model_noise) I in the analysis (r_inv [p])."""
        self.r_var = noise_variance + self.cfg.model_noise
        self.r_inv = torch.full((self.p,), 1.0 / self.r_var, device=self.plant.device, dtype=self.plant.dtype)

    def reset(self) -> None:
        """Initial ensemble: phi_{-1} ~ N(0, s Sigma_phi) (the turbulence's law), phi_0 = a phi_{-1} + V; the
        configured model and noise."""
        self.model.reset()
        self.set_noise_variance(self.plant.noise_variance)
        self.generator.manual_seed(self.seed + 7_919)
        prev = self.model.sigma.sample(self.m, self.generator, math.sqrt(self.model.scale))
        self.forecast = self.forecast_from(prev, self.initial_offset())
        self.pol.reset()
        self.spread0 = float(self.forecast.X[: self.n_act].std(dim=1).mean())
        self.k = 0
        self._innovation = None             # (y_pol, HX) of the last analysis, for scalars()

    def initial_offset(self) -> torch.Tensor | None:
        """The command-only offset of the first forecast (None: the law applies none)."""
        return None

    def forecast_from(self, phi: torch.Tensor, offset: torch.Tensor | None = None) -> Forecast:
        """x_{k+1|k} = [a phi_k + V_k; phi_k] for the analysed phi_k [n_act, m], V_k ~ N(0, Q)."""
        with self.stage("draw"):
            V = self.model.sample_driving(self.m, self.generator)
        with self.stage("forecast"):
            a, n = self.model.a, phi.shape[0]
            X = phi.new_empty((2 * n, phi.shape[1]))            # [a phi + V; phi] without temporaries
            torch.mul(phi, a, out=X[:n]).add_(V)
            X[n:] = phi
            return Forecast(X, V, a, offset)

    def analysis(self, f: Forecast, HX: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """phi_k^a [n_act, m] of the forecast ``f`` given HX [p, m], y_pol [p] (see noise localisation above), and
        the command-only offset of the analysis (None when the law applies none)."""
        n = self.n_act
        if not self.cfg.noise_localisation:
            rows, offset = self.transform(f.X, HX, y, f.a)
            return rows[:n], offset
        prev, offset = self.transform(f.X[n:], HX, y, f.a)
        with self.stage("forecast"):
            return f.a * prev + f.V, offset

    def transform(self, rows: torch.Tensor, HX: torch.Tensor, y: torch.Tensor,
                  a: float) -> tuple[torch.Tensor, torch.Tensor | None]:
        """ETKF transform of ``rows`` [r, m] (x, or its observed block phi_{k-1}) with HX [p, m], y [p];
        ``a``: the forecast's AR1 coefficient. Returns (analysed rows [r, m], None)."""
        return self.local_analysis(rows, HX, y, self.r_inv), None

    def local_analysis(self, Xf: torch.Tensor, HXf: torch.Tensor, y: torch.Tensor,
                       r_inv: torch.Tensor) -> torch.Tensor:
        """:func:`aotorch.linalg.etkf_analysis` of [..., r, m] rows, by its three stages (gram, square root,
        transform) so that each can be timed."""
        prior = (HXf.shape[-1] - 1) / self.cfg.inflation
        with self.stage("gram"):
            A, Cd = ensemble_gram(HXf, y, r_inv, prior)
        with self.stage("sqrt"):
            workers = self.eigh_workers(A.shape[:-2].numel())
            w, W = square_root(A, Cd, prior, solver=self.cfg.solver, workers=workers)
        with self.stage("transform"):
            return apply_transform(Xf, w, W)

    def eigh_workers(self, batch: int) -> int | None:
        """The threads that the batch of ``batch`` m x m eigendecompositions is spread over on a CPU
        (:func:`aotorch.linalg.batched_eigh`, one LAPACK thread each, the same bits for any count): the process's
        :func:`aotorch.linalg.get_workers` when that is > 1 and the batch's work, batch m^3, is at least
        ``PARALLEL_EIGH_WORK`` (below it the threads cost more than they save: README, Speed); None elsewhere (one
        call on torch's threads: the global ETKF's one matrix, small batches, other devices)."""
        workers = get_workers()
        big = batch > 1 and batch * self.m ** 3 >= PARALLEL_EIGH_WORK
        return workers if self.plant.device.type == "cpu" and workers > 1 and big else None

    def step(self, y: torch.Tensor) -> torch.Tensor:
        n = self.n_act
        with self.stage("pol"):
            y_pol = self.pol(y)
        f = self.forecast
        with self.stage("fried"):
            HX = self.plant.fried.apply(f.X[n:])
        self._innovation = (y_pol, HX)
        phi_a, offset = self.analysis(f, HX, y_pol)
        self.forecast = self.forecast_from(phi_a, offset)
        with self.stage("fit"):
            u = self.plant.fit_matrix @ self.prediction()
        self.pol.push(u)
        self.k += 1
        return u

    def prediction(self) -> torch.Tensor:
        """The forecast mean of phi_{k+1} [n_act] (what the command is computed from)."""
        f = self.forecast
        mean = f.X[: self.n_act].mean(dim=1)
        return mean if f.offset is None else mean + f.a * f.offset

    def innovation_ratio(self) -> torch.Tensor:
        """RMS innovation of the last analysis over what the ensemble predicts, sqrt(mean var(HX) + R) (1 before
        the first); a device scalar."""
        if self._innovation is None:
            return torch.ones((), device=self.plant.device, dtype=self.plant.dtype)
        y_pol, HX = self._innovation
        innovation = y_pol - HX.mean(dim=1)
        return (innovation.square().mean() / (HX.var(dim=1).mean() + self.r_var)).sqrt()

    def turbulence_changed(self, params: TurbulenceParams) -> None:
        """A new (a, Q) from the model (no Riccati solve) and the new noise variance in R."""
        self.model.update(params)
        self.set_noise_variance(params.noise_variance)

    def scalars(self) -> dict:
        X = self.forecast.X
        spread = X[: self.n_act].std(dim=1).mean()
        value = float(spread)
        if not math.isfinite(value) or not bool(torch.isfinite(X).all()):
            raise DivergenceError(f"{self.name}: the ensemble became non-finite by frame {self.k}")
        if value < self.cfg.collapse_ratio * self.spread0:
            raise DivergenceError(f"{self.name}: ensemble spread collapsed to {value:.3g} rad (initial "
                                  f"{self.spread0:.3g}) by frame {self.k}; raise controller.inflation")
        innovation_ratio = self.innovation_ratio()
        ratio = float(innovation_ratio)
        if ratio > self.cfg.divergence_ratio:
            raise DivergenceError(f"{self.name}: diverged by frame {self.k}: innovations are {ratio:.3g} times what "
                                  f"the ensemble predicts (limit controller.divergence_ratio = "
                                  f"{self.cfg.divergence_ratio}); use more members, localisation or model_noise")
        return {"spread": spread, "innovation_ratio": innovation_ratio}

    def summary(self) -> dict:
        return {"members": self.m, "inflation": self.cfg.inflation, "model_noise": self.cfg.model_noise,
                "solver": self.cfg.solver,
                "noise_localisation": self.cfg.noise_localisation, "sampler": self.model.sigma.method,
                "sampler_torus": self.model.sigma.T, **self.model.summary()}
