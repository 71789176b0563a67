"""The global Ensemble Transform Kalman Filter (ETKF) control law, and the ensemble machinery LETKF reuses."""
from __future__ import annotations

import math

import torch

from ..config import ConfigError, choice, number, reject_unknown, require
from ..linalg import etkf_analysis
from .ar1 import TurbulenceModel
from .base import Controller, DivergenceError, PseudoOpenLoop

ENSEMBLE_FIELDS = ["name", "members", "ar1", "driving_noise", "horizon", "inflation", "model_noise",
                   "collapse_ratio", "divergence_ratio", "sampler", "noise_localisation"]


class ETKF(Controller):
    """ETKF on the linear model of :mod:`.ar1` (Hunt et al. 2007 analysis, :func:`aotorch.linalg.etkf_analysis`).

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
    update), whose spurious V-slope correlations degrade small ensembles (8 m, model=ar1, m = 64, a = 0.995:
    1.72 rad^2 instead of 0.61) and make the mean error grow exponentially at a = 0.98 (see the README).

    Config: ``members`` m >= 2, ``ar1`` a, ``driving_noise`` / ``horizon`` (Q), ``inflation`` rho >= 1,
    ``model_noise`` (rad^2 added to R), ``sampler`` (``auto`` | ``fft`` | ``cholesky``, see CirculantSampler).
    Divergence is checked at each log interval (no per-frame host sync): the run stops with DivergenceError
    when the ensemble is not finite, when its spread falls below ``collapse_ratio`` times its initial value, or
    when the innovation RMS exceeds ``divergence_ratio`` times what the ensemble itself predicts,
    sqrt(mean var(HX) + R) (a filter that has lost the turbulence: typical of too few members without
    localisation).
    """

    name = "etkf"
    extra_fields: list[str] = []

    def __init__(self, system, cfg, *, seed=0, cache_dir=None):
        super().__init__(system, cfg)
        reject_unknown(cfg, "controller", ENSEMBLE_FIELDS + self.extra_fields)
        self.m = number(cfg, "members", "controller", int, lo=2)
        self.inflation = number(cfg, "inflation", "controller", lo=1)
        self.model_noise = number(cfg, "model_noise", "controller", lo=0)
        self.collapse_ratio = number(cfg, "collapse_ratio", "controller", lo=0, hi=1, hi_open=True)
        self.divergence_ratio = number(cfg, "divergence_ratio", "controller", lo=1, lo_open=True)
        r_var = self.r_var = system.noise_variance + self.model_noise
        if r_var <= 0:
            raise ConfigError("wfs.noise_variance: the ensemble analysis needs noise_variance + "
                              "controller.model_noise > 0")
        dev, dt = system.device, system.dtype
        method = choice(cfg, "sampler", "controller", ("auto", "fft", "cholesky"))
        self.model = TurbulenceModel(system, cfg, dev, dt, method)
        self.r_inv = torch.full((self.p,), 1.0 / r_var, device=dev, dtype=dt)
        self.fit = system.fit_matrix
        self.generator = torch.Generator(device=dev)
        self.seed = seed
        self.noise_localisation = cfg.get("noise_localisation")
        require(isinstance(self.noise_localisation, bool), "controller.noise_localisation", "must be true or false")
        self.pol = PseudoOpenLoop(system)
        self.reset()

    @property
    def a(self) -> float:
        """The AR1 coefficient in force (TurbulenceModel.a)."""
        return self.model.a

    def reset(self) -> None:
        """Initial ensemble: phi_{-1} ~ N(0, s Sigma_phi) (the turbulence's law), phi_0 = a phi_{-1} + V."""
        self.model.reset()
        self.generator.manual_seed(self.seed + 7_919)
        prev = self.model.sigma.sample(self.m, self.generator) * math.sqrt(self.model.scale)
        self.X = torch.cat([self._forecast(prev), prev], dim=0)
        self.pol.reset()
        self.spread0 = float(self.X[: self.n_act].std(dim=1).mean())
        self.k = 0
        self.innovation_ratio = torch.ones((), device=self.X.device, dtype=self.X.dtype)

    def _forecast(self, phi: torch.Tensor) -> torch.Tensor:
        """phi_{k+1} = a phi_k + V_k for phi [n_act, m]; keeps (a, V_k) for the next analysis."""
        self.V = self.model.sample_driving(self.m, self.generator)
        self.a_forecast = self.model.a
        return self.a_forecast * phi + self.V

    def analysis(self, X: torch.Tensor, HX: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """X_{k|k} [n, m] from X_{k|k-1} [n, m], HX [p, m], y_pol [p] (see noise localisation above)."""
        n = self.n_act
        if not self.noise_localisation:
            return self.update(X, HX, y)
        prev = self.update(X[n:], HX, y)
        return torch.cat([self.a_forecast * prev + self.V, prev], dim=0)

    def update(self, rows: torch.Tensor, HX: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """ETKF transform of ``rows`` [r, m] (x, or its observed block phi_{k-1}) with HX [p, m], y [p]."""
        return etkf_analysis(rows, HX, y, self.r_inv, self.inflation, validate=False)

    def step(self, y: torch.Tensor) -> torch.Tensor:
        n = self.n_act
        y_pol = self.pol(y)
        HX = self.system.fried.apply(self.X[n:])
        innovation = y_pol - HX.mean(dim=1)
        self.innovation_ratio = (innovation.square().mean() / (HX.var(dim=1).mean() + self.r_var)).sqrt()
        Xa = self.analysis(self.X, HX, y_pol)
        self.X = torch.cat([self._forecast(Xa[:n]), Xa[:n]], dim=0)
        u = self.fit @ self.prediction()
        self.pol.push(u)
        self.k += 1
        return u

    def prediction(self) -> torch.Tensor:
        """The forecast mean of phi_{k+1} [n_act] (what the command is computed from)."""
        return self.X[: self.n_act].mean(dim=1)

    def turbulence_changed(self, params) -> None:
        self.model.update(params)

    def scalars(self) -> dict:
        spread = self.X[: self.n_act].std(dim=1).mean()
        value = float(spread)
        if not math.isfinite(value) or not bool(torch.isfinite(self.X).all()):
            raise DivergenceError(f"{self.name}: the ensemble became non-finite by frame {self.k}")
        if value < self.collapse_ratio * self.spread0:
            raise DivergenceError(f"{self.name}: ensemble spread collapsed to {value:.3g} rad (initial "
                                  f"{self.spread0:.3g}) by frame {self.k}; raise controller.inflation")
        ratio = float(self.innovation_ratio)
        if ratio > self.divergence_ratio:
            raise DivergenceError(f"{self.name}: diverged by frame {self.k}: innovations are {ratio:.3g} times what "
                                  f"the ensemble predicts (limit controller.divergence_ratio = "
                                  f"{self.divergence_ratio}); use more members, localisation or model_noise")
        return {"spread": spread, "innovation_ratio": self.innovation_ratio}

    def summary(self) -> dict:
        return {"members": self.m, "inflation": self.inflation, "model_noise": self.model_noise,
                "noise_localisation": self.noise_localisation, "sampler": self.model.sigma.method,
                "sampler_torus": self.model.sigma.T, **self.model.summary()}
