"""The controller interface shared by every control law."""
from __future__ import annotations

from typing import Any, Mapping

import torch

from ..system import System


class DivergenceError(RuntimeError):
    """A control law diverged (non-finite residual or ensemble, collapsed ensemble spread)."""


class Controller:
    """A control law: slopes y_k [p] -> command u_k [n_act] (rad of phase), applied during frame k+1.

    Subclasses implement :meth:`step`; they may override :meth:`reset`, :meth:`scalars` (device scalars the
    loop logs every ``sim.log_interval`` frames), :meth:`summary` (keys added to summary.json) and
    :meth:`turbulence_changed` (called by the loop when the turbulence parameters in force change).
    """

    name = "base"

    def __init__(self, system: System, cfg: Mapping[str, Any], *, seed: int = 0, cache_dir: str | None = None):
        self.system = system
        self.n_act = system.geometry.n_actuators
        self.p = system.geometry.n_slopes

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

    def turbulence_changed(self, params: Mapping[str, float]) -> None:
        """The turbulence parameters changed to ``params`` (r0, wind_scale); default: ignore."""

    def zeros_command(self) -> torch.Tensor:
        return torch.zeros(self.n_act, device=self.system.device, dtype=self.system.dtype)


class PseudoOpenLoop:
    """Pseudo-open-loop slopes y_pol_k = y_k + S N u_{k-2}: what the WFS would measure without the DM.

    Exact because the WFS S and the DM N are linear; S N u is computed from the surface (no dense interaction
    matrix, so it scales to 40 m). Keeps the two most recent commands of the two-frame-delay loop.
    """

    def __init__(self, system: System):
        self.system = system
        self.reset()

    def reset(self) -> None:
        zeros = torch.zeros(self.system.geometry.n_actuators, device=self.system.device, dtype=self.system.dtype)
        self.u1, self.u2 = zeros, zeros.clone()     # u_{k-1}, u_{k-2}

    def __call__(self, y: torch.Tensor) -> torch.Tensor:
        return y + self.system.dm_slopes(self.u2)

    def push(self, u: torch.Tensor) -> None:
        self.u2, self.u1 = self.u1, u
