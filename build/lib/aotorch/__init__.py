"""aotorch: a batched PyTorch engine for Kalman-type adaptive-optics control (KF, ETKF, local ETKF) on ELTs.

Public API (everything else is internal):
    etkf_analysis, etkf_weights          batched ensemble-space ETKF analysis (Hunt et al. 2007)
    solve_filter_dare                    filtering Riccati equation by structure-preserving doubling
    von_karman_covariance, von_karman_screens, FrozenFlowAtmosphere
    build_geometry, decompose            pupil / Fried geometry, LETKF domains
    compose, parse_config, ConfigError   Hydra config of ``python -m aotorch`` -> validated RunConfig
    build_system, build_turbulence_model, build_controller, build_run, run_loop, run_experiment
    CONTROLLERS                          {name: (class, schema)} of the control laws
"""
from .atmosphere import FrozenFlowAtmosphere, von_karman_covariance, von_karman_screens
from .config import RunConfig, compose, parse_config
from .controllers import CONTROLLERS, build_controller
from .geometry import build_geometry, decompose
from .linalg import etkf_analysis, etkf_weights, solve_filter_dare
from .loop import run_loop
from .run import build_run, build_system, build_turbulence_model, run_experiment
from .schema import ConfigError

__all__ = ["etkf_analysis", "etkf_weights", "solve_filter_dare", "von_karman_covariance", "von_karman_screens",
           "FrozenFlowAtmosphere", "build_geometry", "decompose", "compose", "parse_config", "RunConfig",
           "ConfigError", "build_system", "build_turbulence_model", "build_controller", "build_run", "CONTROLLERS",
           "run_loop", "run_experiment"]
