"""``python -m aotorch``: the Hydra app (configs under conf/, found as aotorch.config.CONF_DIR; schemas in
aotorch/config.py)."""
from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import sys
import threading
import time
import traceback

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from hydra.types import RunMode
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from .callbacks import FAILED
from .config import BURN_IN, CONF_DIR, explain, parse_config
from .controllers.base import DivergenceError
from .loop import RunInterrupted
from .riccati import RiccatiError
from .run import default_threads, run_experiment
from .schema import ConfigError


def fail(message: str, status: int = 2) -> None:
    print(f"aotorch: error: {message}", file=sys.stderr)
    sys.exit(status)


def refuse(message: str, run_dir: str, mode: RunMode) -> None:
    """A run refused before it started (exit 2): the folder Hydra made for it goes too when it holds nothing but
    Hydra's own files (.hydra/ and the log), so nothing half-written is left behind (a sweep's folders stay)."""
    if mode == RunMode.RUN and os.path.isdir(run_dir) and set(os.listdir(run_dir)) <= {".hydra", "__main__.log"}:
        shutil.rmtree(run_dir, ignore_errors=True)
    fail(message)


def launcher_share(launcher: DictConfig) -> tuple[int, int]:
    """(threads, workers) of one job when ``sim.threads`` / ``sim.workers`` are null. A job given cores of its own
    (``cpus_per_task``, a Slurm job's) uses them all; else one intra-op thread and, as eigendecomposition workers,
    the cores shared by the jobs the launcher runs at once: joblib's ``n_jobs`` (negative counted as joblib does:
    -1 all cores, -2 all but one), all of them for submitit_local (which starts every job at once), or one (the
    basic launcher runs one job at a time)."""
    cpus = launcher.get("cpus_per_task")
    if cpus:
        return int(cpus), int(cpus)
    if str(launcher.get("_target_", "")).endswith("LocalLauncher"):
        return 1, 1
    n_jobs = int(launcher.get("n_jobs", 1) or 1)
    return 1, default_threads(n_jobs if n_jobs > 0 else max(1, default_threads() + 1 + n_jobs))


def is_sweep(sweeper: DictConfig) -> bool:
    """Whether the sweeper config describes a sweep that only ``-m`` runs: aotorch_grid's ``grids`` (the figure
    sweeps) or a search (Optuna). A basic sweeper's ``params`` are not: ``experiment=fig1`` is one picture without
    ``-m`` and all of them with it."""
    return bool(sweeper.get("grids")) or "optuna" in str(sweeper.get("_target_", ""))


def sweep_hint(message: str, argv: list[str]) -> str:
    """The hint for an unknown ``controller.<field>`` in a sweep over laws: Hydra checks the command line against
    the default law (the integrator) before the sweep picks each job's law."""
    laws = any(a.startswith("controller=") and "," in a for a in argv)
    if not (laws and {"-m", "--multirun"} & set(argv) and message.startswith("controller.")
            and "unknown field" in message):
        return message
    key = message.split(":")[0]
    return (f"{message}; in a sweep over laws Hydra checks {key} against the default law: write ++{key}=... to set "
            f"it in every job (each law must have it), or give each law its own grid (hydra/sweeper=aotorch_grid)")


def _lock_slots(folder: str, cores: int, need: int) -> list | None:
    """``need`` of the ``cores`` slot files of ``folder``, each held by an exclusive lock; None (and none held) when
    fewer are free."""
    held = []
    for i in range(cores):
        f = open(os.path.join(folder, f"core{i}"), "a")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            continue
        held.append(f)
        if len(held) == need:
            return held
    for f in held:
        f.close()
    return None


