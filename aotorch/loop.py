"""The closed loop: owns time, the two-frame delay line and the WFS noise."""
from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from .controllers.base import Controller, DivergenceError
from .estimation.profilers import OracleProfiler
from .metrics import residual_variance
from .system import System


@dataclass
class LoopResult:
    """Per-frame results on the CPU: sigma2 [steps] residual variance, open_loop [steps] turbulent variance
    (both piston removed, rad^2), and timing: wall_s in all, ms_per_step = wall time per frame, and
    ms_per_step_median_window, the median over the log windows (robust to a slow first window or a busy machine)."""

    sigma2: torch.Tensor
    open_loop: torch.Tensor
    wall_s: float
    ms_per_step: float
    ms_per_step_median_window: float


class RunInterrupted(Exception):
    """Ctrl-C during the loop: ``frame`` was being computed, frames before ``logged`` reached the logger."""

    def __init__(self, frame: int, steps: int, logged: int):
        super().__init__(f"interrupted at frame {frame} of {steps}")
        self.frame, self.steps, self.logged = frame, steps, logged


class DivergenceWatch:
    """The divergence policy of every law, applied at each log window (the host sync that is there anyway).

    The loop is declared diverged when, over a window of frames, a residual is non-finite, or the mean residual
    variance exceeds ``BLOW_UP`` times the mean open-loop variance (growth without bound), or it exceeds the
    open-loop variance (the loop is worse than no loop) in ``windows`` consecutive windows (0: never by that
    rule). The law's ``divergence_hint`` says what to change.
    """

    BLOW_UP = 1e3

    def __init__(self, controller: Controller, windows: int):
        self.controller, self.windows, self.bad = controller, windows, 0

    def _stop(self, why: str) -> None:
        c = self.controller
        raise DivergenceError(f"controller {c.name!r} diverged: {why}; {c.divergence_hint}")

    def check(self, k0: int, sigma2: torch.Tensor, open_loop: torch.Tensor) -> None:
        """sigma2, open_loop [frames] of the window starting at frame k0 (on the host)."""
        bad = (~torch.isfinite(sigma2)).nonzero()
        if len(bad):
            self._stop(f"non-finite residual at frame {k0 + int(bad[0])}")
        res, ol = float(sigma2.double().mean()), float(open_loop.double().mean())
        k1 = k0 + len(sigma2) - 1
        if res > self.BLOW_UP * ol:
            self._stop(f"the residual grew to {res:.3g} rad^2, {res / ol:.3g} times the open-loop turbulence, "
                       f"by frame {k1}")
        self.bad = self.bad + 1 if res > ol else 0
        if self.windows and self.bad >= self.windows:
            self._stop(f"the residual ({res:.3g} rad^2) exceeded the open-loop turbulence ({ol:.3g} rad^2) in "
                       f"{self.bad} consecutive log windows, up to frame {k1}")


