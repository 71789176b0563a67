"""The turbulence currency (aotorch.turbulence): one validation of the layer profile, the schedule's step and ramp
against hand arithmetic, and the one schedule that the atmosphere, the loop's noise and the oracle all read."""
from __future__ import annotations

import math

import pytest
from conftest import load_run

from aotorch.arguments import ArgumentError
from aotorch.run import build_profiler, build_system
from aotorch.turbulence import LayerProfile, TurbulenceParams, TurbulenceSchedule


@pytest.mark.parametrize("fields, argument", [
    (dict(speeds=()), "speeds"), (dict(directions=(0.0,)), "directions"), (dict(fractions=(1.0,)), "fractions"),
    (dict(speeds=(5.0, -1.0)), "speeds"), (dict(directions=(0.0, math.nan)), "directions"),
    (dict(fractions=(0.7, 0.4)), "fractions"), (dict(speeds="fast"), "speeds"),
])
def test_a_bad_profile_names_its_field(fields, argument):
    good = dict(speeds=(5.0, 10.0), directions=(0.0, 90.0), fractions=(0.6, 0.4))
    with pytest.raises(ArgumentError) as err:
        LayerProfile(**(good | fields))
    assert err.value.argument == argument and str(err.value).startswith(argument)


def test_profile_velocities_scaling_and_distance():
    p = LayerProfile([10, 20], [0, 90], [0.5, 0.5])
    assert p.speeds == (10.0, 20.0) and isinstance(p.speeds[0], float)         # tuples of floats
    (vx0, vy0), (vx1, vy1) = p.velocities()
    assert (vx0, vy0) == pytest.approx((10.0, 0.0)) and (vx1, vy1) == pytest.approx((0.0, 20.0), abs=1e-12)
    assert p.scaled(1.5).speeds == (15.0, 30.0) and p.scaled(1.5).directions == p.directions
    assert p.v_bar == pytest.approx((0.5 * 10 ** (5 / 3) + 0.5 * 20 ** (5 / 3)) ** 0.6)
    assert LayerProfile.from_rows(p.rows()) == p
    # layer 1 turned by 90 degrees: |dv| = sqrt(2) 20 m/s against the reference's v_bar
    turned = LayerProfile([10, 20], [0, 180], [0.5, 0.5])
    assert turned.distance(p) == pytest.approx(math.sqrt(2) * 20 / p.v_bar)
    assert p.distance(p) == 0 and LayerProfile([10], [0], [1]).distance(p) == math.inf
    assert not LayerProfile([0, 5], [0, 0], [1, 0]).moving and p.moving


def test_schedule_step_and_ramp():
    step = TurbulenceSchedule.change(0.5, 0.1, 10, new_r0=0.3, wind_scale=2.0)
    assert step.at(9) == TurbulenceParams(0.5, 1.0, 0.1) and step.at(10) == TurbulenceParams(0.3, 2.0, 0.1)
    ramp = TurbulenceSchedule.change(0.5, 0.1, 10, new_noise_variance=1.1, ramp_steps=4)
    for k, a in ((9, 0.0), (10, 0.0), (11, 0.25), (13, 0.75), (14, 1.0), (99, 1.0)):
        truth = ramp.at(k)
        assert (truth.r0, truth.wind_scale) == (0.5, 1.0)
        assert truth.noise_variance == pytest.approx(0.1 + a * 1.0)
    still = TurbulenceSchedule.stationary(0.5, 0.1)
    assert all(still.at(k) == still.initial for k in (0, 7, 10**6))
    with pytest.raises(ArgumentError, match="at_step"):
        TurbulenceSchedule.from_mapping(0.5, 0.1, {"r0": 0.3})
    with pytest.raises(ArgumentError, match="unknown keys"):
        TurbulenceSchedule.from_mapping(0.5, 0.1, {"at_step": 3, "speed": 2.0})


def test_one_schedule_drives_the_atmosphere_the_noise_and_the_oracle(tmp_path):
    run = load_run(tmp_path, ["telescope.name=t4", "telescope.diameter=4.0", "telescope.n_subaps=8",
                              "experiment=nonstationary", "atmosphere.change.at_step=5", "atmosphere.change.r0=0.35",
                              "atmosphere.change.wind_scale=1.5", "atmosphere.change.noise_variance=0.4",
                              "profiler=oracle", "sim.steps=10", "sim.burn_in=0"])
    system = build_system(run)
    assert system.schedule is system.atmosphere.schedule
    assert system.schedule.at(5) == TurbulenceParams(0.35, 1.5, 0.4)
    assert system.schedule.at(4) == TurbulenceParams(run.atmosphere.r0, 1.0, run.wfs.noise_variance)
    oracle = build_profiler(run, system)
    assert oracle.schedule is system.schedule
    assert oracle.observe(4, None, None) is None and oracle.observe(5, None, None) == system.schedule.at(5)
