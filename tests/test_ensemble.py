"""The ensemble control laws (aotorch.controllers.etkf / letkf) and their sampler, against independent truths.

* the LETKF domain decomposition (aotorch.geometry.decompose) of the 16 m and 40 m presets: the documented
  counts, a partition of the valid actuators, observation regions recomputed here from the docstring's
  definition, the padded index layout, the merging of small edge domains;
* one domain covering the pupil: the LETKF is the global ETKF (update, and whole filter steps);
* the batched LETKF update against an explicit per-domain loop over the unpadded local problems (the oracle,
  written here with aotorch.linalg.etkf_analysis only);
* piston removal: the least-squares offsets recover known per-domain steps, inside update() and in the loop;
* the Von Karman sampler: its covariance is B_VK of the actuator distances, and the empirical covariance of
  its FFT and Cholesky draws matches it within tolerances derived from the exact (Wishart) variance;
* a linear-Gaussian system drawn from the AR1 model itself: a large ETKF is as good as the Kalman filter, and
  its spread matches its actual error;
* divergence detection, config errors, and a CUDA-vs-CPU equality test (marked gpu).

Configs are composed from the real Hydra tree under conf/ (compose + parse_config + build_system) with
sim.cache_dir pointing into a pytest tmp dir.
"""
from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import load_run
from omegaconf import OmegaConf

from aotorch.config import CONF_DIR, ConfigError
from aotorch.controllers import CONTROLLERS, build_controller
from aotorch.controllers.base import DivergenceError
from aotorch.controllers.etkf import Forecast
from aotorch.estimation.models import von_karman_fn
from aotorch.estimation.samplers import CirculantSampler
from aotorch.geometry import build_geometry, decompose
from aotorch.linalg import etkf_analysis
from aotorch.loop import run_loop
from aotorch.run import build_run, build_system, build_turbulence_model
from aotorch.turbulence import von_karman_covariance

T4 = ["telescope.name=t4", "telescope.diameter=4.0", "telescope.n_subaps=8", "telescope.pixels_per_subap=10",
      "telescope.transmission_threshold=0.5", "telescope.domains_per_side=2", "telescope.domain_margin=1",
      "telescope.domain_min_actuators=1"]
R0, L0 = 0.525, 25.0
F64 = torch.float64
MODEL_FIELDS = {"ar1", "driving_noise", "horizon", "sampler"}


# ---------------------------------------------------------------------------------------------------- fixtures


class _Configs:
    """Composed configs and built systems, memoised per override tuple (composition costs ~0.1 s)."""

    def __init__(self, cache_dir):
        self.cache_dir = cache_dir
        self._cfg, self._sys = {}, {}

    def cfg(self, *overrides):
        if overrides not in self._cfg:
            self._cfg[overrides] = load_run(self.cache_dir, overrides)
        return self._cfg[overrides]

    def system(self, *overrides):
        if overrides not in self._sys:
            self._sys[overrides] = build_system(self.cfg(*overrides))
        return self._sys[overrides]

    def system_of(self, ctrl):
        """The built system whose plant the controller runs on."""
        return next(s for s in self._sys.values() if s.plant is ctrl.plant)


@pytest.fixture(scope="module")
def configs(cache_dir):
    return _Configs(cache_dir)


SYS_T4 = tuple(T4) + ("sim.steps=10", "sim.burn_in=0")
SYS_8M = ("sim.steps=600", "sim.burn_in=100")


def _value(v) -> str:
    return "null" if v is None else str(v).lower() if isinstance(v, bool) else str(v)


def make(configs, name, telescope=SYS_T4, seed=0, **over):
    """The law ``name`` on the memoised system of ``telescope``, with model fields (ar1, driving_noise, horizon,
    sampler) and controller fields overridden as on the command line (validated as the app validates them)."""
    fields = tuple(f"{'model' if k in MODEL_FIELDS else 'controller'}.{k}={_value(v)}" for k, v in over.items())
    run = configs.cfg(*telescope, f"controller={name}", *fields)
    system = configs.system(*telescope)
    law_model = build_turbulence_model(run, system.plant) if CONTROLLERS[name].cls.needs_model else None
    return build_controller(system.plant, run.controller, model=law_model, seed=seed)


def update(ctrl, rows, HX, y, a=0.98):
    """The law's ensemble update (ETKF.update) of ``rows``, the rows it analyses (phi_{k-1} [n_act, m] with noise
    localisation, x [2 n_act, m] without), with the slopes HX [p, m], as the forecast it analyses."""
    n = ctrl.n_act
    assert rows.shape[0] == (n if ctrl.cfg.noise_localisation else 2 * n)
    X = torch.cat([torch.zeros_like(rows), rows]) if rows.shape[0] == n else rows
    ctrl.forecast = Forecast(X, torch.zeros_like(X[:n]), a, HX)
    return ctrl.update(y)


def localised(blocks):
    """The noise_localisation whose analysed rows are ``blocks`` actuator vectors (1: phi_{k-1}, 2: x)."""
    return blocks == 1


@contextlib.contextmanager
def _tolerate_singular_solve():
    """Workaround used only to reach the single-domain LETKF past the bug exposed by
    test_single_domain_letkf_constructs: torch.linalg.solve falls back to the minimum-norm (pinv) solution when
    the matrix is singular (for one domain G = D 1 = 0, so that solution is c = 0: nothing to remove)."""
    original = torch.linalg.solve

    def solve(A, B, *args, **kwargs):
        try:
            return original(A, B, *args, **kwargs)
        except RuntimeError:
            return torch.linalg.pinv(A) @ B

    torch.linalg.solve = solve
    try:
        yield
    finally:
        torch.linalg.solve = original


