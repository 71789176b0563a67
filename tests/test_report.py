"""aotorch.report: losses against the KF pair runs only within one turbulence model."""
from __future__ import annotations

import pytest

from aotorch.report import with_loss


def _row(controller, e, model=None, seed=0, **kw):
    r = {"controller": controller, "telescope": "8m", "noise_variance": 0.1, "seed": seed, "coherent_energy": e}
    if model:
        r.update(driving_noise=model, ar1={"ar1": 0.995, "frozen_flow": 0.999}[model], horizon=20)
    r.update(kw)
    return r


def test_losses_pair_runs_of_the_same_model():
    rows = with_loss([_row("kf", 0.8, "ar1"), _row("kf", 0.5, "frozen_flow"), _row("etkf", 0.6, "ar1"),
                      _row("etkf", 0.45, "frozen_flow"), _row("integrator", 0.4), _row("etkf", 0.3, "ar1", seed=1)],
                     "kf")
    assert rows[2]["loss_vs_kf"] == pytest.approx(0.25)           # ETKF(ar1) against KF(ar1), not KF(frozen_flow)
    assert rows[3]["loss_vs_kf"] == pytest.approx(0.1)
    assert "loss_vs_kf" not in rows[4]                            # two KF models ran: no unique reference
    assert "loss_vs_kf" not in rows[5]                            # no KF for seed 1
    rows = with_loss([_row("kf", 0.5, "frozen_flow"), _row("integrator", 0.4)], "kf")
    assert rows[1]["loss_vs_kf"] == pytest.approx(0.2)           # one KF model: the integrator is compared
    assert rows[0]["loss_vs_kf"] == 0.0                           # the reference against itself
