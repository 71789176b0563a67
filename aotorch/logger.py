"""TensorBoard monitoring of a run (torch.utils.tensorboard.SummaryWriter in the run dir)."""
from __future__ import annotations

import math
from typing import Mapping

import torch
from torch.utils.tensorboard import SummaryWriter

from .render import phase_picture
from .turbulence import LayerProfile, TurbulenceParams


class RunLogger:
    """Scalars per frame (coherent energy, running mean after burn-in, residual variance), step time,
    controller scalars, residual-phase pictures (colour scale +-``image_scale`` rad) and, at close, the run's hparams
    and final metrics."""

    def __init__(self, run_dir: str, burn_in: int, image_scale: float = 1.5):
        self.writer = SummaryWriter(log_dir=run_dir)
        self.burn_in = burn_in
        self.image_scale = image_scale
        self._sum, self._count = 0.0, 0

    def frames(self, k0: int, sigma2: torch.Tensor, ms_per_step: float, extra: Mapping[str, torch.Tensor]) -> None:
        """Log frames k0 .. k0 + len(sigma2) - 1 (sigma2 on the CPU)."""
        w = self.writer
        for i, s in enumerate(sigma2.tolist()):
            k = k0 + i
            e = math.exp(-s)
            w.add_scalar("coherent_energy/frame", e, k)
            w.add_scalar("residual_variance/frame", s, k)
            if k >= self.burn_in:
                self._sum, self._count = self._sum + e, self._count + 1
                w.add_scalar("coherent_energy/running_mean", self._sum / self._count, k)
        k_last = k0 + len(sigma2) - 1
        w.add_scalar("time/ms_per_step", ms_per_step, k_last)
        for name, value in extra.items():
            w.add_scalar(f"controller/{name}", float(value), k_last)

    def profiler(self, k: int, profiler, truth: TurbulenceParams, layers: LayerProfile | None = None) -> None:
        """The turbulence in force (truth) next to the profiler's last estimate (the logger may know the truth;
        the laws may not); ``layers``: the simulated layers, whose speeds times the true wind scale are logged
        next to per-layer estimates."""
        w = self.writer
        for name in ("r0", "wind_scale", "noise_variance"):
            w.add_scalar(f"turbulence/{name}_true", float(getattr(truth, name)), k)
        last = getattr(profiler, "last", None)
        if last is None:
            return
        for name in ("r0", "wind_scale", "noise_variance"):
            w.add_scalar(f"turbulence/{name}_estimate", float(getattr(last.slopes, name)), k)
        w.add_scalar("turbulence/restarts", float(last.restarts), k)
        if last.layers is not None and layers is not None:
            true = truth.profile(layers)
            for name in ("speed", "direction", "fraction"):
                for layer, value in enumerate(getattr(last.layers, f"{name}s")):
                    w.add_scalar(f"turbulence/layer{layer}_{name}_estimate", float(value), k)
                    if layer < len(true):
                        w.add_scalar(f"turbulence/layer{layer}_{name}_true", float(getattr(true, f"{name}s")[layer]),
                                     k)

    def estimate(self, k: int, error_rms: torch.Tensor) -> None:
        """RMS error (rad, piston removed) of the law's prediction of phi_k at the actuators."""
        self.writer.add_scalar("controller/error_rms", float(error_rms), k)

    def image(self, k: int, residual: torch.Tensor, pupil: torch.Tensor, sigma2: torch.Tensor) -> None:
        """Residual phase [n_pix, n_pix] over the pupil [n_pix, n_pix] bool, piston removed, on the fixed colour scale
        +-image_scale rad (the same in every run that shares it), with a colour bar and the frame's sigma^2 = ``sigma2``
        (rad^2) and E = exp(-sigma^2) in the title."""
        r = (residual - residual[pupil].mean()).double().cpu().numpy()
        s2 = float(sigma2)
        title = f"frame {k}: sigma^2 {s2:.3f} rad^2, E {math.exp(-s2):.3f}"
        picture = phase_picture(r, pupil.cpu().numpy(), self.image_scale, title)
        self.writer.add_image("residual_phase", picture, k, dataformats="HWC")

    def close(self, hparams: Mapping, metrics: Mapping[str, float]) -> None:
        self.writer.add_hparams(dict(hparams), {f"hparam/{k}": v for k, v in metrics.items()}, run_name=".")
        self.writer.close()