def _random_inputs(system, m, seed, blocks):
    """rows [blocks n_act, m] with a common offset, HX = D rows[-n:] + small noise, y [p] (float64, CPU)."""
    g = torch.Generator().manual_seed(seed)
    plant = system
    n, p = plant.geometry.n_actuators, plant.geometry.n_slopes
    rows = torch.randn(blocks * n, m, generator=g, dtype=F64) + 3.0 * torch.randn(blocks * n, 1, generator=g,
                                                                                   dtype=F64)
    HX = plant.fried.apply(rows[-n:].cpu()) + 0.1 * torch.randn(p, m, generator=g, dtype=F64)
    y = HX.mean(dim=1) + torch.randn(p, generator=g, dtype=F64)
    return rows, HX, y


class _Log:
    """The methods run_loop calls on a logger; keeps the controller scalars."""

    def __init__(self):
        self.scalars = []

    def frames(self, k0, sigma2, ms_per_step, extra):
        self.scalars.append((k0, {k: float(v) for k, v in extra.items()}))

    def estimate(self, k, error_rms):
        pass

    def profiler(self, k, profiler, truth, layers=None):
        pass

    def image(self, k, residual, pupil):
        pass


# ---------------------------------------------------------------------------------------------------- 1. domains


def _preset(name):
    return OmegaConf.to_container(OmegaConf.load(Path(CONF_DIR) / "telescope" / f"{name}.yaml"))


def _regions_from_docstring(geometry, acts, margin):
    """Valid subapertures within ``margin`` (Chebyshev) of a subaperture (valid or not) with a corner in the
    domain, as sorted valid-subaperture indices."""
    ns = geometry.n_subaps
    on = np.zeros((ns + 1, ns + 1), dtype=bool)
    rc = geometry.actuator_rc[acts]
    on[rc[:, 0], rc[:, 1]] = True
    touching = [(i, j) for i in range(ns) for j in range(ns)
                if on[i, j] or on[i, j + 1] or on[i + 1, j] or on[i + 1, j + 1]]
    touching = np.array(touching)
    sub = geometry.subap_rc                                                  # row-major valid subapertures
    cheb = np.abs(sub[:, None, :] - touching[None, :, :]).max(axis=-1).min(axis=1)
    return np.flatnonzero(cheb <= margin), touching


@pytest.mark.parametrize("preset, margin, n_domains, n_max, p_max", [
    ("16m", None, 25, 98, 288),
    ("40m", None, 69, 162, 288),
    ("40m", 2, 69, 162, 392),
])
def test_decomposition_presets(preset, margin, n_domains, n_max, p_max):
    t = _preset(preset)
    expected_preset = {"16m": (5, 2, 1), "40m": (9, 1, 5)}[preset]
    assert (t["domains_per_side"], t["domain_margin"], t["domain_min_actuators"]) == expected_preset
    margin = t["domain_margin"] if margin is None else margin
    g = build_geometry(t["diameter"], t["n_subaps"], t["pixels_per_subap"], t["transmission_threshold"])
    dec = decompose(g, t["domains_per_side"], margin, t["domain_min_actuators"])
    assert (dec.n_domains, dec.n_max, dec.p_max) == (n_domains, n_max, p_max)

    # a partition of the valid actuators, consistent with domain_of_actuator
    n = g.n_actuators
    allacts = np.concatenate(dec.actuators)
    assert len(allacts) == n and np.array_equal(np.sort(allacts), np.arange(n))
    for b, acts in enumerate(dec.actuators):
        assert len(acts) > 0 and np.all(np.diff(acts) > 0)
        assert np.all(dec.domain_of_actuator[acts] == b)
        rc = g.actuator_rc[acts]
        assert np.array_equal(dec.boxes[b], np.stack([rc.min(axis=0), rc.max(axis=0)]))
    # observation regions: exactly the docstring's definition, containing every valid subaperture touching it
    valid_index = -np.ones((g.n_subaps, g.n_subaps), dtype=np.int64)
    valid_index[g.valid_subaps] = np.arange(g.n_valid_subaps)
    for b, acts in enumerate(dec.actuators):
        region, touching = _regions_from_docstring(g, acts, margin)
        assert np.array_equal(dec.subaps[b], region), b
        touching_valid = valid_index[touching[:, 0], touching[:, 1]]
        touching_valid = touching_valid[touching_valid >= 0]
        assert len(touching_valid) > 0 and np.isin(touching_valid, dec.subaps[b]).all()
    assert n_max == 2 * max(len(a) for a in dec.actuators) and p_max == 2 * max(len(s) for s in dec.subaps)

    # padded layout: both blocks of x (or phi_{k-1} alone) and [s_x; s_y], padded with one-past-the-end sentinels
    ns = g.n_valid_subaps
    for blocks in (1, 2):
        state, obs = dec.padded_indices(n, ns, blocks)
        assert state.shape == (n_domains, blocks * n_max // 2) and obs.shape == (n_domains, p_max)
        for b, (acts, subs) in enumerate(zip(dec.actuators, dec.subaps)):
            k, q = len(acts), len(subs)
            want = np.concatenate([acts + j * n for j in range(blocks)])
            assert np.array_equal(state[b, :blocks * k], want)
            assert np.all(state[b, blocks * k:] == blocks * n)
            assert np.array_equal(obs[b, :2 * q], np.concatenate([subs, subs + ns]))
            assert np.all(obs[b, 2 * q:] == 2 * ns)


def test_16m_blocks_are_symmetric_about_the_centre():
    """33 actuators per side in 5 blocks: 6 + 7 + 7 + 7 + 6; every domain lies inside one row and column block."""
    g = build_geometry(16.0, 32, 10, 0.5)
    dec = decompose(g, 5, 2, 1)
    edges = np.cumsum([0, 6, 7, 7, 7, 6])
    block = np.searchsorted(edges, np.arange(33), side="right") - 1
    seen = set()
    for acts in dec.actuators:
        rc = g.actuator_rc[acts]
        rows, cols = set(block[rc[:, 0]]), set(block[rc[:, 1]])
        assert len(rows) == 1 and len(cols) == 1
        seen.add((rows.pop(), cols.pop()))
    assert len(seen) == 25


def _connected(geometry, acts):
    """4-connectivity of a set of valid actuators on the actuator grid (BFS)."""
    cells = {tuple(x) for x in geometry.actuator_rc[acts]}
    start = next(iter(cells))
    todo, done = [start], {start}
    while todo:
        r, c = todo.pop()
        for nb in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if nb in cells and nb not in done:
                done.add(nb)
                todo.append(nb)
    return len(done) == len(cells)


def test_40m_small_edge_domains_are_merged_into_neighbours():
    t = _preset("40m")
    g = build_geometry(t["diameter"], t["n_subaps"], t["pixels_per_subap"], t["transmission_threshold"])
    merged = decompose(g, 9, 1, 5)
    raw = decompose(g, 9, 1, 1)
    sizes_raw = np.array([len(a) for a in raw.actuators])
    assert (sizes_raw < 5).sum() > 0                          # the preset does have slivers to merge
    assert min(len(a) for a in merged.actuators) >= 5
    assert merged.n_domains == raw.n_domains - (sizes_raw < 5).sum() == 69
    # merging only unites whole raw domains, into a connected domain
    for b, acts in enumerate(raw.actuators):
        assert len(np.unique(merged.domain_of_actuator[acts])) == 1, b
    for acts in merged.actuators:
        assert _connected(g, acts)


# ---------------------------------------------------------------------------------------------------- 2. one domain

SINGLE = dict(domains_per_side=1, margin=8, min_actuators=1)


@pytest.mark.parametrize("piston", ["none", "remove"])
def test_single_domain_letkf_constructs(configs, piston):
    """domains_per_side = 1 is allowed by the config check (lo=1): the LETKF must then be the global ETKF.
    (With one domain G = D E = D 1 = 0, so there is no differential piston to remove: c must be 0.)"""
    letkf = make(configs, "letkf", **SINGLE, piston=piston)
    assert letkf.decs[0].n_domains == 1
    rows, HX, y = _random_inputs(letkf.plant, 8, 0, 1)
    out = update(letkf, rows, HX, y)
    ref = etkf_analysis(rows, HX, y, letkf.r_inv, letkf.cfg.inflation)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-10)


