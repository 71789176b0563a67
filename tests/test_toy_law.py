"""A law registered from a test file alone (one class, one schema dataclass, one registry line) goes through every
tool with no edit in the package: the run entry (compose + parse_config + run_experiment), the bench, the memory
estimate and the geometry figure.

The toy law is a fixed-gain integrator, u_k = u_{k-1} + g R y_k with the integrator's own reconstructor, written in
two named stages: its coherent energy equals the real integrator's at the same gain bit for bit.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import pytest
import torch
from omegaconf import OmegaConf

from aotorch import bench, figures
from aotorch.config import compose, parse_config
from aotorch.controllers import CONTROLLERS, Law
from aotorch.controllers.base import Controller, Overlay
from aotorch.controllers.integrator import reconstructor
from aotorch.memory import Sizes, run_estimate
from aotorch.run import build_run, build_system, draw_geometry, run_experiment
from aotorch.schema import bounded
from aotorch.timing import Stages


@dataclass
class ToyConfig:
    """``controller.name=toy``: a fixed-gain integrator."""

    name: str = "toy"
    gain: float = bounded(0.5, 0, 2, lo_open=True, hi_open=True, doc="loop gain g")


class Toy(Controller):
    """u_k = u_{k-1} + g R y_k, R the integrator's reconstructor at its default regularisation (1e-3)."""

    name = "toy"

    def __init__(self, plant, cfg: ToyConfig, **kwargs):
        super().__init__(plant, cfg, **kwargs)
        self.rec = cfg.gain * reconstructor(plant, 1e-3)
        self.reset()

    @classmethod
    def stages(cls):
        return {"reconstruct": ("reconstruct",), "integrate": ("integrate",)}

    @classmethod
    def memory_bytes(cls, run, sizes, element):
        return [("controller.gain", "the toy's reconstructor", element * sizes.n_act * sizes.p)]

    @classmethod
    def geometry_overlay(cls, cfg, geometry):
        return Overlay(caption=f"toy gain {cfg.gain}")

    def reset(self) -> None:
        self.u = self.zeros_command()

    def step(self, y: torch.Tensor) -> torch.Tensor:
        self.u = self.integrate(self.reconstruct(y))
        return self.u

    def reconstruct(self, y: torch.Tensor) -> torch.Tensor:
        return self.rec @ y

    def integrate(self, du: torch.Tensor) -> torch.Tensor:
        return self.u + du


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(CONTROLLERS, "toy", Law(Toy, ToyConfig))      # the one registry line


def run_of(cache_dir, law: str, *overrides, **fields):
    """The composed app config (conf/) with the controller group set to ``law`` and ``fields``, validated."""
    cfg = OmegaConf.to_container(compose([f"sim.cache_dir={cache_dir}", "sim.progress=false", "sim.image_interval=0",
                                          "sim.threads=1", *overrides]), resolve=False)
    cfg["controller"] = {"name": law, **fields}
    return parse_config(cfg)


def test_toy_runs_like_the_integrator_bit_for_bit(toy, cache_dir, tmp_path):
    steps = ("sim.steps=240", "sim.burn_in=100")
    ours = run_experiment(run_of(cache_dir, "toy", *steps, gain=0.4), str(tmp_path / "toy"))
    real = run_experiment(run_of(cache_dir, "integrator", *steps, gain=0.4), str(tmp_path / "integrator"))
    assert ours["controller"] == "toy" and real["controller"] == "integrator"
    assert ours["coherent_energy"] == real["coherent_energy"] and 0.3 < ours["coherent_energy"] < 1
    assert ours["residual_variance"] == real["residual_variance"]
    assert json.loads((tmp_path / "toy" / "summary.json").read_text())["coherent_energy"] == ours["coherent_energy"]


def test_stage_timers_wrap_the_law_from_outside(toy, cache_dir):
    law = build_run(run_of(cache_dir, "toy", "sim.steps=2", "sim.burn_in=0")).controller
    y = torch.ones(law.p, dtype=law.plant.dtype)
    stages = Stages(law.plant.device)
    with law.timed(stages):
        u = law.step(y)
    assert dict(stages.calls) == {"reconstruct": 1, "integrate": 1}
    assert not {"reconstruct", "integrate"} & set(vars(law))             # the wrappers are gone again
    torch.testing.assert_close(law.step(y), 2 * u, rtol=0, atol=0)


def test_bench_times_the_toy_stages(toy, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert "toy" in bench.timed_laws()
    assert bench.main(["--telescope", "8m", "--laws", "toy", "--repeats", "1", "--warmup", "0", "--threads", "1",
                       "--no-loops", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["law"] == "toy" and row["members"] is None and row["analysis_ms"] is None   # no ensemble analysis
    assert set(row["stages_ms"]) == {"simulate frame", "reconstruct", "integrate"}
    assert all(ms > 0 for ms in row["stages_ms"].values()) and row["step_ms"] > 0
    table = capsys.readouterr().out
    assert table.count("| 8m | toy |") == 2 and "| simulate frame | reconstruct | integrate |" in table


def test_memory_estimate_is_the_laws_method(toy, cache_dir):
    run = run_of(cache_dir, "toy", "sim.steps=2", "sim.burn_in=0")
    s = Sizes.of(run.telescope.n_subaps, run.telescope.pixels_per_subap)
    parts = run_estimate(run)
    assert parts[-1] == ("controller.gain", "the toy's reconstructor", 8 * s.n_act * s.p)
    assert parts[-1] == Toy.memory_bytes(run, s, 8)[0]
    assert [p[1] for p in parts[:-1]] == [p[1] for p in run_estimate(run_of(cache_dir, "none", "sim.steps=2",
                                                                            "sim.burn_in=0"))]


def test_geometry_is_drawn_with_the_laws_overlay(toy, cache_dir, tmp_path, monkeypatch):
    drawn, real = {}, figures.geometry_figure          # the real figure, its arguments recorded on the way
    monkeypatch.setattr(figures, "geometry_figure", lambda *args: drawn.setdefault("args", args) and real(*args))
    run = run_of(cache_dir, "toy", "sim.steps=0", gain=0.4)
    geometry = build_system(run).plant.geometry
    paths = draw_geometry(run, geometry, str(tmp_path))
    assert paths == [str(tmp_path / "geometry.png"), str(tmp_path / "geometry.svg")]
    assert all((tmp_path / name).stat().st_size > 0 for name in ("geometry.png", "geometry.svg"))
    g, decompositions, margin, title = drawn["args"]
    assert g is geometry and tuple(decompositions) == () and margin == 0
    assert title == (f"8m: {geometry.n_subaps} x {geometry.n_subaps} subapertures ({geometry.n_valid_subaps} valid), "
                     f"{geometry.n_actuators} actuators; toy gain 0.4")
