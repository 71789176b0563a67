"""The circulant sampler's draws: a scale is applied bit for bit, and the pruned FFT is numpy's fft2 at the
actuators."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from aotorch.estimation.models import von_karman_fn
from aotorch.estimation.samplers import CirculantSampler
from aotorch.geometry import build_geometry

F64 = torch.float64


@pytest.fixture(scope="module")
def geom8():
    return build_geometry(8.0, 16, 10, 0.5)


@pytest.mark.parametrize("method", ["fft", "cholesky"])
def test_a_scaled_draw_is_the_scale_times_the_draw(geom8, method):
    sampler = CirculantSampler(geom8, von_karman_fn(0.525, 25.0), 25.0, "cpu", F64, method)
    scaled, plain = torch.Generator().manual_seed(11), torch.Generator().manual_seed(11)
    for m in (7, 7, 12, 7):
        a, b = sampler.sample(m, scaled, 0.3), sampler.sample(m, plain)
        assert torch.equal(a, torch.mul(b, 0.3))              # scale * sample, bit for bit


def test_pruned_fft_is_fft2_at_the_actuators(geom8):
    """e = FFT2(sqrt(2 lambda / T^2) xi) at the actuators, member 2j = Re e_j, 2j + 1 = Im e_j (numpy's fft2)."""
    sampler = CirculantSampler(geom8, von_karman_fn(0.525, 25.0), 25.0, "cpu", F64, "fft")
    m, T = 9, sampler.T
    z = sampler.sample(m, torch.Generator().manual_seed(2)).numpy()
    xi = torch.randn((m + 1) // 2, T, T, generator=torch.Generator().manual_seed(2), dtype=torch.complex128).numpy()
    e = np.fft.fft2(sampler._sqrt_lam_2.numpy() * xi)
    rc = geom8.actuator_rc
    ref = np.stack([e[:, rc[:, 0], rc[:, 1]].real, e[:, rc[:, 0], rc[:, 1]].imag], axis=-1)   # [h, n, 2]
    ref = ref.transpose(1, 0, 2).reshape(len(rc), -1)[:, :m]
    assert np.abs(z - ref).max() < 1e-12 * np.abs(ref).max()
