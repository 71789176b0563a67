"""README.md and docs/*.md run as written: every unmarked ```python, ```bash and
```console block executes and prints the numbers written next to it; marked blocks are long experiments with
their wall time, or run by the file they name. Every relative link and image path of README.md and docs/*.md
exists, anchors included, and the public API page lists what ``aotorch`` exports. The convention:
tests/docblocks.py and docs/contributing.md."""
from __future__ import annotations

import re

import pytest
from docblocks import REPO, documents, link_problems, parse, run_blocks

import aotorch

PAGES = ("usage", "physics", "results", "profiler", "nonstationary", "speed", "launchers", "contributing")
DOCS = sorted((REPO / "docs").glob("*.md"))
PARSED = {path: parse(path) for path in DOCS}
BLOCKS = [b for blocks, _ in PARSED.values() for b in blocks]


def test_the_pages_exist_and_the_readme_maps_them():
    readme = (REPO / "README.md").read_text()
    for page in PAGES:
        assert (REPO / "docs" / f"{page}.md").is_file(), page
        assert f"](docs/{page}.md)" in readme, page


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_the_docs_follow_the_block_convention(path):
    assert PARSED[path][1] == []


@pytest.mark.parametrize("path", documents(), ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_and_images_exist(path):
    assert link_problems(path) == []


def test_figures_live_in_docs():
    for path in documents():
        assert "runs/figures" not in path.read_text(), path
    assert not (REPO / "runs" / "figures").exists()


def test_the_public_api_page_lists_the_exports():
    text = (REPO / "docs" / "contributing.md").read_text().split("## Public API", 1)[1].split("\n## ", 1)[0]
    listed = {name for row in text.splitlines() if row.startswith("| `")
              for name in re.findall(r"`(\w+)`", row.split("|")[1])}
    assert listed == set(aotorch.__all__)


RUNNABLE = [b for b in parse(REPO / "README.md")[0] + BLOCKS if b.runs]       # the README's and the docs'


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """Every runnable block run once, two at a time (tests/test_figures.py does the same with its sweeps)."""
    return run_blocks(RUNNABLE, tmp_path_factory.mktemp("blocks"))


@pytest.mark.parametrize("block", RUNNABLE, ids=lambda b: b.name)
def test_docs_block_runs_and_prints_its_numbers(outcomes, block):
    problem = outcomes[block.name]
    assert problem is None, problem
