"""Integrator with a regularised least-squares reconstructor."""
from __future__ import annotations

import torch

from ..config import number, reject_unknown
from .base import Controller


def regularised_reconstructor(m_int: torch.Tensor, alpha: float) -> torch.Tensor:
    """R = (M^T M + alpha s_max I)^{-1} M^T with piston removed from its output, [n_act, p].

    s_max is the largest eigenvalue of M^T M. R = M^T (M M^T + alpha s_max I)^{-1} maps into the row space of M,
    so modes the WFS cannot see (waffle, and piston up to DM edge effects) are never integrated; the explicit
    piston projection (I - 1 1^T / n) removes the DM piston that edge subapertures see faintly.
    """
    mtm = m_int.T @ m_int
    s_max = torch.linalg.eigvalsh(mtm)[-1]
    eye = torch.eye(mtm.shape[0], device=m_int.device, dtype=m_int.dtype)
    chol = torch.linalg.cholesky(mtm + alpha * s_max * eye)
    rec = torch.cholesky_solve(m_int.T, chol)
    return rec - rec.mean(dim=0, keepdim=True)


class Integrator(Controller):
    """u_k = u_{k-1} + g R y_k (controller.gain g, controller.regularisation alpha)."""

    name = "integrator"

    def __init__(self, system, cfg, **kwargs):
        super().__init__(system, cfg, **kwargs)
        reject_unknown(cfg, "controller", ["name", "gain", "regularisation"])
        self.gain = number(cfg, "gain", "controller", lo=0, hi=2, lo_open=True, hi_open=True)
        self.alpha = number(cfg, "regularisation", "controller", lo=0, lo_open=True)
        self.rec = self.gain * regularised_reconstructor(system.interaction_matrix, self.alpha)
        self.reset()

    def reset(self) -> None:
        self.u = self.zeros_command()

    def step(self, y: torch.Tensor) -> torch.Tensor:
        self.u = self.u + self.rec @ y
        return self.u

    def summary(self) -> dict:
        return {"gain": self.gain, "regularisation": self.alpha}
