r"""The turbulence: the Von Karman theory and the typed currency every other module speaks.

Conventions (shared by the whole package):

* phase in radians at the science wavelength (1.654 um); ``r0`` (m) is the Fried parameter *at that wavelength*,
  so no chromatic scaling happens anywhere;
* a layer's direction theta (deg) is measured from +x towards +y, and its pattern moves along
  v (cos theta, sin theta); arrays are indexed ``[row = y, col = x]``.

The currency, one type per concept:

* :class:`LayerProfile`: the frozen-flow layers (speeds v_l, directions theta_l, Cn2 fractions f_l), validated
  here and nowhere else;
* :class:`TurbulencePrior`: what a law and a profiler are told at the start (r0, L0, the layers, the frame
  period dt);
* :class:`TurbulenceParams`: the turbulence at one frame (r0, wind scale, WFS noise variance and, where a
  profiler estimates them, the layers): what a profiler tells a law, what the schedule says is true;
* :class:`TurbulenceSchedule`: the truth at frame k (``at(k)``), from ``atmosphere.change``; the atmosphere, the
  loop's WFS noise, the oracle profiler and the logger all read it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import Mapping

import numpy as np
import scipy.integrate
import scipy.special
import torch

from .arguments import ArgumentError, integer, non_negative, positive

__all__ = ["von_karman_psd", "von_karman_covariance", "von_karman_structure_function", "piston_removed_variance",
           "LayerProfile", "TurbulencePrior", "TurbulenceParams", "TurbulenceSchedule", "ramp_progress"]

# (24/5 Gamma(6/5))^{5/6}: the factor linking r0 to the Kolmogorov constant;
# 2 * this = 6.8839 is the coefficient of D(r) = 6.88 (r / r0)^{5/3}.
_FRIED = (24.0 / 5.0 * math.gamma(6.0 / 5.0)) ** (5.0 / 6.0)
# Phase PSD constant, ~0.022896.
_PSD_CONST = _FRIED * math.gamma(11.0 / 6.0) ** 2 / (2.0 * math.pi ** (11.0 / 3.0))
# Covariance constant, ~0.08583: Gamma(11/6) / (2^{5/6} pi^{8/3}) * _FRIED.
_COV_CONST = math.gamma(11.0 / 6.0) / (2.0 ** (5.0 / 6.0) * math.pi ** (8.0 / 3.0)) * _FRIED
# lim_{x -> 0} x^{5/6} K_{5/6}(x) = 2^{-1/6} Gamma(5/6).
_XK_AT_ZERO = 2.0 ** (-1.0 / 6.0) * math.gamma(5.0 / 6.0)


def von_karman_psd(f, r0: float, L0: float):
    r"""Von Karman phase power spectral density (rad^2 m^2).

    .. math::
        W(f) = c \, r_0^{-5/3} (f^2 + L_0^{-2})^{-11/6},\qquad
        c = \frac{(\tfrac{24}{5}\Gamma(\tfrac65))^{5/6}\,\Gamma(\tfrac{11}{6})^2}{2\pi^{11/3}}
          \approx 0.02290

    Parameters
    ----------
    f : spatial frequency modulus (cycles / m), tensor of any shape (plain
        arithmetic, so numpy arrays and floats work too).
    r0 : Fried parameter (m).
    L0 : outer scale (m).

    Returns
    -------
    W(f), same shape, dtype and device as ``f``.
    """
    return _PSD_CONST * r0 ** (-5.0 / 3.0) * (f * f + L0 ** -2.0) ** (-11.0 / 6.0)


def von_karman_covariance(r, r0: float, L0: float):
    r"""Von Karman phase covariance B(r) (rad^2) at separation r (m).

    .. math::
        B(r) = \Big(\frac{L_0}{r_0}\Big)^{5/3} c_B\, x^{5/6} K_{5/6}(x),\quad
        x = \frac{2\pi r}{L_0},\quad
        c_B = \frac{\Gamma(\tfrac{11}{6})}{2^{5/6}\pi^{8/3}}
              \big(\tfrac{24}{5}\Gamma(\tfrac65)\big)^{5/6} \approx 0.08583

    with the exact limit :math:`B(0) = (L_0/r_0)^{5/3} c_B 2^{-1/6}\Gamma(5/6)
    \approx 0.0863 (L_0/r_0)^{5/3}`, equal to :math:`\int_0^\infty 2\pi f W(f) df`.
    (:math:`c_B = 2^{1/6}\Gamma(11/6)/(2\pi^{8/3})(\ldots)^{5/6}`: the factor
    1/2 is what makes B(0) match the PSD integral.)

    Evaluated with ``scipy.special.kv`` in float64 on the CPU.

    Parameters
    ----------
    r : separations (m), any shape; |r| is used (B is even).
        A torch tensor gives a torch tensor of the same dtype and device;
        a numpy array gives a numpy float64 array, a float a np.float64.
    r0 : Fried parameter (m).
    L0 : outer scale (m).

    Returns
    -------
    B(r), same shape as ``r``.
    """
    is_torch = isinstance(r, torch.Tensor)
    r_np = r.detach().cpu().to(torch.float64).numpy() if is_torch else np.asarray(r, dtype=np.float64)
    x = 2.0 * math.pi * np.abs(r_np) / L0
    # kv(5/6, 0) is inf; substitute a harmless argument and patch in the limit.
    safe_x = np.where(x > 0.0, x, 1.0)
    xk = np.where(x > 0.0, safe_x ** (5.0 / 6.0) * scipy.special.kv(5.0 / 6.0, safe_x), _XK_AT_ZERO)
    b = (L0 / r0) ** (5.0 / 3.0) * _COV_CONST * xk
    if is_torch:
        return torch.as_tensor(b).to(device=r.device, dtype=r.dtype)
    return b


def von_karman_structure_function(r, r0: float, L0: float):
    r"""Von Karman phase structure function D(r) = 2 (B(0) - B(r)) (rad^2).

    For r << L0, :math:`D(r) \approx 6.88 (r/r_0)^{5/3} [1 - 1.485 (r/L_0)^{1/3}]`.
    Computed as a difference of covariances, so about
    :math:`\log_{10}(B(0)/D(r))` significant digits are lost at tiny r
    (3 of 16 at r = 1 cm, r0 = 0.525 m, L0 = 25 m).

    Parameters
    ----------
    r : separations (m), any shape; same type rules as
        :func:`von_karman_covariance`.
    r0 : Fried parameter (m).
    L0 : outer scale (m).

    Returns
    -------
    D(r), same shape and type as ``r``.
    """
    b0 = (L0 / r0) ** (5.0 / 3.0) * _COV_CONST * _XK_AT_ZERO
    return 2.0 * (b0 - von_karman_covariance(r, r0, L0))


def piston_removed_variance(D: float, r0: float, L0: float) -> float:
    r"""Expected piston-removed phase variance (rad^2) over a circular pupil.

    .. math::
        \sigma^2 = \int_0^\infty 2\pi f\, W(f)
            \Big[1 - \Big(\frac{2 J_1(\pi D f)}{\pi D f}\Big)^2\Big] df
          = B(0) - \int_0^\infty 2\pi f\, W(f)
            \Big(\frac{2 J_1(\pi D f)}{\pi D f}\Big)^2 df

    The second form is used: B(0) is exact and the piston integrand decays
    as f^{-17/3} (instead of f^{-8/3}), so ``scipy.integrate.quad`` over
    segments of width 1/D up to f = 400/D leaves a neglected tail below
    1e-12 relative.  About 21.80 rad^2 for D = 8 m, r0 = 0.525 m, L0 = 25 m.

    Parameters
    ----------
    D : pupil diameter (m).
    r0 : Fried parameter (m).
    L0 : outer scale (m).
    """
    D = positive("D", D)
    r0 = positive("r0", r0)
    L0 = positive("L0", L0)

    def piston(f: float) -> float:
        u = math.pi * D * f
        airy = 1.0 if u == 0.0 else 2.0 * scipy.special.j1(u) / u
        return 2.0 * math.pi * f * von_karman_psd(f, r0, L0) * airy * airy

    total = 0.0
    for k in range(400):
        a, b = k / D, (k + 1) / D
        # The PSD knee at 1/L0 would otherwise sit unresolved inside a segment.
        knee = [1.0 / L0] if a < 1.0 / L0 < b else None
        total += scipy.integrate.quad(piston, a, b, points=knee, epsabs=0.0, epsrel=1e-12, limit=200)[0]
    return float(von_karman_covariance(0.0, r0, L0)) - total


def ramp_progress(k: int, at_step: int, ramp_steps: int) -> float:
    """Progress a(k) in [0, 1] of a scheduled change: [k >= at_step] for ramp_steps = 0, else
    clip((k - at_step) / ramp_steps, 0, 1); a quantity q moves as q_0 + a(k) (q_1 - q_0)."""
    if ramp_steps == 0:
        return float(k >= at_step)
    return min(max((k - at_step) / ramp_steps, 0.0), 1.0)


# ----------------------------------------------------------------------------------------------------------------
# The currency


def _numbers(name: str, values) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ArgumentError(name, f"must be a sequence of numbers, got {values!r}") from None


@dataclass(frozen=True)
class LayerProfile:
    r"""The frozen-flow layers: per layer l the speed v_l (m/s, >= 0), the direction theta_l (deg from +x towards
    +y) and the Cn2 fraction f_l (>= 0, sum 1 within 1e-6). Validated on construction (the one place); the
    fields are tuples of floats.

    Raises ArgumentError naming the field (``speeds``, ``directions`` or ``fractions``).
    """

    speeds: tuple[float, ...]
    directions: tuple[float, ...]
    fractions: tuple[float, ...]

    def __post_init__(self):
        speeds, directions, fractions = (_numbers(name, getattr(self, name))
                                         for name in ("speeds", "directions", "fractions"))
        if not speeds:
            raise ArgumentError("speeds", "must list at least one layer")
        for name, values in (("directions", directions), ("fractions", fractions)):
            if len(values) != len(speeds):
                raise ArgumentError(name, f"must have one entry per layer ({len(speeds)}), got {len(values)}")
        if any(not math.isfinite(v) or v < 0 for v in speeds):
            raise ArgumentError("speeds", f"must be finite and >= 0, got {list(speeds)}")
        if any(not math.isfinite(d) for d in directions):
            raise ArgumentError("directions", f"must be finite, got {list(directions)}")
        if any(not math.isfinite(f) or f < 0 for f in fractions):
            raise ArgumentError("fractions", f"must be >= 0, got {list(fractions)}")
        if abs(sum(fractions) - 1.0) > 1e-6:
            raise ArgumentError("fractions", f"must sum to 1, got {list(fractions)}")
        for name, values in (("speeds", speeds), ("directions", directions), ("fractions", fractions)):
            object.__setattr__(self, name, values)

    @classmethod
    def from_rows(cls, rows) -> LayerProfile:
        """From ((speed, direction, fraction), ...)."""
        try:
            rows = [tuple(layer) for layer in rows]
        except TypeError:
            raise ArgumentError("layers", f"must be (speed, direction, fraction) triples, got {rows!r}") from None
        if not rows or any(len(r) != 3 for r in rows):
            raise ArgumentError("layers", f"must be a non-empty sequence of (speed, direction, fraction), "
                                          f"got {rows!r}")
        return cls(*zip(*rows))

    def __len__(self) -> int:
        return len(self.speeds)

    def rows(self) -> tuple[tuple[float, float, float], ...]:
        """((speed, direction, fraction), ...) per layer."""
        return tuple(zip(self.speeds, self.directions, self.fractions))

    def scaled(self, wind_scale: float) -> LayerProfile:
        """The same layers at speeds w v_l."""
        return LayerProfile(tuple(wind_scale * v for v in self.speeds), self.directions, self.fractions)

    def toward(self, other: LayerProfile, a: float) -> LayerProfile:
        r"""The layers a fraction ``a`` of the way to ``other`` (the same number of layers): per layer the velocity
        vector v = (1 - a) v_l + a v'_l (a rotation and a speed change pass through the straight line between the
        two vectors) and the fraction (1 - a) f_l + a f'_l; ``a`` = 0 gives ``self``, 1 gives ``other``."""
        if len(other) != len(self):
            raise ArgumentError("layers", f"must have {len(self)} layers, got {len(other)}")
        if a <= 0.0:
            return self
        if a >= 1.0:
            return other
        v = [((1 - a) * x0 + a * x1, (1 - a) * y0 + a * y1)
             for (x0, y0), (x1, y1) in zip(self.velocities(), other.velocities())]
        return LayerProfile(tuple(math.hypot(x, y) for x, y in v),
                            tuple(math.degrees(math.atan2(y, x)) for x, y in v),
                            tuple((1 - a) * f0 + a * f1 for f0, f1 in zip(self.fractions, other.fractions)))

    def strongest(self, count: int) -> LayerProfile:
        """The ``count`` layers of largest Cn2 fraction (in their order; ties: the first), the fractions rescaled to
        sum 1: what a model that assumes fewer layers than the truth carries (the same total r0)."""
        if not 1 <= count <= len(self.speeds):
            raise ArgumentError("layers", f"must be in [1, {len(self.speeds)}] (the profile's layers), got {count}")
        keep = sorted(sorted(range(len(self.speeds)), key=lambda i: -self.fractions[i])[:count])
        total = sum(self.fractions[i] for i in keep)
        return LayerProfile(tuple(self.speeds[i] for i in keep), tuple(self.directions[i] for i in keep),
                            tuple(self.fractions[i] / total for i in keep))

    @property
    def moving(self) -> bool:
        """Whether some layer with a Cn2 fraction > 0 moves (frozen flow then renews the phase)."""
        return any(v * f > 0 for v, f in zip(self.speeds, self.fractions))

    @property
    def v_bar(self) -> float:
        """The turbulence-weighted speed (sum_l f_l v_l^(5/3))^(3/5) (m/s)."""
        return sum(f * v ** (5.0 / 3.0) for v, f in zip(self.speeds, self.fractions)) ** 0.6

    def velocities(self) -> tuple[tuple[float, float], ...]:
        """The velocity vectors (v_x, v_y) = v_l (cos theta_l, sin theta_l) per layer (m/s)."""
        return tuple((s * math.cos(math.radians(d)), s * math.sin(math.radians(d)))
                     for s, d in zip(self.speeds, self.directions))

    def distance(self, reference: LayerProfile) -> float:
        r"""How far this profile is from ``reference``: max_l |v_l - v'_l| / v_bar' over the velocity vectors,
        or max_l |f_l - f'_l|, whichever is larger (inf for profiles with different numbers of layers)."""
        if len(self) != len(reference):
            return math.inf
        dv = max(math.dist(a, b) for a, b in zip(self.velocities(), reference.velocities()))
        return max(dv / max(reference.v_bar, 1e-12),
                   max(abs(f - f0) for f, f0 in zip(self.fractions, reference.fractions)))


