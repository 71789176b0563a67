"""Standard normal draws of a torch.Generator, the next block optionally drawn ahead on a worker thread.

An ensemble law draws the same block of N(0, 1) numbers every frame (the driving noise V_k ~ N(0, Q): 2.6 M
complex normals per frame at 40 m with m = 197, ~22 ms of serial random-number generation on this project's
CPU). :meth:`NormalStream.prefetch` starts that block on a worker thread, so that it runs beside other work of
the frame (the batched eigendecomposition, itself split over single-threaded workers), and the next
:meth:`NormalStream.randn` of the same (shape, dtype) receives it. Every number still comes from the one
generator in the order a serial caller draws it, so results are bit-identical with and without prefetching:

- a request that matches the block drawn ahead receives it (the generator has already advanced past it);
- any other request (another shape or dtype), a reseed or a state query first waits for the worker and puts
  the generator back in the state it had before the block was drawn ahead, then proceeds in order.

torch releases the GIL inside ``torch.randn`` and the CPU normal generator is serial (no intra-op threads), so
the worker is one busy thread at most. It should overlap single-threaded work only: beside torch's own
2-thread kernels on 2 cores it stalls their busy-waiting threads (measured: the small kernels of a 40 m step
5-10x slower).
"""
from __future__ import annotations

import os
import weakref
from concurrent.futures import Future, ThreadPoolExecutor

import torch


class NormalStream:
    """torch.randn from ``generator``, bit for bit, with one block optionally drawn ahead (:meth:`prefetch`).

    Parameters
    ----------
    generator : the only source of the numbers; nothing else may draw from it while this stream is in use. A
        child forked while a block was being drawn ahead goes on with a new generator in the same state
        (``stream.generator``).
    """

    def __init__(self, generator: torch.Generator):
        self.generator = generator
        self.device = generator.device
        self.enabled = True                # False: prefetch() does nothing (e.g. to time a kernel without it)
        self.served = 0                    # requests answered by a block drawn ahead
        self._pending: tuple[tuple, torch.dtype, torch.Tensor, Future] | None = None   # shape, dtype, state, future
        _STREAMS.add(self)

    def _draw(self, shape: tuple, dtype: torch.dtype) -> torch.Tensor:
        return torch.randn(shape, generator=self.generator, device=self.device, dtype=dtype)

    def prefetch(self, shape, dtype: torch.dtype) -> None:
        """Start drawing the next block of (shape, dtype) on the worker thread (CPU generators only: elsewhere
        draws are asynchronous already and this does nothing); nothing when that block is already pending or
        ``enabled`` is False."""
        shape = tuple(shape)
        if not self.enabled or self.device.type != "cpu":
            return
        if self._pending is not None:
            if self._pending[:2] == (shape, dtype):
                return
            self.cancel()
        state = self.generator.get_state()
        self._pending = (shape, dtype, state, _worker().submit(self._draw, shape, dtype))

    def cancel(self) -> None:
        """Drop the block drawn ahead, if any: wait for the worker, restore the generator to its state before."""
        if self._pending is None:
            return
        _, _, state, future = self._pending
        future.exception()                 # waits; an error of a dropped draw does not matter
        self._pending = None               # (only now: interrupted while waiting, the block is still pending)
        self.generator.set_state(state)

    def randn(self, shape, dtype: torch.dtype) -> torch.Tensor:
        """torch.randn(shape, generator=generator, dtype=dtype), bit for bit: the block drawn ahead if it matches."""
        shape = tuple(shape)
        if self._pending is not None and self._pending[:2] == (shape, dtype):
            block = self._pending[3].result()   # a failed draw raises here and stays pending (cancel restores)
            self._pending = None
            self.served += 1
            return block
        self.cancel()
        return self._draw(shape, dtype)

    def manual_seed(self, seed: int) -> "NormalStream":
        """Reseed the generator (after dropping any block drawn ahead)."""
        self.cancel()
        self.generator.manual_seed(seed)
        return self

    def get_state(self) -> torch.Tensor:
        """The generator's state as a serial caller sees it (nothing drawn ahead)."""
        self.cancel()
        return self.generator.get_state()

    def _forked(self) -> None:
        """In a forked child, whose copy of the parent's worker thread does not exist: drop the block it was
        drawing, and go on with a new generator in the state before it (the old one's lock may be held for ever
        by the thread that is not there)."""
        if self._pending is None:
            return
        state = self._pending[2]
        self._pending = None
        self.generator = torch.Generator(device=self.device)
        self.generator.set_state(state)


_WORKER: ThreadPoolExecutor | None = None
_STREAMS: weakref.WeakSet[NormalStream] = weakref.WeakSet()     # every live stream, for the fork hook


def _worker() -> ThreadPoolExecutor:
    """The one worker thread of every stream of the process (a law built per run in a multirun process adds none)."""
    global _WORKER
    if _WORKER is None:
        _WORKER = ThreadPoolExecutor(1, thread_name_prefix="aotorch-normals")
    return _WORKER


def _forget_worker() -> None:
    """A forked child has none of its parent's threads: it starts its own worker when it needs one, and a block
    the parent's worker was drawing at the fork is dropped (:meth:`NormalStream._forked`)."""
    global _WORKER
    _WORKER = None
    for stream in list(_STREAMS):
        stream._forked()


os.register_at_fork(after_in_child=_forget_worker)


def randn(source: torch.Generator | NormalStream, shape, dtype: torch.dtype, device) -> torch.Tensor:
    """N(0, 1) [shape] from a generator or a :class:`NormalStream` (the same numbers either way)."""
    if isinstance(source, NormalStream):
        return source.randn(shape, dtype)
    return torch.randn(shape, generator=source, device=device, dtype=dtype)
