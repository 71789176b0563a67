"""The figures as one command each, end to end: ``python -m aotorch -m experiment=<fig>_quick`` through the
aotorch_grid sweeper, then ``python -m aotorch.report <sweep dir> --plot``; figure 1 from ``experiment=fig1``; the
residual-phase pictures the runs log to TensorBoard.

The three quick sweeps and the figure-1 run are launched once, concurrently (one per core), by the module fixture
``figure_runs``, each in its own tmp dir (hydra.sweep.dir, sim.cache_dir); the tests inspect what they wrote.
"""
from __future__ import annotations

import csv
import io
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from aotorch.logger import RunLogger
from aotorch.render import diverging_colours, phase_picture

pytestmark = pytest.mark.slow      # four quick sweeps: deselected by default (pyproject addopts)

REPO = Path(__file__).resolve().parent.parent
QUICK = ("fig2_quick", "fig3_quick", "nonstationary_sweep_quick")


def app_env() -> dict:
    env = dict(os.environ)
    env.pop("HYDRA_FULL_ERROR", None)
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = str(REPO)        # the checkout's aotorch (with its Hydra plugin), whatever is installed
    return env


def run(args, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, env=app_env(), capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def figure_runs(tmp_path_factory):
    """name -> (folder, CompletedProcess of the app, exit status of ``python -m aotorch.report <folder> --plot``
    or None) for the quick sweeps and 'fig1'. The apps run as subprocesses, concurrently; the reports then run here
    (aotorch.report.main, the command's entry point: this process has imported torch already), one by one."""
    pytest.importorskip("matplotlib", reason="the figures need the optional extra .[plots]")
    from aotorch.report import main as report

    root = tmp_path_factory.mktemp("figures")

    def app(name):
        out, cache = root / name, f"sim.cache_dir={root / 'cache' / name}"
        if name == "fig1":
            return name, out, run(["-m", "aotorch", "experiment=fig1", "controller.partitions=2",
                                   f"hydra.run.dir={out}", cache])
        return name, out, run(["-m", "aotorch", "-m", f"experiment={name}", f"hydra.sweep.dir={out}",
                               "sim.progress=false", "sim.threads=1", cache])

    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        done = list(pool.map(app, ("nonstationary_sweep_quick", "fig2_quick", "fig3_quick", "fig1")))
    return {name: (out, proc, report([str(out), "--plot"]) if proc.returncode == 0 and name in QUICK else None)
            for name, out, proc in done}


def finished(figure_runs, name) -> Path:
    out, proc, report_status = figure_runs[name]
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert report_status in (0, None)
    return out


def csv_rows(out: Path) -> list[dict]:
    with open(out / "report" / "rows.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def png_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as im:
        return im.size


def report_figures(out: Path, name: str) -> None:
    """<out>/report/<name>.png (the figure's 700 x 450 or wider) and .svg exist, and the TensorBoard file holds it."""
    png, svg = out / "report" / f"{name}.png", out / "report" / f"{name}.svg"
    assert png.exists() and svg.exists()
    assert png_size(png)[1] == 450 and png_size(png)[0] >= 650
    assert svg.read_text().lstrip().startswith("<?xml")
    events = EventAccumulator(str(out / "report"))
    events.Reload()
    assert f"report/{name}" in events.Tags()["images"]


# ---------------------------------------------------------------------------------------------- figure 2


def test_fig2_quick_rows_table_and_figure(figure_runs):
    out = finished(figure_runs, "fig2_quick")
    rows = csv_rows(out)
    jobs = sorted((r["controller"], r["members"], r["noise_variance"], r["seed"]) for r in rows)
    expected = sorted([("kf", "", n, s) for n in ("0.1", "1.0") for s in ("0", "1")] +
                      [("etkf", m, n, s) for m in ("16", "64") for n in ("0.1", "1.0") for s in ("0", "1")])
    assert jobs == expected                                   # the union of the two grids, the KF once per setup
    for r in rows:
        assert r["path"].startswith(str(out)) and r["note"] == ""
        loss = float(r["loss_vs_kf"])
        assert loss == 0.0 if r["controller"] == "kf" else 0.0 < loss < 1.0
    table = (out / "report" / "table.md").read_text().splitlines()
    assert table[0].startswith("| telescope |") and len([line for line in table if line.startswith("| 8m |")]) == 12
    report_figures(out, "loss_vs_members")
    assert not (out / "report" / "energy_vs_frame.png").exists()    # no non-stationary run here


def test_fig2_quick_runs_log_colour_pictures(figure_runs):
    out = finished(figure_runs, "fig2_quick")
    sizes = set()
    for job in sorted(p.parent for p in out.glob("*/summary.json")):
        events = EventAccumulator(str(job), size_guidance={"images": 0})
        events.Reload()
        pictures = events.Images("residual_phase")
        assert [p.step for p in pictures] == [0, 100]           # sim.image_interval=100 of fig2_quick
        rgb = np.asarray(Image.open(io.BytesIO(pictures[-1].encoded_image_string)).convert("RGB"))
        assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 50        # colours, not grey levels
        sizes.add(rgb.shape)
    assert len(sizes) == 1


def _logged_pictures(tmp_path, residuals, scale):
    """The residual_phase pictures RunLogger writes for ``residuals`` (one frame each) at ``scale``."""
    n = residuals[0].shape[0]
    yy, xx = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    pupil = (yy - n / 2 + 0.5) ** 2 + (xx - n / 2 + 0.5) ** 2 <= (n / 2) ** 2
    logger = RunLogger(str(tmp_path), burn_in=0, image_scale=scale)
    for k, r in enumerate(residuals):
        logger.image(k, r, pupil, torch.tensor(0.25))
    logger.writer.close()
    events = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    events.Reload()
    return [np.asarray(Image.open(io.BytesIO(e.encoded_image_string)).convert("RGB"))
            for e in events.Images("residual_phase")]


def test_pictures_keep_one_colour_scale(tmp_path):
    """A fixed scale in rad: twice the residual is a different picture (an autoscaled one would be the same),
    and zero phase is white, +-scale the colour bar's ends."""
    g = torch.Generator().manual_seed(0)
    r = 0.3 * torch.randn(64, 64, generator=g, dtype=torch.float64)
    one, two = _logged_pictures(tmp_path, [r, 2 * r], scale=1.5)
    assert one.shape == two.shape and not np.array_equal(one, two)
    flat = np.zeros((8, 8))
    picture = phase_picture(flat, np.ones((8, 8), dtype=bool), 1.0, "t")
    zoom = -(-256 // 8)
    assert np.array_equal(picture[picture.shape[0] - 4 - 1, zoom * 8 - 1], diverging_colours(np.array(0.0)))
    assert np.array_equal(diverging_colours(np.array([-2.0, 1.0])), [[5, 48, 97], [103, 0, 31]])   # clipped


# ---------------------------------------------------------------------------------------------- figure 3


def test_fig3_quick_ranks_the_laws_as_the_paper(figure_runs):
    out = finished(figure_runs, "fig3_quick")
    rows = csv_rows(out)
    assert len(rows) == 7
    loss = {(r["controller"], r["piston"], r["members"]): float(r["loss_vs_kf"]) for r in rows}
    assert loss[("kf", "", "")] == 0.0
    for m in ("16", "64"):
        # the LETKF with its pistons removed beats the global ETKF and the LETKF with them kept
        assert loss[("letkf", "remove", m)] < min(loss[("etkf", "", m)], loss[("letkf", "none", m)])
    report_figures(out, "loss_vs_members")


# ---------------------------------------------------------------------------------------------- non-stationary


def test_nonstationary_quick_energy_per_frame_with_the_change(figure_runs):
    from aotorch.report import energy_traces, load

    out = finished(figure_runs, "nonstationary_sweep_quick")
    rows = csv_rows(out)
    labels = sorted((r["controller"], r["gain"], r["kf_mode"], r["members"], r["profiler"]) for r in rows)
    assert labels == sorted((law, gain, mode, m, p) for p in ("oracle", "estimated") for law, gain, mode, m in
                            (("integrator", "0.4", "", ""), ("kf", "", "stale", ""), ("kf", "", "retune", ""),
                             ("etkf", "", "", "64"), ("letkf", "", "", "64")))
    traces = energy_traces(load([str(out)]))
    assert len(traces) == 10 and {t.change_at for t in traces} == {150}
    assert {t.panel for t in traces} == {"8m, profiler oracle", "8m, profiler estimated"}
    for t in traces:
        assert list(t.frames) == list(range(300)) and np.all((t.energy >= 0) & (t.energy <= 1))
    report_figures(out, "energy_vs_frame")


# ---------------------------------------------------------------------------------------------- figure 1


def test_fig1_picture_of_both_partitions(figure_runs):
    out = finished(figure_runs, "fig1")
    assert png_size(out / "geometry.png") == (1280, 640)             # two 6.4 in panels at 100 dpi
    assert (out / "geometry.svg").exists()
    assert not list(out.glob("events.out.tfevents.*"))              # a picture, not a loop


def test_draw_geometry_without_matplotlib_is_a_config_error(monkeypatch, tmp_path):
    import importlib.util

    from aotorch.config import compose, parse_config
    from aotorch.schema import ConfigError

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib" else
                        find_spec(name, *a))
    with pytest.raises(ConfigError, match=r"^sim.draw_geometry: needs matplotlib: pip install 'aotorch\[plots\]'$"):
        parse_config(compose(["sim.steps=0", "sim.draw_geometry=true", f"sim.cache_dir={tmp_path}"]))


# ---------------------------------------------------------------------------------------------- titles and axes


def test_energy_title_names_each_distinct_change_and_the_window():
    from aotorch.figures import EnergyTrace, energy_title

    def trace(change, ramp=0):
        return EnergyTrace("kf", "8m", np.arange(3), np.ones(3), 1, ramp, change)

    title = energy_title([trace("r0 0.525 -> 0.35 m at frame 1"), trace("noise 0.1 -> 1 rad^2 per slope at frame 1"),
                          trace("r0 0.525 -> 0.35 m at frame 1"), trace("")], window=20)
    assert title.splitlines() == ["coherent energy per frame: noise 0.1 -> 1 rad^2 per slope at frame 1; "
                                  "r0 0.525 -> 0.35 m at frame 1",
                                  "dashed: the change; each curve a trailing 20-frame mean"]
    assert "shaded: its ramp" in energy_title([trace("r0 0.525 -> 0.35 m ramped over frames 1-3", ramp=2)], 50)


def test_loss_axis_plots_the_fraction_in_percent_and_says_so():
    """rows.csv holds loss_vs_kf = 0.25 (a fraction); the figure plots 25 on an axis labelled in %."""
    pytest.importorskip("matplotlib")
    from aotorch.figures import loss_figure, pyplot

    fig = loss_figure([{"controller": "etkf", "members": 16, "telescope": "8m", "loss_vs_kf": 0.25}], "kf")
    ax = fig.axes[0]
    curve = next(line for line in ax.lines if line.get_marker() == "o")
    assert list(curve.get_ydata()) == [25.0]
    assert ax.get_ylabel() == "loss against the KF, (E_KF - E) / E_KF in %"
    assert "rows.csv: loss_vs_kf as a fraction" in ax.get_title()
    pyplot().close(fig)
