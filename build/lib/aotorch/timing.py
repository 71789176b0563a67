"""Stage timing of a control step: wall time per named stage, the device synchronised at both ends."""
from __future__ import annotations

import contextlib
import time
from collections import defaultdict

import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def no_stages(name: str):
    """The default stage marker of a law: times nothing and synchronises nothing."""
    return contextlib.nullcontext()


class Stages:
    """A stage marker that accumulates ms per stage name: ``with stages("gram"): ...`` (set as ``law.stage``)."""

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
