"""Frozen-flow Von Karman layers streamed in constant memory (Assemat et al. 2006).

The theory and the conventions live in :mod:`aotorch.turbulence`, the FFT screens in :mod:`aotorch.screens`;
here the pupil grid is ``n_pix`` x ``n_pix`` pixels of ``pixel_scale`` (m), pixel centres at
``x_i = (i + 0.5 - n_pix / 2) * pixel_scale``, arrays indexed ``[row = y, col = x]``.
"""

from __future__ import annotations

import functools
import math
from typing import Mapping

import numpy as np
import torch

from .arguments import ArgumentError, integer, positive
from .screens import BATCH_ELEMENTS, fft_size, periodic_screens
from .turbulence import LayerProfile, TurbulenceSchedule, von_karman_covariance

__all__ = ["FrozenFlowAtmosphere", "atmosphere_bytes"]

# Stored layer side / n_pix.
_OVERSAMPLE = 1.0
# Point spacing / 2^k on the stencil line 1 + 2^k lines behind a new line (k >= 1).
_FAR_SPACING = 2
# Extruded lines whose innovations a layer draws at once.
_NOISE_BLOCK = 32


def _layer_size(n_pix: int, oversample) -> int:
    """Side M of a stored layer: oversample * n_pix, and room for the window plus its bilinear neighbour."""
    if positive("oversample", oversample) < 1:
        raise ArgumentError("oversample", f"must be >= 1, got {oversample!r}")
    return max(math.ceil(oversample * n_pix), n_pix + 2)


def _pixel_velocity(step_px: float, direction_deg: float) -> tuple[float, float]:
    """(row, col) displacement of the pattern per frame (pixels) at wind scale 1."""
    theta = math.radians(direction_deg)
    # cos(90 deg) = 6e-17, not 0: such round-off would make a layer extrude along an axis it never moves on.
    return tuple(0.0 if abs(c) < 1e-12 else step_px * c for c in (math.sin(theta), math.cos(theta)))


def extrusion_stencil(size: int) -> np.ndarray:
    """Stencil (u, v) [s, 2] of a new line of ``size`` pixels: u >= 1 lines back, v along the edge.

    The two nearest lines in full, then lines u = 1 + 2^k (k >= 1, u < size)
    sampled every ``_FAR_SPACING`` * 2^k pixels and at the last pixel: the
    further back, the sparser, so s ~ (2 + 1 / _FAR_SPACING) size points
    still reach the whole stored screen and carry its large scales.
    """
    lines = [np.stack([np.full(size, u), np.arange(size)], axis=1) for u in (1, 2)]
    k = 1
    while 1 + 2**k < size:
        v = np.unique(np.append(np.arange(0, size, _FAR_SPACING * 2**k), size - 1))
        lines.append(np.stack([np.full(v.size, 1 + 2**k), v], axis=1))
        k += 1
    return np.concatenate(lines)


@functools.lru_cache(maxsize=4)
def extrusion_operators(size: int, pixel_scale: float, L0: float):
    r"""Stencil and extrusion matrices of a new line of ``size`` pixels, at r0 = 1 m.

    .. math::
        C_{ZZ} = L L^T,\quad W = L^{-1} C_{ZX}\ [s, M],\quad
        A^T = L^{-T} W\ [s, M],\quad
        B = \mathrm{chol}(C_{XX} - W^T W)\ [M, M]

    i.e. A = C_XZ C_ZZ^{-1} and B B^T = C_XX - A C_ZX, for X the new line
    (u = 0, v = 0..M-1) and Z the stencil of :func:`extrusion_stencil`.
    Every covariance is a lookup in a table of B(pixel_scale * hypot(du, dv))
    over the few line offsets du that occur and all dv, so only about
    (number of stencil lines)^2 / 2 x M Bessel functions are evaluated.
    B scales as r0^{-5/6}.

    Returns
    -------
    stencil [s, 2] (int64 numpy), A [M, s] and B [M, M] (float64, CPU).
    """
    stencil = extrusion_stencil(size)
    points = np.concatenate([np.stack([np.zeros(size, dtype=np.int64), np.arange(size)], axis=1), stencil])
    lines, line_of = np.unique(points[:, 0], return_inverse=True)
    offsets, offset_of = np.unique(np.abs(lines[:, None] - lines[None, :]), return_inverse=True)
    offset_of = offset_of.reshape(len(lines), len(lines))
    table = von_karman_covariance(pixel_scale * np.hypot(offsets[:, None], np.arange(size)[None, :]), 1.0, L0)
    v = points[:, 1]
    flat = offset_of[line_of[:, None], line_of[None, :]] * size + np.abs(v[:, None] - v[None, :])
    cov = torch.from_numpy(table.ravel()[flat])
    del flat
    c_xx, c_zx, c_zz = cov[:size, :size], cov[size:, :size], cov[size:, size:]
    chol = torch.linalg.cholesky(c_zz)
    w = torch.linalg.solve_triangular(chol, c_zx, upper=False)
    a_t = torch.linalg.solve_triangular(chol.T, w, upper=True)
    b = torch.linalg.cholesky(c_xx - w.T @ w)
    return stencil, a_t.T, b


