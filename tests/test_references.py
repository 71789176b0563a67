"""The reference rows (aotorch.references) against independent truths: the dense least-squares problem, the
optimality of the projection, and the run that computes them beside a law without touching it."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import load_run

from aotorch.references import ReferenceRows
from aotorch.run import build_system, run_experiment

T4 = ["telescope.name=t4", "telescope.diameter=4.0", "telescope.n_subaps=8", "telescope.pixels_per_subap=10",
      "telescope.domains_per_side=2", "telescope.domain_margin=1", "telescope.domain_min_actuators=1"]


@pytest.fixture(scope="module")
def plant_and_frames(tmp_path_factory):
    system = build_system(load_run(tmp_path_factory.mktemp("ref"), T4))
    atm = system.atmosphere
    atm.reset()
    return system.plant, [atm.step() for _ in range(120)]


def dense_dm(plant) -> np.ndarray:
    """N_P [n_pupil, n_act]: the surface of every actuator poke on the pupil pixels (float64)."""
    n = plant.geometry.n_actuators
    pokes = plant.dm.surface(torch.eye(n, dtype=torch.float64))                 # [n_act, n_pix, n_pix]
    return pokes.flatten(1)[:, plant.pupil_index].T.numpy()


def test_separable_gram_equals_the_dense_product(plant_and_frames):
    plant, _ = plant_and_frames
    n_p = dense_dm(plant)
    gram, s = plant.dm.pupil_gram()
    np.testing.assert_allclose(gram.numpy(), n_p.T @ n_p, rtol=1e-12, atol=1e-12 * np.abs(n_p.T @ n_p).max())
    np.testing.assert_allclose(s.numpy(), n_p.sum(axis=0), rtol=1e-12)


def test_fitting_limit_is_the_piston_free_least_squares_fit(plant_and_frames):
    """The row equals numpy's least-squares solution of min_u || Pi (phi_P - N_P u) ||, and no command of the DM
    does better: the actuator-phase oracle rows and random perturbations of the optimum are all worse."""
    plant, frames = plant_and_frames
    n_p = dense_dm(plant)
    pi = lambda a: a - a.mean(axis=0)                                              # noqa: E731
    ref = ReferenceRows(plant, len(frames), 1)
    g = torch.Generator().manual_seed(0)
    for k, phi in enumerate(frames[:5]):
        ref.observe(k, phi)
        phi_p = phi.flatten()[plant.pupil_index].numpy()
        u, *_ = np.linalg.lstsq(pi(n_p), pi(phi_p), rcond=None)
        best = np.var(phi_p - n_p @ u)
        assert float(ref.sigma2["fitting_limit"][k]) == pytest.approx(best, rel=1e-9)
        for _ in range(3):
            du = 1e-2 * torch.randn(n_p.shape[1], generator=g, dtype=torch.float64).numpy()
            assert np.var(phi_p - n_p @ (u + du)) > best
        for row in ("actuator_phase_minimum_variance", "actuator_phase_interpolate"):
            assert float(ref.sigma2[row][k]) > best


def test_minimum_variance_fit_beats_interpolation_on_von_karman_phase(plant_and_frames):
    """The minimum-variance fit minimises the expected pupil error given the actuator values, so over many
    frames of Von Karman phase its mean residual is below the interpolating fit's."""
    plant, frames = plant_and_frames
    ref = ReferenceRows(plant, len(frames), 1)
    for k, phi in enumerate(frames):
        ref.observe(k, phi)
    mv = ref.sigma2["actuator_phase_minimum_variance"].mean()
    interpolate = ref.sigma2["actuator_phase_interpolate"].mean()
    assert mv < interpolate
    assert ref.sigma2["fitting_limit"].mean() < mv


def test_a_run_reports_the_rows_and_its_law_does_not_see_them(tmp_path):
    common = ["controller=integrator", *T4, "sim.steps=120", "sim.burn_in=20", "sim.progress=false",
              "sim.image_interval=0", "sim.threads=1"]
    plain = run_experiment(load_run(tmp_path, common), str(tmp_path / "plain"))
    summary = run_experiment(load_run(tmp_path, [*common, "sim.reference_interval=3"]), str(tmp_path / "ref"))
    assert summary["coherent_energy"] == plain["coherent_energy"]           # bit for bit: no law sees the truth
    assert summary["reference_frames"] == len(range(21, 120, 3))              # frames 21, 24, ... after burn-in
    e = {row: summary[f"reference_{row}"] for row in ("fitting_limit", "actuator_phase_minimum_variance",
                                                      "actuator_phase_interpolate")}
    assert e["fitting_limit"] > e["actuator_phase_minimum_variance"] > summary["coherent_energy"]
    assert math.exp(-summary["reference_fitting_limit_residual"]) <= e["fitting_limit"]   # Jensen
    assert "reference_fitting_limit" in json.loads((tmp_path / "ref" / "summary.json").read_text())
    assert "reference_fitting_limit" not in plain