def _single_domain(configs, **over):
    """The single-domain LETKF (through _tolerate_singular_solve until that bug is fixed)."""
    with _tolerate_singular_solve():
        return make(configs, "letkf", **SINGLE, **over)


@pytest.mark.parametrize("blocks", [2, 1])
def test_single_domain_update_equals_etkf(configs, blocks):
    kw = dict(inflation=1.07, model_noise=0.03, noise_localisation=localised(blocks))
    letkf = _single_domain(configs, piston="none", **kw)
    etkf = make(configs, "etkf", **kw)
    g = letkf.plant.geometry
    assert np.array_equal(letkf.decs[0].subaps[0], np.arange(g.n_valid_subaps))       # the region is every subap
    assert np.array_equal(letkf.decs[0].actuators[0], np.arange(g.n_actuators))
    for seed in range(3):
        rows, HX, y = _random_inputs(letkf.plant, 16, seed, blocks)
        out_l, out_e = update(letkf, rows, HX, y), update(etkf, rows, HX, y)
        assert out_l.shape == rows.shape
        torch.testing.assert_close(out_l, out_e, rtol=0, atol=1e-10)
        # and the ETKF's update is the documented analysis with r_inv = 1 / (noise_variance + model_noise)
        r_inv = torch.full((g.n_slopes,), 1.0 / (letkf.plant.noise_variance + 0.03), dtype=F64)
        torch.testing.assert_close(out_e, etkf_analysis(rows, HX, y, r_inv, 1.07), rtol=0, atol=1e-12)


@pytest.mark.parametrize("localisation", [True, False])
def test_single_domain_filter_steps_equal_etkf(configs, localisation):
    """Same seed, same sampler: a few whole filter steps give the same ensembles and commands."""
    letkf = _single_domain(configs, piston="none", members=12, noise_localisation=localisation)
    etkf = make(configs, "etkf", members=12, noise_localisation=localisation)
    torch.testing.assert_close(letkf.forecast.X, etkf.forecast.X, rtol=0, atol=0)
    gen = torch.Generator().manual_seed(5)
    for _ in range(5):
        y = 2.0 * torch.randn(letkf.p, generator=gen, dtype=F64)
        u_l, u_e = letkf.step(y), etkf.step(y)
        torch.testing.assert_close(u_l, u_e, rtol=0, atol=1e-10)
        torch.testing.assert_close(letkf.forecast.X, etkf.forecast.X, rtol=0, atol=1e-10)


# ---------------------------------------------------------------------------------------------------- 3. oracle


