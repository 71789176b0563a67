"""``python -m aotorch``: the Hydra app (configs under conf/)."""
from __future__ import annotations

import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import InterpolationResolutionError

from .config import ConfigError
from .linalg import RiccatiError
from .controllers.base import DivergenceError
from .run import run_experiment


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    try:
        summary = run_experiment(OmegaConf.to_container(cfg, resolve=True), HydraConfig.get().runtime.output_dir)
    except InterpolationResolutionError as err:      # e.g. ~model: the controller reads ${model.ar1}
        print(f"aotorch: error: {str(err).splitlines()[0]}", file=sys.stderr)
        sys.exit(2)
    except (ConfigError, RiccatiError, DivergenceError) as err:
        print(f"aotorch: error: {err}", file=sys.stderr)
        sys.exit(2)
    print(" ".join(f"{k}={summary[k]:.6g}" if isinstance(summary[k], float) else f"{k}={summary[k]}"
                   for k in ("telescope", "controller", "steps", "coherent_energy", "residual_variance",
                             "ms_per_step") if k in summary))
    return summary.get("coherent_energy", float("nan"))


if __name__ == "__main__":
    main()
