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
