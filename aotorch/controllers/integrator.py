"""Integrator with a regularised least-squares reconstructor."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..cache import announced, fingerprint
from ..schema import bounded
from .base import Controller


@dataclass
class IntegratorConfig:
    """``controller=integrator``."""

    name: str = "integrator"
    gain: float = bounded(0.5, 0, 2, lo_open=True, hi_open=True, doc="loop gain g in u_k = u_{k-1} + g R y_k")
    regularisation: float = bounded(1e-3, 0, 1, lo_open=True,
                                    doc="Tikhonov weight alpha relative to the largest eigenvalue of M^T M")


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


def integrator_bytes(s, element: int) -> int:
    """M_int [p, n_act] built in chunks, M^T M and its factor [n_act^2], the reconstructor [n_act, p]; ``s``: the
    :class:`aotorch.memory.Sizes` of the system."""
    return element * (3 * s.p * s.n_act + 3 * s.n_act ** 2)


def reconstructor(plant, alpha: float) -> torch.Tensor:
    """:func:`regularised_reconstructor` of the plant's M_int [n_act, p], in the plant's dtype: an offline result
    (40 m: 2.7e12 flop), cached under a fingerprint of the geometry, the DM coupling, the WFS
    model, alpha and the dtype it is computed in."""
    key = fingerprint("rec", 1, plant.geometry, plant.dm.coupling, plant.wfs.model, alpha, str(plant.dtype))
    compute = lambda: regularised_reconstructor(plant.interaction_matrix, alpha).cpu()     # noqa: E731
    n, p = plant.geometry.n_actuators, plant.geometry.n_slopes
    if n > 1000:
        flop = 4 * n * n * p
        compute = announced(f"computing the integrator's reconstructor of {n} actuators (about {flop:.1e} flop; "
                            f"cached)", compute)
    rec, _ = plant.cache.get("rec", key, compute)
    return rec.to(plant.device, plant.dtype)


class Integrator(Controller):
    """u_k = u_{k-1} + g R y_k (``gain`` g, ``regularisation`` alpha of :func:`regularised_reconstructor`)."""

    name = "integrator"
    divergence_hint = "lower controller.gain (with the two-frame delay the integrator is stable below about 1)"

    def __init__(self, plant, cfg: IntegratorConfig, **kwargs):
        super().__init__(plant, cfg, **kwargs)
        self.rec = cfg.gain * reconstructor(plant, cfg.regularisation)
        self.reset()

    @classmethod
    def memory_bytes(cls, run, sizes, element):
        return [("telescope.n_subaps", "the integrator's interaction matrix", integrator_bytes(sizes, element))]

    def reset(self) -> None:
        self.u = self.zeros_command()

    def step(self, y: torch.Tensor) -> torch.Tensor:
        self.u = self.u + self.rec @ y
        return self.u

    def summary(self) -> dict:
        return {"gain": self.cfg.gain, "regularisation": self.cfg.regularisation}
