"""The paper's figures with matplotlib (the optional extra ``.[plots]``): the LETKF's domain decomposition (figure 1),
the loss against the KF versus members (figures 2 and 3) and the coherent energy per frame of non-stationary runs.

Each function returns a matplotlib Figure; :func:`save` writes it as PNG and SVG. matplotlib is imported on first
use (:func:`pyplot`), so ``import aotorch`` never needs it.
"""
from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np

from .geometry import Decomposition, Geometry

DPI = 100
PANEL_INCHES = 6.4        # one panel of the geometry figure: 640 x 640 pixels at DPI


class MissingMatplotlib(RuntimeError):
    """matplotlib is not installed (it is the optional extra ``.[plots]``)."""


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend; MissingMatplotlib (one line) when not installed."""
    try:
        import matplotlib
    except ImportError:
        raise MissingMatplotlib("figures need matplotlib: pip install 'aotorch[plots]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, stem: str) -> list[str]:
    """Write ``fig`` to <stem>.png (DPI dots per inch, the figure's own size) and <stem>.svg; returns the paths."""
    paths = [f"{stem}.png", f"{stem}.svg"]
    for path in paths:
        fig.savefig(path, dpi=DPI)
    return paths


# ------------------------------------------------------------------------------------- figure 1: the geometry


def label_grid(geometry: Geometry, dec: Decomposition) -> np.ndarray:
    """[n_subaps+1, n_subaps+1] domain of the actuator at each corner, -1 where there is none."""
    grid = -np.ones(geometry.valid_actuators.shape, dtype=np.int64)
    rc = geometry.actuator_rc
    grid[rc[:, 0], rc[:, 1]] = dec.domain_of_actuator
    return grid


def boundary_segments(labels: np.ndarray, pitch: float, origin: float) -> np.ndarray:
    """[S, 2, 2] segments (x, y in m) between neighbouring actuator cells of different domains (a cell is the
    pitch-wide square around an actuator at (origin + c pitch, origin + r pitch)); edges to empty cells are kept
    only where the other side holds an actuator of the pupil."""
    segs = []
    for axis in (0, 1):
        a = labels.take(range(labels.shape[axis] - 1), axis=axis)
        b = labels.take(range(1, labels.shape[axis]), axis=axis)
        r, c = np.nonzero((a != b) & (np.maximum(a, b) >= 0) & (np.minimum(a, b) >= 0))
        if axis == 0:        # between rows r and r+1: a horizontal edge at y = r + 1/2
            x0, y0, x1, y1 = c - 0.5, r + 0.5, c + 0.5, r + 0.5
        else:                # between columns c and c+1: a vertical edge at x = c + 1/2
            x0, y0, x1, y1 = c + 0.5, r - 0.5, c + 0.5, r + 0.5
        segs.append(np.stack([np.stack([x0, y0], -1), np.stack([x1, y1], -1)], 1))
    return origin + pitch * np.concatenate(segs).astype(float)


def central_domain(geometry: Geometry, dec: Decomposition) -> int:
    """The domain of the actuator nearest the pupil centre."""
    return int(dec.domain_of_actuator[np.argmin(np.square(geometry.actuator_xy).sum(axis=1))])


def _draw_pupil(ax, geometry: Geometry, shade: np.ndarray) -> None:
    """Subapertures coloured by ``shade`` [n_subaps, n_subaps] (0 outside the pupil, 1 valid, 2 margin of the
    observation region, 3 touching the domain), the pupil's edge, axes in metres."""
    D, d = geometry.diameter, geometry.pitch
    colours = np.array([[1, 1, 1], [0.93, 0.93, 0.93], [0.99, 0.85, 0.55], [0.96, 0.62, 0.25]])
    ax.imshow(colours[shade.astype(int)], origin="lower", extent=(-D / 2, D / 2, -D / 2, D / 2),
              interpolation="nearest")
    from matplotlib.patches import Circle

    ax.add_patch(Circle((0, 0), D / 2, fill=False, color="0.3", linewidth=0.8))
    ax.set_xlim(-D / 2 - d, D / 2 + d)
    ax.set_ylim(-D / 2 - d, D / 2 + d)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _dot_size(geometry: Geometry) -> float:
    """Marker area (points^2) that keeps neighbouring actuators apart on a PANEL_INCHES panel."""
    return max(0.5, 0.15 * (72 * PANEL_INCHES / (geometry.n_subaps + 3)) ** 2)


def _draw_domains(ax, geometry: Geometry, dec: Decomposition, margin: int, other: Decomposition | None) -> None:
    """One partition: the observation region of the central domain (the subapertures touching it and its margin),
    actuators coloured by domain (the central one ringed), domain boundaries (``other``'s dashed)."""
    from matplotlib.collections import LineCollection

    D, d = geometry.diameter, geometry.pitch
    b = central_domain(geometry, dec)
    region = np.zeros(geometry.n_valid_subaps, dtype=bool)
    region[dec.subaps[b]] = True
    on = label_grid(geometry, dec) == b
    touching = (on[:-1, :-1] | on[1:, :-1] | on[:-1, 1:] | on[1:, 1:])[geometry.valid_subaps]
    shade = np.zeros(geometry.valid_subaps.shape)
    shade[geometry.valid_subaps] = 1 + region + (region & touching)
    _draw_pupil(ax, geometry, shade)
    xy, mine = geometry.actuator_xy, dec.domain_of_actuator == b
    # tab20 pairs a dark and a light shade of one hue: stepping by 3 gives neighbouring domains different hues
    ax.scatter(xy[:, 0], xy[:, 1], c=(3 * dec.domain_of_actuator) % 20, cmap="tab20", vmin=0, vmax=19,
               s=_dot_size(geometry), linewidths=0)
    ax.scatter(xy[mine, 0], xy[mine, 1], s=_dot_size(geometry), facecolors="none", edgecolors="black",
               linewidths=0.5)
    if other is not None:
        ax.add_collection(LineCollection(boundary_segments(label_grid(geometry, other), d, -D / 2), colors="0.45",
                                         linewidths=0.7, linestyles="dashed"))
    ax.add_collection(LineCollection(boundary_segments(label_grid(geometry, dec), d, -D / 2), colors="black",
                                     linewidths=1.0))
    ax.set_title(f"{dec.n_domains} domains, n_max {dec.n_max}, p_max {dec.p_max}\n"
                 f"domain {b}: {len(dec.actuators[b])} actuators, {len(dec.subaps[b])} subapertures observed "
                 f"(margin {margin})", fontsize=9)


def geometry_figure(geometry: Geometry, decompositions: Sequence[Decomposition], margin: int, title: str):
    """Figure 1: one panel per partition: the pupil, valid subapertures, actuators coloured by estimation domain
    with the domain boundaries, and the observation region of the central domain (dark: subapertures with a
    corner in the domain, light: its margin); the second (shifted) partition's panel shows the first's boundaries
    dashed. Without decompositions (a law without domains), one panel of subapertures and actuators.
    PANEL_INCHES square per panel."""
    plt = pyplot()
    panels = max(1, len(decompositions))
    fig, axes = plt.subplots(1, panels, figsize=(PANEL_INCHES * panels, PANEL_INCHES), squeeze=False,
                             layout="constrained")
    if not decompositions:
        ax = axes[0, 0]
        _draw_pupil(ax, geometry, geometry.valid_subaps.astype(float))
        xy = geometry.actuator_xy
        ax.scatter(xy[:, 0], xy[:, 1], s=_dot_size(geometry), color="black", linewidths=0)
        ax.set_title(f"{geometry.n_actuators} actuators, {geometry.n_valid_subaps} subapertures", fontsize=9)
    for j, dec in enumerate(decompositions):
        _draw_domains(axes[0, j], geometry, dec, margin, decompositions[0] if j else None)
    fig.suptitle(title, fontsize=10)
    return fig


# ------------------------------------------------------------------------------------- figures 2 and 3: losses

CURVE_KEYS = ("telescope", "controller", "piston", "partitions", "noise_variance", "driving_noise")


def loss_curves(rows: Sequence[Mapping], loss_key: str) -> dict[tuple, dict[int, list[float]]]:
    """{curve: {members: [loss per seed]}} of the rows with members and a loss; a curve is one value of
    CURVE_KEYS (law, piston handling, noise, ...)."""
    curves: dict[tuple, dict[int, list[float]]] = {}
    for r in rows:
        if r.get("members") is not None and r.get(loss_key) is not None:
            key = tuple(r.get(k) for k in CURVE_KEYS)
            curves.setdefault(key, {}).setdefault(int(r["members"]), []).append(float(r[loss_key]))
    return curves


LABEL_NAMES = {"noise_variance": "noise", "driving_noise": "model", "rank": "r"}


def curve_labels(keys: Sequence[tuple], names: Sequence[str]) -> list[str]:
    """Labels naming the law and what else differs between the curves where they have it ('<law>, noise 0.1',
    '<law>, piston none')."""
    law = names.index("controller")
    varying = [i for i in range(len(names)) if i != law and len({k[i] for k in keys if k[i] is not None}) > 1]
    return [", ".join([str(k[law])] + [f"{LABEL_NAMES.get(names[i], names[i])} {k[i]}" for i in varying
                                       if k[i] is not None]) for k in keys]


FAILED_LABEL = "diverged / failed (no summary.json)"


def _mark_failed(ax, failed: Sequence[Mapping], colours: Mapping[tuple, str]) -> None:
    """An 'x' at the top of the axis at each failed job's members, in its curve's colour (grey where no run of the
    curve finished): a diverged run has no loss, so its point would otherwise just be missing from the curve."""
    if not failed:
        return
    top = ax.get_xaxis_transform()           # x in data (members), y in axes fractions
    for point in failed:
        colour = colours.get(tuple(point.get(k) for k in CURVE_KEYS), "0.3")
        ax.plot(int(point["members"]), 0.96, "x", transform=top, color=colour, markersize=8, markeredgewidth=2)
    ax.plot([], [], "x", color="0.3", markersize=8, markeredgewidth=2, label=FAILED_LABEL)    # one legend entry


def loss_figure(rows: Sequence[Mapping], reference: str, failed: Sequence[Mapping] = ()):
    """Figures 2 and 3: loss 100 (E_ref - E) / E_ref in % versus members (log axis), one curve per law / noise
    (CURVE_KEYS), the mean over seeds with their min-max as error bars; ``failed`` (CURVE_KEYS and members of the
    jobs without summary.json) marked by an 'x' at the top. None when no row has members and a loss."""
    loss_key = f"loss_vs_{reference}"
    curves = loss_curves(rows, loss_key)
    if not curves:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    keys = sorted(curves, key=lambda k: tuple(str(v) for v in k))
    members = sorted({m for c in curves.values() for m in c} | {int(p["members"]) for p in failed})
    colours = {}
    for key, label in zip(keys, curve_labels(keys, CURVE_KEYS)):
        m = sorted(curves[key])
        bars = _seed_curve(ax, m, [np.asarray(curves[key][x]) for x in m], label, scale=100)
        colours[key] = bars.lines[0].get_color()
    _mark_failed(ax, failed, colours)
    ax.axhline(0, color="0.5", linewidth=0.8)
    ax.set_xscale("log", base=2)
    ax.set_xticks(members, [str(m) for m in members])
    ax.set_xlabel("members m")
    ref = reference.upper()
    ax.set_ylabel(f"loss against the {ref}, (E_{ref} - E) / E_{ref} in %")
    _finish(fig, ax, keys, CURVE_KEYS, f" (rows.csv: {loss_key} as a fraction)", legend=8)
    return fig


def _seed_curve(ax, x, values, label: str, scale: float = 1.0):
    """One curve: at each x the mean of its values over seeds (``values``: an array per x) with their min-max as
    error bars, times ``scale``; the label says how many seeds ('1-3 seeds' where the points have different
    counts). Returns the errorbar container."""
    mean = np.array([v.mean() for v in values])
    spread = np.array([[mean[i] - v.min(), v.max() - mean[i]] for i, v in enumerate(values)]).T
    fewest, most = min(len(v) for v in values), max(len(v) for v in values)
    seeds = f"{most}" if fewest == most else f"{fewest}-{most}"
    return ax.errorbar(x, scale * mean, yerr=scale * spread, marker="o", capsize=3,
                       label=label + (f" ({seeds} seeds)" if most > 1 else ""))


def _finish(fig, ax, keys, names, note: str, legend: int) -> None:
    """Title (the telescopes of the curves ``keys`` over ``names``, the seeds' statistics and ``note``), legend,
    grid and layout."""
    telescopes = ", ".join(sorted({str(k[names.index("telescope")]) for k in keys}))
    ax.set_title(f"{telescopes}: mean over seeds, bars: min-max{note}", fontsize=9)
    ax.legend(fontsize=legend)
    ax.grid(alpha=0.3)
    fig.tight_layout()


# ------------------------------------------------------------------------------------- E against the noise

NOISE_CURVE_KEYS = ("telescope", "controller", "driving_noise", "members", "rank", "profiler")
# the reference rows of a run (sim.reference_interval): no WFS, no noise, no delay; the same at every noise level
REFERENCE_ROWS = {"reference_actuator_phase_minimum_variance": "actuator-phase oracle (minimum-variance fit)",
                  "reference_fitting_limit": "DM fitting limit"}


def energy_noise_curves(rows: Sequence[Mapping]) -> dict[tuple, dict[float, dict]]:
    """{curve: {noise variance: {seed: E}}} of the rows with a coherent energy; a curve is one value of
    NOISE_CURVE_KEYS (law, model, members or rank, profiler); a seed counts once per point (a rerun, e.g. the one that
    also wrote the reference rows, does not weigh twice: the first row found wins)."""
    curves: dict[tuple, dict[float, dict]] = {}
    for r in rows:
        if r.get("coherent_energy") is not None and r.get("noise_variance") is not None:
            key = tuple(r.get(k) for k in NOISE_CURVE_KEYS)
            point = curves.setdefault(key, {}).setdefault(float(r["noise_variance"]), {})
            point.setdefault(r.get("seed"), float(r["coherent_energy"]))
    return curves


def reference_levels(rows: Sequence[Mapping]) -> dict[str, float]:
    """{reference row: its mean over the runs' seeds} (each seed once) for the rows that hold it."""
    out = {}
    for key in REFERENCE_ROWS:
        seeds: dict = {}
        for r in rows:
            if r.get(key) is not None:
                seeds.setdefault(r.get("seed"), float(r[key]))
        if seeds:
            out[key] = float(np.mean(list(seeds.values())))
    return out


def energy_noise_figure(rows: Sequence[Mapping]):
    """E = exp(-sigma^2) against the WFS noise variance (log axis), one curve per law (NOISE_CURVE_KEYS), the mean
    over seeds with their min-max as error bars, and the reference rows (:data:`REFERENCE_ROWS`, mean over seeds)
    as horizontal dashed lines. None when no curve has two noise levels."""
    curves = energy_noise_curves(rows)
    if not any(len(c) > 1 for c in curves.values()):
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    keys = sorted(curves, key=lambda k: tuple(str(v) for v in k))
    for key, label in zip(keys, curve_labels(keys, NOISE_CURVE_KEYS)):
        noise = sorted(curves[key])
        _seed_curve(ax, noise, [np.array(list(curves[key][x].values())) for x in noise], label)
    for (key, level), style in zip(reference_levels(rows).items(), ("--", ":")):
        ax.axhline(level, color="0.3", linestyle=style, linewidth=1.0, label=f"{REFERENCE_ROWS[key]}: {level:.4f}")
    ax.set_xscale("log")
    ax.set_xlabel("WFS noise variance (rad^2 per slope)")
    ax.set_ylabel("coherent energy E = exp(-sigma^2)")
    _finish(fig, ax, keys, NOISE_CURVE_KEYS, "; lines: the reference rows", legend=7)
    return fig


# ------------------------------------------------------------------------------------- non-stationary runs


class EnergyTrace(NamedTuple):
    """E_k of one run: frames [K], values [K], where the turbulence changes (frame, ramp frames), its panel and
    what changes, in words ('r0 0.525 -> 0.35 m, wind x1.5 at frame 1500'; '' when not known)."""

    label: str
    panel: str
    frames: np.ndarray
    energy: np.ndarray
    change_at: int
    ramp_steps: int
    change: str = ""


def moving_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` frames (fewer at the start): y_k = mean(x_{k-w+1} .. x_k). [K] -> [K]."""
    c = np.concatenate([[0.0], np.cumsum(x, dtype=float)])
    k = np.arange(1, len(x) + 1)
    lo = np.maximum(0, k - window)
    return (c[k] - c[lo]) / (k - lo)


def energy_title(traces: Sequence[EnergyTrace], window: int) -> str:
    """The energy figure's title: what changed (the runs' distinct changes, joined by '; '), how the change is
    marked and the smoothing; the sweeps (step, drift, flux drop) differ only in it."""
    changes = "; ".join(sorted({t.change for t in traces if t.change}))
    marks = "dashed: the change" + (", shaded: its ramp" if any(t.ramp_steps for t in traces) else "")
    return ("coherent energy per frame" + (f": {changes}" if changes else "") +
            f"\n{marks}; each curve a trailing {window}-frame mean")


def energy_figure(traces: Sequence[EnergyTrace], window: int = 50):
    """E_k versus frame (trailing ``window``-frame mean), one panel per ``panel`` (e.g. the profiler), the change
    frame marked (its ramp shaded) and named in the title (:func:`energy_title`); None without traces."""
    if not traces:
        return None
    plt = pyplot()
    panels = sorted({t.panel for t in traces})
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.5), squeeze=False, sharey=True)
    for ax, panel in zip(axes[0], panels):
        mine = sorted((t for t in traces if t.panel == panel), key=lambda t: t.label)
        for t in mine:
            ax.plot(t.frames, moving_mean(t.energy, window), linewidth=1.0, label=t.label)
        for at, ramp in sorted({(t.change_at, t.ramp_steps) for t in mine}):
            ax.axvline(at, color="black", linestyle="--", linewidth=0.8)
            if ramp:
                ax.axvspan(at, at + ramp, color="0.85", alpha=0.5)
        ax.set_title(panel, fontsize=9)
        ax.set_xlabel("frame k")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel(f"E_k = exp(-sigma^2_k), trailing {window}-frame mean")
    fig.suptitle(energy_title(traces, window), fontsize=10)
    fig.tight_layout()
    return fig
