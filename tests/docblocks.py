"""The documentation's code blocks and links, as tests/test_readme.py and tests/test_docs.py check them.

The convention (docs/contributing.md, "Documentation"):

- Every fenced block has an info string: ``python``, ``bash`` and ``console`` blocks are run, ``text`` and
  ``yaml`` are not; there are no indented code blocks.
- ``bash``: one command a line (blank lines and ``#`` lines skipped), run in order in one fresh folder; each must
  exit 0, and every ``name=number`` in its trailing ``# comment`` is a value it prints as ``name=value``, to the
  digits shown.
- ``console``: ``$ command`` lines, each followed by lines it prints (each one a line of its stdout or stderr).
- ``python``: run with ``python -c``; a ``print(...)`` line's ``# number`` comment is what it prints.
- A marker is an HTML comment on the line right before the opening fence: ``<!-- experiment: TIME -->`` (a long
  experiment, not run; TIME is its measured wall time, at least a minute, or says ``not recorded``) or
  ``<!-- run by FILE -->`` (every command line of the block appears verbatim in FILE, which runs it).
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RUN = ("python", "bash", "console")
INFO = RUN + ("text", "yaml")
TIMEOUT = 600
_FENCE = re.compile(r"^```(.*)$")
_MARKER = re.compile(r"^<!--\s*(.*?)\s*-->$")
_DURATION = re.compile(r"(\d+(?:\.\d+)?)\s*(h|min|s)\b")
_VALUE = re.compile(r"([A-Za-z_][\w.]*)=([-+]?\d[\d.]*(?:e[-+]?\d+)?)")
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


@dataclass(frozen=True)
class Block:
    path: Path
    line: int              # 1-based line of the opening fence
    info: str
    body: str
    marker: str | None     # the HTML comment's text right before the fence, if any

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(REPO)}:{self.line}"

    @property
    def runs(self) -> bool:
        return self.info in RUN and self.marker is None

    def commands(self) -> list[tuple[str, str]]:
        """(command, comment) of each command line: ``bash`` lines, or the ``$`` lines of ``console``."""
        out = []
        for line in self.body.splitlines():
            line = line.strip()
            if self.info == "console":
                if not line.startswith("$ "):
                    continue
                line = line[2:]
            if not line or line.startswith("#"):
                continue
            command, comment = re.match(r"^(.*?)(?:\s+#(.*))?$", line).groups()
            out.append((command.strip(), (comment or "").strip()))
        return out


def documents() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def parse(path: Path) -> tuple[list[Block], list[str]]:
    """The fenced blocks of ``path`` and the convention problems found while reading it."""
    lines = path.read_text().splitlines()
    blocks, problems, i = [], [], 0
    while i < len(lines):
        fence = _FENCE.match(lines[i])
        if lines[i].lstrip().startswith("```") and not fence:
            problems.append(f"{path.relative_to(REPO)}:{i + 1}: a fence must start in column 1")
        if not fence:
            if (lines[i].startswith("    ") and lines[i].strip() and (i == 0 or not lines[i - 1].strip())):
                problems.append(f"{path.relative_to(REPO)}:{i + 1}: an indented code block; use a fenced block")
            i += 1
            continue
        info = fence.group(1).strip()
        end = next((j for j in range(i + 1, len(lines)) if lines[j].rstrip() == "```"), None)
        if end is None:
            problems.append(f"{path.relative_to(REPO)}:{i + 1}: the block is never closed")
            break
        marker = _MARKER.match(lines[i - 1].strip()) if i > 0 else None
        block = Block(path, i + 1, info, "\n".join(lines[i + 1:end]) + "\n", marker.group(1) if marker else None)
        if info not in INFO:
            problems.append(f"{block.name}: info string {info!r}, not one of {', '.join(INFO)}")
        problems += marker_problems(block)
        blocks.append(block)
        i = end + 1
    return blocks, problems


def marker_problems(block: Block) -> list[str]:
    if block.marker is None:
        return []
    if block.info != "bash":
        return [f"{block.name}: only bash blocks carry a marker, not {block.info}"]
    if block.marker.startswith("experiment:"):
        text = block.marker.split(":", 1)[1]
        seconds = [float(v) * {"h": 3600, "min": 60, "s": 1}[u] for v, u in _DURATION.findall(text)]
        if "not recorded" not in text and not any(s >= 60 for s in seconds):
            return [f"{block.name}: an experiment marker gives its wall time, at least a minute (or 'not "
                    f"recorded'): {block.marker!r}"]
        return []
    if block.marker.startswith("run by "):
        name = block.marker[len("run by "):].strip()
        if not (REPO / name).is_file():
            return [f"{block.name}: {name} does not exist"]
        text = (REPO / name).read_text()
        return [f"{block.name}: {name} does not run {command!r}" for command, _ in block.commands()
                if command not in text]
    return [f"{block.name}: unknown marker {block.marker!r} (experiment: TIME, or run by FILE)"]


def shown(printed: str, written: str) -> bool:
    """``printed`` rounds to ``written`` at the digits ``written`` shows."""
    digits = len(written.split(".")[1]) if "." in written else 0
    try:
        return f"{float(printed):.{digits}f}" == written
    except ValueError:
        return False


def environment() -> dict:
    """This checkout's aotorch (and its Hydra plugin) whatever is installed, this interpreter as ``python``."""
    env = dict(os.environ)
    env.pop("HYDRA_FULL_ERROR", None)
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env["PATH"] = os.pathsep.join([os.path.dirname(sys.executable), env.get("PATH", "")])
    return env