@contextlib.contextmanager
def _deferred_interrupt():
    """Hold a Ctrl-C (SIGINT) that arrives inside the block until the block ends, then raise it; so the
    TensorBoard file holds exactly the frames the interrupt message names. Outside the main thread (where signal
    handlers cannot be set, e.g. some launchers) the block runs unguarded."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_loop(system: System, controller: Controller, steps: int, *, seed: int = 0, log_interval: int = 100,
             image_interval: int = 0, logger=None, progress: bool = False, divergence_windows: int = 3,
             profiler=None, references=None) -> LoopResult:
    """Run ``steps`` frames of the closed loop at the AO frame rate.

    Timing convention (frame k, phi_k = atmosphere.step()):
        residual_k = phi_k - N u_{k-1}                      (u_{k-1} applied during frame k)
        y_k        = S(residual_{k-1}) + w_k,  w_k ~ N(0, noise_variance I)
                   = S(phi_{k-1}) - M_int u_{k-2} + w_k
        u_k        = controller.step(y_k)                   (applied during frame k+1)
        sigma2_k   = piston-removed variance of residual_k over the pupil.
    At the frame before each log point the law's prediction of phi_{k+1} is compared with the true phase at
    the actuators (piston removed) and logged next to the law's own scalars (e.g. the ensemble spread).
    The truth at frame k (r0, wind scale, the WFS noise variance) is ``system.schedule.at(k)``; ``references``
    (:class:`aotorch.references.ReferenceRows`, optional) sees each frame's true phase, which no law receives.
    ``profiler`` (default: the oracle, :class:`aotorch.estimation.profilers.OracleProfiler`) sees y_k and
    u_{k-2} at each frame; whatever it reports reaches the law through ``controller.turbulence_changed``
    before the law's step.
    Results stay on the device and are copied to the host (and the logger) every ``log_interval`` frames,
    where :class:`DivergenceWatch` (``divergence_windows``) and the law's own checks (``controller.scalars()``)
    may raise DivergenceError. Ctrl-C raises :class:`RunInterrupted` (frames up to the last window are logged).
    """
    plant, atm, schedule = system.plant, system.atmosphere, system.schedule
    device, dtype, pupil = plant.device, plant.dtype, plant.pupil_index
    atm.reset()
    controller.reset()
    # WFS noise is drawn on the host, one block per log window, so that a run with the same seed sees the same
    # noise on every device (a KF run on CUDA then equals the CPU run to rounding).
    gen = torch.Generator()
    gen.manual_seed(seed + 1_000_003)
    if profiler is None:
        profiler = OracleProfiler(schedule)
    profiler.reset()
    p = plant.geometry.n_slopes
    sigma2 = torch.empty(steps, device=device, dtype=dtype)
    open_loop = torch.empty(steps, device=device, dtype=dtype)
    s_prev = torch.zeros(p, device=device, dtype=dtype)
    u_prev = u_prev2 = controller.zeros_command()          # u_{k-1} (applied during frame k), u_{k-2}
    window_ms = []
    watch = DivergenceWatch(controller, divergence_windows)
    _sync(device)
    t_start = t_window = time.perf_counter()
    k_window = 0
    pending = None       # the law's prediction of phi_k, kept only before a logged frame
    k = 0
    try:
        for k in tqdm(range(steps), disable=not progress, desc=controller.name, unit="frame", mininterval=1.0):
            phi = atm.step()
            if references is not None:
                references.observe(k, phi)
            if pending is not None:
                err = plant.wfs.actuator_phase(phi) - pending
                logger.estimate(k, (err - err.mean()).square().mean().sqrt())
                pending = None
            residual = phi - plant.dm.surface(u_prev)
            sigma2[k] = residual_variance(residual, pupil)
            open_loop[k] = residual_variance(phi, pupil)
            if k % log_interval == 0:
                frames = range(k, min(k + log_interval, steps))
                block = torch.randn(len(frames), p, generator=gen, dtype=torch.float64)
                std = torch.tensor([math.sqrt(schedule.at(j).noise_variance) for j in frames], dtype=torch.float64)
                noise = (std[:, None] * block).to(device=device, dtype=dtype)
            y = s_prev + noise[k % log_interval]
            s_prev = plant.wfs.slopes(residual)
            params = profiler.observe(k, y, u_prev2)
            if params is not None:
                controller.turbulence_changed(params)
            u_prev2, u_prev = u_prev, controller.step(y)
            if logger is not None and (k + 2) % log_interval == 0:
                pending = controller.prediction()
            if image_interval and logger is not None and k % image_interval == 0:
                logger.image(k, residual, plant.pupil, sigma2[k])
            if (k + 1) % log_interval == 0 or k == steps - 1:
                _sync(device)
                now = time.perf_counter()
                window_ms.append(1e3 * (now - t_window) / (k + 1 - k_window))
                chunk = sigma2[k_window:k + 1].cpu()
                watch.check(k_window, chunk, open_loop[k_window:k + 1].cpu())
                scalars = controller.scalars()          # also where the law checks itself for divergence
                with _deferred_interrupt():             # a window is logged whole or not at all
                    if logger is not None:
                        logger.frames(k_window, chunk, window_ms[-1], scalars)
                        logger.profiler(k, profiler, schedule.at(k), atm.layers)
                    t_window, k_window = time.perf_counter(), k + 1
    except KeyboardInterrupt:
        raise RunInterrupted(k, steps, k_window) from None
    _sync(device)
    wall = time.perf_counter() - t_start
    return LoopResult(sigma2=sigma2.cpu(), open_loop=open_loop.cpu(), wall_s=wall,
                      ms_per_step=1e3 * wall / max(steps, 1),
                      ms_per_step_median_window=float(torch.tensor(window_ms).median()) if window_ms else float("nan"))
