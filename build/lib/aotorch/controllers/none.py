"""Open loop: the DM stays flat."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .base import Controller


@dataclass
class OpenLoopConfig:
    """``controller=none``: no fields."""

    name: str = "none"


class OpenLoop(Controller):
    """u_k = 0 for all k: measures the uncorrected turbulence."""

    name = "none"

    def __init__(self, plant, cfg: OpenLoopConfig, **kwargs):
        super().__init__(plant, cfg, **kwargs)
        self._u = self.zeros_command()

    def step(self, y: torch.Tensor) -> torch.Tensor:
        return self._u
