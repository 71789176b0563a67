"""``hydra/sweeper=aotorch_grid``: a sweep that is the union of several grids (Hydra's basic sweeper runs one).

A figure compares laws whose fields differ: the KF has no ``controller.members``, so ``controller=kf,etkf
controller.members=16,64`` cannot be one Cartesian product. Here the sweep is

    jobs = union over g in grids of  product(params, grids[g], command line)

where ``params`` holds the axes every law shares (noise, seeds) and each entry of ``grids`` the law's own; for a
key set twice, the command line wins over a grid, a grid over ``params``. Jobs that compose the same experiment
run once, in the order first met: the identity of a job is its composed config without Hydra's own node, with its
interpolations resolved, so ``controller.members=64`` given explicitly and the law's default 64 are one job, and
``experiment=fig3 controller=letkf`` runs the ten LETKF jobs once each, not once per grid.
Everything else (batches of ``max_batch_size``, multirun.yaml, the validation of each batch, the
launcher: basic, joblib, submitit) is Hydra's basic sweeper::

    hydra:
      sweeper:
        params: {noise: "low,mid,high", sim.seed: "0,1,2"}
        grids:
          - {controller: kf}
          - {controller: etkf, controller.members: "16,32,64"}
"""
# no "from __future__ import annotations": Hydra executes plugin modules before they are in sys.modules, where
# dataclasses would look the string annotations up
import json
from dataclasses import dataclass
from typing import Any, Dict, List, Optional

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException


@dataclass
class GridSweeperConf:
    _target_: str = "hydra_plugins.aotorch_grid_sweeper.grid_sweeper.GridSweeper"
    max_batch_size: Optional[int] = None
    params: Optional[Dict[str, str]] = None
    grids: Optional[List[Dict[str, Any]]] = None     # Any: OmegaConf does not turn 0.4 into '0.4' inside a list


ConfigStore.instance().store(group="hydra/sweeper", name="aotorch_grid", node=GridSweeperConf, provider="aotorch")


class GridSweeper(BasicSweeper):
    """Hydra's basic sweeper over the union of ``grids``, each completed by the shared ``params``."""

    def __init__(self, max_batch_size: Optional[int], params: Optional[Dict[str, str]] = None,
                 grids: Optional[List[Dict[str, Any]]] = None) -> None:
        super().__init__(max_batch_size, params)
        self.grids = [{k: str(v) for k, v in g.items()} for g in grids or [{}]]

    def _parse_config(self) -> List[str]:
        return []          # the basic sweeper's sweep() then parses the command line alone; params join per grid

    def split_arguments(self, overrides: List[Override], max_batch_size: Optional[int]) -> List[List[List[str]]]:
        """The batches of jobs (each a list of 'key=value' overrides) of the union of the grids."""
        parser = OverridesParser.create(config_loader=self.hydra_context.config_loader)
        jobs: List[List[str]] = []
        seen = set()
        for grid in self.grids:
            own = parser.parse_overrides([f"{k}={v}" for k, v in {**self.params, **grid}.items()])
            for job in BasicSweeper.split_arguments(own + list(overrides), None)[0]:
                identity = self.identity(job)
                if identity not in seen:
                    seen.add(identity)
                    jobs.append(job)
        return list(self.split_overrides_to_chunks(jobs, max_batch_size))

    def validate_batch_is_legal(self, batch) -> None:
        """Hydra's check composes every job; :meth:`identity` has composed each one already (in split_arguments,
        where a job that does not compose stops the sweep before its folder is written), so it runs only where
        identity could not compose (no config loader)."""
        if not self._composes():
            super().validate_batch_is_legal(batch)

    def _composes(self) -> bool:
        return getattr(getattr(self, "hydra_context", None), "config_loader", None) is not None and \
            getattr(self, "config", None) is not None

    def identity(self, job: List[str]) -> str:
        """What makes a job the experiment it is: its composed config minus ``hydra``, interpolations resolved
        (unresolved where a value reads Hydra's node), as sorted JSON. Without a config loader (the sweeper
        outside a Hydra run), the job's overrides as a key -> value map."""
        if not self._composes():
            return json.dumps(dict(o.split("=", 1) for o in job), sort_keys=True)
        loader = self.hydra_context.config_loader
        composed = OmegaConf.to_container(loader.load_sweep_config(self.config, list(job)), resolve=False)
        composed.pop("hydra", None)
        try:
            composed = OmegaConf.to_container(OmegaConf.create(composed), resolve=True)
        except (OmegaConfBaseException, ValueError):      # an interpolation into hydra's node: unresolved
            pass
        return json.dumps(composed, sort_keys=True, default=str)
