"""The global Ensemble Transform Kalman Filter (ETKF) control law, and the ensemble machinery LETKF reuses."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..estimation.layered import layered_bytes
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
    HX : [p, m] the members' slopes D phi_k (what y_{k+1} observes; Hunt et al. 2007, step 1).
    """

    X: torch.Tensor
    V: torch.Tensor
    a: float
    HX: torch.Tensor


class LocalProblem(NamedTuple):
    """The inputs of one batched ETKF analysis (Hunt et al. 2007, steps 3-8): B local problems padded to the
    largest, stacked (the global ETKF: one problem and no batch dimension).

    Attributes
    ----------
    X : [B, r_max, m] forecast rows to analyse (padded rows may hold anything: they are never scattered back).
    HX : [B, p_max, m] the members' slopes.
    y : [B, p_max] the observed slopes; the innovation is y - mean(HX).
    r_inv : [B, p_max] diagonal of R^-1 (the taper applied), 0 on padding: padded observations are masked out.
    inflation : the prior multiplicative inflation rho.
    rows : per problem, its number of rows before padding.
    obs : per problem, its number of observations before padding.
    """

    X: torch.Tensor
    HX: torch.Tensor
    y: torch.Tensor
    r_inv: torch.Tensor
    inflation: float
    rows: tuple[int, ...]
    obs: tuple[int, ...]

    @property
    def batch(self) -> int:
        """B, the number of local problems."""
        return len(self.rows)

    def batched(self) -> LocalProblem:
        """The same problem with its batch dimension (the global ETKF's gets B = 1)."""
        if self.HX.ndim == 3:
            return self
        return self._replace(X=self.X[None], HX=self.HX[None], y=self.y[None], r_inv=self.r_inv[None])


def ensemble_bytes(s, members: int, element: int, *, local: tuple[int, int, int] | None = None,
                   torus: int | None = None) -> int:
    """X [2 n_act, m] and its forecast, HX [p, m], the driving noise [n_act, m], the analysis temporaries; with
    ``local`` = (B, n_max, p_max) the padded LETKF batches [B, n_max, m], [B, p_max, m] and the Gram and
    eigenvectors [B, m, m]; a Cholesky sampler's factor [n_act^2] or, with ``torus`` T, the FFT draws
    [m, T, T] (complex, twice). ``s``: the :class:`aotorch.memory.Sizes` of the system."""
    m = members
    total = element * (8 * s.n_act * m + 3 * s.p * m + 4 * m * m)
    if local is not None:
        B, n_max, p_max = local
        total += element * B * (3 * n_max * m + 3 * p_max * m + 4 * m * m)
    total += 16 * 2 * m * torus ** 2 if torus else 8 * s.n_act ** 2
    return total


