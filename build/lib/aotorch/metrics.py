"""Per-frame image-quality metrics."""
from __future__ import annotations

import torch


def residual_variance(phase: torch.Tensor, pupil: torch.Tensor) -> torch.Tensor:
    """Piston-removed phase variance over the pupil pixels, sigma^2 = <(phi - <phi>_P)^2>_P (rad^2).

    phase [..., n_pix, n_pix]; pupil: [n_pix, n_pix] bool mask, or (no host sync on a GPU) the [n_pupil]
    flat indices of the pupil pixels -> [...].
    """
    if pupil.dtype == torch.bool:
        pupil = pupil.flatten().nonzero().squeeze(1)
    return phase.flatten(-2)[..., pupil].var(dim=-1, unbiased=False)


def coherent_energy(sigma2: torch.Tensor) -> torch.Tensor:
    """Marechal coherent energy E = exp(-sigma^2) (sigma^2 in rad^2 at the science wavelength)."""
    return torch.exp(-sigma2)