@contextlib.contextmanager
def core_slots(sweep_dir: str, threads: int):
    """Hold ``threads`` of the sweep's core slots (one lock file per core, in ``sweep_dir``/.cores) while one of its
    jobs runs, so that jobs x threads <= cores whatever a local launcher starts at once (submitit_local starts
    every job). All or nothing, so that two jobs each holding part of what they need never wait for each other."""
    cores = default_threads()
    folder = os.path.join(sweep_dir, ".cores")
    os.makedirs(folder, exist_ok=True)
    while (held := _lock_slots(folder, cores, min(threads, cores))) is None:
        time.sleep(0.25)
    try:
        yield
    finally:
        for f in held:
            f.close()


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    hydra_cfg = HydraConfig.get()
    run_dir = hydra_cfg.runtime.output_dir
    if hydra_cfg.mode == RunMode.RUN and is_sweep(hydra_cfg.sweeper):
        name = hydra_cfg.runtime.choices.get("experiment")
        preset = f"experiment={name}" if name else "this config"
        refuse(f"{preset} is a sweep (its hydra.sweeper): run it with -m, python -m aotorch -m {preset} ...", run_dir,
               hydra_cfg.mode)
    try:
        run = parse_config(cfg)
        if run.sim.burn_in_halved:
            print(f"aotorch: note: sim.burn_in = {run.sim.burn_in} (half the run: the default {BURN_IN} frames is not "
                  f"shorter than sim.steps = {run.sim.steps})")
        share = launcher_share(hydra_cfg.launcher)    # a parallel launcher's jobs share the cores
        slots = max(run.sim.threads or share[0], run.sim.workers or share[1])
        local_sweep = hydra_cfg.mode == RunMode.MULTIRUN and "Slurm" not in str(hydra_cfg.launcher.get("_target_"))
        with core_slots(hydra_cfg.sweep.dir, slots) if local_sweep else contextlib.nullcontext():
            summary = run_experiment(run, run_dir, share)
    except (RiccatiError, DivergenceError) as err:
        if hydra_cfg.mode != RunMode.MULTIRUN:
            refuse(str(err), run_dir, hydra_cfg.mode)       # a diverged run keeps its TensorBoard file
        # in a sweep a diverged law is a result (e.g. figure 3's LETKF without piston removal at small m): this
        # job writes no summary.json, aotorch.report lists it, the other jobs run
        line = f"aotorch: error: job {hydra_cfg.job.num} ({run_dir}): {err}"
        print(line, file=sys.stderr)
        with open(os.path.join(run_dir, FAILED), "w") as f:     # counted at the sweep's end (SweepEnd)
            f.write(line + "\n")
        return float("nan")
    except ConfigError as err:
        refuse(str(err), run_dir, hydra_cfg.mode)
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
    except (HydraException, OmegaConfBaseException) as err:
        if full_error:
            raise
        fail(sweep_hint(explain(err), sys.argv[1:]))
    except AssertionError as err:    # OmegaConf's update of a field below a node the command line set to null
        if full_error or "Unexpected type for root" not in str(err):
            raise
        keys = [(a.lstrip("+~").partition("=")[0], a) for a in sys.argv[1:] if "=" in a]    # (key, override)
        nulled = {k for k, a in keys if a.endswith("=null")}
        below = [k for k, _ in keys if any(k.startswith(n + ".") for n in nulled)]
        key = below[0] if below else "a field"
        fail(f"{key}: its parent is set to null on the command line; drop the null or set the whole node "
             f"(e.g. atmosphere.change={{at_step:1000,r0:0.35}})")
    except OSError as err:           # Hydra cannot create the run directory or write its .hydra files
        fail(f"cannot write {err.filename or 'the run directory'}: {err.strerror or err}", status=1)
    except ValueError as err:        # Hydra's own override parsing (e.g. controller=null) raises plain ValueError
        if full_error or "/hydra/" not in traceback.extract_tb(err.__traceback__)[-1].filename:
            raise
        nulls = [a.partition("=")[0] for a in sys.argv[1:] if a.endswith("=null") and "." not in a]
        fail(f"{nulls[0]}: a config group needs one of its presets, got null" if nulls else str(err).splitlines()[0])


if __name__ == "__main__":
    cli()
