"""Geometric Shack-Hartmann slopes from the fine phase, and the Fried model matrix D.

Slope vectors are ordered ``[s_x of every valid subaperture, s_y of every valid subaperture]`` (p entries),
each the phase difference across the subaperture in rad (not a gradient: tilt a*x gives a*d).
"""
from __future__ import annotations

import warnings

import numpy as np
import torch

from .arguments import ArgumentError
from .geometry import Geometry

# The Fried stencil: the corners a, b, c, e of a subaperture at (row, col) offsets (0, 0), (0, 1), (1, 0), (1, 1)
# in actuator pitches, and the weights of s_x = ((b + e) - (a + c)) / 2 and s_y = ((c + e) - (a + b)) / 2.
FRIED_CORNERS = ((0, 0), (0, 1), (1, 0), (1, 1))
FRIED_WEIGHTS_X = (-0.5, 0.5, -0.5, 0.5)
FRIED_WEIGHTS_Y = (-0.5, -0.5, 0.5, 0.5)

WFS_MODELS = ("fried", "gradient")


def corner_phase(phase: torch.Tensor, geometry: Geometry) -> torch.Tensor:
    """Phase at every subaperture corner, phase [..., n_pix, n_pix] -> [..., n_subaps+1, n_subaps+1].

    Corners lie on pixel boundaries: the value is the mean of the four pixels sharing the corner, i.e. bilinear
    interpolation of the pixel-centred phase; at the grid border the missing pixels are linearly extrapolated
    (phi_{-1} = 2 phi_0 - phi_1), which keeps tilts exact.
    """
    q, ns = geometry.pixels_per_subap, geometry.n_subaps
    padded = _extrapolate_border(_extrapolate_border(phase, -1), -2)
    idx = torch.arange(ns + 1, device=phase.device) * q           # padded index of the pixel before the corner
    rows = padded[..., idx, :] + padded[..., idx + 1, :]
    return 0.25 * (rows[..., idx] + rows[..., idx + 1])


