"""The closed loop (aotorch.loop.run_loop) against independent truths.

* closed loop vs open loop at 8 m: the integrator corrects the turbulence, a flat DM does not;
* the timing convention of the run_loop docstring (two-frame delay), checked with a static phase screen and a
  single-frame impulse, against a reference recursion written here from the docstring alone;
* determinism of the seeds on the CPU;
* divergence detection (non-finite commands -> DivergenceError naming the first bad frame).

The configs are composed from the real Hydra tree under conf/ and validated (conftest.load_run).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import build_system, load_run

from aotorch.config import law_config
from aotorch.controllers import build_controller
from aotorch.controllers.base import Controller
from aotorch.loop import DivergenceError, LoopResult, run_loop
from aotorch.turbulence import TurbulenceParams, TurbulenceSchedule


def pupil_variance(phase: torch.Tensor, pupil: torch.Tensor) -> float:
    """Piston-removed variance over the pupil, computed independently in numpy (float64)."""
    v = phase.detach().cpu().double().numpy()[pupil.cpu().numpy()]
    return float(np.mean((v - v.mean()) ** 2))


class StaticAtmosphere:
    """A frozen phase: the same phi every frame (or only at frame 0 when ``impulse``)."""

    r0 = 0.525
    schedule = TurbulenceSchedule.stationary(0.525, 0.0)

    def __init__(self, phi: torch.Tensor, impulse: bool = False):
        self.phi, self.impulse, self.k = phi, impulse, 0

    def reset(self) -> None:
        self.k = 0

    def step(self) -> torch.Tensor:
        k, self.k = self.k, self.k + 1
        if self.impulse and k > 0:
            return torch.zeros_like(self.phi)
        return self.phi.clone()


class NaNAfter(Controller):
    """Zero commands for steps 0 .. bad_step - 1, then NaN commands."""

    name = "nan-after"

    def __init__(self, system, bad_step: int):
        super().__init__(system.plant, None)
        self.bad_step = bad_step
        self.reset()

    def reset(self) -> None:
        self.calls = 0

    def step(self, y):
        u = self.zeros_command()
        if self.calls >= self.bad_step:
            u = torch.full_like(u, float("nan"))
        self.calls += 1
        return u


# ---------------------------------------------------------------------------------------------- fixtures

STEPS, BURN_IN = 500, 100


@pytest.fixture(scope="module")
def run_cfg(cache_dir):
    return load_run(cache_dir, [f"sim.steps={STEPS}", f"sim.burn_in={BURN_IN}", "controller.gain=0.4"])


@pytest.fixture(scope="module")
def system(run_cfg):
    return build_system(run_cfg)


@pytest.fixture(scope="module")
def static_phi(system) -> torch.Tensor:
    """One real turbulent frame of the 8 m system (n_pix x n_pix)."""
    system.atmosphere.reset()
    phi = system.atmosphere.step().clone()
    system.atmosphere.reset()
    return phi


@pytest.fixture(scope="module")
def closed_and_open(system, run_cfg):
    integ = build_controller(system.plant, run_cfg.controller, seed=0)
    closed = run_loop(system, integ, STEPS, seed=0)
    none = build_controller(system.plant, law_config("none"))
    opened = run_loop(system, none, STEPS, seed=0)
    return closed, opened


# ---------------------------------------------------------------------------------------------- config


def test_composed_config_is_the_8m_integrator(run_cfg, system, cache_dir):
    assert run_cfg.telescope.name == "8m"
    assert run_cfg.controller == law_config("integrator", gain=0.4, regularisation=1e-3)
    assert run_cfg.wfs.noise_variance == pytest.approx(0.1)
    assert run_cfg.sim.cache_dir == str(cache_dir)
    g = system.plant.geometry
    assert (g.n_actuators, g.n_valid_subaps, g.n_pix) == (241, 208, 160)
    assert system.plant.noise_variance == pytest.approx(0.1)


# ---------------------------------------------------------------------------------------------- closed loop


def test_result_shapes_and_dtypes(closed_and_open):
    closed, _ = closed_and_open
    assert isinstance(closed, LoopResult)
    assert closed.sigma2.shape == (STEPS,) and closed.open_loop.shape == (STEPS,)
    assert closed.sigma2.device.type == "cpu" and closed.sigma2.dtype == torch.float64
    assert torch.isfinite(closed.sigma2).all() and torch.isfinite(closed.open_loop).all()
    assert closed.wall_s > 0 and math.isfinite(closed.ms_per_step) and closed.ms_per_step > 0


def test_integrator_closes_the_loop(closed_and_open):
    closed, opened = closed_and_open
    s2 = closed.sigma2[BURN_IN:].double()
    ol = closed.open_loop[BURN_IN:].double()
    ce_closed = float(torch.exp(-s2).mean())
    ce_open = float(torch.exp(-opened.sigma2[BURN_IN:].double()).mean())
    assert ce_closed > 0.5, ce_closed
    assert ce_open < 1e-3, ce_open
    # the residual is far below the uncorrected turbulence, frame by frame and on average
    assert float(s2.mean()) < 0.05 * float(ol.mean())
    assert bool((closed.sigma2[BURN_IN:] < 0.2 * closed.open_loop[BURN_IN:]).all())
    # frame 0: the DM is still flat (u_{-1} = 0)
    assert torch.equal(closed.sigma2[:1], closed.open_loop[:1])


def test_open_loop_controller_leaves_the_turbulence_uncorrected(closed_and_open):
    closed, opened = closed_and_open
    # a flat DM: the residual is the turbulence itself, and the turbulence does not depend on the controller
    assert torch.equal(opened.sigma2, opened.open_loop)
    assert torch.equal(opened.open_loop, closed.open_loop)


def test_open_loop_variance_is_the_pupil_variance_of_the_atmosphere(system, closed_and_open):
    _, opened = closed_and_open
    system.atmosphere.reset()
    ref = [pupil_variance(system.atmosphere.step(), system.plant.pupil) for _ in range(5)]
    system.atmosphere.reset()
    np.testing.assert_allclose(opened.open_loop[:5].numpy(), ref, rtol=1e-12)


# ---------------------------------------------------------------------------------------------- timing


def reference_loop(system, controller, atmosphere, steps):
    """The run_loop docstring's convention, without noise, written independently:
    residual_k = phi_k - N u_{k-1};  y_k = S(residual_{k-1}) (y_0 = 0);  u_k = controller.step(y_k)."""
    atmosphere.reset()
    controller.reset()
    u_prev = controller.zeros_command()
    res_prev = None
    out = []
    plant = system.plant
    for _ in range(steps):
        residual = atmosphere.step() - plant.dm.surface(u_prev)
        out.append(pupil_variance(residual, plant.pupil))
        y = torch.zeros(plant.geometry.n_slopes, dtype=plant.dtype) if res_prev is None \
            else plant.wfs.slopes(res_prev)
        u_prev = controller.step(y)
        res_prev = residual
    return np.array(out)


def replace(system, atmosphere=None, noise_variance=None):
    """``system`` with another atmosphere and/or another (true and nominal) WFS noise variance."""
    plant = system.plant if noise_variance is None else dataclasses.replace(system.plant,
                                                                            noise_variance=noise_variance)
    atmosphere = atmosphere or system.atmosphere
    return dataclasses.replace(system, plant=plant, atmosphere=atmosphere,
                               schedule=atmosphere.schedule if isinstance(atmosphere, SteppedParams) else None)


@pytest.fixture(scope="module")
def static_system(system, static_phi):
    return replace(system, atmosphere=StaticAtmosphere(static_phi), noise_variance=0.0)


def integrator(system, gain=1.0):
    return build_controller(system.plant, law_config("integrator", gain=gain, regularisation=1e-3))


def test_two_frame_delay_on_a_static_screen(static_system, static_phi):
    result = run_loop(static_system, integrator(static_system), 8, seed=0)
    v0 = pupil_variance(static_phi, static_system.plant.pupil)
    assert v0 > 1.0
    np.testing.assert_allclose(result.open_loop.numpy(), v0, rtol=1e-12)
    # frames 0 and 1: nothing has been applied yet (a one-frame delay would already correct frame 1)
    np.testing.assert_allclose(result.sigma2[:2].numpy(), v0, rtol=1e-12)
    # frame 2: the first command, computed from the slopes of frame 0 (read out during frame 1), acts;
    # a three-frame delay would leave frame 2 uncorrected
    assert float(result.sigma2[2]) < 0.1 * v0


def test_frame2_is_exactly_one_gain1_correction(static_system, static_phi):
    """residual_2 = phi - N R S phi for the gain-1 integrator (R its reconstructor)."""
    ctrl = integrator(static_system)
    result = run_loop(static_system, ctrl, 3, seed=0)
    ctrl.reset()
    plant = static_system.plant
    u1 = ctrl.step(plant.wfs.slopes(static_phi))
    expected = pupil_variance(static_phi - plant.dm.surface(u1), plant.pupil)
    assert float(result.sigma2[2]) == pytest.approx(expected, rel=1e-10)


def test_static_screen_matches_reference_recursion(static_system):
    ctrl = integrator(static_system, gain=0.5)
    result = run_loop(static_system, ctrl, 12, seed=0)
    ref = reference_loop(static_system, integrator(static_system, gain=0.5), static_system.atmosphere, 12)
    np.testing.assert_allclose(result.sigma2.numpy(), ref, rtol=1e-10, atol=1e-14)


def test_single_frame_impulse_response(static_system, static_phi):
    """phi only at frame 0: the DM reacts exactly at frame 2, never at frame 1."""
    impulse = replace(static_system, atmosphere=StaticAtmosphere(static_phi, impulse=True))
    result = run_loop(impulse, integrator(impulse), 6, seed=0)
    v0 = pupil_variance(static_phi, impulse.plant.pupil)
    s2 = result.sigma2.numpy()
    assert s2[0] == pytest.approx(v0, rel=1e-12)
    assert s2[1] <= 1e-20 * v0            # no command yet: the DM is flat and the turbulence is gone
    assert s2[2] > 0.5 * v0               # -N R S phi_0: the (now wrong) correction of frame 0 arrives
    ref = reference_loop(impulse, integrator(impulse), impulse.atmosphere, 6)
    np.testing.assert_allclose(s2, ref, rtol=1e-10, atol=1e-14)


def test_noise_enters_the_measurement(static_system, static_phi):
    """With noise, y_0 = w_0 (no slopes yet), so u_0 = g R w_0 moves the DM during frame 1 by noise alone;
    the turbulence correction still arrives at frame 2."""
    noisy = replace(static_system, noise_variance=0.1)
    result = run_loop(noisy, integrator(noisy), 3, seed=0)
    v0 = pupil_variance(static_phi, noisy.plant.pupil)
    assert float(result.sigma2[0]) == pytest.approx(v0, rel=1e-12)
    assert float(result.sigma2[1]) != pytest.approx(v0, rel=1e-12)   # u_0 = R w_0 != 0
    assert abs(float(result.sigma2[1]) - v0) < 0.2 * v0              # ... but it is only noise
    assert float(result.sigma2[2]) < 0.1 * v0


class Recorder(Controller):
    """Flat DM; records every measurement y_k and every turbulence_changed call, in order."""

    name = "recorder"

    def __init__(self, system):
        super().__init__(system.plant, None)
        self.events = []

    def step(self, y):
        self.events.append(("y", y.clone()))
        return self.zeros_command()

    def turbulence_changed(self, params):
        self.events.append(("changed", params))

    def ys(self):
        return [e[1] for e in self.events if e[0] == "y"]


def test_measurement_is_the_previous_frame_slopes(static_system, static_phi):
    """y_0 = 0 (no earlier frame), then y_k = S(residual_{k-1}) = S(phi) exactly when noiseless."""
    rec = Recorder(static_system)
    run_loop(static_system, rec, 4, seed=0)
    ys = rec.ys()
    assert len(ys) == 4
    assert torch.equal(ys[0], torch.zeros_like(ys[0]))
    s_phi = static_system.plant.wfs.slopes(static_phi)
    assert float(s_phi.abs().max()) > 0
    for y in ys[1:]:
        torch.testing.assert_close(y, s_phi, rtol=0, atol=0)


def test_slope_noise_is_white_with_the_configured_variance(static_system):
    """Zero turbulence: y_k = w_k ~ N(0, sigma_w^2 I), independent between slopes and frames."""
    sigma_w2 = 0.1
    flat = replace(static_system, noise_variance=sigma_w2,
                   atmosphere=StaticAtmosphere(torch.zeros_like(static_system.plant.pupil, dtype=torch.float64)))
    rec = Recorder(flat)
    run_loop(flat, rec, 200, seed=5)
    y = torch.stack(rec.ys()).double()                                     # [200, p]
    n = y.numel()
    assert float(y.mean()) == pytest.approx(0.0, abs=5 * math.sqrt(sigma_w2 / n))
    # sample variance of n Gaussian draws: relative standard error sqrt(2 / n) (~0.1 % here)
    assert float(y.var()) == pytest.approx(sigma_w2, rel=5 * math.sqrt(2 / n))
    lag1 = float((y[1:] * y[:-1]).mean() / y.var())                        # frame-to-frame correlation
    assert abs(lag1) < 5 / math.sqrt(y[1:].numel())
    adjacent = float((y[:, 1:] * y[:, :-1]).mean() / y.var())              # slope-to-slope correlation
    assert abs(adjacent) < 5 / math.sqrt(y[:, 1:].numel())
    # the loop seed drives the noise: another seed, other draws; the same seed, the same draws
    same, other = Recorder(flat), Recorder(flat)
    run_loop(flat, same, 3, seed=5)
    run_loop(flat, other, 3, seed=6)
    assert all(torch.equal(a, b) for a, b in zip(rec.ys()[:3], same.ys()))
    assert not any(torch.equal(a, b) for a, b in zip(rec.ys()[:3], other.ys()))


class SteppedParams(StaticAtmosphere):
    """Static screen whose scheduled turbulence parameters change at frame ``at`` (r0 0.525 -> 0.4 m)."""

    def __init__(self, phi, at):
        super().__init__(phi)
        self.schedule = TurbulenceSchedule.change(0.525, 0.0, at, new_r0=0.4)


def test_turbulence_changed_is_called_once_before_the_frame(static_system, static_phi):
    sys_ = replace(static_system, atmosphere=SteppedParams(static_phi, at=5))
    rec = Recorder(sys_)
    run_loop(sys_, rec, 9, seed=0)
    kinds = [e[0] for e in rec.events]
    # the controller learns of the change before it processes y_5 (frame 5), and only once
    assert kinds == ["y"] * 5 + ["changed"] + ["y"] * 4
    assert rec.events[5][1] == TurbulenceParams(0.4, 1.0, 0.0)


# ---------------------------------------------------------------------------------------------- determinism


@pytest.fixture(scope="module")
def seeded_runs(cache_dir):
    """Two independent builds and runs with seed 3 and one with seed 4 (each from a freshly composed config)."""
    out = []
    for seed in (3, 3, 4):
        cfg = load_run(cache_dir, ["sim.steps=300", "sim.burn_in=50", f"sim.seed={seed}"])
        sys_ = build_system(cfg)
        out.append(run_loop(sys_, build_controller(sys_.plant, cfg.controller, seed=seed), 300, seed=seed))
    return out


def test_same_seed_is_bitwise_reproducible(seeded_runs):
    a, b, _ = seeded_runs
    assert torch.equal(a.sigma2, b.sigma2)
    assert torch.equal(a.open_loop, b.open_loop)


def test_different_seed_differs(seeded_runs):
    a, _, c = seeded_runs
    assert not torch.equal(a.sigma2, c.sigma2)
    assert not torch.equal(a.open_loop, c.open_loop)   # new turbulence, too


def test_replay_on_the_same_system_is_bitwise_reproducible(system, run_cfg, closed_and_open):
    closed, _ = closed_and_open
    # the loop is causal and the atmosphere replays after reset(): a shorter rerun gives the same first frames
    again = run_loop(system, build_controller(system.plant, run_cfg.controller, seed=0), 60, seed=0)
    assert torch.equal(closed.sigma2[:60], again.sigma2)


def test_loop_seed_changes_only_the_noise(system, run_cfg, closed_and_open):
    closed, _ = closed_and_open
    other = run_loop(system, build_controller(system.plant, run_cfg.controller, seed=0), 20, seed=1)
    assert torch.equal(other.open_loop, closed.open_loop[:20])
    # frame 0 cannot see any noise; frame 1 already sees u_0 = g R w_0
    assert torch.equal(other.sigma2[:1], closed.sigma2[:1])
    assert not torch.equal(other.sigma2[1], closed.sigma2[1])


# ---------------------------------------------------------------------------------------------- divergence


@pytest.mark.parametrize("bad_step, log_interval", [(0, 100), (23, 10), (57, 100), (19, 20)])
def test_nan_commands_raise_divergence_error_naming_the_frame(system, bad_step, log_interval):
    # the NaN command u_j is applied during frame j + 1: that is the first non-finite residual
    ctrl = NaNAfter(system, bad_step)
    with pytest.raises(DivergenceError, match=rf"non-finite residual at frame {bad_step + 1}\b") as info:
        run_loop(system, ctrl, 80, seed=0, log_interval=log_interval)
    assert "nan-after" in str(info.value)
    # the loop stopped at the end of the window holding the bad frame
    assert ctrl.calls <= ((bad_step + 1) // log_interval + 1) * log_interval


def test_finite_commands_do_not_raise(system):
    result = run_loop(system, NaNAfter(system, 10 ** 9), 50, seed=0, log_interval=7)
    assert torch.equal(result.sigma2, result.open_loop)