def _shell(command: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", command], cwd=cwd, env=environment(), capture_output=True, text=True,
                          timeout=TIMEOUT)


def run_block(block: Block, folder: Path) -> None:
    """Run ``block`` in ``folder`` and assert what it shows (see the module docstring)."""
    if block.info == "python":
        run_python(block, folder)
    elif block.info == "bash":
        for command, comment in block.commands():
            proc = _shell(command, folder)
            assert proc.returncode == 0, f"{block.name}: {command}\n{proc.stderr[-3000:]}"
            for name, written in _VALUE.findall(comment):
                printed = re.findall(rf"(?<![\w.]){re.escape(name)}=([-+0-9.e]+)", proc.stdout)
                assert any(shown(p, written) for p in printed), (block.name, command, name, written, printed)
    elif block.info == "console":
        for command, shown_lines in console_commands(block):
            proc = _shell(command, folder)
            printed = {line.strip() for line in (proc.stdout + "\n" + proc.stderr).splitlines()}
            missing = [line for line in shown_lines if line not in printed]
            assert not missing, f"{block.name}: {command}\nnot printed: {missing}\n{proc.stderr[-3000:]}"


def run_blocks(blocks: list[Block], root: Path, workers: int = 2) -> dict[str, str | None]:
    """Block name -> None, or what went wrong: each block run by :func:`run_block` in its own folder under
    ``root``, ``workers`` blocks at a time (the commands of one block in order), the longest blocks first."""
    def one(item: tuple[int, Block]) -> tuple[str, str | None]:
        number, block = item
        folder = root / f"block{number}"
        folder.mkdir()
        try:
            run_block(block, folder)
            return block.name, None
        except Exception as e:                       # an assertion, a timeout: the block's test reports it
            return block.name, f"{type(e).__name__}: {e}" if str(e) else traceback.format_exc()
    order = sorted(enumerate(blocks), key=lambda item: -len(item[1].body.splitlines()))
    with ThreadPoolExecutor(max_workers=max(1, min(workers, os.cpu_count() or 1))) as pool:
        return dict(pool.map(one, order))


def console_commands(block: Block) -> list[tuple[str, list[str]]]:
    out = []
    for line in block.body.splitlines():
        if line.startswith("$ "):
            out.append((line[2:].strip(), []))
        elif line.strip():
            assert out, f"{block.name}: output before the first $ command"
            out[-1][1].append(line.strip())
    return out


def run_python(block: Block, folder: Path) -> None:
    expected = [re.match(r"\s*([-0-9.e]+)", line.split("#", 1)[1]).group(1)
                for line in block.body.splitlines() if line.lstrip().startswith("print(") and "#" in line]
    proc = subprocess.run([sys.executable, "-c", block.body], cwd=folder, env=environment(), capture_output=True,
                          text=True, timeout=TIMEOUT)
    assert proc.returncode == 0, f"{block.name}\n{proc.stderr[-3000:]}"
    printed = proc.stdout.split()
    assert len(printed) == len(expected), (block.name, printed, expected)
    for got, want in zip(printed, expected):
        assert shown(got, want), (block.name, got, want)


# ----------------------------------------------------------------------------------------------------- links

def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out, fenced = set(), False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        heading = None if fenced else re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if heading:
            base = slug(heading.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def link_problems(path: Path) -> list[str]:
    """Relative links and image paths of ``path`` (outside code) that do not exist, anchors included."""
    problems, fenced = [], False
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.startswith("```"):
            fenced = not fenced
        if fenced:
            continue
        for target in _LINK.findall(re.sub(r"`[^`]*`", "", line)):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):
                continue                                         # https:, mailto:
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                problems.append(f"{path.name}:{number}: {target}: no such file")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                problems.append(f"{path.name}:{number}: {target}: no heading with that anchor in {dest.name}")
    return problems
