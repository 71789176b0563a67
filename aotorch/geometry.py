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

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Geometry:
    """Static geometry of a zonal SCAO system (numpy, built once; modules move what they need to the device).

    Attributes:
        diameter: telescope diameter D (m).
        n_subaps: subapertures per side of the Shack-Hartmann.
        pixels_per_subap: phase pixels per subaperture side.
        threshold: minimum illuminated fraction of a valid subaperture.
        pupil: [n_pix, n_pix] bool, pixel centres inside the circular pupil.
        subap_fraction: [n_subaps, n_subaps] illuminated fraction of each subaperture.
        valid_subaps: [n_subaps, n_subaps] bool.
        valid_actuators: [n_subaps+1, n_subaps+1] bool, corners of valid subapertures (Fried geometry).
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
    """Circular unobstructed pupil, valid subapertures (illuminated fraction >= threshold), Fried actuators."""
    n_pix = n_subaps * pixels_per_subap
    c = (np.arange(n_pix) + 0.5 - n_pix / 2) / (n_pix / 2)
    pupil = (c[None, :] ** 2 + c[:, None] ** 2) <= 1.0
    fraction = illuminated_fraction(n_subaps)
    valid = fraction >= transmission_threshold
    act = np.zeros((n_subaps + 1, n_subaps + 1), dtype=bool)
    for dr in (0, 1):
        for dc in (0, 1):
            act[dr:dr + n_subaps, dc:dc + n_subaps] |= valid
    return Geometry(float(diameter), int(n_subaps), int(pixels_per_subap), float(transmission_threshold),
                    pupil, fraction, valid, act)
