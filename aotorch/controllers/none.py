"""Open loop: the DM stays flat."""
from __future__ import annotations

import torch

from ..config import reject_unknown
from .base import Controller


class OpenLoop(Controller):
    """u_k = 0 for all k: measures the uncorrected turbulence."""

    name = "none"

    def __init__(self, system, cfg, **kwargs):
        super().__init__(system, cfg, **kwargs)
        reject_unknown(cfg, "controller", ["name"])
        self._u = self.zeros_command()

    def step(self, y: torch.Tensor) -> torch.Tensor:
        return self._u
