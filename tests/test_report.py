"""aotorch.report: losses pair runs that share everything but the law (setup_id, and model_id for the laws on a
turbulence model); every other run gets no loss and a note."""
from __future__ import annotations

import pytest

from aotorch.report import with_loss


def _row(controller, e, setup="s0", model=None, **kw):
    r = {"controller": controller, "telescope": "8m", "noise_variance": 0.1, "seed": 0, "coherent_energy": e,
         "setup_id": setup}
    if model:
        r["model_id"] = model
    r.update(kw)
    return r


def test_losses_pair_runs_of_the_same_setup_and_model():
    rows = with_loss([_row("kf", 0.8, model="ar1"), _row("kf", 0.5, model="ff"), _row("etkf", 0.6, model="ar1"),
                      _row("etkf", 0.45, model="ff"), _row("integrator", 0.4), _row("etkf", 0.3, "s1", "ar1")],
                     "kf")
    assert rows[2]["loss_vs_kf"] == pytest.approx(0.25)           # ETKF(ar1) against KF(ar1), not KF(ff)
    assert rows[3]["loss_vs_kf"] == pytest.approx(0.1)
    assert "loss_vs_kf" not in rows[4] and "2 kf runs" in rows[4]["note"]   # two KF models: no unique reference
    assert "loss_vs_kf" not in rows[5] and "no kf run" in rows[5]["note"]   # another setup (e.g. another seed)
    rows = with_loss([_row("kf", 0.5, model="ff"), _row("integrator", 0.4)], "kf")
    assert rows[1]["loss_vs_kf"] == pytest.approx(0.2)           # one KF model: the integrator is compared
    assert rows[0]["loss_vs_kf"] == 0.0                           # the reference against itself


def test_a_non_stationary_run_is_never_paired_with_a_stationary_one():
    """The reported case: stationary integrator runs next to a non-stationary KF gave loss_vs_kf = -0.4531."""
    rows = with_loss([_row("integrator", 0.66, "stationary"), _row("kf", 0.4539, "nonstationary", model="ff")],
                     "kf")
    assert "loss_vs_kf" not in rows[0] and "no kf run with the same setup" in rows[0]["note"]


def test_older_summaries_without_setup_get_a_note():
    rows = with_loss([{"controller": "kf", "coherent_energy": 0.7}, {"controller": "etkf", "coherent_energy": 0.6}],
                     "kf")
    assert all("loss_vs_kf" not in r and "older run" in r["note"] for r in rows)


# ---------------------------------------------------------------------------------------------- DIR, --plot


def _job(root, name, summary=None):
    """A Hydra job folder (its .hydra/config.yaml) with ``summary`` as summary.json (None: a failed job)."""
    import json

    job = root / name
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "config.yaml").write_text("atmosphere:\n  change: null\n")
    if summary is not None:
        (job / "summary.json").write_text(json.dumps(summary))
    return job


def test_missing_jobs_are_listed_not_dropped(tmp_path, capsys):
    from aotorch.report import main

    _job(tmp_path, "0_kf", _row("kf", 0.8, model="ar1"))
    _job(tmp_path, "1_etkf", _row("etkf", 0.6, model="ar1", members=16))
    failed = _job(tmp_path, "2_etkf")
    assert main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "1 job(s) without summary.json" in out and f"- {failed}" in out
    assert main([str(tmp_path / "2_etkf")]) == 2                       # nothing finished: an error, still listed
    assert f"- {failed}" in capsys.readouterr().err


