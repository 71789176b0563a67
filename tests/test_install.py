"""A non-editable install (``pip install .``) runs from any directory: the top-level conf/ ships inside the package
as aotorch/conf (pyproject.toml maps it there; no symlink in git), Hydra finds the grid sweeper in the installed
``hydra_plugins`` namespace, and a joblib sweep's worker processes run the installed copy too (issue: 'Primary
config directory not found' after ``pip install .``)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sysconfig
import venv
from pathlib import Path

from conftest import REPO
from omegaconf import OmegaConf

from aotorch.config import CONF_DIR

TINY = ("telescope.diameter=4", "telescope.n_subaps=8", "sim.steps=20", "sim.burn_in=2", "sim.progress=false",
        "sim.threads=1", "sim.image_interval=0")


def test_the_checkout_runs_on_its_own_conf():
    assert Path(CONF_DIR) == REPO / "conf" and (REPO / "conf" / "config.yaml").is_file()
    assert not (REPO / "aotorch" / "conf").is_symlink()
    assert not (REPO / "hydra_plugins" / "__init__.py").exists()      # Hydra's namespace package, shared


def install(tmp_path: Path, *pip_args: str) -> tuple[str, Path, dict]:
    """A fresh venv with aotorch installed by ``pip install --no-deps <pip_args> <a copy of the checkout>``: its
    python, its site-packages and the environment to run it in (no PYTHONPATH)."""
    # a copy of the checkout: pip builds there (build/, *.egg-info), not in the checkout
    source = tmp_path / "source"
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(".git", "runs", "build", "*.egg-info", "__pycache__",
                                                                ".*_cache", "outputs", "multirun"))
    env_dir = tmp_path / "venv"
    python = str(env_dir / "bin" / "python")
    # torch etc. from the test environment's own site-packages (a .pth file adds them after the new venv's own),
    # not the base Python's: a fresh machine's base Python has none of them (system_site_packages would hide that).
    # The .pth files of those folders (an editable aotorch's finder) are not run: only the new venv's are.
    venv.create(env_dir, system_site_packages=False, with_pip=False)
    purelib = Path(subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  capture_output=True, text=True, check=True).stdout.strip())
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (purelib / "aotorch-test-deps.pth").write_text("".join(f"{p}\n" for p in sorted(ours)))
    proc = subprocess.run([python, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-q", *pip_args,
                           str(source)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "HYDRA_FULL_ERROR")}
    env["OMP_NUM_THREADS"] = "1"
    return python, purelib, env


def test_a_non_editable_install_runs_a_job_and_a_joblib_sweep_from_another_directory(tmp_path):
    python, purelib, env = install(tmp_path)
    (record,) = purelib.glob("aotorch-*.dist-info/RECORD")
    installed = {line.split(",")[0] for line in record.read_text().splitlines()}
    for path in (REPO / "conf").rglob("*.yaml"):
        assert f"aotorch/conf/{path.relative_to(REPO / 'conf').as_posix()}" in installed, path
    for folder in ("aotorch", "hydra_plugins"):       # every module (pyproject.toml lists the packages)
        for path in (REPO / folder).rglob("*.py"):
            assert path.relative_to(REPO).as_posix() in installed, path
    assert "hydra_plugins/__init__.py" not in installed

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    probe = ("import aotorch, aotorch.config, hydra_plugins.aotorch_grid_sweeper as g\n"
             "print(aotorch.__file__, aotorch.config.CONF_DIR, g.__file__, sep='\\n')")
    where = subprocess.run([python, "-c", probe], cwd=elsewhere, env=env, capture_output=True, text=True,
                           check=True).stdout.split()
    assert len(where) == 3 and all(Path(p).resolve().is_relative_to(purelib.resolve()) for p in where), where
    assert Path(where[1]) == purelib / "aotorch" / "conf"          # the installed copy, not the checkout's

    proc = subprocess.run([python, "-m", "aotorch", *TINY], cwd=elsewhere, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "coherent_energy=" in proc.stdout
    assert list(elsewhere.glob("runs/*/*/summary.json"))               # results under the launch directory

    # two jobs on two joblib worker processes, through the installed grid sweeper (hydra/sweeper=aotorch_grid)
    sweep = elsewhere / "sweep"
    proc = subprocess.run([python, "-m", "aotorch", "-m", "hydra/sweeper=aotorch_grid", "hydra/launcher=joblib",
                           "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={sweep}", "sim.seed=0,1", *TINY],
                          cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert OmegaConf.load(sweep / "multirun.yaml").hydra.sweeper._target_ == \
        "hydra_plugins.aotorch_grid_sweeper.grid_sweeper.GridSweeper"
    jobs = {p.parent.name.split("_")[0]: json.loads(p.read_text()) for p in sweep.glob("*/summary.json")}
    assert {num: s["seed"] for num, s in jobs.items()} == {"0": 0, "1": 1}, jobs     # Hydra's job numbers


def test_an_editable_install_finds_the_checkouts_conf_and_grid_sweeper_from_another_directory(tmp_path):
    python, _, env = install(tmp_path, "-e")
    probe = ("import aotorch.config\nfrom hydra.core.plugins import Plugins\n"
             "from hydra.plugins.sweeper import Sweeper\n"
             "print(aotorch.config.CONF_DIR, *(c.__name__ for c in Plugins.instance().discover(Sweeper)))")
    out = subprocess.run([python, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == str(tmp_path / "source" / "conf") and "GridSweeper" in out[1:], out     # Hydra's plugin scan
