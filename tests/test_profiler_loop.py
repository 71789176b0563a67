"""The profiler in the closed loop: what reaches the laws, from where, and when.

* no law and no estimated profiler ever touches the atmosphere object (a proxy records every access and who made
  it); the oracle is the one component that reads it;
* the estimated profiler, fed only y_k and u_{k-2} of a closed 8 m loop, finds r0, the wind scale and the noise;
* a guide-star flux drop (atmosphere.change.noise_variance) changes the slope noise at its frame, the oracle
  reports it and the ensemble's R follows;
* a retuned KF applies its new gain retune_latency frames after the change, the old one until then;
* bad profiler settings stop with one line naming the field.
"""
from __future__ import annotations

import copy
import inspect
import math

import pytest
import torch
from conftest import load_run

from aotorch.loop import run_loop
from aotorch.run import build_profiler, build_run
from aotorch.schema import ConfigError

T4 = ["telescope.name=t4", "telescope.diameter=4.0", "telescope.n_subaps=8", "telescope.domains_per_side=2",
      "telescope.domain_margin=1", "telescope.domain_min_actuators=1"]


class Tripwire:
    """Wraps the atmosphere; records the module of every caller that touches it."""

    def __init__(self, atmosphere):
        object.__setattr__(self, "_inner", atmosphere)
        object.__setattr__(self, "callers", set())

    def __getattr__(self, name):
        frame = inspect.currentframe().f_back
        self.callers.add(frame.f_globals.get("__name__"))
        return getattr(self._inner, name)


def _run(tmp_path, overrides, steps, tripwire=False):
    run = load_run(tmp_path, [*overrides, f"sim.steps={steps}", "sim.burn_in=0"])
    built = build_run(run)
    system = built.system
    if tripwire:                                                # after the System checked its schedule
        system = copy.copy(system)
        system.atmosphere = Tripwire(system.atmosphere)
    profiler = build_profiler(run, system)
    result = run_loop(system, built.controller, steps, profiler=profiler)
    return run, system, built.controller, profiler, result


@pytest.mark.parametrize("law, layers", [("kf", False), ("etkf", False), ("letkf", False), ("letkf", True)])
def test_laws_and_the_estimator_never_touch_the_atmosphere(tmp_path, law, layers):
    _, system, ctrl, profiler, _ = _run(tmp_path, [f"controller={law}", "profiler=estimated", "profiler.warmup=20",
                                                   "profiler.interval=10", "controller.mode=retune" if law == "kf"
                                                   else "controller.members=16", f"profiler.layers={layers}", *T4],
                                        60, tripwire=True)
    assert system.atmosphere.callers == {"aotorch.loop"}, system.atmosphere.callers
    assert not any(v is system.atmosphere for v in vars(ctrl).values())
    assert not any(v is system.atmosphere for v in vars(profiler).values())
    assert profiler.history                                     # it did estimate
    if layers:                                                  # the layers reached the law's frozen-flow model
        summary = profiler.summary()
        assert len(summary["layer_speeds_estimate"]) == 3 and ctrl.model.layers is not None
        assert profiler.sent.layers.distance(ctrl.model.layers) <= ctrl.model.WIND_STEP


def test_the_oracle_reads_the_schedule_not_the_atmosphere(tmp_path):
    _, system, _, profiler, _ = _run(tmp_path, ["controller=kf", *T4], 20, tripwire=True)
    assert system.atmosphere.callers == {"aotorch.loop"}
    assert profiler.schedule is system.schedule


def test_estimated_profiler_finds_r0_wind_and_noise_in_closed_loop(tmp_path):
    """8 m integrator loop, r0 0.35 m, wind 1.3x the configured profile, noise 0.3: after 1500 frames the
    estimates (from y_k + M_int u_{k-2} only) are within 10 % (open-loop spread at 500 frames: ~3 %)."""
    _, _, _, profiler, _ = _run(tmp_path, ["controller=integrator", "profiler=estimated", "experiment=nonstationary",
                                           "atmosphere.change.at_step=0", "atmosphere.change.r0=0.35",
                                           "atmosphere.change.wind_scale=1.3", "atmosphere.change.noise_variance=0.3"],
                                1500)
    est = profiler.last.slopes
    assert abs(est.r0 / 0.35 - 1) < 0.1, est
    assert abs(est.wind_scale / 1.3 - 1) < 0.1, est
    assert abs(est.noise_variance / 0.3 - 1) < 0.1, est


