"""Geometry counts, the Fried model D, the geometric Shack-Hartmann and the DM against exact truths."""

import numpy as np
import pytest
import torch

from aotorch.dm import DeformableMirror
from aotorch.geometry import build_geometry
from aotorch.wfs import FriedModel, ShackHartmann


@pytest.mark.parametrize("diameter, ns, thr, subaps, acts, n_pix", [
    (8, 16, 0.5, 208, 241, 160), (16, 32, 0.5, 812, 877, 320), (40, 80, 0.6, 5016, 5177, 800)])
def test_preset_counts(diameter, ns, thr, subaps, acts, n_pix):
    g = build_geometry(diameter, ns, 10, thr)
    assert (g.n_valid_subaps, g.n_actuators, g.n_pix) == (subaps, acts, n_pix)
    assert (g.n_state, g.n_slopes) == (2 * acts, 2 * subaps)


def test_actuators_are_fried_corners():
    g = build_geometry(8, 16, 10, 0.5)
    grid = g.actuator_index_grid
    for r, c in g.subap_rc:
        assert min(grid[r, c], grid[r, c + 1], grid[r + 1, c], grid[r + 1, c + 1]) >= 0
    # every valid actuator touches at least one valid subaperture
    v = g.valid_subaps
    touched = np.zeros_like(g.valid_actuators)
    for dr in (0, 1):
        for dc in (0, 1):
            touched[dr:dr + v.shape[0], dc:dc + v.shape[1]] |= v
    assert (touched == g.valid_actuators).all()


@pytest.fixture(scope="module")
def g8():
    return build_geometry(8, 16, 10, 0.5)


def test_fried_piston_waffle_tilt(g8):
    D = FriedModel(g8).dense()
    rc = torch.as_tensor(g8.actuator_rc, dtype=torch.float64)
    xy = torch.as_tensor(g8.actuator_xy)
    assert D.shape == (416, 241)
    assert torch.allclose(D @ torch.ones(241, dtype=torch.float64), torch.zeros(416, dtype=torch.float64))
    waffle = (-1.0) ** (rc[:, 0] + rc[:, 1])
    assert (D @ waffle).abs().max() < 1e-12
    a, b = 0.7, -1.3
    s = D @ (a * xy[:, 0] + b * xy[:, 1])
    d = g8.pitch
    assert torch.allclose(s[:208], torch.full((208,), a * d, dtype=torch.float64))
    assert torch.allclose(s[208:], torch.full((208,), b * d, dtype=torch.float64))
    # the nullspace of D is exactly {piston, waffle}
    assert int((torch.linalg.svdvals(D) < 1e-9).sum()) == 2


def test_fried_apply_batches_like_dense(g8):
    f = FriedModel(g8)
    X = torch.randn(241, 7, dtype=torch.float64)
    assert torch.allclose(f.apply(X), f.dense() @ X)


def test_geometric_slopes_of_tilt_and_piston(g8):
    wfs = ShackHartmann(g8)
    n = g8.n_pix
    x = (torch.arange(n, dtype=torch.float64) + 0.5 - n / 2) * g8.pixel_scale
    X, Y = x[None, :].expand(n, n), x[:, None].expand(n, n)
    s = wfs.slopes(torch.stack([2.0 * X - 0.5 * Y, torch.full((n, n), 3.0, dtype=torch.float64)]))
    d = g8.pitch
    assert torch.allclose(s[0, :208], torch.full((208,), 2.0 * d, dtype=torch.float64))
    assert torch.allclose(s[0, 208:], torch.full((208,), -0.5 * d, dtype=torch.float64))
    assert s[1].abs().max() < 1e-12