def _extrapolate_border(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Pad one linearly extrapolated sample at both ends of ``dim``."""
    first = 2 * x.narrow(dim, 0, 1) - x.narrow(dim, 1, 1)
    last = 2 * x.narrow(dim, -1, 1) - x.narrow(dim, -2, 1)
    return torch.cat([first, x, last], dim=dim)


def corner_matrix(geometry: Geometry, device="cpu", dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """C [n_subaps+1, n_pix]: :func:`corner_phase` along one axis, corner_phase(phi) = C phi C^T (the extrapolated
    border included). The DM surface at the corners of commands U on the actuator grid is then
    C (H^T U H) C^T = (C H^T) U (C H^T)^T: two small products (aotorch.system.Plant.dm_slopes)."""
    q, ns = geometry.pixels_per_subap, geometry.n_subaps
    padded = _extrapolate_border(torch.eye(geometry.n_pix, device=device, dtype=dtype), 0)
    idx = torch.arange(ns + 1, device=device) * q                 # padded index of the pixel before the corner
    return 0.5 * (padded[idx] + padded[idx + 1])


class ShackHartmann:
    """Geometric (noise-free) Shack-Hartmann on the fine phase grid, two measurement models:

    - ``fried`` (default, the paper's emulation "a matrix D which calculates difference of the phase at the edges
      of the subapertures"): the fine phase at the four corners a, b, c, e of each subaperture (see
      :func:`corner_phase`) and s_x = ((b + e) - (a + c)) / 2, s_y = ((c + e) - (a + b)) / 2, i.e. the Fried
      model D applied to the true phase at the actuator positions: the zonal state-space model is exact.
    - ``gradient``: the mean phase difference between neighbouring illuminated pixels of the subaperture times
      the pixels across it, s_x = q * sum_pairs (phi[i, j+1] - phi[i, j]) / #pairs (likewise s_y), i.e. the
      average wavefront gradient over the illuminated area; it aliases high spatial frequencies that the zonal
      model does not represent (about 0.3 rad^2 per slope of model error at 8 m).

    Both give the exact difference a*d across a subaperture for a tilt a*x and zero for a piston.

    Parameters
    ----------
    geometry : the system geometry.
    device, dtype : where the weights live.
    model : ``fried`` | ``gradient``.
    """

    def __init__(self, geometry: Geometry, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float64,
                 model: str = "fried"):
        if model not in WFS_MODELS:
            raise ArgumentError("model", f"must be one of {', '.join(WFS_MODELS)}, got {model!r}")
        self.geometry, self.model = geometry, model
        self._fried = FriedModel(geometry, device, dtype)
        ns, q = geometry.n_subaps, geometry.pixels_per_subap
        pup = torch.as_tensor(geometry.pupil, dtype=dtype, device=device).reshape(ns, q, ns, q)
        pair_x = pup[..., 1:] * pup[..., :-1]            # [ns, q, ns, q-1]
        pair_y = pup[:, 1:] * pup[:, :-1]                # [ns, q-1, ns, q]
        count_x = pair_x.sum(dim=(1, 3))      # > 0 on every valid subaperture (build_geometry checks it)
        count_y = pair_y.sum(dim=(1, 3))
        self._wx = pair_x * (q / count_x.clamp(min=1))[:, None, :, None]
        self._wy = pair_y * (q / count_y.clamp(min=1))[:, None, :, None]
        self._act_flat = torch.as_tensor(geometry.actuator_flat, device=device)
        self._valid_flat = torch.as_tensor(np.flatnonzero(geometry.valid_subaps), device=device)

    def actuator_phase(self, phase: torch.Tensor) -> torch.Tensor:
        """The phase at the valid actuator positions (corner values), [..., n_pix, n_pix] -> [..., n_act]."""
        return corner_phase(phase, self.geometry).flatten(-2)[..., self._act_flat]

    def slopes(self, phase: torch.Tensor) -> torch.Tensor:
        """Slopes of ``phase`` [..., n_pix, n_pix] -> [..., p] (rad across each subaperture)."""
        if self.model == "fried":
            corners = self.actuator_phase(phase)                                             # [..., n_act]
            return self._fried.apply(corners.movedim(-1, 0)).movedim(0, -1)
        g = self.geometry
        ns, q = g.n_subaps, g.pixels_per_subap
        ph = phase.reshape(*phase.shape[:-2], ns, q, ns, q)
        sx = ((ph[..., 1:] - ph[..., :-1]) * self._wx).sum(dim=(-3, -1))
        sy = ((ph[..., 1:, :, :] - ph[..., :-1, :, :]) * self._wy).sum(dim=(-3, -1))
        return torch.cat([sx.flatten(-2)[..., self._valid_flat], sy.flatten(-2)[..., self._valid_flat]], dim=-1)


class FriedModel:
    """The Fried-geometry model matrix D acting on the phase at the valid actuators.

    For subaperture (i, j) with corner phases a = phi(i, j), b = phi(i, j+1), c = phi(i+1, j), e = phi(i+1, j+1):
        s_x = ((b + e) - (a + c)) / 2,   s_y = ((c + e) - (a + b)) / 2.
    Piston and waffle ((-1)^(r+c)) give zero slopes; a tilt gives the exact difference across the subaperture.
    Applied as a sparse CSR product (4 entries per row: 4 p multiply-adds instead of p n_act for a dense D;
    cuSPARSE on a GPU); ``dense()`` gives D [p, n_act].
    """

    def __init__(self, geometry: Geometry, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float64):
        self.geometry = geometry
        grid = geometry.actuator_index_grid
        rc = geometry.subap_rc
        r, c = rc[:, 0], rc[:, 1]
        corners = np.stack([grid[r + dr, c + dc] for dr, dc in FRIED_CORNERS], axis=1)               # a, b, c, e
        if (corners < 0).any():
            raise AssertionError("a valid subaperture lacks a Fried corner actuator")
        self.corners = torch.as_tensor(corners, device=device)       # [n_valid_subaps, 4]
        self.device, self.dtype = torch.device(device), dtype
        ns = len(corners)
        rows = np.repeat(np.arange(2 * ns), 4)
        cols = np.concatenate([corners, corners]).reshape(-1)
        # s_x = (b + e - a - c) / 2, s_y = (c + e - a - b) / 2 in the corner order a, b, c, e
        vals = np.concatenate([np.tile(FRIED_WEIGHTS_X, ns), np.tile(FRIED_WEIGHTS_Y, ns)])
        coo = torch.sparse_coo_tensor(torch.as_tensor(np.stack([rows, cols])), torch.as_tensor(vals),
                                      (2 * ns, geometry.n_actuators), check_invariants=False).coalesce()
        with warnings.catch_warnings():          # torch marks CSR "beta"; the product is all that is used
            warnings.simplefilter("ignore", UserWarning)
            self._csr = coo.to(device=device, dtype=dtype).to_sparse_csr()

    @property
    def shape(self) -> tuple[int, int]:
        return (self.geometry.n_slopes, self.geometry.n_actuators)

    def apply(self, phi: torch.Tensor) -> torch.Tensor:
        """D phi for phi [n_act] or [n_act, k] (actuators on the first axis, e.g. an ensemble [n_act, m])
        -> [p] or [p, k]."""
        D = self._csr
        if phi.dtype != self.dtype or phi.device != D.device:
            D = D.to(device=phi.device, dtype=phi.dtype)
        return D @ phi

    def dense(self) -> torch.Tensor:
        """D as a dense [p, n_act] tensor."""
        return self._csr.to_dense()
