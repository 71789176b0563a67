"""Pupil, Shack-Hartmann subapertures and Fried-geometry actuators.

Conventions (used by every module):
- the phase grid has ``n_pix = n_subaps * pixels_per_subap`` pixels per side of size
  ``pixel_scale = diameter / n_pix``; pixel centres sit at ``x_i = (i + 0.5 - n_pix/2) * pixel_scale``;
  arrays are indexed ``[row = y, col = x]``;
- subaperture ``(i, j)`` covers pixel rows ``i*pps .. (i+1)*pps - 1`` and columns ``j*pps ..``;
- actuator ``(r, c)``, ``0 <= r, c <= n_subaps``, sits on the subaperture corner
  ``x = (c - n_subaps/2) * d``, ``y = (r - n_subaps/2) * d`` with ``d = diameter / n_subaps``;
- valid subapertures and valid actuators are listed in row-major order of their grid index.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.ndimage

from .arguments import ArgumentError


@dataclass(frozen=True)
class Geometry:
    """Static geometry of a zonal SCAO system (numpy, built once; modules move what they need to the device).

    Attributes
    ----------
    diameter : telescope diameter D (m).
    n_subaps : subapertures per side of the Shack-Hartmann.
    pixels_per_subap : phase pixels per subaperture side.
    threshold : minimum illuminated fraction of a valid subaperture.
    pupil : [n_pix, n_pix] bool, pixel centres inside the circular pupil.
    subap_fraction : [n_subaps, n_subaps] illuminated fraction of each subaperture.
    valid_subaps : [n_subaps, n_subaps] bool.
    valid_actuators : [n_subaps+1, n_subaps+1] bool, corners of valid subapertures (Fried geometry).
    """

    diameter: float
    n_subaps: int
    pixels_per_subap: int
    threshold: float
    pupil: np.ndarray = field(repr=False)
    subap_fraction: np.ndarray = field(repr=False)
    valid_subaps: np.ndarray = field(repr=False)
    valid_actuators: np.ndarray = field(repr=False)

    @property
    def n_pix(self) -> int:
        return self.n_subaps * self.pixels_per_subap

    @property
    def pixel_scale(self) -> float:
        return self.diameter / self.n_pix

    @property
    def pitch(self) -> float:
        """Actuator pitch = subaperture size d (m)."""
        return self.diameter / self.n_subaps

    @property
    def n_valid_subaps(self) -> int:
        return int(self.valid_subaps.sum())

    @property
    def n_actuators(self) -> int:
        return int(self.valid_actuators.sum())

    @property
    def n_state(self) -> int:
        """n = 2 x actuators: the state [phi_k; phi_{k-1}] on valid actuators."""
        return 2 * self.n_actuators

    @property
    def n_slopes(self) -> int:
        """p = 2 x valid subapertures (x slopes first, then y slopes)."""
        return 2 * self.n_valid_subaps

    @property
    def subap_rc(self) -> np.ndarray:
        """[n_valid_subaps, 2] (row, col) grid index of each valid subaperture."""
        return np.argwhere(self.valid_subaps)

    @property
    def actuator_rc(self) -> np.ndarray:
        """[n_actuators, 2] (row, col) grid index of each valid actuator."""
        return np.argwhere(self.valid_actuators)

    @property
    def actuator_xy(self) -> np.ndarray:
        """[n_actuators, 2] (x, y) actuator positions in metres."""
        rc = self.actuator_rc.astype(float)
        return np.stack([rc[:, 1], rc[:, 0]], axis=1) * self.pitch - self.diameter / 2

    @property
    def actuator_flat(self) -> np.ndarray:
        """[n_actuators] index of each valid actuator in the flattened (n_subaps+1)^2 actuator grid."""
        rc = self.actuator_rc
        return rc[:, 0] * (self.n_subaps + 1) + rc[:, 1]

    @property
    def actuator_index_grid(self) -> np.ndarray:
        """[n_subaps+1, n_subaps+1] int: index of the valid actuator at each corner, -1 where none."""
        grid = -np.ones(self.valid_actuators.shape, dtype=np.int64)
        grid[self.valid_actuators] = np.arange(self.n_actuators)
        return grid


def illuminated_fraction(n_subaps: int, supersample: int = 32) -> np.ndarray:
    """Fraction of each subaperture's area inside the unit-diameter circular pupil.

    fraction_ij = (1/s^2) sum over an s x s grid of sample points of 1[|x| <= D/2], which converges to the
    exact area ratio as s grows; s = 32 reproduces the exact-area counts of the 8, 16 and 40 m presets.
    Returns [n_subaps, n_subaps].
    """
    n = n_subaps * supersample
    c = (np.arange(n) + 0.5 - n / 2) / (n / 2)
    inside = (c[None, :] ** 2 + c[:, None] ** 2) <= 1.0
    return inside.reshape(n_subaps, supersample, n_subaps, supersample).mean(axis=(1, 3))


def build_geometry(diameter: float, n_subaps: int, pixels_per_subap: int = 10,
                   transmission_threshold: float = 0.5) -> Geometry:
    """Circular unobstructed pupil, valid subapertures (illuminated fraction >= threshold), Fried actuators.

    Raises ValueError naming the argument: diameter <= 0, n_subaps < 2, pixels_per_subap < 2, a threshold outside
    (0, 1], no valid subaperture, or a valid subaperture without two neighbouring pupil pixels along x and y
    (too few pixels per subaperture to sample its phase).
    """
    if not (isinstance(diameter, (int, float)) and math.isfinite(diameter) and diameter > 0):
        raise ArgumentError("diameter", f"must be a positive finite number, got {diameter!r}")
    for name, value in (("n_subaps", n_subaps), ("pixels_per_subap", pixels_per_subap)):
        if not isinstance(value, (int, np.integer)) or value < 2:
            raise ArgumentError(name, f"must be an integer >= 2, got {value!r}")
    if not 0.0 < transmission_threshold <= 1.0:
        raise ArgumentError("transmission_threshold", f"must be in (0, 1], got {transmission_threshold!r}")
    n_pix = n_subaps * pixels_per_subap
    c = (np.arange(n_pix) + 0.5 - n_pix / 2) / (n_pix / 2)
    pupil = (c[None, :] ** 2 + c[:, None] ** 2) <= 1.0
    fraction = illuminated_fraction(n_subaps)
    valid = fraction >= transmission_threshold
    act = np.zeros((n_subaps + 1, n_subaps + 1), dtype=bool)
    for dr in (0, 1):
        for dc in (0, 1):
            act[dr:dr + n_subaps, dc:dc + n_subaps] |= valid
    if not valid.any():
        raise ArgumentError("transmission_threshold", f"no subaperture is illuminated to {transmission_threshold} "
                         f"with {n_subaps} subapertures across")
    q = pixels_per_subap
    pup = pupil.reshape(n_subaps, q, n_subaps, q)
    pairs_x = (pup[..., 1:] & pup[..., :-1]).sum(axis=(1, 3))
    pairs_y = (pup[:, 1:] & pup[:, :-1]).sum(axis=(1, 3))
    if ((pairs_x == 0) | (pairs_y == 0))[valid].any():
        raise ArgumentError("pixels_per_subap", f"{q} pixels per subaperture leave a valid subaperture without two "
                         f"neighbouring pupil pixels; use more pixels or a higher transmission_threshold")
    return Geometry(float(diameter), int(n_subaps), int(pixels_per_subap), float(transmission_threshold),
                    pupil, fraction, valid, act)


@dataclass(frozen=True)
class Decomposition:
    """Estimation domains (a partition of the valid actuators) and their observation regions.

    Attributes
    ----------
    domain_of_actuator : [n_act] domain index of each valid actuator (each actuator in exactly one domain).
    actuators : per domain, the sorted valid-actuator indices.
    subaps : per domain, the sorted valid-subaperture indices of its observation region.
    boxes : [B, 2, 2] (row, col) of the lowest and highest actuator of each domain (its bounding box).
    """

    domain_of_actuator: np.ndarray
    actuators: tuple
    subaps: tuple
    boxes: np.ndarray

    @property
    def n_domains(self) -> int:
        return len(self.actuators)

    @property
    def n_max(self) -> int:
        """Largest local state: 2 x actuators of the largest domain."""
        return 2 * max(len(a) for a in self.actuators)

    @property
    def p_max(self) -> int:
        """Largest local observation vector: 2 x subapertures of the largest region."""
        return 2 * max(len(s) for s in self.subaps)

    def padded_indices(self, n_act: int, n_subaps: int, blocks: int = 2, n_max: int | None = None,
                       p_max: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """state_idx [B, blocks n_max/2] into a state of ``blocks`` stacked actuator vectors (x = [phi_k; phi_{k-1}]
        for blocks = 2, phi_{k-1} alone for 1) and obs_idx [B, p_max] into the slopes [s_x; s_y], padded with the
        sentinels blocks * n_act and 2 n_subaps (one past the end); n_max / p_max may be widened (to stack
        several partitions)."""
        width = blocks * ((n_max or self.n_max) // 2)
        state = np.full((self.n_domains, width), blocks * n_act, dtype=np.int64)
        obs = np.full((self.n_domains, p_max or self.p_max), 2 * n_subaps, dtype=np.int64)
        for b, (acts, subs) in enumerate(zip(self.actuators, self.subaps)):
            state[b, :blocks * len(acts)] = np.concatenate([acts + j * n_act for j in range(blocks)])
            obs[b, :2 * len(subs)] = np.concatenate([subs, subs + n_subaps])
        return state, obs


def decompose(geometry: Geometry, domains_per_side: int, margin: int, min_actuators: int = 1,
              shifted: bool = False) -> Decomposition:
    """Square estimation domains on the actuator grid and their observation regions (setup only, numpy).

    - The (n_subaps+1)-actuator side is cut into ``domains_per_side`` blocks of floor((n_subaps+1)/B)
      actuators, the remainder going one each to the blocks nearest the centre (33 = 6+7+7+7+6), so the
      partition is symmetric about the pupil centre where possible; empty blocks are dropped.
      ``shifted``: the boundaries move by half a block (33 = 3+7+7+7+6+3), so that every boundary of the
      unshifted partition runs through the middle of a shifted domain (the paper's second partition).
    - A domain with fewer than ``min_actuators`` actuators is merged into the neighbouring domain it shares the
      most actuator-grid edges with (ties: the smaller one), repeatedly, so that edge slivers of the circular
      pupil do not become tiny, badly observed analyses.
    - Observation region: the valid subapertures within ``margin`` subapertures (Chebyshev distance) of a
      subaperture that has a corner in the domain.
    """
    if domains_per_side < 1:
        raise ArgumentError("domains_per_side", f"must be >= 1, got {domains_per_side}")
    if margin < 0:
        raise ArgumentError("margin", f"must be >= 0, got {margin}")
    na = geometry.n_subaps + 1
    sizes = _block_sizes(na, domains_per_side)
    if shifted:
        sizes = np.concatenate([[sizes[0] // 2], (sizes[:-1] - sizes[:-1] // 2) + sizes[1:] // 2,
                                [sizes[-1] - sizes[-1] // 2]])
        sizes = sizes[sizes > 0]
    blk = np.repeat(np.arange(len(sizes)), sizes)
    rc = geometry.actuator_rc
    label = blk[rc[:, 0]] * len(sizes) + blk[rc[:, 1]]
    grid = geometry.actuator_index_grid
    # actuator-grid edges between valid actuators (4-neighbours), used for merging
    edges = [(grid[:, :-1], grid[:, 1:]), (grid[:-1, :], grid[1:, :])]
    edges = np.concatenate([np.stack([a[(a >= 0) & (b >= 0)], b[(a >= 0) & (b >= 0)]], 1) for a, b in edges])
    while True:
        ids, counts = np.unique(label, return_counts=True)
        small = ids[counts < min_actuators]
        if len(small) == 0 or len(ids) == 1:
            break
        d = small[np.argmin(counts[np.isin(ids, small)])]
        la, lb = label[edges[:, 0]], label[edges[:, 1]]
        other = np.concatenate([lb[la == d], la[lb == d]])
        other = other[other != d]
        if len(other) == 0:
            break
        cand, links = np.unique(other, return_counts=True)
        size = dict(zip(ids, counts))
        best = min(zip(cand, links), key=lambda t: (-t[1], size[t[0]]))[0]
        label[label == d] = best
    ids = np.unique(label)
    domain_of_actuator = np.searchsorted(ids, label)
    ns = geometry.n_subaps
    sub_index = -np.ones((ns, ns), dtype=np.int64)
    sub_index[geometry.valid_subaps] = np.arange(geometry.n_valid_subaps)
    actuators, subaps, boxes = [], [], []
    for b in range(len(ids)):
        acts = np.flatnonzero(domain_of_actuator == b)
        on = np.zeros((na, na), dtype=bool)
        on[rc[acts, 0], rc[acts, 1]] = True
        touch = on[:-1, :-1] | on[1:, :-1] | on[:-1, 1:] | on[1:, 1:]        # subaps with a corner in the domain
        if margin:
            touch = scipy.ndimage.binary_dilation(touch, np.ones((2 * margin + 1, 2 * margin + 1), dtype=bool))
        region = touch & geometry.valid_subaps
        actuators.append(acts)
        subaps.append(np.sort(sub_index[region]))
        boxes.append([rc[acts].min(axis=0), rc[acts].max(axis=0)])
    return Decomposition(domain_of_actuator, tuple(actuators), tuple(subaps), np.array(boxes, dtype=float))


def _block_sizes(n: int, blocks: int) -> np.ndarray:
    base, extra = divmod(n, blocks)
    if base == 0:
        raise ArgumentError("domains_per_side", f"must be <= {n} (actuators per side), got {blocks}")
    sizes = np.full(blocks, base)
    sizes[np.argsort(np.abs(np.arange(blocks) - (blocks - 1) / 2), kind="stable")[:extra]] += 1
    return sizes
