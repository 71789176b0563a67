"""The README runs as written: every ```python block executes and prints the numbers written next to its
print() calls, and every command of its "Quick start" section exits 0 and prints the coherent energy written
next to it (to the digits shown)."""
from __future__ import annotations

import re
import subprocess
import sys
import textwrap

import pytest
from conftest import REPO

README = (REPO / "README.md").read_text()


def _python_blocks() -> list[str]:
    return [textwrap.dedent(b) for b in re.findall(r"```python\n(.*?)```", README, flags=re.S)]


def _quick_commands() -> list[tuple[str, str | None]]:
    section = README.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    out = []
    for line in section.splitlines():
        if line.startswith("    python -m aotorch"):
            command, _, comment = line.strip().partition("#")
            match = re.search(r"coherent_energy=([0-9.]+)", comment)
            out.append((command.strip(), match.group(1) if match else None))
    return out


def _shown(printed: str, written: str) -> bool:
    """``printed`` rounds to ``written`` at the digits ``written`` shows."""
    digits = len(written.split(".")[1]) if "." in written else 0
    return f"{float(printed):.{digits}f}" == written


@pytest.mark.parametrize("block", _python_blocks(), ids=lambda b: b.splitlines()[0][:40])
def test_python_blocks_run_and_print_their_numbers(tmp_path, block):
    expected = [re.match(r"\s*([-0-9.e]+)", line.split("#", 1)[1]).group(1)
                for line in block.splitlines() if line.lstrip().startswith("print(") and "#" in line]
    proc = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    printed = proc.stdout.split()
    assert len(printed) == len(expected), (printed, expected)
    for got, want in zip(printed, expected):
        assert _shown(got, want), (got, want)


QUICK = _quick_commands()


def test_the_quick_start_has_commands():
    assert len(QUICK) >= 4 and all(e is not None for c, e in QUICK if "steps=0" not in c)


@pytest.mark.parametrize("command, energy", QUICK, ids=[c for c, _ in QUICK])
def test_quick_start_commands_run_and_print_their_coherent_energy(tmp_path, command, energy):
    args = command.split()[3:]
    proc = subprocess.run([sys.executable, "-m", "aotorch", *args, f"hydra.run.dir={tmp_path / 'run'}",
                           f"sim.cache_dir={tmp_path / 'cache'}", "sim.progress=false"], cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert f"results: {tmp_path / 'run'}" in proc.stdout
    if energy is not None:
        printed = re.search(r"coherent_energy=([0-9.]+)", proc.stdout).group(1)
        assert _shown(printed, energy), (printed, energy)
