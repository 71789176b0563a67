"""Control laws, registered by name. A new law is one module here plus one file in conf/controller/."""
from __future__ import annotations

from typing import Any, Mapping

from ..config import require
from ..system import System
from .base import Controller
from .integrator import Integrator
from .etkf import ETKF
from .kalman import KalmanFilter
from .letkf import LETKF
from .none import OpenLoop

CONTROLLERS: dict[str, type[Controller]] = {c.name: c for c in (OpenLoop, Integrator, KalmanFilter, ETKF, LETKF)}


def build_controller(system: System, cfg: Mapping[str, Any], *, seed: int = 0,
                     cache_dir: str | None = None) -> Controller:
    """Instantiate the control law ``cfg['name']`` for ``system`` (raises ConfigError on bad fields)."""
    name = cfg.get("name")
    require(name in CONTROLLERS, "controller.name", f"must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    return CONTROLLERS[name](system, cfg, seed=seed, cache_dir=cache_dir)
