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


class CommandHistory:
    """The two most recent commands, for the pseudo-open-loop slopes y_pol_k = y_k + M_int u_{k-2}."""

    def __init__(self, zeros: torch.Tensor):
        self._zeros = zeros
        self.reset()

    def reset(self) -> None:
        self.u1 = self._zeros.clone()    # u_{k-1}
        self.u2 = self._zeros.clone()    # u_{k-2}

    def push(self, u: torch.Tensor) -> None:
        self.u2, self.u1 = self.u1, u
