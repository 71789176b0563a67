"""aotorch.rng.NormalStream and the samplers' use of it: the numbers of a serial torch.randn caller, bit for bit,
whether or not a block was drawn ahead on the worker thread, and the pruned circulant FFT against numpy's fft2."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import build_run, load_run

from aotorch.geometry import build_geometry
from aotorch.linalg import get_workers, set_workers
from aotorch.rng import NormalStream
from aotorch.samplers import CirculantSampler
from aotorch.turbulence_model import von_karman_fn

F32, F64, C64 = torch.float32, torch.float64, torch.complex64


def serial(seed, requests):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=g, dtype=dtype) for shape, dtype in requests]


def test_blocks_drawn_ahead_are_the_serial_ones():
    g = torch.Generator().manual_seed(5)
    s = NormalStream(g)
    out = []
    for _ in range(4):
        before = g.get_state()
        s.prefetch((3, 50), C64)
        s.prefetch((3, 50), C64)                 # already pending: nothing more is drawn
        s._pending[3].result()
        assert not torch.equal(g.get_state(), before)        # the block really was drawn ahead
        out.append(s.randn((3, 50), C64))
    assert s.served == 4
    for a, b in zip(out, serial(5, [((3, 50), C64)] * 4)):
        assert torch.equal(a, b)


def test_other_requests_put_the_generator_back():
    """A request of another shape or dtype, a reseed or a state query while a block is pending sees the serial
    stream: the block is dropped and the generator restored."""
    s = NormalStream(torch.Generator().manual_seed(7))
    s.prefetch((4, 4), C64)
    a = s.randn((9,), F64)                       # not the pending block
    s.prefetch((5,), F32)
    b = s.randn((5,), F32)                       # served
    s.prefetch((2, 3), F64)
    c = s.randn((2, 3), F32)                     # same shape, other dtype
    assert s.served == 1
    ref = serial(7, [((9,), F64), ((5,), F32), ((2, 3), F32)])
    for x, y in zip((a, b, c), ref):
        assert torch.equal(x, y)
    g = torch.Generator().manual_seed(7)
    for shape, dtype in [((9,), F64), ((5,), F32), ((2, 3), F32)]:
        torch.randn(shape, generator=g, dtype=dtype)
    s.prefetch((6,), F64)
    assert torch.equal(s.get_state(), g.get_state())
    s.prefetch((6,), F64)
    s.manual_seed(7)
    assert torch.equal(s.randn((9,), F64), ref[0])
    s.cancel()


def test_disabled_and_failed_prefetch_draw_nothing_ahead():
    g = torch.Generator().manual_seed(3)
    s = NormalStream(g)
    s.enabled = False
    before = g.get_state()
    s.prefetch((100,), F64)
    assert s._pending is None and torch.equal(g.get_state(), before)
    s.enabled = True
    s.prefetch((2,), torch.int64)                # randn cannot draw integers: the worker fails
    assert torch.equal(s.randn((8,), F64), serial(3, [((8,), F64)])[0])
    s.prefetch((2,), torch.int64)
    with pytest.raises(RuntimeError):
        s.randn((2,), torch.int64)               # the error reaches the request it belongs to


@pytest.fixture(scope="module")
def geom8():
    return build_geometry(8.0, 16, 10, 0.5)


@pytest.mark.parametrize("method", ["fft", "cholesky"])
def test_sampler_draws_the_same_with_a_stream(geom8, method):
    sampler = CirculantSampler(geom8, von_karman_fn(0.525, 25.0), 25.0, "cpu", F64, method)
    plain = torch.Generator().manual_seed(11)
    s = NormalStream(torch.Generator().manual_seed(11))
    for m in (7, 7, 12, 7):
        sampler.prefetch(7, s)
        a, b = sampler.sample(m, s, 0.3), sampler.sample(m, plain)
        assert torch.equal(a, torch.mul(b, 0.3))              # scale * sample, bit for bit
    assert s.served == 3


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


def test_ensemble_law_identical_with_and_without_prefetch(cache_dir):
    """The 8 m LETKF on the same slopes, its eigh split over 2 workers (9 domains of 128 members: above the law's
    threshold, so the prefetch is on) and with the prefetch disabled: the same commands, bit for bit."""
    run = load_run(cache_dir, ["controller=letkf", "controller.members=128"])
    workers = get_workers()
    set_workers(2)
    try:
        commands = []
        for enabled in (True, False):
            ctrl = build_run(run).controller
            ctrl.normals.enabled = enabled
            gen = torch.Generator().manual_seed(0)
            u = [ctrl.step(torch.randn(ctrl.p, generator=gen, dtype=F64)) for _ in range(6)]
            assert ctrl.normals.served == (6 if enabled else 0)
            commands.append(torch.stack(u))
    finally:
        set_workers(workers)
    assert torch.equal(*commands)


def test_a_forked_child_draws_with_its_own_worker():
    """After fork the parent's worker thread does not exist in the child: the child's prefetch must still run."""
    import multiprocessing as mp
    s = NormalStream(torch.Generator().manual_seed(1))
    s.prefetch((3,), F64)
    s.randn((3,), F64)                           # the parent's worker exists now
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        child = pool.apply_async(_draw_in_child).get(timeout=60)
    assert torch.equal(child, serial(2, [((5,), F64)])[0])


def _draw_in_child():
    s = NormalStream(torch.Generator().manual_seed(2))
    s.prefetch((5,), F64)
    return s.randn((5,), F64)


def test_a_child_forked_while_a_block_is_drawn_ahead_gets_the_serial_numbers():
    """Forked while the parent's worker draws a block: that worker does not exist in the child, whose stream must
    neither wait for it for ever (it did) nor lose the block's numbers."""
    import multiprocessing as mp
    global _FORKED_STREAM, _FORKED_GENERATOR
    s = _FORKED_STREAM = NormalStream(torch.Generator().manual_seed(4))
    _FORKED_GENERATOR = s.generator
    s.prefetch(BIG, F32)                         # ~70 ms of drawing: the pool's fork lands while it runs
    with mp.get_context("fork").Pool(1) as pool:
        child, pending, replaced = pool.apply_async(_draw_after_fork).get(timeout=60)
    assert not pending and replaced
    expected = serial(4, [(BIG, F32), ((3,), F64)])
    assert torch.equal(child[0], expected[0]) and torch.equal(child[1], expected[1])
    assert torch.equal(s.randn(BIG, F32), expected[0])        # the parent still receives its block
    _FORKED_STREAM = _FORKED_GENERATOR = None


BIG = (16_000_000,)
_FORKED_STREAM = _FORKED_GENERATOR = None


def _draw_after_fork():
    s = _FORKED_STREAM                           # the parent's stream, as the fork copied it
    pending, replaced = s._pending is not None, s.generator is not _FORKED_GENERATOR
    return (s.randn(BIG, F32), s.randn((3,), F64)), pending, replaced