def _domain_loop(controller, rows, HX, y, inflation, r_var, dec=None):
    """Per domain: its actuators (both blocks when rows has 2 n_act), its region's x and y slopes, the unpadded
    local etkf_analysis, written back to the domain's rows."""
    dec = controller.decs[0] if dec is None else dec
    n = controller.plant.geometry.n_actuators
    ns = controller.plant.geometry.n_valid_subaps
    blocks = rows.shape[0] // n
    r_inv = torch.full((2 * ns,), 1.0 / r_var, dtype=rows.dtype)
    out = torch.full_like(rows, float("nan"))
    for acts, subs in zip(dec.actuators, dec.subaps):
        ridx = torch.as_tensor(np.concatenate([acts + j * n for j in range(blocks)]))
        oidx = torch.as_tensor(np.concatenate([subs, subs + ns]))
        out[ridx] = etkf_analysis(rows[ridx], HX[oidx], y[oidx], r_inv[oidx], inflation)
    return out


@pytest.mark.parametrize("telescope", ["t4", "8m"])
@pytest.mark.parametrize("blocks", [2, 1])
@pytest.mark.parametrize("inflation", [1.0, 1.2])
def test_batched_update_equals_domain_loop(configs, telescope, blocks, inflation):
    tel = SYS_T4 if telescope == "t4" else SYS_8M
    letkf = make(configs, "letkf", tel, piston="none", taper=None, inflation=inflation, model_noise=0.05,
                 members=10, noise_localisation=localised(blocks))
    assert letkf.decs[0].n_domains == {"t4": 4, "8m": 9}[telescope]
    r_var = letkf.plant.noise_variance + 0.05
    for seed in range(2):
        rows, HX, y = _random_inputs(letkf.plant, 10, 10 + seed, blocks)
        ref = _domain_loop(letkf, rows, HX, y, inflation, r_var)
        assert torch.isfinite(ref).all()                     # every row belongs to some domain
        out = update(letkf, rows, HX, y)
        torch.testing.assert_close(out, ref, rtol=0, atol=1e-10)
        # the local analyses differ from the global one (the test would be void otherwise)
        assert float((out - etkf_analysis(rows, HX, y, letkf.r_inv, inflation)).abs().max()) > 1e-3


def test_two_partitions_average_the_shifted_analyses(configs):
    """partitions = 2: every row is the mean of its analyses in the partition and in the half-domain-shifted one,
    all in one batch (the oracle loops over both decompositions)."""
    for blocks in (2, 1):
        letkf = make(configs, "letkf", SYS_8M, piston="none", taper=None, members=10, partitions=2,
                     noise_localisation=localised(blocks))
        assert len(letkf.decs) == 2 and letkf.n_domains == sum(d.n_domains for d in letkf.decs)
        first = {tuple(a) for a in letkf.decs[0].actuators}
        assert not any(tuple(a) in first for a in letkf.decs[1].actuators)      # the second partition really moved
        r_var = letkf.plant.noise_variance
        rows, HX, y = _random_inputs(letkf.plant, 10, 3, blocks)
        ref = 0.5 * sum(_domain_loop(letkf, rows, HX, y, 1.0, r_var, dec) for dec in letkf.decs)
        torch.testing.assert_close(update(letkf, rows, HX, y), ref, rtol=0, atol=1e-10)


def test_taper(configs):
    """taper: r_inv *= exp(-dist^2 / (2 taper^2)) with dist the Chebyshev distance of the subaperture centre from
    the domain centre beyond the domain's half-width: weights in (0, 1], the same for x and y slopes, 0 on the
    padding, non-increasing with the distance from the centre, exactly 1 on the subapertures touching a full
    square domain and below 1 beyond; a huge taper changes nothing."""
    kw = dict(piston="none", noise_localisation=False)
    plain = make(configs, "letkf", SYS_8M, taper=None, **kw)
    huge = make(configs, "letkf", SYS_8M, taper=1e7, **kw)
    tapered = make(configs, "letkf", SYS_8M, taper=1.0, **kw)
    rows, HX, y = _random_inputs(plain.plant, 10, 3, 2)
    torch.testing.assert_close(update(huge, rows, HX, y), update(plain, rows, HX, y), rtol=0, atol=1e-10)
    assert float((update(tapered, rows, HX, y) - update(plain, rows, HX, y)).abs().max()) > 1e-3
    g = plain.plant.geometry
    w = tapered.local_problem(y).r_inv * tapered.r_var                                     # the weights
    squares = 0
    for b, (acts, subs) in enumerate(zip(tapered.decs[0].actuators, tapered.decs[0].subaps)):
        q = len(subs)
        wb = w[b, :q]
        assert torch.equal(wb, w[b, q:2 * q])
        assert torch.all(w[b, 2 * q:] == 0)
        assert torch.all((wb > 0) & (wb <= 1))
        centre = g.actuator_rc[acts].mean(axis=0)
        cheb = np.abs(g.subap_rc[subs] + 0.5 - centre).max(axis=1)
        order = np.argsort(cheb, kind="stable")
        assert bool((np.diff(wb.numpy()[order]) <= 1e-15).all())
        rc = g.actuator_rc[acts]
        side = rc[:, 0].max() - rc[:, 0].min() + 1
        if len(acts) == side * side and rc[:, 1].max() - rc[:, 1].min() + 1 == side:     # a full square domain
            squares += 1
            _, touching = _regions_from_docstring(g, acts, 0)
            touch = {tuple(t) for t in touching}
            inside = torch.tensor([tuple(g.subap_rc[s]) in touch for s in subs])
            assert torch.equal(wb[inside], torch.ones_like(wb[inside]))
            assert (~inside).any() and bool((wb[~inside] < 1).all())
    assert squares >= 1


# ---------------------------------------------------------------------------------------------------- 4. piston


def _smooth_phase(geometry):
    xy = torch.as_tensor(geometry.actuator_xy, dtype=F64)
    x, y = xy[:, 0], xy[:, 1]
    return 0.3 * x - 0.2 * y + 0.05 * x * y + 0.02 * y ** 2 - 0.01 * x ** 2 + 1.5