class ETKF(Controller):
    """ETKF on the shared linear model (Hunt et al. 2007 analysis, :func:`aotorch.linalg.etkf_analysis`).

    Per frame k, with the forecast ensemble X_{k|k-1} [n, m] of x = [phi_k; phi_{k-1}]:
        y_pol_k = y_k + M_int u_{k-2},   HX = D X[phi_{k-1}] (Fried model on every member),
        X_{k|k} = analysis(X_{k|k-1}, HX, y_pol_k, r_inv = 1 / (noise_variance + model_noise), rho),
        X_{k+1|k} = A1 X_{k|k} + [V_k; 0],  V_k ~ N(0, Q) (TurbulenceModel.sample_driving, m columns),
        u_k = F mean(phi_{k+1|k}),
    Q and a follow the turbulence parameters (TurbulenceModel.update) without any Riccati solve.

    One method per level of the analysis: :meth:`analysis` (the state, with noise localisation), :meth:`update`
    (the ensemble update of the rows it analyses), :meth:`local_problem` (its batched inputs) and
    :meth:`local_analysis` (the batched analysis: :meth:`gram`, :meth:`square_root`, :meth:`transform`).

    Noise localisation (``noise_localisation=true``, default): the forecast block phi_k = a phi_{k-1} + V_{k-1}
    holds the driving noise V_{k-1}, independent of y_k by construction (y_k sees phi_{k-1} only). The exact
    Kalman update leaves V_{k-1} untouched, so the analysis computes the ensemble transform T = (w, W) from the
    observed block, applies it to phi_{k-1}, and sets phi_k^a = a T(phi_{k-1}) + V_{k-1}: the sampled,
    spurious cross-covariance between V_{k-1} and the slopes is replaced by its true value 0 (a Schur
    localisation in time). With ``false`` the transform is applied to the whole x (the textbook augmented
    update), whose spurious V-slope correlations degrade small ensembles and make the mean error grow
    exponentially at a = 0.98 (docs/results.md, noise localisation).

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
        # every draw of the law (first ensemble, driving noise) comes from this one generator, in order
        self.generator = torch.Generator(device=dev)
        self.seed = seed
        self.pol = PseudoOpenLoop(plant)
        self.reset()

    @classmethod
    def stages(cls) -> dict[str, tuple[str, ...]]:
        return {"pol": ("pseudo_open_loop",), "fried": ("observe",), "gram": ("gram",), "sqrt": ("square_root",),
                "transform": ("transform",), "draw": ("draw",), "forecast": ("carry", "forecast_ensemble"),
                "fit": ("command",)}

    @classmethod
    def local_sizes(cls, run) -> tuple[int, int, int] | None:
        """Upper estimates (B, n_max, p_max) of the padded local batch from the config alone (None: global)."""
        return None

    @classmethod
    def memory_bytes(cls, run, sizes, element):
        """The ensemble, its analysis (:meth:`local_sizes`) and the sampler's draws (:func:`ensemble_bytes`)."""
        t, c, s = run.telescope, run.controller, sizes
        fft = run.model.sampler == "fft" or (run.model.sampler == "auto" and s.n_act > 1000)
        pitch = t.diameter / t.n_subaps
        torus = max(2 * (t.n_subaps + 1), math.ceil(2.5 * run.atmosphere.L0 / pitch)) if fft else None
        out = [("controller.members", f"the ensemble of {c.members} members",
                ensemble_bytes(s, c.members, element, local=cls.local_sizes(run), torus=torus))]
        mc = run.model
        if mc.driving_noise == "layered":
            layers = mc.carried_layers(run)
            out.append(("model.oversample", f"the layered ensemble ({layers} layers)",
                        layered_bytes(t.n_subaps, mc.oversample, mc.margin, layers, c.members, element)))
        return out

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
        self.forecast = self.forecast_from(prev)
        self.pol.reset()
        self.spread0 = float(self.spread())
        self.k = 0
        self._innovation = None             # (y_pol, HX) of the last analysis, for scalars()

    # ------------------------------------------------------------------------------------------- the cycle

    def step(self, y: torch.Tensor) -> torch.Tensor:
        y_pol = self.pseudo_open_loop(y)
        self._innovation = (y_pol, self.forecast.HX)
        self.forecast = self.forecast_from(self.analysis(y_pol))
        u = self.command()
        self.pol.push(u)
        self.k += 1
        return u

    def pseudo_open_loop(self, y: torch.Tensor) -> torch.Tensor:
        """y_pol = y + S N u_{k-2} [p] (:class:`PseudoOpenLoop`)."""
        return self.pol(y)

    def forecast_from(self, phi: torch.Tensor) -> Forecast:
        """x_{k+1|k} = [a phi_k + V_k; phi_k] for the analysed phi_k [n_act, m], V_k ~ N(0, Q), and its slopes."""
        V = self.draw()
        X = self.forecast_ensemble(phi, V)
        return Forecast(X, V, self.model.a, self.observe(X))

    def draw(self) -> torch.Tensor:
        """V_k ~ N(0, Q) [n_act, m] from the law's generator."""
        return self.model.sample_driving(self.m, self.generator)

    def forecast_ensemble(self, phi: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
        """[a phi + V; phi] [2 n_act, m] without temporaries."""
        a, n = self.model.a, phi.shape[0]
        X = phi.new_empty((2 * n, phi.shape[1]))
        torch.mul(phi, a, out=X[:n]).add_(V)
        X[n:] = phi
        return X

    def observe(self, X: torch.Tensor) -> torch.Tensor:
        """HX = D phi_k [p, m]: the Fried model on the delayed block of every member of x [2 n_act, m]."""
        return self.plant.fried.apply(X[self.n_act:])

    def analysed_rows(self, f: Forecast) -> torch.Tensor:
        """The rows of ``f`` the update transforms: phi_{k-1} [n_act, m] with noise localisation, else x."""
        return f.X[self.n_act:] if self.cfg.noise_localisation else f.X

    def analysis(self, y: torch.Tensor) -> torch.Tensor:
        """phi_k^a [n_act, m] of the current forecast given y_pol [p] (see noise localisation above)."""
        rows = self.update(y)
        if not self.cfg.noise_localisation:
            return rows[: self.n_act]
        return self.carry(rows)

    def carry(self, prev: torch.Tensor) -> torch.Tensor:
        """phi_k^a = a phi_{k-1}^a + V_{k-1} [n_act, m]: the forecast's own driving noise, untouched by y."""
        f = self.forecast
        return f.a * prev + f.V

    def update(self, y: torch.Tensor) -> torch.Tensor:
        """The global ETKF transform of the analysed rows (:meth:`analysed_rows`) of the current forecast given
        y_pol [p]: the analysis of :meth:`local_problem` (the forecast stays as it is)."""
        return self.local_analysis(self.local_problem(y))

    def local_problem(self, y: torch.Tensor) -> LocalProblem:
        """The global analysis as one problem: the analysed rows [r, m], HX [p, m], y [p], r_inv [p]."""
        f = self.forecast
        X = self.analysed_rows(f)
        return LocalProblem(X, f.HX, y, self.r_inv, self.cfg.inflation, (X.shape[0],), (f.HX.shape[0],))

    def local_analysis(self, problem: LocalProblem) -> torch.Tensor:
        """:func:`aotorch.linalg.etkf_analysis` of the problem's rows [..., r, m] (Hunt et al. 2007, steps 4-8):
        its Gram, square root and transform."""
        prior = (problem.HX.shape[-1] - 1) / problem.inflation
        A, Cd = self.gram(problem, prior)
        w, W = self.square_root(A, Cd, prior)
        return self.transform(problem.X, w, W)

    def gram(self, problem: LocalProblem, prior: float) -> tuple[torch.Tensor, torch.Tensor]:
        """A = prior I + Y'^T R^-1 Y' [..., m, m] and Cd = Y'^T R^-1 (y - mean HX) [..., m, 1]."""
        return ensemble_gram(problem.HX, problem.y, problem.r_inv, prior)

    def square_root(self, A: torch.Tensor, Cd: torch.Tensor, prior: float) -> tuple[torch.Tensor, torch.Tensor]:
        """w = A^-1 Cd [..., m], W = ((m - 1) A^-1)^1/2 [..., m, m] by ``solver``, on :meth:`eigh_workers`."""
        workers = self.eigh_workers(A.shape[:-2].numel())
        return square_root(A, Cd, prior, solver=self.cfg.solver, workers=workers)

    def transform(self, X: torch.Tensor, w: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
        """Xa = xm + X' (w 1^T + W) [..., r, m]."""
        return apply_transform(X, w, W)

    def eigh_workers(self, batch: int) -> int | None:
        """The threads that the batch of ``batch`` m x m eigendecompositions is spread over on a CPU
        (:func:`aotorch.linalg.batched_eigh`, one LAPACK thread each, the same bits for any count): the process's
        :func:`aotorch.linalg.get_workers` when that is > 1 and the batch's work, batch m^3, is at least
        ``PARALLEL_EIGH_WORK`` (below it the threads cost more than they save: docs/speed.md); None elsewhere (one
        call on torch's threads: the global ETKF's one matrix, small batches, other devices)."""
        workers = get_workers()
        big = batch > 1 and batch * self.m ** 3 >= PARALLEL_EIGH_WORK
        return workers if self.plant.device.type == "cpu" and workers > 1 and big else None

    def command(self) -> torch.Tensor:
        """u_k = F prediction() [n_act]."""
        return self.plant.fit_matrix @ self.prediction()

    def prediction(self) -> torch.Tensor:
        """The forecast mean of phi_{k+1} [n_act] (what the command is computed from)."""
        return self.forecast.X[: self.n_act].mean(dim=1)

    # ------------------------------------------------------------------------------------------- monitoring

    def spread(self) -> torch.Tensor:
        """The forecast's mean member standard deviation of phi_{k+1} at the actuators (rad; a device scalar)."""
        return self.forecast.X[: self.n_act].std(dim=1).mean()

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
        spread = self.spread()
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
