"""controller=lrkf, the layered KF with P = C_k - G G^T, against independent truths: the layered KF (itself the
dense textbook filter, test_layered), the optimal rank-r truncation (numpy's SVD), the frames a cell crosses the
pupil (the chord of the actuator grid)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from test_layered import DT, _Identity, prior, small_case

from aotorch.controllers.lowrank import LowRankKF
from aotorch.estimation.layered import LayeredModel
from aotorch.geometry import build_geometry
from aotorch.schema import ConfigError

F64 = torch.float64


def _pair(extra=()):
    kf = small_case(None, controller="kf", extra=extra).controller
    lr = small_case(None, controller="lrkf", extra=("controller.rank=100000", *extra)).controller
    assert isinstance(lr, LowRankKF)
    kf.pol, lr.pol = _Identity(), _Identity()
    return kf, lr


@pytest.mark.parametrize("frames, extra", [(20, ("model.boiling=0.01",)), (60, ())])
def test_the_untruncated_low_rank_kf_is_the_layered_kf(frames, extra):
    """With r above every frame's rank (nothing truncated) the law is the layered KF: P = C_k - G G^T and x equal
    its P and x to rounding on every cell, over 20 frames without a whole-cell move (boiling 0.01: (1 - b)(C_k -
    G G^T) + b C_0) and over 60 frames with 3 moves (C_k carried by the moves, G by the mean's forecast)."""
    kf, lr = _pair(extra)
    gen = torch.Generator().manual_seed(5)
    moves = 0
    for _ in range(frames):
        y = 3.0 * torch.randn(kf.p, generator=gen, dtype=F64)
        moves += len(kf.model.plan())
        kf.step(y)
        lr.step(y)
    assert moves == (0 if frames == 20 else 3)
    torch.testing.assert_close(lr.x, kf.x, rtol=1e-9, atol=1e-9 * float(kf.x.abs().max()))
    torch.testing.assert_close(lr.covariance(), kf.P, rtol=1e-9, atol=1e-9 * float(kf.P.abs().max()))


def test_the_truncation_keeps_the_best_rank_r_correction_and_stays_above_the_posterior():
    """G <- G^a E_r: Omega^1/2 G G^T Omega^1/2 is the best rank-r approximation of Omega^1/2 G^a G^a^T Omega^1/2
    (Eckart-Young: numpy's SVD of Omega^1/2 G^a), and C_k - G G^T - (C_k - G^a G^a^T) is positive semidefinite."""
    lr = small_case(None, controller="lrkf", extra=("controller.rank=12",)).controller
    lr.pol = _Identity()
    gen = torch.Generator().manual_seed(2)
    for _ in range(30):
        lr.step(3.0 * torch.randn(lr.p, generator=gen, dtype=F64))
    y = 3.0 * torch.randn(lr.p, generator=gen, dtype=F64)
    x0 = lr.x.clone()
    U = lr.kalman_update(lr.rows(), y)
    Ga, xa = torch.cat([lr.G, U.T], 1).numpy(), lr.x
    omega = 1.0 + lr.model.dwell()
    lr.x = x0
    lr.analysis(y)
    assert lr.G.shape == (lr.model.n_state, 12)
    u, s, _ = np.linalg.svd(np.sqrt(omega)[:, None] * Ga, full_matrices=False)
    best = (u[:, :12] * s[:12] ** 2) @ u[:, :12].T
    w = np.sqrt(omega)[:, None] * lr.G.numpy()
    np.testing.assert_allclose(w @ w.T, best, atol=1e-9 * np.abs(best).max())
    gap = np.linalg.eigvalsh(Ga @ Ga.T - lr.G.numpy() @ lr.G.numpy().T)
    assert gap.min() > -1e-9 * gap.max()
    torch.testing.assert_close(lr.x, xa)


def test_dwell_is_the_chord_of_the_pupil_ahead_of_each_cell():
    """One layer moving along +x at 7.5 m/s (0.03 cells per frame on the actuator-pitch grid, 8 m): a cell on
    the pupil's middle row at column c spends (c_max + 1/2 - c) / 0.03 frames at the pupil's actuators (c_max the
    row's last valid actuator), the whole chord upwind of the pupil, none downwind; within one sample (33
    frames)."""
    geom = build_geometry(8.0, 16, 10, 0.5)
    model = LayeredModel(geom, prior((7.5,), (0.0,), (1.0,)), 1, 4, 0.0, "cpu", F64)
    s = 7.5 * DT / geom.pitch
    rc = geom.actuator_rc
    mid = geom.n_subaps // 2
    cols = rc[rc[:, 0] == mid, 1]
    lo, hi = cols.min(), cols.max()
    N, M = model.side, model.margin
    dwell = model.dwell().reshape(N, N)[mid + M]                    # the middle row's cells, column c = j - M
    c = np.arange(N) - M
    truth = np.clip(hi + 0.5 - np.maximum(c, lo - 0.5), 0.0, None) / s
    assert np.abs(dwell - truth).max() <= 33 + 1
    assert dwell[c > hi + 1].max() == 0 and dwell[c < lo - 1].min() >= (hi - lo + 1) / s - 34


def test_lrkf_needs_the_layered_model(cache_dir):
    from conftest import load_run
    with pytest.raises(ConfigError, match=r"^model: controller=lrkf runs on the layered state"):
        load_run(cache_dir, ["controller=lrkf"])


def test_memory_estimate_of_the_lrkf_has_no_n_by_n_matrix(cache_dir):
    """controller=lrkf is estimated as the law that runs: G^a [n, r + n_act] and the prior's L blocks [N^2, N^2],
    not the layered KF's 3 n^2 (8 m, oversample 1: n = 1875)."""
    from conftest import load_run

    from aotorch.memory import run_estimate
    run = load_run(cache_dir, ["controller=lrkf", "model=layered", "model.oversample=1", "sim.steps=2"])
    parts = {field: size for field, _, size in run_estimate(run)}
    assert "controller.rank" in parts and "model.oversample" not in parts
    assert parts["controller.rank"] < 3 * 8 * 1875 ** 2 / 2