def _stencil_flat_indices(stencil: np.ndarray, size: int) -> dict:
    """Flat offsets [s] (int64) of the stencil in a doubled ring, from logical pixel (0, 0), per (axis, toward).

    Logical (i, j) is at flat i * 2 size + j; the stencil of a line added at
    the front is mirrored (front at the end) or transposed (columns).
    """
    u, v = torch.from_numpy(stencil[:, 0]), torch.from_numpy(stencil[:, 1])
    back = {-1: u - 1, 1: size - u}
    return {(axis, toward): (i * 2 * size + j)
            for toward, depth in back.items()
            for axis, (i, j) in ((0, (depth, v)), (1, (v, depth)))}


def atmosphere_bytes(n_pix: int, n_layers: int, dtype: torch.dtype = torch.float32,
                     oversample: float = _OVERSAMPLE, transients: bool = True) -> int:
    r"""Bytes that a :class:`FrozenFlowAtmosphere` allocates, whatever the number of frames.

    .. math::
        \underbrace{L (4 M^2 + n_b M)\,e}_{\text{layers}}
        + \underbrace{(M s + M^2)\,e + 4 \cdot 8 s}_{A,\ B,\ \text{stencils}}
        + \underbrace{8 (M s + M^2)}_{\text{cached float64 } A, B}
        + \max(\text{build}) + \text{frame}

    with M the stored side, s the stencil size, L = ``n_layers``, n_b =
    ``_NOISE_BLOCK`` and e the element size of ``dtype``.  The first two
    terms are the tensors the atmosphere keeps on its device; the others
    (``transients=True``) are host or passing: the float64 CPU copies of A
    and B that the operator cache keeps, the larger of the two build peaks
    (float64, CPU: the covariance lookups and factors of the extrusion
    matrices, or the FFT generator of the initial screens on its
    ``fft_size(2 M)`` grid), and a frame's temporaries.

    Parameters
    ----------
    n_pix : pupil pixels per side.
    n_layers : number of layers.
    dtype : of the layers.
    oversample : as for :class:`FrozenFlowAtmosphere`.
    transients : include the host and passing bytes (False: only the
        tensors kept on the device).

    Returns
    -------
    Estimated bytes, int.
    """
    size = _layer_size(integer("n_pix", n_pix, 1), oversample)
    n_layers = integer("n_layers", n_layers, 1)
    e = torch.empty(0, dtype=dtype).element_size()
    s = len(extrusion_stencil(size))
    kept = n_layers * (4 * size + _NOISE_BLOCK) * size * e + (size * s + size * size) * e + 4 * 8 * s
    if not transients:
        return kept
    cached = 8 * (size * s + size * size)
    # Three int64 index planes and the float64 lookup over (s + M)^2 pairs, then the factors.
    operators = 8 * (4 * (s + size) ** 2 + s * s + 3 * s * size + 3 * size * size)
    grid = fft_size(2 * size)
    pairs = (n_layers + 1) // 2
    batch = min(max(1, BATCH_ELEMENTS // (grid * grid)), pairs)
    # Spectrum and amplitudes, the float64 output, per batch two float64 noise planes and three complex128 ones.
    initial = 8 * grid * grid * (4 + 2 * pairs + batch * (2 + 3 * 2))
    frame = e * (3 * n_pix * n_pix + n_pix + s + 2 * size + _NOISE_BLOCK * size)
    return kept + cached + max(operators, initial) + frame


class _StreamedLayer:
    r"""One infinite layer: a ``size`` x ``size`` screen stored as a doubled ring.

    Logical pixel (i, j) of the stored screen, i, j in [0, size), is global
    layer pixel (base_y + i, base_x + j) and lives at physical
    ``(ring_y + i, ring_x + j)`` of ``screen`` [2 size, 2 size], which holds
    each pixel four times (at +0 / +size on each axis).  Any logical block of
    at most ``size`` pixels per side is then one strided view, and dropping
    the back line to make room for a new front line only moves a ring offset.

    The innovations B b of the next ``_NOISE_BLOCK`` lines are drawn in one
    product, from the layer's own CPU generator.
    """

    def __init__(self, initial: torch.Tensor, base, toward, noise: torch.Generator):
        size = initial.shape[0]
        self.size = size
        self.screen = initial.new_empty(2 * size, 2 * size)
        self.screen[:size, :size] = initial
        self.screen[size:, :size] = initial
        self.screen[:, size:] = self.screen[:, :size]
        self.base = list(base)
        self.ring = [0, 0]
        self.toward = toward
        self.noise = noise
        self.innovations = initial.new_empty(_NOISE_BLOCK, size)
        self.used = _NOISE_BLOCK

    def extrude(self, axis: int, a: torch.Tensor, b: torch.Tensor, stencil: torch.Tensor) -> None:
        r"""Add X = A Z + B b as the new front row (axis 0) or column (axis 1), dropping the back one.

        Parameters
        ----------
        axis : 0 for a row, 1 for a column.
        a : A [M, s]; b: B [M, M] (lower triangular).
        stencil : flat offsets [s] of Z from logical pixel (0, 0) for this axis and sign.
        """
        if self.used == _NOISE_BLOCK:
            # Drawn on the CPU in float64, so that every device extrudes the same lines (to rounding);
            # the copy is queued without waiting for the device.
            white = torch.randn(_NOISE_BLOCK, self.size, generator=self.noise, dtype=torch.float64)
            white = white.to(device=self.screen.device, dtype=self.screen.dtype, non_blocking=True)
            torch.mm(white, b.T, out=self.innovations)
            self.used = 0
        size = self.size
        start = self.ring[0] * 2 * size + self.ring[1]
        line = torch.addmv(self.innovations[self.used], a, torch.take(self.screen.view(-1)[start:], stencil))
        self.used += 1
        if self.toward[axis] < 0:
            self.ring[axis] = (self.ring[axis] - 1) % size
            self.base[axis] -= 1
            slot = self.ring[axis]
        else:
            slot = self.ring[axis]
            self.ring[axis] = (slot + 1) % size
            self.base[axis] += 1
        # Physical lines slot and slot + size, each two copies of the ring shifted by the other axis' offset.
        lines = (self.screen if axis == 0 else self.screen.T)[slot::size].view(2, 2, size)
        lines.copy_(torch.roll(line, self.ring[1 - axis]))

    def boil(self, z: torch.Tensor, b: float) -> None:
        """S <- sqrt(1 - b) S + sqrt(b) z for the logical screen S and a fresh screen z [size, size] (logical
        pixel (i, j) is physical ((ring_y + i) mod size, (ring_x + j) mod size) of the base block: z is rolled so)."""
        size = self.size
        block = self.screen[:size, :size]
        block.mul_(math.sqrt(1.0 - b)).add_(torch.roll(z, (self.ring[0], self.ring[1]), (0, 1)), alpha=math.sqrt(b))
        self.screen[size:, :size] = block
        self.screen[:, size:] = self.screen[:, :size]

    def window(self, top: int, left: int, rows: int, cols: int) -> torch.Tensor:
        """View of the global block [top, top + rows) x [left, left + cols), inside the stored screen."""
        i = self.ring[0] + top - self.base[0]
        j = self.ring[1] + left - self.base[1]
        return self.screen[i:i + rows, j:j + cols]


class FrozenFlowAtmosphere:
    r"""Multi-layer Taylor frozen-flow Von Karman turbulence on infinite, streamed layers.

    Each layer l is an endless static Von Karman screen translated by the
    wind (Taylor's hypothesis).  The pupil phase at frame k is

    .. math::
        \phi_k(\mathbf x) = \Big(\frac{r_0(k)}{r_{0,s}}\Big)^{-5/6}
            \sum_l \sqrt{c_l}\; S_l\big(\mathbf x - \mathbf p_l(k)\big),\qquad
        \mathbf p_l(k) = \Delta t \sum_{j<k} \mathbf v_l(j)

    with :math:`c_l` the Cn2 fractions, :math:`S_l` screens drawn at
    :math:`r_{0,s}` = the initial ``r0``, :math:`\mathbf v_l(j) = s(j)\, v_l(\cos\theta_l,
    \sin\theta_l)` (``directions_deg`` measured from +x towards +y; the
    pattern moves along +v), and s(j) the wind scale of frame j, or, where
    the schedule changes the layers one by one, the velocity of layer l in
    its layers of frame j.  The position is the running integral of the
    velocity, so a change of wind never makes the pattern jump; a layer
    that turns extrudes its new lines on the edge it now moves towards,
    conditioned on the stencil stored behind that edge.  Sub-pixel positions are read with
    bilinear interpolation between the four neighbouring pixels.

    Streaming (Assémat, Wilson & Gendron 2006, "Method for simulating
    infinitely long and non stationary phase screens with optimized memory
    storage", Opt. Express 14, 988): each layer stores only an M x M screen,
    ``M = max(ceil(oversample * n_pix), n_pix + 2)`` (the window and its
    bilinear neighbour), whatever the number of frames.  The initial screens
    are FFT + subharmonic screens (Lane et al. 1992, Waves Random Media 2,
    209; Johansson & Gavel 1994, Proc. SPIE 2200, 372) cropped from periodic
    grids of ``fft_size(2 M)`` pixels, all drawn in one call from a CPU
    generator seeded with ``seed``, as :func:`von_karman_screens` draws them.
    Whenever a window would leave its stored screen, a new front row (motion
    along y) or column (along x) of M pixels is extruded and the back one
    dropped, one line at a time (several in a frame for a layer moving more
    than a pixel per frame):

    .. math::
        X = A Z + B b,\qquad A = C_{XZ} C_{ZZ}^{-1}\ [M, s],\qquad
        B B^T = C_{XX} - A C_{ZX}\ [M, M],\qquad b \sim N(0, I_M)

    with X [M] the new line, Z [s] the stored stencil pixels and the C blocks
    the Von Karman covariance (:func:`von_karman_covariance`) between them.
    The stencil (Assémat's shape, :func:`extrusion_stencil`) holds the two
    lines next to the new one in full and, u = 1 + 2^k lines back (k >= 1,
    up to M - 1), one pixel in ``_FAR_SPACING`` * 2^k and the last: s ~ 2.5 M.
    A and B depend only on (pixel scale, M, L0), B scales as
    :math:`r_{0,s}^{-5/6}`: they are computed once per configuration in
    float64 on the CPU and serve every layer, both axes and both signs of
    motion (the stencil is mirrored or transposed instead).  Each layer draws
    its line noise b from its own CPU generator seeded from (seed, layer), in
    float64, ``_NOISE_BLOCK`` lines at a time: frame k depends on the seed
    only (every device gives the same frames to rounding), never on how many
    frames are asked for.

    Non-stationary turbulence: ``schedule`` (:class:`aotorch.turbulence.TurbulenceSchedule`, or a mapping
    with keys at_step, r0, wind_scale, ramp_steps for
    :meth:`~aotorch.turbulence.TurbulenceSchedule.from_mapping`, with the speeds and directions of a per-layer
    change; None: stationary) gives r0(k) and the wind scale s(k), or the layers, of each frame.

    .. note::
        * Extrusion is a Markov approximation: a new line sees the screen
          only through its stencil.  The far stencil lines keep the low
          orders: in the exact stationary covariance of the recursion (8 m
          in 24 and 40 px) the tilt variance is low by 0.25-0.34 %, the
          piston-removed variance by 0.05-0.17 % and the structure function
          within 0.65 % at 1-20 px, against 1-1.2 % of tilt lost and +2.6-4.4 %
          at 10 px without the far lines (12 % lost with one full line).
          Sampled over 24 km at 5 cm (8 m pupil, 6000 frames 4 m apart,
          standard errors from 80 m blocks): piston-removed variance
          1.001 +- 0.010 of the theory's 21.80 rad^2, tilt 1.006 +- 0.016
          of Noll's; structure function at 1/2/5/10/30/60 px 1.001/1.001/
          1.006/1.003/1.001/1.001 across the extruded lines (+- 0.001 to
          0.010) and 0.999/0.999/0.998/0.996/0.990/0.989 along them
          (+- 0.001 to 0.011).  These hold for L0 = 25 m; the stencil reaches
          only M pixels back, so an outer scale much larger than the stored
          screen (Assémat's known limit) leaves more low-order power to the
          Markov chain and is not verified here.
        * Extruded pixels are point samples of the covariance, so the
          structure function at 1-2 pixels is exact there, while the
          initial FFT screen cuts the PSD at Nyquist (-9 % at 1 px) until the
          window has left it (M pixels of travel).  Bilinear interpolation
          low-passes frames read at fractional positions, so the structure
          function at 1-2 pixels is low and fluctuates with the sub-pixel
          phase of the motion.
        * Changing r0 rescales the whole screen (exact, since L0 is fixed);
          the layers' pattern itself is not redrawn.
        * Boiling (``boiling``: b_l per layer, the fraction of its variance
          renewed per frame): after each frame the stored screen of layer l
          becomes :math:`\sqrt{1 - b_l}\, S_l + \sqrt{b_l}\, Z`, Z a fresh
          Von Karman screen of the stored size (cropped from a periodic
          ``fft_size(2 M)`` grid, as the initial screens; two per FFT, from
          the layer's own generator seeded from (seed, layer, 1)): each pixel
          is a stationary AR(1) in time, correlation (1 - b_l)^(j / 2) after j
          frames, with the layer's spatial statistics unchanged, so the
          extrusion that conditions new lines on the stored ones still holds.
          A layer with b_l = 0 is frozen and draws nothing; at b_l > 0 each
          frame costs an FFT of the periodic grid per two frames.
        * Memory is constant in the run length (:func:`atmosphere_bytes`):
          4 M^2 pixels per layer (the doubled ring of
          :class:`_StreamedLayer`), A and B, and float64 build transients
          on the CPU.

    Parameters
    ----------
    n_pix : pupil pixels per side.
    pixel_scale : pixel size (m).
    r0 : initial Fried parameter (m) at 1.654 um.
    L0 : outer scale (m).
    speeds, directions_deg, fractions : the layers (:class:`aotorch.turbulence.LayerProfile`: m/s >= 0,
        degrees, Cn2 fractions >= 0 summing to 1), kept as ``layers``.
    dt : frame period (s).
    seed : random seed of the layers.
    device, dtype : of the layers and of the frames (real floating dtype).
    schedule : None, a TurbulenceSchedule (its initial r0 must be ``r0``) or a mapping, see above.
    oversample : stored layer side / n_pix (>= 1).
    boiling : None (frozen) or b_l in [0, 1) per layer, see the note.
    """

    def __init__(self, n_pix: int, pixel_scale: float, r0: float, L0: float, speeds, directions_deg,
                 fractions, dt: float, seed: int, device="cpu", dtype: torch.dtype = torch.float64,
                 schedule: TurbulenceSchedule | Mapping | None = None, oversample: float = _OVERSAMPLE,
                 boiling=None):
        self.n_pix = integer("n_pix", n_pix, 1)
        self.pixel_scale = positive("pixel_scale", pixel_scale)
        self._r0 = positive("r0", r0)
        self.L0 = positive("L0", L0)
        self.dt = positive("dt", dt)
        self.seed = integer("seed", seed, 0)
        self.size = _layer_size(self.n_pix, oversample)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ArgumentError("dtype", f"must be a real floating torch dtype, got {dtype!r}")
        self.device = torch.device(device)
        self.dtype = dtype

        self.layers = LayerProfile(speeds, directions_deg, fractions)
        if not isinstance(schedule, TurbulenceSchedule):
            schedule = TurbulenceSchedule.from_mapping(self._r0, 0.0, schedule, self.layers)
        if schedule.initial.r0 != self._r0:
            raise ArgumentError("schedule", f"must start at r0 = {self._r0}, got {schedule.initial.r0}")
        for params in (schedule.initial, schedule.final):
            if params.layers is not None and (len(params.layers) != len(self.layers)
                                              or params.layers.fractions != self.layers.fractions):
                raise ArgumentError("schedule", f"must change the speeds and directions of the {len(self.layers)} "
                                                f"layers only (Cn2 fractions {list(self.layers.fractions)}), got "
                                                f"{params.layers}")
        self.schedule = schedule

        boiling = [0.0] * len(self.layers) if boiling is None else [float(b) for b in boiling]
        if len(boiling) != len(self.layers) or any(not 0.0 <= b < 1.0 for b in boiling):
            raise ArgumentError("boiling", f"must be one value in [0, 1) per layer ({len(self.layers)}), got "
                                           f"{boiling}")
        self.boiling = boiling
        self._velocity = [_pixel_velocity(v * self.dt / self.pixel_scale, d)
                          for v, d in zip(self.layers.speeds, self.layers.directions)]
        self._weights = [math.sqrt(c) for c in self.layers.fractions]
        stencil, a, b = extrusion_operators(self.size, self.pixel_scale, self.L0)
        self._a = a.to(device=self.device, dtype=dtype)
        self._b = (b * self._r0 ** (-5.0 / 6.0)).to(device=self.device, dtype=dtype)
        self._stencil = {key: flat.to(self.device) for key, flat in _stencil_flat_indices(stencil, self.size).items()}
        self._build_layers()

    def _build_layers(self) -> None:
        """Initial state: frame 0, the initial screens drawn from ``seed``, the line noise from (seed, layer)."""
        n, size = self.n_pix, self.size
        grid = fft_size(2 * size)
        initial = periodic_screens(len(self._velocity), grid, grid, self.pixel_scale, self._r0, self.L0,
                                           torch.Generator().manual_seed(self.seed))
        self._layers = []
        for l, velocity in enumerate(self._velocity):
            # The window moves along -v over the pattern; it starts at the edge it moves towards.
            toward = [-int(np.sign(c)) for c in velocity]
            base = [0 if t < 0 else n + 1 - size if t > 0 else -((size - n - 1) // 2) for t in toward]
            noise_seed = int(np.random.SeedSequence([self.seed, l]).generate_state(1)[0])
            noise = torch.Generator().manual_seed(noise_seed)
            screen = initial[l, :size, :size].to(device=self.device, dtype=self.dtype)
            self._layers.append(_StreamedLayer(screen, base, toward, noise))
        self._path = 0.0
        # (row, col) pixels of each layer's move that its configured velocity at the wind scale did not make
        # (a per-layer change); +0.0 until then, so that the origins are bit for bit those of -v * path
        self._detour = [[0.0, 0.0] for _ in self._velocity]
        self._boil = [None if b == 0 else
                      torch.Generator().manual_seed(int(np.random.SeedSequence([self.seed, l, 1]).generate_state(1)[0]))
                      for l, b in enumerate(self.boiling)]
        self._boil_next = [None] * len(self.boiling)      # the second screen of the last FFT, per layer
        self._k = 0

    @property
    def r0(self) -> float:
        """Initial Fried parameter (m), the one the layer screens were drawn at."""
        return self._r0

    @property
    def k(self) -> int:
        """Number of frames produced since construction or the last :meth:`reset`."""
        return self._k

    def reset(self) -> None:
        """Return to frame 0: re-seed and rebuild the initial layers, so the frames replay exactly."""
        if self._k > 0:
            self._build_layers()

    def _fresh_screen(self, l: int) -> torch.Tensor:
        """A new Von Karman screen [M, M] at the initial r0 for layer l's boiling (two per periodic FFT)."""
        z = self._boil_next[l]
        if z is None:
            grid = fft_size(2 * self.size)
            pair = periodic_screens(2, grid, grid, self.pixel_scale, self._r0, self.L0, self._boil[l])
            pair = pair[:, :self.size, :self.size].to(device=self.device, dtype=self.dtype)
            z, self._boil_next[l] = pair[0], pair[1]
        else:
            self._boil_next[l] = None
        return z

    def _window_origins(self):
        """Global (row, col) of each layer's window origin at the current position, [layer][2] floats."""
        return [(-vy * self._path - dy, -vx * self._path - dx) for (vy, vx), (dy, dx) in zip(self._velocity,
                                                                                              self._detour)]

    def _extrude_to(self, origins) -> None:
        """Extrude lines until every window, origin to origin + n_pix (inclusive), is stored."""
        n, size = self.n_pix, self.size
        for layer, o in zip(self._layers, origins):
            for axis in (0, 1):
                toward, base = layer.toward[axis], layer.base[axis]
                due = (base - math.floor(o[axis]) if toward < 0 else
                       math.floor(o[axis]) + n - (base + size - 1) if toward > 0 else 0)
                for _ in range(due):
                    layer.extrude(axis, self._a, self._b, self._stencil[axis, toward])

    def step(self) -> torch.Tensor:
        r"""Phase of the current frame, then advance by one frame.

        .. math::
            \phi_k = (r_0(k)/r_{0,s})^{-5/6} \sum_l \sqrt{c_l}\,
                \mathrm{bilinear}(S_l, \mathbf o_l(k))

        where :math:`\mathbf o_l(k) = -\mathbf p_l(k)` (pixels) is the window
        origin on layer l; lines are extruded first where the window needs them.

        Returns
        -------
        phi_k [n_pix, n_pix] (rad) on ``device`` in ``dtype``.
        """
        k, n = self._k, self.n_pix
        origins = self._window_origins()
        self._extrude_to(origins)
        truth = self.schedule.at(k)
        gain = (truth.r0 / self._r0) ** (-5.0 / 6.0)
        phi = torch.zeros(n, n, device=self.device, dtype=self.dtype)
        for layer, weight, (oy, ox) in zip(self._layers, self._weights, origins):
            iy, ix = math.floor(oy), math.floor(ox)
            block = layer.window(iy, ix, n + 1, n + 1)
            along_x = torch.lerp(block[:, :-1], block[:, 1:], ox - ix)
            phi.add_(torch.lerp(along_x[:-1], along_x[1:], oy - iy), alpha=weight * gain)
        for l, b in enumerate(self.boiling):
            if b > 0:
                self._layers[l].boil(self._fresh_screen(l), b)
        self._path += truth.wind_scale
        if truth.layers is not None:                   # each layer at its own velocity of frame k
            for l, (speed, direction) in enumerate(zip(truth.layers.speeds, truth.layers.directions)):
                move = _pixel_velocity(speed * self.dt / self.pixel_scale, direction)
                for axis in (0, 1):
                    self._detour[l][axis] += move[axis] - truth.wind_scale * self._velocity[l][axis]
                    if move[axis] != 0.0:      # the window moves along -v: its new lines enter on that side
                        self._layers[l].toward[axis] = -int(np.sign(move[axis]))
        self._k = k + 1
        return phi
