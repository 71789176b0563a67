"""aotorch: a batched PyTorch engine for Kalman-type adaptive-optics control (KF, ETKF, local ETKF) on ELTs.

Public API (everything else is internal):
    etkf_analysis, etkf_weights, SOLVERS batched ensemble-space ETKF analysis (Hunt et al. 2007), its square roots
    solve_filter_dare                    filtering Riccati equation by structure-preserving doubling
    von_karman_covariance, von_karman_screens, FrozenFlowAtmosphere
    build_geometry, decompose            pupil / Fried geometry, LETKF domains
    compose, parse_config, ConfigError   Hydra config of ``python -m aotorch`` -> validated RunConfig
    build_system, build_turbulence_model, build_controller, build_run, run_loop, run_experiment
    CONTROLLERS                          {name: (class, schema)} of the control laws

``import aotorch`` loads the numerics only (torch, numpy, scipy): the names that need Hydra (the config) or
TensorBoard (the runs) import their modules when first used.
"""
from __future__ import annotations

import importlib

from .atmosphere import FrozenFlowAtmosphere
from .controllers import CONTROLLERS, build_controller
from .geometry import build_geometry, decompose
from .linalg import SOLVERS, etkf_analysis, etkf_weights
from .riccati import solve_filter_dare
from .schema import ConfigError
from .screens import von_karman_screens
from .turbulence import von_karman_covariance

_LAZY = {"compose": "config", "parse_config": "config", "RunConfig": "config", "run_loop": "loop",
         "build_run": "run", "build_system": "run", "build_turbulence_model": "run", "run_experiment": "run"}

__all__ = ["etkf_analysis", "etkf_weights", "solve_filter_dare", "SOLVERS", "von_karman_covariance",
           "von_karman_screens", "FrozenFlowAtmosphere", "build_geometry", "decompose", "compose", "parse_config",
           "RunConfig", "ConfigError", "build_system", "build_turbulence_model", "build_controller", "build_run",
           "CONTROLLERS", "run_loop", "run_experiment"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'aotorch' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
