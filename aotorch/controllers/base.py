"""The controller interface shared by every control law."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from ..schema import bounded
from ..system import Plant
from ..timing import no_stages
from ..turbulence import TurbulenceParams


class DivergenceError(RuntimeError):
    """A control law diverged (non-finite residual or ensemble, collapsed ensemble spread)."""


class Controller:
    """A control law: slopes y_k [p] -> command u_k [n_act] (rad of phase), applied during frame k+1.

    A law receives the :class:`aotorch.system.Plant` (what a real system knows: geometry, WFS model, DM, the
    nominal noise), its typed config (its schema, registered in :data:`aotorch.controllers.CONTROLLERS`) and, for
    the Kalman-type laws (``needs_model = True``), the run's shared turbulence model; never the atmosphere.
    Subclasses implement :meth:`step`; they may override :meth:`reset`, :meth:`scalars` (device scalars the loop
    logs every ``sim.log_interval`` frames), :meth:`summary` (keys added to summary.json) and
    :meth:`turbulence_changed` (called by the loop when the turbulence parameters in force change).
    """

    name = "base"
    needs_model = False
    divergence_hint = "check the law's settings"      # what to change when the loop diverges (DivergenceWatch)
    stage = staticmethod(no_stages)                    # ``with self.stage(name)``: aotorch.timing.Stages times it

    def __init__(self, plant: Plant, cfg: Any, *, model=None, seed: int = 0):
        self.plant = plant
        self.cfg = cfg
        self.n_act = plant.geometry.n_actuators
        self.p = plant.geometry.n_slopes

    def reset(self) -> None:
        """Forget the loop history (commands, estimates)."""

    def step(self, y: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def prediction(self) -> torch.Tensor | None:
        """The law's estimate of phi_{k+1} at the actuators [n_act] (None if it has none); the loop compares it
        with the truth at log intervals (the controller itself never sees the turbulence)."""
        return None

    def scalars(self) -> dict[str, torch.Tensor]:
        return {}

    def summary(self) -> dict[str, Any]:
        return {}

    def turbulence_changed(self, params: TurbulenceParams) -> None:
        """The turbulence parameters changed to ``params`` (:class:`aotorch.turbulence.TurbulenceParams`);
        default: ignore."""

    def zeros_command(self) -> torch.Tensor:
        return torch.zeros(self.n_act, device=self.plant.device, dtype=self.plant.dtype)


class PseudoOpenLoop:
    """Pseudo-open-loop slopes y_pol_k = y_k + S N u_{k-2}: what the WFS would measure without the DM.

    Exact because the WFS S and the DM N are linear; S N u is computed from the surface (no dense interaction
    matrix, so it scales to 40 m). Keeps the two most recent commands of the two-frame-delay loop.
    """

    def __init__(self, plant: Plant):
        self.plant = plant
        self.reset()

    def reset(self) -> None:
        zeros = torch.zeros(self.plant.geometry.n_actuators, device=self.plant.device, dtype=self.plant.dtype)
        self.u1, self.u2 = zeros, zeros.clone()     # u_{k-1}, u_{k-2}

    def __call__(self, y: torch.Tensor) -> torch.Tensor:
        return y + self.plant.dm_slopes(self.u2)

    def push(self, u: torch.Tensor) -> None:
        self.u2, self.u1 = self.u1, u


@dataclass
class KalmanTypeConfig:
    """Fields every law on the shared turbulence model has (kf, etkf, letkf)."""

    model_noise: float = bounded(0.0, 0, 1e4, doc="rad^2 added to the slope-noise variance in R "
                                                   "(aliasing / fitting model error)")

    def check(self, run) -> list[tuple[str, str]]:
        if run.wfs.noise_variance + self.model_noise <= 0:
            return [("wfs.noise_variance", f"the {self.name} law needs wfs.noise_variance + controller.model_noise "
                                           f"> 0 (R must be positive definite), got {run.wfs.noise_variance} + "
                                           f"{self.model_noise}")]
        return []
