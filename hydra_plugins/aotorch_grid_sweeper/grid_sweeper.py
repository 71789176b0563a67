"""``hydra/sweeper=aotorch_grid``: a sweep that is the union of several grids (Hydra's basic sweeper runs one).

A figure compares laws whose fields differ: the KF has no ``controller.members``, so ``controller=kf,etkf
controller.members=16,64`` cannot be one Cartesian product. Here the sweep is

    jobs = union over g in grids of  product(params, grids[g], command line)

where ``params`` holds the axes every law shares (noise, seeds) and each entry of ``grids`` the law's own; for a
key set twice, the command line wins over a grid, a grid over ``params``. Jobs that compose the same experiment
run once, in the order first met: the identity of a job is its composed config without Hydra's own node, with its
interpolations resolved, so ``controller.members=64`` given explicitly and the law's default 64 are one job, and
``experiment=fig3 controller=letkf`` runs the ten LETKF jobs once each, not once per grid.
Everything else is what Hydra's basic sweeper does: batches of ``max_batch_size`` jobs, multirun.yaml in the sweep
folder, each batch validated then given to the launcher (basic, joblib, submitit) with the number of its first
job, so jobs are numbered 0, 1, ... across batches::

    hydra:
      sweeper:
        params: {noise: "low,mid,high", sim.seed: "0,1,2"}
        grids:
          - {controller: kf}
          - {controller: etkf, controller.members: "16,32,64"}

The plugin is a portion of Hydra's ``hydra_plugins`` namespace package (the wheel installs it next to the other
plugins, ``pip install -e .`` maps it to this folder), built on Hydra's public plugin API only.
"""
# no "from __future__ import annotations": Hydra executes plugin modules before they are in sys.modules, where
# dataclasses would look the string annotations up
import itertools
import json
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence

from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.core.plugins import Plugins
from hydra.core.utils import JobReturn
from hydra.errors import HydraException
from hydra.plugins.launcher import Launcher
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

log = logging.getLogger(__name__)


@dataclass
class GridSweeperConf:
    _target_: str = "hydra_plugins.aotorch_grid_sweeper.grid_sweeper.GridSweeper"
    max_batch_size: Optional[int] = None
    params: Optional[Dict[str, str]] = None
    grids: Optional[List[Dict[str, Any]]] = None     # Any: OmegaConf does not turn 0.4 into '0.4' inside a list


ConfigStore.instance().store(group="hydra/sweeper", name="aotorch_grid", node=GridSweeperConf, provider="aotorch")


def product(overrides: List[Override]) -> List[List[str]]:
    """The Cartesian product of ``overrides`` (each job a list of 'key=value'), as Hydra's basic sweeper makes it:
    a key given twice keeps its first place and its last value; a sweep must be discrete (a list, a range)."""
    final: Dict[str, List[str]] = OrderedDict()
    for override in overrides:
        key = override.get_key_element()
        if not override.is_sweep_override():
            final[key] = [f"{key}={override.get_value_element_as_str()}"]
        elif override.is_discrete_sweep():
            final[key] = [f"{key}={value}" for value in override.sweep_string_iterator()]
        else:
            assert override.value_type is not None
            raise HydraException(f"{GridSweeper.__name__} does not support sweep type : {override.value_type.name}")
    return [list(job) for job in itertools.product(*final.values())]


def chunks(jobs: List[List[str]], n: Optional[int]) -> Iterable[List[List[str]]]:
    """``jobs`` in batches of ``n`` (None or -1: one batch)."""
    if n is None or n == -1:
        n = len(jobs)
    assert n > 0
    for i in range(0, len(jobs), n):
        yield jobs[i:i + n]


class GridSweeper(Sweeper):
    """The union of ``grids``, each completed by the shared ``params`` and the command line, in batches."""

    def __init__(self, max_batch_size: Optional[int], params: Optional[Dict[str, str]] = None,
                 grids: Optional[List[Dict[str, Any]]] = None) -> None:
        super().__init__()
        self.max_batch_size = max_batch_size
        self.params: Dict[str, str] = dict(params or {})
        self.grids = [{k: str(v) for k, v in g.items()} for g in grids or [{}]]
        self.overrides: Optional[Sequence[Sequence[Sequence[str]]]] = None
        self.batch_index = 0
        self.hydra_context: Optional[HydraContext] = None
        self.config: Optional[DictConfig] = None
        self.launcher: Optional[Launcher] = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.hydra_context = hydra_context
        self.config = config
        self.launcher = Plugins.instance().instantiate_launcher(hydra_context=hydra_context,
                                                                task_function=task_function, config=config)

    def sweep(self, arguments: List[str]) -> Any:
        """Write multirun.yaml, then launch the batches of :meth:`split_arguments`, jobs numbered across them."""
        assert self.config is not None and self.launcher is not None and self.hydra_context is not None
        parser = OverridesParser.create(config_loader=self.hydra_context.config_loader)
        self.overrides = self.split_arguments(parser.parse_overrides(list(arguments)), self.max_batch_size)
        sweep_dir = Path(self.config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(self.config, sweep_dir / "multirun.yaml")
        returns: List[Sequence[JobReturn]] = []
        initial_job_idx = 0
        while not self.is_done():
            batch = self.get_job_batch()
            tic = time.perf_counter()
            self.validate_batch_is_legal(batch)
            log.debug(f"Validated configs of {len(batch)} jobs in {time.perf_counter() - tic:0.2f} seconds")
            results = self.launcher.launch(batch, initial_job_idx=initial_job_idx)
            for r in results:
                _ = r.return_value     # a failed job's exception is raised here
            initial_job_idx += len(batch)
            returns.append(results)
        return returns

    def get_job_batch(self) -> Sequence[Sequence[str]]:
        assert self.overrides is not None
        self.batch_index += 1
        return self.overrides[self.batch_index - 1]

    def is_done(self) -> bool:
        assert self.overrides is not None
        return self.batch_index >= len(self.overrides)

    def split_arguments(self, overrides: List[Override], max_batch_size: Optional[int]) -> List[List[List[str]]]:
        """The batches of jobs (each a list of 'key=value' overrides) of the union of the grids."""
        parser = OverridesParser.create(config_loader=getattr(self.hydra_context, "config_loader", None))
        jobs: List[List[str]] = []
        seen = set()
        for grid in self.grids:
            own = parser.parse_overrides([f"{k}={v}" for k, v in {**self.params, **grid}.items()])
            for job in product(own + list(overrides)):
                identity = self.identity(job)
                if identity not in seen:
                    seen.add(identity)
                    jobs.append(job)
        return list(chunks(jobs, max_batch_size))

    def validate_batch_is_legal(self, batch: Sequence[Sequence[str]]) -> None:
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
