"""Hydra callbacks of the app (``hydra.callbacks`` in conf/config.yaml)."""
from __future__ import annotations

import glob
import os
import shutil
import sys

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

FAILED = "failed.txt"        # in a sweep job's folder: the job diverged or its Riccati solve failed (the error line)


class SweepEnd(Callback):
    """At the end of a sweep, in the process that launched it: the jobs' core slots (``<sweep dir>/.cores``) are
    removed, and one line counts the jobs that failed, exit 1. The jobs leave their error line in
    ``<job folder>/failed.txt``, so the count holds whatever process ran them (the basic launcher's, joblib's
    workers, submitit's)."""

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        shutil.rmtree(os.path.join(config.hydra.sweep.dir, ".cores"), ignore_errors=True)
        failed = glob.glob(os.path.join(config.hydra.sweep.dir, "*", FAILED))
        if failed:
            print(f"aotorch: error: {len(failed)} job(s) of the sweep failed (lines above, no summary.json); "
                  f"the others finished", file=sys.stderr)
            sys.exit(1)