@pytest.mark.parametrize("telescope", ["8m", "16m"])
def test_piston_least_squares_recovers_offsets(configs, telescope):
    tel = SYS_8M if telescope == "8m" else ("telescope=16m", "sim.steps=1", "sim.burn_in=0")
    letkf = make(configs, "letkf", tel, piston="remove", members=4)
    system = letkf.plant
    g = system.geometry
    B = letkf.decs[0].n_domains
    assert B == {"8m": 9, "16m": 25}[telescope]
    # E is the domain indicator
    E = np.zeros((g.n_actuators, B))
    E[np.arange(g.n_actuators), letkf.decs[0].domain_of_actuator] = 1.0
    assert np.array_equal(letkf.E.numpy(), E)
    gen = torch.Generator().manual_seed(2)
    smooth = _smooth_phase(g)
    y = system.fried.apply(smooth)
    for _ in range(3):
        c_true = torch.randn(B, generator=gen, dtype=F64)
        c_true -= c_true.mean()
        mean = smooth + letkf.E @ c_true
        c = letkf.piston_solve @ (y - system.fried.apply(mean))
        err = (c - c.mean()) + c_true
        assert float(err.norm() / c_true.norm()) < 1e-6
        assert abs(float(c.mean())) < 1e-6 * float(c_true.norm())       # eps: no global piston added


@pytest.mark.parametrize("blocks", [2, 1])
@pytest.mark.parametrize("in_loop", [True, False])
def test_piston_removal_inside_update(configs, blocks, in_loop):
    """A zero-spread ensemble is left as it is by the analysis, so update() returns exactly the mean plus the
    piston correction: smooth + E c_true + E c = smooth (+ a global constant) in both blocks, or, with
    piston_in_loop = false, the ensemble untouched and the correction kept as offsets."""
    letkf = make(configs, "letkf", SYS_8M, piston="remove", piston_in_loop=in_loop, members=6,
                 noise_localisation=localised(blocks))
    g = letkf.plant.geometry
    n, B = g.n_actuators, letkf.decs[0].n_domains
    smooth = _smooth_phase(g)
    c_true = torch.linspace(-1.0, 1.0, B, dtype=F64)
    c_true = c_true[torch.randperm(B, generator=torch.Generator().manual_seed(0))]
    mean = smooth + letkf.E @ c_true
    rows = mean.repeat(blocks)[:, None].repeat(1, 6)
    HX = letkf.plant.fried.apply(rows[-n:])
    y = letkf.plant.fried.apply(smooth)
    out = update(letkf, rows, HX, y, 0.9)
    if in_loop:
        for j in range(blocks):
            blk = out[j * n:(j + 1) * n]
            d = blk - smooth[:, None]
            assert float((d - d.mean()).abs().max()) < 1e-6 * float(c_true.abs().max())
    else:
        torch.testing.assert_close(out, rows, rtol=0, atol=1e-12)
        shift = letkf.offset / (0.9 if blocks == 1 else 1.0)     # the command-only piston of phi_k^a
        d = shift + letkf.E @ c_true
        assert float((d - d.mean()).abs().max()) < 1e-6 * float(c_true.abs().max())


@pytest.mark.parametrize("localisation", [True, False])
def test_piston_post_processing_predicts_like_in_loop_after_one_step(configs, localisation):
    """From the same ensemble, one step with piston_in_loop = false (offsets added to the command's mean only)
    predicts the same phi_{k+1} as piston_in_loop = true (the whole ensemble corrected)."""
    kw = dict(piston="remove", members=16, noise_localisation=localisation)
    a = make(configs, "letkf", SYS_8M, piston_in_loop=True, **kw)
    b = make(configs, "letkf", SYS_8M, piston_in_loop=False, **kw)
    y = 3.0 * torch.randn(a.p, generator=torch.Generator().manual_seed(9), dtype=F64)
    ua, ub = a.step(y), b.step(y)
    plain = make(configs, "letkf", SYS_8M, **{**kw, "piston": "none"})
    plain.step(y)
    assert float((a.prediction() - plain.prediction()).abs().max()) > 1e-3     # the correction is not void
    torch.testing.assert_close(a.prediction(), b.prediction(), rtol=0, atol=1e-9)
    torch.testing.assert_close(ua, ub, rtol=0, atol=1e-9)


@pytest.fixture(scope="module")
def piston_runs(configs):
    out = {}
    for piston in ("remove", "none"):
        # the AR1 model with a = 0.98: a shorter model memory, where unremoved differential pistons grow to
        # ~10x the residual
        letkf = make(configs, "letkf", SYS_8M, piston=piston, members=32, ar1=0.98, driving_noise="ar1")
        out[piston] = run_loop(configs.system_of(letkf), letkf, 600, seed=0, log_interval=100)
    return out


def test_piston_removal_closes_the_loop(piston_runs):
    burn = 100
    s_remove = float(piston_runs["remove"].sigma2[burn:].double().mean())
    s_none = float(piston_runs["none"].sigma2[burn:].double().mean())
    ol = float(piston_runs["remove"].open_loop[burn:].double().mean())
    assert math.isfinite(s_remove) and math.isfinite(s_none)
    assert s_remove < 0.2 * s_none, (s_remove, s_none)
    assert s_remove < 0.1 * ol, (s_remove, ol)


# ---------------------------------------------------------------------------------------------------- 5. sampler


def VonKarmanSampler(geometry, r0, L0, device, dtype, method):
    """The sampler of Sigma_phi the turbulence model uses for initial ensembles."""
    return CirculantSampler(geometry, von_karman_fn(r0, L0), L0, device, dtype, method)


