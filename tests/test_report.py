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