@dataclass(frozen=True)
class TurbulencePrior:
    """The configured turbulence, as the laws and the profilers are told it at the start: r0 (m), L0 (m), the
    layers and the frame period dt (s)."""

    r0: float
    L0: float
    layers: LayerProfile
    dt: float

    def __post_init__(self):
        for name in ("r0", "L0", "dt"):
            object.__setattr__(self, name, positive(name, getattr(self, name)))
        if not isinstance(self.layers, LayerProfile):
            raise ArgumentError("layers", f"must be a LayerProfile, got {type(self.layers).__name__}")


@dataclass(frozen=True)
class TurbulenceParams:
    """The turbulence at one frame: r0 (m), the wind scale w (every configured speed times w), the WFS noise
    variance (rad^2 per slope) and ``layers``: the layers themselves where a profiler estimates them or a schedule
    changes them one by one (their speeds already scaled), None for the configured layers at the wind scale
    (:meth:`profile`)."""

    r0: float
    wind_scale: float
    noise_variance: float
    layers: LayerProfile | None = None

    def profile(self, configured: LayerProfile) -> LayerProfile:
        """The layers in force: ``layers``, or the ``configured`` ones at the wind scale."""
        return self.layers if self.layers is not None else configured.scaled(self.wind_scale)


@dataclass(frozen=True)
class TurbulenceSchedule:
    r"""The true turbulence at each frame: from ``initial`` (frame 0) to ``final``, a step at frame ``at_step``
    (``ramp_steps`` = 0) or a linear ramp over ``ramp_steps`` frames from there:

        q(k) = q_0 + a(k) (q_1 - q_0),   a(k) = [k >= k_0] (n_r = 0),  clip((k - k_0) / n_r, 0, 1) (n_r > 0),

    for q = r0, the wind scale and the noise variance (:func:`ramp_progress`), and, for a change of the layers
    themselves (``final.layers`` set; ``initial.layers`` then holds the configured ones), each layer's velocity
    vector and Cn2 fraction (:meth:`LayerProfile.toward`). ``final`` = ``initial``: stationary turbulence."""

    initial: TurbulenceParams
    final: TurbulenceParams
    at_step: int = 0
    ramp_steps: int = 0

    @classmethod
    def stationary(cls, r0: float, noise_variance: float) -> TurbulenceSchedule:
        params = TurbulenceParams(positive("r0", r0), 1.0, non_negative("noise_variance", noise_variance))
        return cls(params, params)

    @classmethod
    def change(cls, r0: float, noise_variance: float, at_step: int, *, new_r0: float | None = None,
               wind_scale: float | None = None, new_noise_variance: float | None = None,
               ramp_steps: int = 0, layers: LayerProfile | None = None,
               new_layers: LayerProfile | None = None) -> TurbulenceSchedule:
        """From (r0, noise) to (new_r0, wind_scale, new_noise_variance) at frame ``at_step`` (None: unchanged);
        ``new_layers``: the layers after the change (each layer's own speed and direction), from ``layers``, the
        configured ones (both needed; not with ``wind_scale``)."""
        initial = cls.stationary(r0, noise_variance).initial
        if wind_scale is not None and (not isinstance(wind_scale, Real) or not math.isfinite(wind_scale)
                                       or wind_scale < 0):
            raise ArgumentError("wind_scale", f"must be >= 0 or None, got {wind_scale!r}")
        if new_layers is not None:
            if wind_scale is not None:
                raise ArgumentError("wind_scale", "must be None when the layers change one by one (new_layers: "
                                                  "give the new speeds)")
            for name, value in (("layers", layers), ("new_layers", new_layers)):
                if not isinstance(value, LayerProfile):
                    raise ArgumentError(name, f"must be a LayerProfile, got {type(value).__name__}")
            if len(new_layers) != len(layers):
                raise ArgumentError("new_layers", f"must have the {len(layers)} configured layers, got "
                                                  f"{len(new_layers)}")
            initial = TurbulenceParams(initial.r0, 1.0, initial.noise_variance, layers)
        final = TurbulenceParams(
            initial.r0 if new_r0 is None else positive("r0", new_r0),
            1.0 if wind_scale is None else float(wind_scale),
            initial.noise_variance if new_noise_variance is None else non_negative("noise_variance",
                                                                                   new_noise_variance),
            new_layers)
        return cls(initial, final, integer("at_step", at_step, 0), integer("ramp_steps", ramp_steps, 0))

    @classmethod
    def from_mapping(cls, r0: float, noise_variance: float, change: Mapping | None,
                     layers: LayerProfile | None = None) -> TurbulenceSchedule:
        """From a change given as a mapping with keys at_step (required), r0, wind_scale, noise_variance,
        ramp_steps, speeds, directions (None or absent: unchanged; speeds and directions per layer, from the
        configured ``layers``; directions with a wind_scale: the configured speeds scaled), e.g. the
        ``atmosphere.change`` config; None: stationary."""
        if change is None:
            return cls.stationary(r0, noise_variance)
        if not isinstance(change, Mapping):
            raise ArgumentError("schedule", f"must be None or a mapping, got {type(change).__name__}")
        keys = ("at_step", "r0", "wind_scale", "noise_variance", "ramp_steps", "speeds", "directions")
        unknown = sorted(set(change) - set(keys))
        if unknown:
            raise ArgumentError("schedule", f"has unknown keys {unknown}; allowed: {keys}")
        if change.get("at_step") is None:
            raise ArgumentError("at_step", "is required (the first frame of the change)")
        new_layers = None
        if change.get("speeds") is not None or change.get("directions") is not None:
            if not isinstance(layers, LayerProfile):
                raise ArgumentError("layers", "must be the configured LayerProfile when the change sets speeds or "
                                              "directions")
            speeds, directions = change.get("speeds"), change.get("directions")
            for name, values in (("speeds", speeds), ("directions", directions)):
                if values is not None and len(_numbers(name, values)) != len(layers):
                    raise ArgumentError(name, f"must have one entry per layer ({len(layers)}), got {len(values)}")
            wind_scale = change.get("wind_scale")
            if speeds is None:                          # the scale moves into the new layers' speeds
                speeds, wind_scale = layers.scaled(1.0 if wind_scale is None else wind_scale).speeds, None
            new_layers = LayerProfile(speeds, layers.directions if directions is None else directions,
                                      layers.fractions)
        else:
            wind_scale = change.get("wind_scale")
        return cls.change(r0, noise_variance, change["at_step"], new_r0=change.get("r0"), wind_scale=wind_scale,
                          new_noise_variance=change.get("noise_variance"),
                          ramp_steps=change.get("ramp_steps") or 0, layers=layers, new_layers=new_layers)

    def progress(self, k: int) -> float:
        """a(k) in [0, 1]."""
        return 0.0 if self.final == self.initial else ramp_progress(k, self.at_step, self.ramp_steps)

    def at(self, k: int) -> TurbulenceParams:
        """The turbulence in force at frame k."""
        a, i, f = self.progress(k), self.initial, self.final
        layers = None if f.layers is None else i.layers.toward(f.layers, a)
        return TurbulenceParams(i.r0 + a * (f.r0 - i.r0), i.wind_scale + a * (f.wind_scale - i.wind_scale),
                                i.noise_variance + a * (f.noise_variance - i.noise_variance), layers)