def test_plot_writes_table_rows_and_figures(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    import csv

    from aotorch.report import COLUMNS, main

    _job(tmp_path, "0_kf", _row("kf", 0.8, model="ar1"))
    for i, (m, e) in enumerate(((16, 0.4), (64, 0.7))):
        _job(tmp_path, f"{i + 1}_etkf", _row("etkf", e, model="ar1", members=m))
    failed = _job(tmp_path, "9_etkf")
    assert main([str(tmp_path), "--plot"]) == 0
    report = tmp_path / "report"
    printed = capsys.readouterr().out
    assert (report / "table.md").read_text().strip() in printed
    with open(report / "rows.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == [*COLUMNS, "loss_vs_kf", "note", "path"]
    assert [(r["controller"], r["members"]) for r in rows] == [("etkf", "16"), ("etkf", "64"), ("kf", ""), ("", "")]
    assert float(rows[0]["loss_vs_kf"]) == pytest.approx(0.5) and rows[3]["path"] == str(failed)
    assert "failed" in rows[3]["note"]
    assert (report / "loss_vs_members.png").exists() and (report / "loss_vs_members.svg").exists()
    assert not (report / "energy_vs_frame.png").exists()
    assert list(report.glob("events.out.tfevents.*"))


def test_plot_without_matplotlib_is_one_line(tmp_path, capsys, monkeypatch):
    import sys

    from aotorch.report import main

    _job(tmp_path, "0_kf", _row("kf", 0.8, model="ar1"))
    monkeypatch.setitem(sys.modules, "matplotlib", None)            # import matplotlib raises ImportError
    assert main([str(tmp_path), "--plot"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.strip().splitlines() == [
        "aotorch.report: error: --plot: figures need matplotlib: pip install 'aotorch[plots]'"]
    assert not (tmp_path / "report").exists()


def test_loss_curves_group_seeds_by_law_and_noise():
    from aotorch.figures import CURVE_KEYS, curve_labels, loss_curves

    rows = [{"controller": "etkf", "members": m, "noise_variance": n, "seed": s, "telescope": "8m",
             "loss_vs_kf": 0.1 * m / 16 + n + s / 100} for m in (16, 32) for n in (0.1, 1.0) for s in (0, 1)]
    rows.append({"controller": "kf", "noise_variance": 0.1, "seed": 0, "loss_vs_kf": 0.0})
    curves = loss_curves(rows, "loss_vs_kf")
    assert len(curves) == 2 and all(sorted(c) == [16, 32] and all(len(v) == 2 for v in c.values())
                                    for c in curves.values())
    assert sorted(curve_labels(list(curves), CURVE_KEYS)) == ["etkf, noise 0.1", "etkf, noise 1.0"]


def test_moving_mean_and_domain_boundaries():
    import numpy as np

    from aotorch.figures import boundary_segments, moving_mean

    assert moving_mean(np.array([1.0, 3.0, 5.0, 7.0]), 2).tolist() == [1.0, 2.0, 4.0, 6.0]
    labels = np.array([[0, 1], [0, 1]])                  # two domains side by side: one vertical edge, 2 cells long
    segs = boundary_segments(labels, pitch=1.0, origin=0.0)
    assert sorted(map(tuple, segs.reshape(-1, 4).tolist())) == [(0.5, -0.5, 0.5, 0.5), (0.5, 0.5, 0.5, 1.5)]


def test_plot_again_replaces_the_report(tmp_path):
    pytest.importorskip("matplotlib")
    from aotorch.report import main

    _job(tmp_path, "0_kf", _row("kf", 0.8, model="ar1"))
    _job(tmp_path, "1_etkf", _row("etkf", 0.4, model="ar1", members=16))
    assert main([str(tmp_path), "--plot"]) == 0 and main([str(tmp_path), "--plot"]) == 0
    assert len(list((tmp_path / "report").glob("events.out.tfevents.*"))) == 1     # TensorBoard shows it once


def test_no_results_is_one_line_on_stderr(tmp_path, capsys):
    from aotorch.report import main

    assert main([str(tmp_path / "nothing")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("aotorch.report: error: no summary.json under ") and err.count("\n") == 1


# ---------------------------------------------------------------------------------------------- issue: reruns, %


def _write_job(root, name, summary=None, overrides=()):
    """_job with the composed config of ``python -m aotorch <overrides>`` as its .hydra/config.yaml."""
    from omegaconf import OmegaConf

    from aotorch.config import compose

    job = _job(root, name, summary)
    (job / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(compose(list(overrides))))
    return job


def _cells(line: str) -> list[str]:
    """The cells of a markdown table line."""
    return [c.strip() for c in line.strip().strip("|").split("|")]


def test_identical_reruns_of_the_reference_say_why_there_is_no_loss_figure(tmp_path, capsys):
    """Three KF runs of one setup (e.g. a sweep that lists the KF in two grids): no row is paired, and the report
    says so instead of silently drawing no figure; the path column tells the reruns apart."""
    pytest.importorskip("matplotlib")
    from aotorch.report import main

    kfs = [_job(tmp_path, f"{i}_kf", _row("kf", 0.8, model="ar1")) for i in range(3)]
    for i, m in enumerate((16, 64)):
        _job(tmp_path, f"{i + 3}_etkf", _row("etkf", 0.6, model="ar1", members=m))
    assert main([str(tmp_path), "--plot"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert ("aotorch.report: no loss figure: 3 kf runs share one setup (identical reruns?); keep one per setup or "
            "pass a folder per sweep") in out
    assert not (tmp_path / "report" / "loss_vs_members.png").exists()
    assert _cells(out[0])[0] == "telescope" and _cells(out[0])[-2:] == ["note", "path"]
    assert [_cells(line)[-1] for line in out if "| kf |" in line] == [str(job) for job in kfs]
    assert (tmp_path / "report" / "rows.csv").read_text().splitlines()[0].split(",").count("path") == 1
    for mode in ("stale", "retune"):            # two KF modes on one setup are no reruns: the line names them
        _job(tmp_path / "modes", f"kf_{mode}", _row("kf", 0.8, model="ar1", kf_mode=mode))
    _job(tmp_path / "modes", "etkf", _row("etkf", 0.6, model="ar1", members=16))
    assert main([str(tmp_path / "modes"), "--plot"]) == 0
    assert ("aotorch.report: no loss figure: 2 kf runs share one setup (kf retune, kf stale): no unique reference"
            in capsys.readouterr().out.splitlines())


def test_no_reference_run_says_why_there_is_no_loss_figure(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from aotorch.report import main

    _job(tmp_path, "0_etkf", _row("etkf", 0.6, model="ar1", members=16))
    assert main([str(tmp_path), "--plot"]) == 0
    assert ("aotorch.report: no loss figure: no kf run, so no run has a loss against kf (--reference names another "
            "law)") in capsys.readouterr().out.splitlines()


def test_the_loss_column_is_a_fraction_and_says_so(tmp_path, capsys):
    from aotorch.report import main

    _job(tmp_path, "0_kf", _row("kf", 0.8, model="ar1"))
    _job(tmp_path, "1_etkf", _row("etkf", 0.6, model="ar1", members=16))
    assert main([str(tmp_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    etkf, header = (_cells(next(line for line in out if "| etkf |" in line)), _cells(out[0]))
    assert float(etkf[header.index("loss_vs_kf")]) == pytest.approx(0.25)        # (0.8 - 0.6) / 0.8, not 25
    assert "loss_vs_kf: (E_kf - E) / E_kf as a fraction (0.01 = 1 %; the loss figure plots it in %)" in out


def test_failed_jobs_are_marked_on_the_loss_figure(tmp_path):
    """A diverged ETKF at m = 64 (no summary.json) is an 'x' at m = 64 in the ETKF curve's colour, not a point
    silently missing; jobs without members or with an unreadable config are skipped."""
    pytest.importorskip("matplotlib")
    from aotorch.figures import FAILED_LABEL, loss_figure, pyplot
    from aotorch.report import failed_points, load, missing_jobs, with_loss

    _job(tmp_path, "0_kf", _row("kf", 0.8, model="ff", driving_noise="frozen_flow"))
    _job(tmp_path, "1_etkf", _row("etkf", 0.6, model="ff", members=16, driving_noise="frozen_flow"))
    _write_job(tmp_path, "2_etkf", overrides=["controller=etkf", "controller.members=64"])
    _write_job(tmp_path, "3_integrator", overrides=["controller=integrator"])
    (_job(tmp_path, "4_etkf") / ".hydra" / "config.yaml").write_text("controller: [unclosed\n")
    failed = failed_points(missing_jobs([str(tmp_path)]))
    assert [(p["controller"], p["members"], p["telescope"], p["noise_variance"]) for p in failed] == [
        ("etkf", 64, "8m", 0.1)]
    fig = loss_figure(with_loss(load([str(tmp_path)]), "kf"), "kf", failed)
    ax = fig.axes[0]
    curve = next(line for line in ax.lines if line.get_marker() == "o")
    marks = [line for line in ax.lines if line.get_marker() == "x" and len(line.get_xdata())]
    assert [list(line.get_xdata()) for line in marks] == [[64]] and marks[0].get_color() == curve.get_color()
    assert FAILED_LABEL in [t.get_text() for t in ax.get_legend().get_texts()]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["16", "64"]
    pyplot().close(fig)


# ---------------------------------------------------------------------------------------------- non-stationary


@pytest.mark.parametrize("experiment, words", [
    ("nonstationary_sweep", "r0 0.525 -> 0.35 m, wind x1.5 at frame 1500"),
    ("nonstationary_drift_sweep", "r0 0.525 -> 0.35 m ramped over frames 0-4000"),
    ("nonstationary_noise_sweep", "noise 0.1 -> 1 rad^2 per slope at frame 1500"),
    ("nonstationary atmosphere.change.wind_scale=null atmosphere.change.r0=null "
     "atmosphere.change.speeds=[7.5,18.75,15] atmosphere.change.directions=[0,180,45]",
     "layer 12.5 m/s at 90 deg -> 18.75 m/s at 180 deg at frame 1500"),
    ("nonstationary atmosphere.change.directions=[0,90,-45]",
     "r0 0.525 -> 0.35 m, wind x1.5, layer 15 m/s at 45 deg -> 22.5 m/s at -45 deg at frame 1500")])
def test_the_change_is_described_from_the_run_config(experiment, words):
    from aotorch.config import compose
    from aotorch.report import describe_change

    experiment, *overrides = experiment.split()
    assert describe_change(compose([f"experiment={experiment}", *overrides])) == words


def test_the_energy_figure_names_the_change_and_the_window(tmp_path):
    """The flux-drop sweep's figure says what changed (read from the run's .hydra/config.yaml), not 'the
    turbulence change', and that E_k is a trailing 50-frame mean."""
    pytest.importorskip("matplotlib")
    from torch.utils.tensorboard import SummaryWriter

    from aotorch.figures import energy_figure, pyplot
    from aotorch.report import energy_traces, load

    changed = _write_job(tmp_path, "0_kf", _row("kf", 0.5, model="ff"), ["experiment=nonstationary_noise_sweep",
                                                                         "controller=kf"])
    stationary = _write_job(tmp_path, "1_kf", _row("kf", 0.6, model="ff"), ["controller=kf"])
    for job in (changed, stationary):
        writer = SummaryWriter(log_dir=str(job))
        for k in range(40):
            writer.add_scalar("coherent_energy/frame", 0.5, k)
        writer.close()
    traces = energy_traces(load([str(tmp_path)]))        # the stationary run: no trace
    assert [(t.change, t.change_at) for t in traces] == [("noise 0.1 -> 1 rad^2 per slope at frame 1500", 1500)]
    fig = energy_figure(traces)
    title = fig.get_suptitle()
    assert "noise 0.1 -> 1 rad^2 per slope at frame 1500" in title and "turbulence" not in title
    assert "trailing 50-frame mean" in title and "trailing 50-frame mean" in fig.axes[0].get_ylabel()
    pyplot().close(fig)


def test_energy_against_noise_means_each_seed_once_with_the_reference_rows():
    """One curve per law and model: the mean over distinct seeds at each noise level (a rerun of a seed, such as
    the run that also wrote the reference rows, counts once), the min-max as bars, the reference rows as
    horizontal lines at their mean over seeds; no figure with a single noise level."""
    pytest.importorskip("matplotlib")
    from aotorch.figures import energy_noise_figure, pyplot

    def row(law, model, noise, seed, e, **more):
        return {"telescope": "8m", "controller": law, "driving_noise": model, "noise_variance": noise, "seed": seed,
                "coherent_energy": e, **more}

    rows = [row("kf", "layered", 0.1, 0, 0.72), row("kf", "layered", 0.1, 1, 0.74), row("kf", "layered", 1.0, 0, 0.70),
            row("kf", "frozen_flow", 0.1, 0, 0.68), row("kf", "frozen_flow", 1.0, 0, 0.58),
            row("kf", "frozen_flow", 1.0, 0, 0.99, reference_fitting_limit=0.82,
                reference_actuator_phase_minimum_variance=0.73),
            row("kf", "frozen_flow", 1.0, 1, 0.60, reference_fitting_limit=0.84,
                reference_actuator_phase_minimum_variance=0.75)]
    fig = energy_noise_figure(rows)
    ax = fig.axes[0]
    curves = {bars.get_label(): bars.lines[0] for bars in ax.containers}
    assert set(curves) == {"kf, model frozen_flow (1-2 seeds)", "kf, model layered (1-2 seeds)"}  # 2 at 0.1, 1 at 1
    layered, frozen = curves["kf, model layered (1-2 seeds)"], curves["kf, model frozen_flow (1-2 seeds)"]
    assert list(layered.get_xdata()) == [0.1, 1.0] and list(layered.get_ydata()) == pytest.approx([0.73, 0.70])
    assert list(frozen.get_ydata()) == pytest.approx([0.68, 0.59])          # 0.99: the seed-0 rerun, not counted
    levels = sorted(line.get_ydata()[0] for line in ax.lines
                    if "fit" in line.get_label() or "limit" in line.get_label())
    assert levels == pytest.approx([0.74, 0.83])
    assert ax.get_xscale() == "log"
    pyplot().close(fig)
    assert energy_noise_figure([r for r in rows if r["noise_variance"] == 1.0]) is None


def test_energy_against_noise_keeps_the_ranks_of_lrkf_apart():
    """Two lrkf ranks are two curves (r plays the ensemble size's part), each labelled with its r."""
    pytest.importorskip("matplotlib")
    from aotorch.figures import energy_noise_figure, pyplot
    from aotorch.report import run_label

    rows = [{"telescope": "8m", "controller": "lrkf", "driving_noise": "layered", "noise_variance": noise,
             "seed": 0, "coherent_energy": e, "rank": rank}
            for rank, es in ((64, (0.70, 0.61)), (197, (0.71, 0.67))) for noise, e in zip((0.1, 1.0), es)]
    fig = energy_noise_figure(rows)
    curves = {bars.get_label(): bars.lines[0] for bars in fig.axes[0].containers}
    assert set(curves) == {"lrkf, r 64", "lrkf, r 197"}
    assert list(curves["lrkf, r 197"].get_ydata()) == pytest.approx([0.71, 0.67])
    assert run_label(rows[0]) == "lrkf r 64"
    pyplot().close(fig)
