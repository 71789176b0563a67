"""One experiment: validated config -> system -> controller -> loop -> TensorBoard + summary.json."""
from __future__ import annotations

import json
import math
import os
import tempfile
from typing import Any, Mapping

import torch

from .config import parse_config
from .controllers import build_controller
from .logger import RunLogger
from .loop import run_loop
from .system import build_system


def write_json_atomic(path: str, data: Mapping[str, Any]) -> None:
    """Write JSON to a temporary file in the same directory, then rename: readers never see half a file."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".summary-", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, sort_keys=True)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def run_experiment(cfg: Mapping[str, Any], run_dir: str) -> dict[str, Any]:
    """Run the experiment described by the composed config ``cfg`` (plain dict), writing into ``run_dir``.

    Validation (ConfigError) happens before anything is written; summary.json is written last, atomically.
    Returns the summary.
    """
    run = parse_config(cfg)
    sim = run.sim
    system = build_system(run)
    g = system.geometry
    summary: dict[str, Any] = {
        "telescope": run.telescope.name, "controller": run.controller["name"],
        "n_actuators": g.n_actuators, "n_subaps": g.n_valid_subaps, "n": g.n_state, "p": g.n_slopes,
        "n_pix": g.n_pix, "steps": sim.steps, "burn_in": sim.burn_in, "seed": sim.seed,
        "device": str(system.device), "dtype": sim.dtype, "noise_variance": sim.noise_variance,
    }
    if sim.steps == 0:
        write_json_atomic(os.path.join(run_dir, "summary.json"), summary)
        return summary
    controller = build_controller(system, run.controller, seed=sim.seed, cache_dir=sim.cache_dir)
    logger = RunLogger(run_dir, sim.burn_in)
    result = run_loop(system, controller, sim.steps, seed=sim.seed, log_interval=sim.log_interval,
                      image_interval=sim.image_interval, logger=logger, progress=sim.progress)
    s2 = result.sigma2[sim.burn_in:].double()
    mean_s2 = float(s2.mean())
    summary.update({
        "coherent_energy": float(torch.exp(-s2).mean()),
        "coherent_energy_marechal": math.exp(-mean_s2),
        "residual_variance": mean_s2,
        "open_loop_variance": float(result.open_loop[sim.burn_in:].double().mean()),
        "wall_s": result.wall_s, "ms_per_step": result.ms_per_step,
    })
    summary.update(controller.summary())
    hparams = {"telescope": run.telescope.name, "controller": run.controller["name"],
               "noise_variance": sim.noise_variance, "steps": sim.steps, "seed": sim.seed}
    hparams.update({k: v for k, v in run.controller.items() if isinstance(v, (int, float, str, bool))})
    logger.close(hparams, {k: summary[k] for k in ("coherent_energy", "residual_variance", "ms_per_step")})
    write_json_atomic(os.path.join(run_dir, "summary.json"), summary)
    return summary
