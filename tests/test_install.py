"""A non-editable install finds its configs: the wheel ships conf/ inside the package, and ``python -m aotorch``
runs from any directory (issue: 'Primary config directory not found' after ``pip install .``)."""
from __future__ import annotations

import glob
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

from conftest import REPO


def test_the_wheel_ships_the_configs_and_runs_from_another_directory(tmp_path):
    source, wheels = tmp_path / "source", tmp_path / "wheels"
    # a copy of the checkout (links followed, as git checks them out): the build leaves its build/ there
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(".git", "runs", "build", "*.egg-info", "__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", "-q", "-w", str(wheels)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = glob.glob(str(wheels / "aotorch-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for path in (REPO / "conf").rglob("*.yaml"):
        assert f"aotorch/conf/{path.relative_to(REPO / 'conf')}" in names, path
    env_dir = tmp_path / "venv"
    python = str(env_dir / "bin" / "python")
    # torch etc. from the test environment's own site-packages (a .pth file adds them after the new venv's own),
    # not the base Python's: a fresh machine's base Python has none of them (system_site_packages would hide that)
    venv.create(env_dir, system_site_packages=False, with_pip=False)
    purelib = subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (Path(purelib) / "aotorch-test-deps.pth").write_text("".join(f"{p}\n" for p in sorted(ours)))
    subprocess.run([python, "-m", "pip", "install", "--no-deps", "-q", wheel], check=True, capture_output=True,
                   timeout=300)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run([python, "-c", "import aotorch; print(aotorch.__file__)"], cwd=elsewhere,
                           capture_output=True, text=True, check=True).stdout
    assert str(env_dir) in where                       # the installed copy, not the checkout
    proc = subprocess.run([python, "-m", "aotorch", "sim.steps=20", "sim.burn_in=2", "sim.progress=false",
                           "sim.threads=1"], cwd=elsewhere, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "coherent_energy=" in proc.stdout
    assert glob.glob(str(elsewhere / "runs" / "*" / "*" / "summary.json"))   # results under the launch directory
    # the grid sweeper ships inside the package and Hydra finds it there (experiment=fig2 uses it)
    proc = subprocess.run([python, "-m", "aotorch", "experiment=fig2_quick", "--cfg", "hydra", "-p",
                           "hydra.sweeper._target_"], cwd=elsewhere, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "hydra_plugins.aotorch_grid_sweeper" in proc.stdout
    assert "aotorch/plugins/hydra_plugins/aotorch_grid_sweeper/grid_sweeper.py" in names
