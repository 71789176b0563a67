"""``python -m aotorch``: the Hydra app (configs under conf/, schemas in aotorch/config.py)."""
from __future__ import annotations

import os
import sys
import threading
import traceback

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from hydra.types import RunMode
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from .config import explain, parse_config
from .controllers.base import DivergenceError
from .linalg import RiccatiError
from .loop import RunInterrupted
from .run import default_threads, run_experiment, set_threads
from .schema import ConfigError

# jobs of this process's multirun that diverged or whose Riccati solve failed: the sweep goes on without them
FAILED_JOBS: list[str] = []


def fail(message: str, status: int = 2) -> None:
    print(f"aotorch: error: {message}", file=sys.stderr)
    sys.exit(status)


def launcher_threads(launcher: DictConfig) -> int:
    """Threads of one job when ``sim.threads`` is null: a submitit job's ``cpus_per_task``; else the cores shared by
    the jobs a joblib launcher runs at once (``n_jobs``, negative counted as joblib does: -1 all cores, -2 all but
    one), or all of them (one job at a time)."""
    cpus = launcher.get("cpus_per_task")
    if cpus:
        return int(cpus)
    n_jobs = int(launcher.get("n_jobs", 1) or 1)
    return default_threads(n_jobs if n_jobs > 0 else max(1, default_threads() + 1 + n_jobs))


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    hydra_cfg = HydraConfig.get()
    run_dir = hydra_cfg.runtime.output_dir
    try:
        run = parse_config(cfg)
        if run.sim.threads is None:       # a parallel launcher's jobs share the cores
            set_threads(launcher_threads(hydra_cfg.launcher))
        summary = run_experiment(run, run_dir)
    except (RiccatiError, DivergenceError) as err:
        if hydra_cfg.mode != RunMode.MULTIRUN:
            fail(str(err))
        # in a sweep a diverged law is a result (e.g. figure 3's LETKF without piston removal at small m): this
        # job writes no summary.json, aotorch.report lists it, the other jobs run
        print(f"aotorch: error: job {hydra_cfg.job.num} ({run_dir}): {err}", file=sys.stderr)
        FAILED_JOBS.append(run_dir)
        return float("nan")
    except ConfigError as err:
        fail(str(err))
    except RunInterrupted as err:
        print(f"aotorch: interrupted at frame {err.frame} of {err.steps}; the TensorBoard file in {run_dir} holds "
              f"frames 0-{err.logged - 1}; no summary.json", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:
        print("aotorch: interrupted before the loop started; no summary.json", file=sys.stderr)
        sys.exit(130)
    except OSError as err:
        fail(f"cannot write {err.filename or run_dir}: {err.strerror or err}", status=1)
    print(" ".join(f"{k}={summary[k]:.6g}" if isinstance(summary[k], float) else f"{k}={summary[k]}"
                   for k in ("telescope", "controller", "steps", "coherent_energy", "residual_variance",
                             "ms_per_step") if k in summary))
    print(f"results: {run_dir}")
    return summary.get("coherent_energy", float("nan"))


def _quiet_writer_errors(args) -> None:
    """TensorBoard writes from a thread: its OSError (a full disk) reaches the main thread, which reports it in one
    line; the thread's own traceback is not printed."""
    if not issubclass(args.exc_type, OSError):
        sys.__excepthook__(args.exc_type, args.exc_value, args.exc_traceback)


def cli() -> None:
    """Run the app; composition errors (unknown keys, wrong types, bad overrides) become one line, exit 2."""
    threading.excepthook = _quiet_writer_errors
    full_error = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ["HYDRA_FULL_ERROR"] = "1"       # let composition errors reach us instead of Hydra's report
    try:
        main()
        if FAILED_JOBS:
            fail(f"{len(FAILED_JOBS)} job(s) of the sweep failed (lines above, no summary.json); the others finished",
                 status=1)
    except (HydraException, OmegaConfBaseException) as err:
        if full_error:
            raise
        fail(explain(err))
    except OSError as err:           # Hydra cannot create the run directory or write its .hydra files
        fail(f"cannot write {err.filename or 'the run directory'}: {err.strerror or err}", status=1)
    except ValueError as err:        # Hydra's own override parsing (e.g. controller=null) raises plain ValueError
        if full_error or "/hydra/" not in traceback.extract_tb(err.__traceback__)[-1].filename:
            raise
        nulls = [a.partition("=")[0] for a in sys.argv[1:] if a.endswith("=null") and "." not in a]
        fail(f"{nulls[0]}: a config group needs one of its presets, got null" if nulls else str(err).splitlines()[0])


if __name__ == "__main__":
    cli()