def _vk(geometry):
    xy = geometry.actuator_xy
    dist = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    return von_karman_covariance(dist, R0, L0)


@pytest.mark.parametrize("diameter, n_subaps", [(8.0, 16), (16.0, 32)])
def test_sampler_covariance_is_von_karman(diameter, n_subaps):
    g = build_geometry(diameter, n_subaps, 10, 0.5)
    s = VonKarmanSampler(g, R0, L0, "cpu", F64, "auto")
    assert s.clipped_fraction == 0.0
    assert s.T >= 2 * (n_subaps + 1) and s.T * g.pitch >= 2.5 * L0      # exact minimum-image distances
    truth = _vk(g)
    cov = s.covariance().numpy()
    assert np.abs(cov - truth).max() < 1e-10 * np.abs(truth).max()


@pytest.fixture(scope="module")
def geom8():
    return build_geometry(8.0, 16, 10, 0.5)


N_DRAWS = 6000


def _draw(geom, method, n, seed, chunk=500):
    s = VonKarmanSampler(geom, R0, L0, "cpu", F64, method)
    gen = torch.Generator().manual_seed(seed)
    return s, torch.cat([s.sample(chunk, gen) for _ in range(n // chunk)], dim=1)


@pytest.fixture(scope="module")
def draws(geom8):
    out = {}
    for method in ("fft", "cholesky"):
        s, X = _draw(geom8, method, N_DRAWS, 11 if method == "fft" else 12)
        out[method] = (s, X.numpy())
    return out


def _lag_matrix(geometry, dr, dc):
    """Symmetric weights averaging S_ij over actuator pairs at grid offset (dr, dc)."""
    grid = geometry.actuator_index_grid
    a = grid[max(0, -dr):grid.shape[0] - max(0, dr), max(0, -dc):grid.shape[1] - max(0, dc)]
    b = grid[max(0, dr):, max(0, dc):][:a.shape[0], :a.shape[1]]
    keep = (a >= 0) & (b >= 0)
    i, j = a[keep], b[keep]
    A = np.zeros((geometry.n_actuators,) * 2)
    A[i, j] += 0.5 / len(i)
    A[j, i] += 0.5 / len(i)
    return A


LAGS = [(0, 0), (0, 1), (1, 0), (1, 1), (1, -1), (0, 3), (4, 2)]


def _stat_checks(geometry, S, Sigma, N, z=5.0):
    """t_A = sum A_ij S_ij for S = X X^T / N (X ~ N(0, Sigma), known zero mean): E t = tr(A Sigma),
    Var t = 2 tr(A Sigma A Sigma) / N (Wishart). Returns (value, expected, sd) per lag."""
    out = []
    for lag in LAGS:
        A = _lag_matrix(geometry, *lag)
        AS = A @ Sigma
        out.append((float(np.sum(A * S)), float(np.trace(AS)), math.sqrt(2.0 * np.sum(AS * AS.T) / N)))
    return out


@pytest.mark.parametrize("method", ["fft", "cholesky"])
def test_sampler_empirical_covariance(draws, geom8, method):
    s, X = draws[method]
    Sigma = s.covariance().numpy()
    N = X.shape[1]
    assert X.shape == (geom8.n_actuators, N)
    S = X @ X.T / N
    # entrywise: Var S_ij = (Sigma_ij^2 + Sigma_ii Sigma_jj) / N; 6 sd over ~2.9e4 distinct entries
    d = np.diag(Sigma)
    sd = np.sqrt((Sigma ** 2 + d[:, None] * d[None, :]) / N)
    assert np.all(np.abs(S - Sigma) < 6 * sd), float((np.abs(S - Sigma) / sd).max())
    # the diagonal mean and a few lag averages, within 5 sd of their exact Wishart variance
    for lag, (t, e, sd_t) in zip(LAGS, _stat_checks(geom8, S, Sigma, N)):
        assert abs(t - e) < 5 * sd_t, (lag, t, e, sd_t)
        assert sd_t < 0.05 * abs(e)                               # sharp enough to mean something
    # the member mean is zero (Var of the mean over members of the actuator average: 1^T Sigma 1 / (n^2 N))
    v = float(Sigma.mean()) / N
    assert abs(float(X.mean())) < 5 * math.sqrt(v)


def test_sampler_methods_agree(draws, geom8):
    (s1, X1), (s2, X2) = draws["fft"], draws["cholesky"]
    assert torch.equal(s1.covariance(), s2.covariance())
    Sigma = s1.covariance().numpy()
    N1, N2 = X1.shape[1], X2.shape[1]
    S1, S2 = X1 @ X1.T / N1, X2 @ X2.T / N2
    d = np.diag(Sigma)
    var = (Sigma ** 2 + d[:, None] * d[None, :])
    sd = np.sqrt(var / N1 + var / N2)
    assert np.all(np.abs(S1 - S2) < 6 * sd)
    for lag, a, b in zip(LAGS, _stat_checks(geom8, S1, Sigma, N1), _stat_checks(geom8, S2, Sigma, N2)):
        assert abs(a[0] - b[0]) < 5 * math.hypot(a[2], b[2]), lag


def test_fft_real_and_imaginary_members_are_independent(geom8):
    """Members 2j and 2j + 1 of one fft draw are the real and imaginary parts of one FFT: uncorrelated.
    t = (1/h) sum_k x_k^T A z_k has mean tr(A Cov(z, x)) = 0 and Var tr(A Sigma A^T Sigma) / h."""
    s = VonKarmanSampler(geom8, R0, L0, "cpu", F64, "fft")
    gen = torch.Generator().manual_seed(4)
    h = 1000
    X = torch.cat([s.sample(2 * 250, gen) for _ in range(h // 250)], dim=1).numpy()
    x, z = X[:, 0::2], X[:, 1::2]
    Sigma = s.covariance().numpy()
    grid = geom8.actuator_index_grid
    right = np.zeros_like(Sigma)                                       # non-symmetric: i -> right neighbour
    a, b = grid[:, :-1], grid[:, 1:]
    keep = (a >= 0) & (b >= 0)
    right[a[keep], b[keep]] = 1.0 / keep.sum()
    for A in (np.eye(len(Sigma)) / len(Sigma), right, right.T):
        t = float(np.einsum("ik,ij,jk->", x, A, z)) / h
        sd = math.sqrt(np.trace(A @ Sigma @ A.T @ Sigma) / h)
        assert abs(t) < 5 * sd, (t, sd)
    # an odd member count is served (the last imaginary part dropped)
    assert s.sample(7, gen).shape == (geom8.n_actuators, 7)


@pytest.mark.parametrize("method", ["fft", "cholesky"])
def test_sampler_seed_reproducible(geom8, method):
    s = VonKarmanSampler(geom8, R0, L0, "cpu", F64, method)
    a = s.sample(9, torch.Generator().manual_seed(3))
    b = s.sample(9, torch.Generator().manual_seed(3))
    c = s.sample(9, torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert torch.isfinite(a).all() and a.dtype == F64


# ---------------------------------------------------------------------------------------------------- 6. LG check

LG_MEMBERS, LG_STEPS, LG_BURN = 200, 1500, 200


@pytest.fixture(scope="module")
def lg_run(configs):
    """phi_{k+1} = a phi_k + v_k (v ~ N(0, (1 - a^2) Sigma)), y_k = D phi_{k-1} + w_k, drawn here with numpy's
    Cholesky factor of Sigma and an own generator; the ETKF (m = 200 > 2 n_act = 138 at t4) and the KF both run
    in closed loop (fed y_k - S N u_{k-2}) on the same frames. Errors are piston removed (the piston is not
    observable and decorrelates only as a^h, which would dominate the statistics of one chain)."""
    etkf = make(configs, "etkf", members=LG_MEMBERS, driving_noise="ar1")
    kf = make(configs, "kf", driving_noise="ar1")
    plant = etkf.plant
    a = kf.a                      # the configured default; the data below are drawn with it
    assert etkf.model.a == a
    n = plant.geometry.n_actuators
    Sigma = etkf.model.sigma.covariance().numpy()
    L = torch.as_tensor(np.linalg.cholesky(Sigma))
    D = plant.fried.dense()
    dm_slopes = lambda u: plant.wfs.slopes(plant.dm.surface(u))  # noqa: E731   (the physical S N u)
    sq_q, sq_r = math.sqrt(1 - a * a), math.sqrt(plant.noise_variance)
    gen = torch.Generator().manual_seed(20240611)
    randn = lambda *shape: torch.randn(*shape, generator=gen, dtype=F64)  # noqa: E731
    phi_prev = L @ randn(n)
    phi = a * phi_prev + sq_q * (L @ randn(n))
    hist = {"etkf": [etkf.zeros_command()] * 2, "kf": [kf.zeros_command()] * 2}
    err = {"etkf": 0.0, "kf": 0.0}
    spread, count = 0.0, 0
    for k in range(LG_STEPS):
        y = D @ phi_prev + sq_r * randn(D.shape[0])
        for name, ctrl in (("etkf", etkf), ("kf", kf)):
            u = ctrl.step(y - dm_slopes(hist[name][0]))
            hist[name] = [hist[name][1], u]
        phi_prev, phi = phi, a * phi + sq_q * (L @ randn(n))
        if k >= LG_BURN:
            for name, ctrl in (("etkf", etkf), ("kf", kf)):
                e = phi - ctrl.prediction()
                e = e - e.mean()
                err[name] += float(e @ e)
            Xp = etkf.forecast.X[:n] - etkf.forecast.X[:n].mean(dim=1, keepdim=True)
            Xp = Xp - Xp.mean(dim=0, keepdim=True)
            spread += float(Xp.square().sum()) / (LG_MEMBERS - 1)
            count += 1
    P = kf.P.numpy()
    Pi = np.eye(n) - 1.0 / n
    theory = float(np.trace(Pi @ (a * a * P + (1 - a * a) * Sigma) @ Pi))
    return {"etkf": err["etkf"] / count, "kf": err["kf"] / count, "spread": spread / count, "theory": theory}


def test_large_ensemble_matches_the_kalman_filter(lg_run):
    # sanity of the synthetic data: the KF's error is its stationary prediction covariance (one chain: ~5 %)
    assert abs(lg_run["kf"] / lg_run["theory"] - 1) < 0.15, lg_run
    assert abs(lg_run["etkf"] / lg_run["kf"] - 1) < 0.10, lg_run


def test_ensemble_spread_is_consistent_with_its_error(lg_run):
    ratio = lg_run["spread"] / lg_run["etkf"]
    assert 0.7 <= ratio <= 1.4, lg_run


# ---------------------------------------------------------------------------------------------------- 7. divergence


@pytest.mark.parametrize("name", ["etkf", "letkf"])
def test_no_noise_localisation_diverges_with_a_logger(configs, name):
    ctrl = make(configs, name, SYS_8M, members=16, noise_localisation=False)
    with pytest.raises(DivergenceError, match=r"divergence_ratio|non-finite|diverged"):
        run_loop(configs.system_of(ctrl), ctrl, 300, seed=0, log_interval=20, logger=_Log())
    assert ctrl.k <= 300


def test_no_noise_localisation_diverges_without_a_logger(configs):
    """The ETKF documents its divergence checks as done at each log interval of the loop; run_loop without a
    logger must stop this diverging filter too (its residual reaches ~1e32 rad^2 by frame 400, still finite)."""
    ctrl = make(configs, "etkf", SYS_8M, members=16, noise_localisation=False)
    with pytest.raises(DivergenceError, match=r"divergence_ratio|non-finite|diverged"):
        run_loop(configs.system_of(ctrl), ctrl, 300, seed=0, log_interval=20)


def test_spread_collapse_is_detected(configs):
    ctrl = make(configs, "etkf", SYS_8M, members=16, collapse_ratio=0.999)
    with pytest.raises(DivergenceError, match=r"collapsed.*inflation"):
        run_loop(configs.system_of(ctrl), ctrl, 100, seed=0, log_interval=20, logger=_Log())


def test_non_finite_ensemble_is_detected(configs):
    ctrl = make(configs, "etkf", members=8)
    assert set(ctrl.scalars()) >= {"spread", "innovation_ratio"}
    ctrl.forecast.X[3, 2] = float("nan")
    with pytest.raises(DivergenceError, match="non-finite"):
        ctrl.scalars()


@pytest.mark.parametrize("model, bound", [("ar1", 0.2), ("frozen_flow", 0.6)])
def test_normal_run_does_not_raise(configs, model, bound):
    """Both models: no false divergence alarm, and the loop corrects (frozen_flow's small driving noise makes a
    16-member global ETKF converge more slowly: residual about 0.4 of open loop over frames 100-200, 0.21 for ar1)."""
    a = {"ar1": 0.995, "frozen_flow": 0.999}[model]
    ctrl = make(configs, "etkf", SYS_8M, members=16, collapse_ratio=1e-9, driving_noise=model, ar1=a)
    log = _Log()
    result = run_loop(configs.system_of(ctrl), ctrl, 200, seed=0, log_interval=20, logger=log)
    assert len(log.scalars) == 10
    assert all(math.isfinite(v["spread"]) and v["spread"] > 0 and v["innovation_ratio"] < 100
               for _, v in log.scalars)
    assert float(result.sigma2[100:].mean()) < bound * float(result.open_loop[100:].mean())


# ---------------------------------------------------------------------------------------------------- 8. config


@pytest.mark.parametrize("name, over, field", [
    ("etkf", {"members": 1}, "controller.members"),
    ("letkf", {"members": 1}, "controller.members"),
    ("etkf", {"inflation": 0.5}, "controller.inflation"),
    ("letkf", {"piston": "foo"}, "controller.piston"),
    ("letkf", {"domains_per_side": 0}, "controller.domains_per_side"),
    ("letkf", {"margin": -1}, "controller.margin"),
    ("letkf", {"min_actuators": 0}, "controller.min_actuators"),
    ("letkf", {"piston_in_loop": "maybe"}, "controller.piston_in_loop"),
    ("letkf", {"taper": 0.0}, "controller.taper"),
    ("etkf", {"sampler": "svd"}, "model.sampler"),
    ("etkf", {"noise_localisation": "maybe"}, "controller.noise_localisation"),
    ("etkf", {"collapse_ratio": 1.0}, "controller.collapse_ratio"),
    ("etkf", {"divergence_ratio": 1.0}, "controller.divergence_ratio"),
    ("etkf", {"ar1": 1.0}, "model.ar1"),
    ("etkf", {"domains_per_side": 2}, "controller.domains_per_side"),       # an LETKF field on the ETKF
])
def test_config_errors_name_the_field(configs, name, over, field):
    with pytest.raises(ConfigError, match=rf"^{field}\b"):
        make(configs, name, **over)


@pytest.mark.parametrize("name", ["etkf", "letkf"])
def test_zero_noise_and_zero_model_noise_is_a_config_error(configs, name):
    tel = SYS_T4 + ("wfs.noise_variance=0.0",)
    with pytest.raises(ConfigError, match=r"wfs\.noise_variance"):
        make(configs, name, tel, model_noise=0.0)
    # model noise alone makes R positive
    ctrl = make(configs, name, tel, model_noise=0.1)
    assert torch.allclose(ctrl.r_inv, torch.full_like(ctrl.r_inv, 10.0))


# ---------------------------------------------------------------------------------------------------- 9. GPU


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("blocks", [2, 1])
def test_letkf_update_cuda_equals_cpu(configs, blocks):
    kw = dict(piston="remove", members=24, noise_localisation=localised(blocks))
    cpu = make(configs, "letkf", SYS_8M, **kw)
    gpu_tel = SYS_8M + ("sim.device=cuda",)
    gpu = make(configs, "letkf", gpu_tel, **kw)
    assert gpu.plant.device.type == "cuda"
    rows, HX, y = _random_inputs(cpu.plant, 24, 7, blocks)
    out_cpu = update(cpu, rows, HX, y)
    out_gpu = update(gpu, rows.cuda(), HX.cuda(), y.cuda()).cpu()
    torch.testing.assert_close(out_gpu, out_cpu, rtol=0, atol=1e-8)


def test_letkf_float32_closed_loop_stays_stable(tmp_path):
    """float32 end to end: the piston least squares must not invert the global-piston null space."""
    built = build_run(load_run(tmp_path, ["controller=letkf", "controller.members=32", "sim.dtype=float32",
                                          "sim.steps=300", "sim.burn_in=100"]))
    result = run_loop(built.system, built.controller, 300, log_interval=50)
    assert float(result.sigma2[100:].double().mean()) < 1.0