def test_dm_coupling_and_separability(g8):
    dm = DeformableMirror(g8, coupling=0.3)
    ma = dm.influence_at_actuators()
    grid = g8.actuator_index_grid
    r, c = 8, 8
    i, j, k = grid[r, c], grid[r, c + 1], grid[r + 1, c + 1]
    assert ma[i, i] == pytest.approx(1.0) and ma[i, j] == pytest.approx(0.3) and ma[i, k] == pytest.approx(0.09)
    # the surface of one poke is the 2-D Gaussian, value 0.3 one pitch away, evaluated at pixel centres
    u = torch.zeros(241, dtype=torch.float64)
    u[i] = 1.0
    surf = dm.surface(u)
    ps = g8.pixel_scale
    x_pix = (torch.arange(g8.n_pix, dtype=torch.float64) + 0.5 - g8.n_pix / 2) * ps
    xa, ya = (c - 8) * g8.pitch, (r - 8) * g8.pitch
    expect = 0.3 ** (((x_pix[None, :] - xa) ** 2 + (x_pix[:, None] - ya) ** 2) / g8.pitch ** 2)
    assert torch.allclose(surf, expect)
    # fit_matrix interpolates: surface at actuator positions equals the target phase
    phi = torch.randn(241, dtype=torch.float64)
    assert torch.allclose(ma @ (dm.fit_matrix() @ phi), phi, atol=1e-10)


def test_interaction_matrix_is_wfs_of_dm(g8):
    wfs, dm = ShackHartmann(g8), DeformableMirror(g8)
    m_int = dm.interaction_matrix(wfs, chunk=50)
    u = torch.randn(241, dtype=torch.float64)
    assert torch.allclose(m_int @ u, wfs.slopes(dm.surface(u)), atol=1e-10)


@pytest.mark.parametrize("diameter, n_subaps, threshold", [(8.0, 16, 0.5), (16.0, 32, 0.5)])
def test_fried_csr_product_is_the_corner_formula(diameter, n_subaps, threshold):
    """D phi (sparse CSR) equals the Fried differences of the four corners, written here from the docstring."""
    g = build_geometry(diameter, n_subaps, 10, threshold)
    fried = FriedModel(g)
    phi = torch.randn(g.n_actuators, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    grid = g.actuator_index_grid
    r, c = g.subap_rc[:, 0], g.subap_rc[:, 1]
    a, b, cc, e = (phi[torch.as_tensor(grid[r + i, c + j])] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    ref = torch.cat([0.5 * ((b + e) - (a + cc)), 0.5 * ((cc + e) - (a + b))])
    torch.testing.assert_close(fried.apply(phi), ref, rtol=0, atol=1e-14)
    torch.testing.assert_close(fried.apply(phi[:, 0]), ref[:, 0], rtol=0, atol=1e-14)
    torch.testing.assert_close(fried.dense() @ phi, ref, rtol=0, atol=1e-14)


@pytest.mark.parametrize("model", ["fried", "gradient"])
def test_pol_slopes_of_the_dm_are_those_of_its_surface(model):
    """Plant.dm_slopes (for the Fried WFS: the surface at the corners only, two small products) equals the WFS
    slopes of the full DM surface, and M_int u."""
    from aotorch.config import compose, parse_config
    from aotorch.run import build_system

    plant = build_system(parse_config(compose([f"wfs.model={model}", "sim.cache_dir=null"]))).plant
    u = torch.randn(plant.geometry.n_actuators, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    ref = plant.wfs.slopes(plant.dm.surface(u))
    torch.testing.assert_close(plant.dm_slopes(u), ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(plant.interaction_matrix @ u, ref, rtol=0, atol=1e-12)
    # column by column: each actuator poked through the full DM surface and the WFS
    torch.testing.assert_close(plant.interaction_matrix, plant.dm.interaction_matrix(plant.wfs), rtol=0,
                               atol=1e-12)


@pytest.mark.parametrize("telescope", [["telescope.name=t4", "telescope.diameter=4.0", "telescope.n_subaps=8"],
                                       ["telescope=8m"]])
def test_lattice_minimum_variance_fit_equals_the_direct_sum(tmp_path, telescope):
    """The lattice evaluation (separable Gram, Sigma_pa as crops of one covariance table) and the direct chunked
    sums give one F: they differ by the direct sum's tabulated B_VK (relative error < 1e-6)."""
    from conftest import load_run

    from aotorch.run import build_system

    dm = build_system(load_run(tmp_path, telescope)).plant.dm
    direct = dm.minimum_variance_fit(25.0, method="direct")
    lattice = dm.minimum_variance_fit(25.0, method="lattice")
    assert float((direct - lattice).abs().max() / direct.abs().max()) < 1e-6
    assert dm.fit_method() == "direct" and dm.fit_flop("lattice") < dm.fit_flop("direct")
