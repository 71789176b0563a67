"""Sweeps on Hydra's real launchers and sweepers: 2-job KF sweeps through joblib (two local processes) and
submitit_local (two submitit jobs), both computing the same Riccati gain and DM fit into one fresh cache; the
torch threads each job takes; the Slurm example config; the aotorch_grid sweeper's union of grids; a short Optuna
gain search.

The three app runs go concurrently (module fixture ``launcher_runs``), each in its own tmp dir.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser

from aotorch.config import CONF_DIR
from aotorch.run import default_threads

REPO = Path(__file__).resolve().parent.parent
# a 4 m telescope with 8 x 8 subapertures: a KF (gain and minimum-variance DM fit) in well under a second
TINY = ("controller=kf", "telescope.diameter=4", "telescope.n_subaps=8", "sim.steps=100", "sim.burn_in=20",
        "sim.progress=false", "sim.image_interval=0", "sim.seed=0,1")
HAS_OPTUNA = subprocess.run([sys.executable, "-c", "import hydra_plugins.hydra_optuna_sweeper.optuna_sweeper"],
                            capture_output=True).returncode == 0


def app_env() -> dict:
    env = dict(os.environ)
    env.pop("HYDRA_FULL_ERROR", None)
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = str(REPO)     # the launchers' worker processes import the checkout's aotorch too
    return env


def jobs() -> dict[str, tuple[str, ...]]:
    out = {
        "joblib": ("hydra/launcher=joblib", "hydra.launcher.n_jobs=2", *TINY),
        "submitit": ("hydra/launcher=submitit_local", "hydra.launcher.cpus_per_task=1", "hydra.launcher.timeout_min=5",
                     *TINY),
    }
    if HAS_OPTUNA:
        out["optuna"] = ("experiment=gain_search", "hydra.sweeper.n_trials=3",
                         "hydra.sweeper.sampler.n_startup_trials=2", "telescope.diameter=4", "telescope.n_subaps=8",
                         "sim.steps=100", "sim.burn_in=20", "sim.progress=false", "sim.threads=1")
    return out


@pytest.fixture(scope="module")
def launcher_runs(tmp_path_factory):
    """name -> (sweep dir, cache dir, CompletedProcess)."""
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="the optional extra .[launchers]")
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="the optional extra .[launchers]")
    root = tmp_path_factory.mktemp("launchers")

    def one(item):
        name, args = item
        sweep, cache = root / name / "multi", root / name / "cache"
        cmd = [sys.executable, "-m", "aotorch", "-m", *args, f"hydra.sweep.dir={sweep}", f"sim.cache_dir={cache}"]
        proc = subprocess.run(cmd, cwd=REPO, env=app_env(), capture_output=True, text=True, timeout=400)
        return name, (sweep, cache, proc)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(one, jobs().items()))


def summaries(sweep: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(sweep.glob("*/summary.json"))]


@pytest.mark.parametrize("launcher", ["joblib", "submitit"])
def test_two_jobs_share_one_cache(launcher_runs, launcher):
    sweep, cache, proc = launcher_runs[launcher]
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = summaries(sweep)
    assert sorted(s["seed"] for s in runs) == [0, 1]
    for s in runs:
        assert s["controller"] == "kf" and s["steps"] == 100 and 0 < s["coherent_energy"] <= 1
    # one Riccati gain and one DM fit (the seed changes neither), each written once, atomically, by whichever job
    # finished first; the other job's entry replaced it or was read from it, and both load with their checksums
    assert len(list(cache.glob("kf-*.pt"))) == 1 and len(list(cache.glob("fit-*.pt"))) == 1
    assert not [p for p in cache.iterdir() if not p.name.endswith(".pt")]      # no temporary file left


def test_joblib_jobs_share_the_cores(launcher_runs):
    sweep, _, _ = launcher_runs["joblib"]
    assert {s["threads"] for s in summaries(sweep)} == {default_threads(2)}      # cores // n_jobs


def test_submitit_jobs_run_as_submitit_jobs_with_cpus_per_task_threads(launcher_runs):
    sweep, _, _ = launcher_runs["submitit"]
    assert {s["threads"] for s in summaries(sweep)} == {1}                      # hydra.launcher.cpus_per_task
    assert list((sweep / ".submitit").glob("*/*_result.pkl"))


@pytest.mark.skipif(not HAS_OPTUNA, reason="hydra-optuna-sweeper (.[optuna]) is not installed or does not import")
def test_optuna_gain_search_reports_the_best_gain(launcher_runs):
    sweep, _, proc = launcher_runs["optuna"]
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = summaries(sweep)
    assert len(runs) == 3 and all(s["controller"] == "integrator" and 0.05 <= s["gain"] <= 0.9 for s in runs)
    best = (sweep / "optimization_results.yaml").read_text()
    assert f"best_value: {max(s['coherent_energy'] for s in runs)}" in best


# ---------------------------------------------------------------------------------------------- configs


def hydra_config(overrides):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


def test_slurm_example_extends_submitit_slurm():
    launcher = hydra_config(["hydra/launcher=aotorch_slurm"]).hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert (launcher.cpus_per_task, launcher.tasks_per_node, launcher.nodes) == (8, 1, 1)
    assert launcher.timeout_min > 0 and launcher.mem_gb > 0 and "partition" in launcher


def grid_jobs(experiment, command_line=()):
    """The jobs the aotorch_grid sweeper of ``experiment`` makes of ``command_line``, each as a sorted tuple."""
    cfg = hydra_config([f"experiment={experiment}"]).hydra.sweeper
    # imported after Hydra's first plugin scan, which re-executes the modules of hydra_plugins (this one too)
    from hydra_plugins.aotorch_grid_sweeper.grid_sweeper import GridSweeper

    sweeper = GridSweeper(None, dict(cfg.params), [dict(g) for g in cfg.grids])
    sweeper.hydra_context = SimpleNamespace(config_loader=None)
    overrides = OverridesParser.create().parse_overrides(list(command_line))
    return [tuple(sorted(job)) for batch in sweeper.split_arguments(overrides, None) for job in batch]


def test_grid_sweeper_runs_the_union_of_the_grids():
    fig2 = grid_jobs("fig2")
    assert len(fig2) == len(set(fig2)) == 3 * 3 * (1 + 5)                   # noise x seeds x (KF + 5 ETKF sizes)
    assert not [j for j in fig2 if "controller=kf" in j and any(o.startswith("controller.members") for o in j)]
    assert len(grid_jobs("fig3")) == 1 + 5 + 2 * 5
    assert len(grid_jobs("nonstationary_sweep")) == 2 * (1 + 2 + 2 * 2)
    assert len(grid_jobs("nonstationary_drift_sweep")) == len(grid_jobs("nonstationary_noise_sweep")) == 14
    # the command line wins over the shared params (and would over a grid's own keys)
    seeds = grid_jobs("fig2", ["sim.seed=7", "noise=low"])
    assert len(seeds) == 6 and all("sim.seed=7" in j and "noise=low" in j for j in seeds)
    assert len(grid_jobs("nonstationary_sweep", ["profiler=oracle"])) == 1 + 2 + 2 * 2


def test_grid_sweeper_runs_a_job_of_overlapping_grids_once():
    hydra_config([])                   # Hydra's plugin scan first (see grid_jobs)
    from hydra_plugins.aotorch_grid_sweeper.grid_sweeper import GridSweeper

    sweeper = GridSweeper(None, {"sim.seed": "0,1"}, [{"controller": "kf"}, {"controller": "kf,etkf"}])
    sweeper.hydra_context = SimpleNamespace(config_loader=None)
    batches = sweeper.split_arguments([], None)
    assert sorted(tuple(sorted(job)) for job in batches[0]) == [(f"controller={law}", f"sim.seed={s}")
                                                                for law in ("etkf", "kf") for s in (0, 1)]


def composed_grid_jobs(experiment, command_line=()):
    """The jobs of ``experiment``'s sweep as a Hydra run makes them: a real config loader, so duplicates are found
    by the composed config (the sweeper's ``identity``)."""
    from hydra.core.global_hydra import GlobalHydra

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        master = compose("config", overrides=[f"experiment={experiment}"], return_hydra_config=True)
        from hydra_plugins.aotorch_grid_sweeper.grid_sweeper import GridSweeper
        cfg = master.hydra.sweeper
        sweeper = GridSweeper(None, dict(cfg.params), [dict(g) for g in cfg.grids])
        sweeper.config = master
        sweeper.hydra_context = SimpleNamespace(config_loader=GlobalHydra.instance().config_loader())
        overrides = OverridesParser.create().parse_overrides(list(command_line))
        return [dict(o.split("=", 1) for o in job) for batch in sweeper.split_arguments(overrides, None)
                for job in batch]


def test_grid_sweeper_runs_each_composed_experiment_once():
    # the command line's law replaces every grid's: the KF grid and the ETKF grid become LETKF jobs that the
    # LETKF grid already holds (the KF grid's with the default m = 64 and piston=remove)
    jobs = composed_grid_jobs("fig3", ["controller=letkf"])
    assert len(jobs) == 2 * 5
    assert sorted((j.get("controller.piston", "remove"), int(j.get("controller.members", 64))) for j in jobs) == \
        [(p, m) for p in ("none", "remove") for m in (16, 32, 64, 128, 197)]
    # by their overrides alone (no config loader) the same LETKF jobs look different: piston and members given
    # or left to the defaults
    assert len(grid_jobs("fig3", ["controller=letkf"])) == 1 + 5 + 2 * 5
    # the command line's m = 64 replaces each grid's: one job
    assert len(composed_grid_jobs("fig2", ["controller=etkf", "controller.members=64", "noise=low",
                                           "sim.seed=0"])) == 1
    # different experiments stay apart
    assert len(composed_grid_jobs("nonstationary_sweep")) == 2 * (1 + 2 + 2 * 2)


def test_threads_per_job_follow_the_launcher():
    from omegaconf import OmegaConf

    from aotorch.__main__ import launcher_share

    cores = default_threads()
    share = lambda **launcher: launcher_share(OmegaConf.create(launcher))     # noqa: E731
    # (intra-op threads, eigendecomposition workers): one intra-op thread on a shared machine, workers <= cores
    assert share() == (1, cores)                                       # the basic launcher: one job at a time
    assert share(n_jobs=2) == (1, max(1, cores // 2))
    assert share(n_jobs=-1) == (1, 1)                                  # joblib's default: a job per core
    assert share(n_jobs=-2) == (1, max(1, cores // max(1, cores - 1)))  # all cores but one run jobs
    assert share(cpus_per_task=3, n_jobs=8) == (3, 3)                  # a Slurm job: its own CPUs
    assert share(cpus_per_task=None) == (1, cores)
    local = "hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher"
    assert share(_target_=local) == (1, 1)                             # submitit_local starts every job at once


def test_core_slots_hold_jobs_to_the_cores(tmp_path):
    # submitit_local starts every job at once: a job waits for core slots, so jobs x threads <= cores
    import threading
    import time

    from aotorch.__main__ import core_slots

    cores, events = default_threads(), []

    def job(name: str) -> None:
        with core_slots(str(tmp_path), 1):
            events.append(("start", name))
            time.sleep(0.3)
            events.append(("end", name))

    with core_slots(str(tmp_path), cores):                  # a job holding every core
        waiting = threading.Thread(target=job, args=("late",))
        waiting.start()
        time.sleep(0.6)
        assert events == []                                 # no slot free: the second job waits
    waiting.join(timeout=30)
    assert events == [("start", "late"), ("end", "late")]
    jobs = [threading.Thread(target=job, args=(str(i),)) for i in range(cores + 1)]
    for j in jobs:
        j.start()
    for j in jobs:
        j.join(timeout=30)
    running = peak = 0
    for kind, _ in events[2:]:
        running += 1 if kind == "start" else -1
        peak = max(peak, running)
    assert peak == cores                                    # never more jobs than cores at once
