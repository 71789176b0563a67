"""The controller interface shared by every control law, and what tools ask of a law."""
from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, ContextManager, NamedTuple, Sequence

import torch

from ..geometry import Decomposition, Geometry
from ..schema import bounded
from ..system import Plant
from ..turbulence import TurbulenceParams

if TYPE_CHECKING:
    from ..memory import Sizes
    from .etkf import LocalProblem


class DivergenceError(RuntimeError):
    """A control law diverged (non-finite residual or ensemble, collapsed ensemble spread)."""


class Overlay(NamedTuple):
    """What figure 1 (:func:`aotorch.figures.geometry_figure`) draws of a law over the pupil: its estimation
    domains (one decomposition per partition, none for a global law), the margin of their observation regions
    in subapertures, and a caption added to the title ('' for none)."""

    decompositions: Sequence[Decomposition] = ()
    margin: int = 0
    caption: str = ""


class Controller:
    """A control law: slopes y_k [p] -> command u_k [n_act] (rad of phase), applied during frame k+1.

    A law receives the :class:`aotorch.system.Plant` (what a real system knows: geometry, WFS model, DM, the
    nominal noise), its typed config (its schema, registered in :data:`aotorch.controllers.CONTROLLERS`) and, for
    the Kalman-type laws (``needs_model = True``), the run's shared turbulence model; never the atmosphere.
    Subclasses implement :meth:`step`; they may override :meth:`reset`, :meth:`scalars` (device scalars the loop
    logs every ``sim.log_interval`` frames), :meth:`summary` (keys added to summary.json) and
    :meth:`turbulence_changed` (called by the loop when the turbulence parameters in force change).

    What the tools need of a law is asked through methods with defaults here, never by reading its insides: its
    memory estimate before anything is built (:meth:`memory_bytes`), what figure 1 draws of it
    (:meth:`geometry_overlay`), its named stages for the bench's timers (:meth:`stages`, :meth:`timed`) and, for
    an ensemble law, the inputs of its batched analysis (:meth:`local_problem`) and that analysis (:meth:`update`).
    """

    name = "base"
    needs_model = False
    divergence_hint = "check the law's settings"      # what to change when the loop diverges (DivergenceWatch)

    def __init__(self, plant: Plant, cfg: Any, *, model=None, seed: int = 0):
        self.plant = plant
        self.cfg = cfg
        self.n_act = plant.geometry.n_actuators
        self.p = plant.geometry.n_slopes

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

    def turbulence_changed(self, params: TurbulenceParams) -> None:
        """The turbulence parameters changed to ``params`` (:class:`aotorch.turbulence.TurbulenceParams`);
        default: ignore."""

    def zeros_command(self) -> torch.Tensor:
        return torch.zeros(self.n_act, device=self.plant.device, dtype=self.plant.dtype)

    # ------------------------------------------------------------------------------------ what tools ask of a law

    @classmethod
    def memory_bytes(cls, run, sizes: Sizes, element: int) -> list[tuple[str, str, int]]:
        """(driving field, what, bytes) of each allocation of the law that scales with the input of the validated
        run config ``run``, from the sizes alone (:class:`aotorch.memory.Sizes`, ``element`` bytes per number);
        called before anything is built (:func:`aotorch.memory.run_estimate`). Default: none."""
        return []

    @classmethod
    def geometry_overlay(cls, cfg: Any, geometry: Geometry) -> Overlay:
        """What figure 1 draws of the law with config ``cfg`` on ``geometry`` (called without building the law:
        ``sim.steps=0`` draws too). Default: nothing but the pupil."""
        return Overlay()

    @classmethod
    def stages(cls) -> dict[str, tuple[str, ...]]:
        """The named stages of a step, in the order of the cycle: {stage: names of the law's methods it is made
        of}. Each method runs whole in one stage and no stage method calls another, so the stages' times add up.
        Default: none (the bench times only laws that have stages)."""
        return {}

    @contextlib.contextmanager
    def timed(self, timer: Callable[[str], ContextManager]):
        """Within the block, every stage method (:meth:`stages`) of this law runs inside ``timer(stage)`` (e.g. an
        :class:`aotorch.timing.Stages`): the methods are wrapped from outside, on this instance only, and
        restored at the end; the mathematics is untouched."""
        names = [(stage, name) for stage, methods in self.stages().items() for name in methods]
        for stage, name in names:
            setattr(self, name, _in_stage(timer, stage, getattr(self, name)))
        try:
            yield self
        finally:
            for _, name in names:
                delattr(self, name)

    def local_problem(self, y: torch.Tensor) -> LocalProblem | None:
        """The batched local inputs (:class:`aotorch.controllers.etkf.LocalProblem`) of the law's next ensemble
        analysis of the slopes y [p] from its current forecast, the very tensors :meth:`update` analyses.
        Default: None (the law has no ensemble analysis)."""
        return None

    def update(self, y: torch.Tensor) -> torch.Tensor:
        """The ensemble analysis of the slopes y [p] from the current forecast (the analysed rows), as the step
        runs it; only a law with a :meth:`local_problem` has one."""
        raise NotImplementedError(f"the {self.name} law has no ensemble analysis")


def _in_stage(timer: Callable[[str], ContextManager], stage: str, method: Callable) -> Callable:
    """``method`` run inside ``timer(stage)``."""
    @functools.wraps(method)
    def timed(*args, **kwargs):
        with timer(stage):
            return method(*args, **kwargs)
    return timed


class PseudoOpenLoop:
    """Pseudo-open-loop slopes y_pol_k = y_k + S N u_{k-2}: what the WFS would measure without the DM.

    Exact because the WFS S and the DM N are linear; S N u is computed from the surface (no dense interaction
    matrix, so it scales to 40 m). Keeps the two most recent commands of the two-frame-delay loop.
    """

    def __init__(self, plant: Plant):
        self.plant = plant
        self.reset()

    def reset(self) -> None:
        zeros = torch.zeros(self.plant.geometry.n_actuators, device=self.plant.device, dtype=self.plant.dtype)
        self.u1, self.u2 = zeros, zeros.clone()     # u_{k-1}, u_{k-2}

    def __call__(self, y: torch.Tensor) -> torch.Tensor:
        return y + self.plant.dm_slopes(self.u2)

    def push(self, u: torch.Tensor) -> None:
        self.u2, self.u1 = self.u1, u


@dataclass
class KalmanTypeConfig:
    """Fields every law on the shared turbulence model has (kf, etkf, letkf)."""

    model_noise: float = bounded(0.0, 0, 1e4, doc="rad^2 added to the slope-noise variance in R "
                                                   "(aliasing / fitting model error)")

    def check(self, run) -> list[tuple[str, str]]:
        if run.wfs.noise_variance + self.model_noise <= 0:
            return [("wfs.noise_variance", f"the {self.name} law needs wfs.noise_variance + controller.model_noise "
                                           f"> 0 (R must be positive definite), got {run.wfs.noise_variance} + "
                                           f"{self.model_noise}")]
        return []
