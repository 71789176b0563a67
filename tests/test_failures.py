"""What a user meets when a run is interrupted or cannot write: one line, a non-zero exit, nothing half-written.

Subprocesses of ``python -m aotorch`` as a user runs it: Ctrl-C (SIGINT) during the loop, a run directory that
cannot be created, a summary.json that cannot be replaced after Hydra wrote its files, and a full disk
(RLIMIT_FSIZE: the writes fail with EFBIG, as on a full file system). The tests run as root in CI, where
permission bits do not stop writes, so they use paths no user can write instead.
"""
from __future__ import annotations

import glob
import resource
import signal
import subprocess
import sys
import time

import pytest
from conftest import REPO

FAST = ["sim.progress=false", "sim.cache_dir=null", "sim.threads=1"]


def _app(args, **kw):
    return subprocess.run([sys.executable, "-m", "aotorch", *args, *FAST], cwd=REPO, capture_output=True, text=True,
                          timeout=300, **kw)


def _one_line(stderr):
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def _default_sigint() -> None:
    """In the child: Ctrl-C's default handler, which Python turns into KeyboardInterrupt. A suite run as a
    background job (``pytest &``) has SIGINT ignored, children inherit that, and Python then installs no handler."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_prints_one_line_and_exits_130(tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "aotorch", f"hydra.run.dir={run_dir}", "sim.steps=1000000",
                             "sim.log_interval=20", *FAST], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)
    deadline = time.time() + 120
    while not glob.glob(str(run_dir / "events.out.tfevents.*")) and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)                                   # a few log windows
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (proc.returncode, err)
    line = _one_line(err)
    assert line.startswith("aotorch: interrupted at frame ") and "of 1000000" in line and "no summary.json" in line
    assert not (run_dir / "summary.json").exists()
    logged = int(line.split("holds frames 0-")[1].split(";")[0])
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    assert [e.step for e in acc.Scalars("coherent_energy/frame")][-1] == logged


def test_a_run_dir_that_cannot_be_created(tmp_path):
    proc = _app(["hydra.run.dir=/proc/aotorch/run", "sim.steps=10", "sim.burn_in=1"])
    assert proc.returncode == 1
    assert _one_line(proc.stderr).startswith("aotorch: error: cannot write /proc/aotorch")


def test_a_summary_that_cannot_be_written_after_hydra_wrote_its_files(tmp_path):
    (tmp_path / "summary.json").mkdir()               # the run directory itself is fine, its summary path is not
    proc = _app([f"hydra.run.dir={tmp_path}", "sim.steps=10", "sim.burn_in=1"])
    assert proc.returncode == 1
    assert _one_line(proc.stderr) == f"aotorch: error: cannot write {tmp_path / 'summary.json'}: Is a directory"
    assert not glob.glob(str(tmp_path / ".tmp-*"))     # no temporary left behind


def _small_disk():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (30_000, 30_000))


def test_a_full_disk(tmp_path):
    proc = _app([f"hydra.run.dir={tmp_path}", "sim.steps=2000", "sim.burn_in=1"], preexec_fn=_small_disk)
    assert proc.returncode == 1
    assert _one_line(proc.stderr).startswith("aotorch: error: cannot write ") and "File too large" in proc.stderr
    assert not (tmp_path / "summary.json").exists()


# ------------------------------------------------------------------------------------------- divergence policy

def test_an_unstable_integrator_gain_stops_with_one_line(tmp_path):
    # g = 1.2 is inside the documented range (0, 2) but unstable with the two-frame delay
    run_dir = tmp_path / "run"
    proc = _app([f"hydra.run.dir={run_dir}", "controller.gain=1.2", "sim.steps=600"])
    assert proc.returncode == 2
    line = _one_line(proc.stderr)
    assert line.startswith("aotorch: error: controller 'integrator' diverged: ") and "controller.gain" in line
    assert not (run_dir / "summary.json").exists()


def test_a_two_member_etkf_that_is_worse_than_no_loop_stops(tmp_path):
    run_dir = tmp_path / "run"
    proc = _app([f"hydra.run.dir={run_dir}", "controller=etkf", "controller.members=2", "sim.steps=3000"])
    assert proc.returncode == 2
    line = _one_line(proc.stderr)
    assert "controller 'etkf' diverged" in line and "exceeded the open-loop turbulence" in line
    assert "controller.members" in line
    assert not (run_dir / "summary.json").exists()


def test_divergence_watch_rules():
    import pytest
    import torch

    from aotorch.controllers.base import DivergenceError
    from aotorch.loop import DivergenceWatch

    law = type("Law", (), {"name": "law", "divergence_hint": "hint"})()
    ol, good, worse = torch.full((10,), 10.0), torch.full((10,), 1.0), torch.full((10,), 11.0)
    watch = DivergenceWatch(law, windows=3)
    for chunk in (worse, worse, good, worse, worse):        # never three in a row: no alarm
        watch.check(0, chunk, ol)
    with pytest.raises(DivergenceError, match="3 consecutive log windows, up to frame 109; hint"):
        watch.check(100, worse, ol)
    off = DivergenceWatch(law, windows=0)                   # 0: the consecutive rule is off ...
    for _ in range(10):
        off.check(0, worse, ol)
    with pytest.raises(DivergenceError, match=r"grew to 1\.1e\+04 rad\^2"):   # ... growth without bound is not
        off.check(0, torch.full((10,), 1.1e4), ol)
    nan = good.clone()
    nan[4] = float("nan")
    with pytest.raises(DivergenceError, match="non-finite residual at frame 24"):
        off.check(20, nan, ol)


@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_a_diverged_job_does_not_stop_its_sweep(tmp_path, launcher):
    # joblib's jobs run in worker processes: the count must reach the process that launched the sweep
    sweep = tmp_path / "sweep"
    proc = _app(["-m", f"hydra.sweep.dir={sweep}", "controller.gain=1.2,0.4", "sim.steps=600",
                 f"hydra/launcher={launcher}"])
    assert proc.returncode == 1
    errors = [line for line in proc.stderr.splitlines() if line.startswith("aotorch: error:")]
    assert len(errors) == 2 and "job 0 (" in errors[0] and "diverged" in errors[0], proc.stderr
    assert errors[1] == ("aotorch: error: 1 job(s) of the sweep failed (lines above, no summary.json); "
                         "the others finished")
    assert [p.parent.name.split("_")[0] for p in sweep.glob("*/summary.json")] == ["1"]
