"""The README follows the block convention (its unmarked ```python, ```bash and ```console blocks, the Quick
start's coherent energies among them, are run with the docs' by tests/test_docs.py), the set-up commands are the
CI's, and the README stays a front door. The convention: tests/docblocks.py and docs/contributing.md."""
from __future__ import annotations

from docblocks import REPO, link_problems, parse

README = REPO / "README.md"
BLOCKS, PROBLEMS = parse(README)


def test_the_readme_follows_the_block_convention():
    assert PROBLEMS == []


def test_the_readme_is_a_front_door():
    assert len(README.read_text().splitlines()) < 250


def test_the_readme_links_exist():
    assert link_problems(README) == []


def test_the_quick_start_has_commands_and_their_numbers():
    section = README.read_text().split("## Quick start", 1)[1].split("\n## ", 1)[0]
    quick = [b for b in BLOCKS if b.info == "bash" and b.runs and b.body in section]
    commands = [c for b in quick for c in b.commands()]
    assert len(commands) >= 4
    assert all("coherent_energy=" in comment for command, comment in commands if "steps=0" not in command)


def test_the_setup_commands_are_run_by_the_ci():
    setup = [b for b in BLOCKS if b.marker == "run by .ci/run"]
    commands = [c for b in setup for c, _ in b.commands()]
    assert "pip install torch==2.13.0 && pip install -e . && python -m aotorch" in commands
    assert "pip install torch==2.13.0 && pip install -e '.[test]' && python -m pytest -q" in commands