def test_noise_step_changes_the_slopes_and_the_oracle_and_r_follow(tmp_path):
    overrides = ["controller=etkf", "controller.members=8", *T4, "experiment=nonstationary",
                 "atmosphere.change.at_step=30", "atmosphere.change.r0=null", "atmosphere.change.wind_scale=null",
                 "atmosphere.change.noise_variance=1.0", "profiler=oracle"]
    run, system, ctrl, profiler, _ = _run(tmp_path, overrides, 40)
    schedule = system.schedule
    assert schedule.at(29).noise_variance == pytest.approx(0.1) and schedule.at(30).noise_variance == pytest.approx(1.0)
    assert profiler.sent.noise_variance == pytest.approx(1.0) and profiler.updates == 1
    assert float(ctrl.r_inv[0]) == pytest.approx(1.0 / 1.0)      # model_noise 0: R = the new noise


def test_slope_noise_follows_the_schedule(tmp_path):
    """Open loop on a tiny telescope: the variance of the slope increments jumps by the scheduled factor."""
    overrides = ["controller=none", *T4, "experiment=nonstationary", "atmosphere.change.at_step=200",
                 "atmosphere.change.r0=null", "atmosphere.change.wind_scale=null",
                 "atmosphere.change.noise_variance=1.0", "atmosphere.speeds=[0.0,0.0,0.0]", "model=ar1"]
    run = load_run(tmp_path, [*overrides, "sim.steps=400", "sim.burn_in=0"])
    built = build_run(run)
    seen = []
    step = built.controller.step
    built.controller.step = lambda y: seen.append(y.clone()) or step(y)
    run_loop(built.system, built.controller, 400)
    y = torch.stack(seen[2:]).double()
    inc = y[1:] - y[:-1]                          # a static phase: increments are noise only, variance 2 sigma^2
    before, after = float(inc[:190].var()) / 2, float(inc[205:].var()) / 2
    n = inc[:190].numel()
    assert before == pytest.approx(0.1, rel=6 * math.sqrt(2 / n))
    assert after == pytest.approx(1.0, rel=6 * math.sqrt(2 / n))


def test_retuned_kf_applies_its_gain_after_the_latency(tmp_path):
    base = ["controller=kf", "controller.mode=retune", *T4, "experiment=nonstationary",
            "atmosphere.change.at_step=20", "profiler=oracle"]
    now = _run(tmp_path, [*base, "controller.retune_latency=0"], 60)[2]
    late = _run(tmp_path, [*base, "controller.retune_latency=15"], 60)[2]
    stale = _run(tmp_path, [*base, "controller.mode=stale"], 60)[2]
    assert now.retunes == late.retunes == 1 and late.retune_latency_frames == 15
    torch.testing.assert_close(late.A1H, now.A1H, rtol=0, atol=0)          # applied by frame 35 < 60
    assert not torch.equal(now.A1H, stale.A1H)
    early = _run(tmp_path, [*base, "controller.retune_latency=100"], 60)[2]
    torch.testing.assert_close(early.A1H, stale.A1H, rtol=0, atol=0)       # not yet at frame 60
    measured = _run(tmp_path, [*base, "controller.retune_latency=null"], 60)[2]
    assert measured.retune_latency_frames == math.ceil(measured.riccati_s * 500)


@pytest.mark.parametrize("override, field", [
    ("profiler.window=0", "profiler.window"),
    ("profiler.interval=0", "profiler.interval"),
    ("profiler.tolerance=-1", "profiler.tolerance"),
    ("profiler=bayesian", "profiler"),
])
def test_bad_profiler_settings_name_the_field(tmp_path, override, field):
    with pytest.raises(ConfigError, match=rf"^{field}\b|'{field}/"):
        load_run(tmp_path, ["profiler=estimated", override, *T4])


