"""Stage timing of a control step: wall time per named stage, the device synchronised at both ends."""
from __future__ import annotations

import contextlib
import time
from collections import defaultdict

import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Stages:
    """A stage timer that accumulates ms per stage name: ``with stages("gram"): ...`` (a law's stage methods run in
    it within ``with law.timed(stages):``, :meth:`aotorch.controllers.base.Controller.timed`)."""

    def __init__(self, device: torch.device):
        self.device = torch.device(device)
        self.ms: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    @contextlib.contextmanager
    def __call__(self, name: str):
        sync(self.device)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            sync(self.device)
            self.ms[name] += 1e3 * (time.perf_counter() - t0)
            self.calls[name] += 1

    def per_step(self, steps: int) -> dict[str, float]:
        """ms per step of each stage over ``steps`` timed steps."""
        return {name: ms / steps for name, ms in self.ms.items()}