def test_restart_window_must_be_shorter_than_the_window(tmp_path):
    with pytest.raises(ConfigError, match=r"^profiler\.restart_window: must be shorter than profiler\.window \(500\)"):
        load_run(tmp_path, ["profiler=estimated", "profiler.restart=0.1", "profiler.restart_window=500", *T4])


def test_a_detected_change_restarts_the_statistics_and_the_layer_maps(tmp_path):
    """A guide-star flux drop (noise 0.1 -> 1 at frame 70) on the 4 m LETKF loop with layers: the change detector
    restarts at the first estimate after it, the layer maps start again (too few frames for a layer fit: the
    layers last reported stay in force) and summary.json counts the restart."""
    overrides = ["controller=letkf", "controller.members=16", *T4, "experiment=nonstationary",
                 "atmosphere.change.at_step=70", "atmosphere.change.r0=null", "atmosphere.change.wind_scale=null",
                 "atmosphere.change.noise_variance=1.0", "profiler.warmup=20", "profiler.interval=10",
                 "profiler.layers=true", "profiler.restart=0.15", "profiler.restart_window=10", "profiler.window=100"]
    _, _, _, profiler, _ = _run(tmp_path, overrides, 100)
    restarts = [entry["frame"] for entry in profiler.history if entry.get("restarted")]
    assert restarts == [79], profiler.history
    assert profiler.layers.maps.frames == 100 - 80
    assert profiler.summary()["profiler_restarts"] == 1 and profiler.last.restarts == 1
    assert profiler.last.layers is not None         # the layers reported before the restart
    assert abs(profiler.last.slopes.noise_variance - 1.0) < 0.3, profiler.last


def test_layers_need_a_pupil_of_six_subapertures(tmp_path):
    small = ["telescope.name=t3", "telescope.diameter=2.5", "telescope.n_subaps=5", "telescope.domains_per_side=1",
             "telescope.domain_margin=1", "telescope.domain_min_actuators=1"]
    with pytest.raises(ConfigError, match=r"^profiler\.layers: n_subaps must be at least 6 for per-layer velocities"):
        _run(tmp_path, ["profiler=estimated", "profiler.layers=true", *small], 10)


def test_a_static_profile_needs_lags(tmp_path):
    with pytest.raises(ConfigError, match=r"^profiler\.lags: must be given for a static profile"):
        _run(tmp_path, ["profiler=estimated", "atmosphere.speeds=[0.0,0.0,0.0]", "model=ar1", *T4], 10)


def test_tensorboard_logs_each_layer_estimate_next_to_its_truth(tmp_path):
    """RunLogger.profiler with a profiler that estimated layers: per-layer estimate and true scalars (true speeds
    = configured speeds x the true wind scale)."""
    from types import SimpleNamespace

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from aotorch.estimation.estimators import SlopeEstimate
    from aotorch.estimation.layers import LayerEstimate
    from aotorch.estimation.profilers import ProfilerEstimate
    from aotorch.logger import RunLogger
    from aotorch.turbulence import LayerProfile, TurbulenceParams
    logger = RunLogger(str(tmp_path), burn_in=0)
    last = ProfilerEstimate(99, SlopeEstimate(0.5, 0.1, 1.4, 0.5, 100),
                            LayerEstimate((10.0, 20.0), (1.0, 91.0), (0.6, 0.4), 0.1), restarts=1)
    logger.profiler(99, SimpleNamespace(last=last), TurbulenceParams(0.525, 1.5, 0.1),
                    LayerProfile((7.5, 12.5), (0.0, 90.0), (0.55, 0.45)))
    logger.writer.close()
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    value = {tag: acc.Scalars(tag)[0].value for tag in acc.Tags()["scalars"]}
    assert value["turbulence/layer1_speed_estimate"] == pytest.approx(20.0)
    assert value["turbulence/layer1_speed_true"] == pytest.approx(1.5 * 12.5)
    assert value["turbulence/layer0_direction_true"] == pytest.approx(0.0)
    assert value["turbulence/layer0_fraction_estimate"] == pytest.approx(0.6)
    assert value["turbulence/wind_scale_true"] == pytest.approx(1.5)
    assert value["turbulence/restarts"] == 1
