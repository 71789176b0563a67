"""Tables and figures from finished runs: ``python -m aotorch.report DIR [--by key,key] [--reference kf] [--plot]``.

Collects every summary.json under DIR (a Hydra multirun folder, or several), prints one markdown row per run
sorted by the ``--by`` keys, and the loss of coherent energy against the reference law, (E_ref - E) / E_ref, as
in the paper's figures 2 and 3, for runs that share everything but the law: the same ``setup_id`` (telescope,
atmosphere with its change, WFS, DM, noise, steps, burn-in, seed, dtype) and, for laws on a turbulence model,
the same ``model_id``. A run without a unique reference gets no loss and a note saying why. The loss is a
fraction in the table and rows.csv (0.01 = 1 %), in % on the figure. The last column, ``path``, is the run folder:
it tells identical reruns apart. Job folders (those with a ``.hydra`` config) without summary.json, failed or
unfinished jobs, are listed after the table.

``--plot`` (needs matplotlib, ``.[plots]``) also writes DIR/report/ (DIR: the first folder given): table.md,
rows.csv (one row per run and per missing job), loss_vs_members.png / .svg (figures 2 and 3, the failed jobs marked
at their member counts; when it cannot be drawn, one line says why), for runs with ``atmosphere.change``,
energy_vs_frame.png / .svg (E_k from each run's TensorBoard file, the change marked and named in the title) and,
for runs at two noise levels or more, energy_vs_noise.png / .svg (E against the WFS noise per law, with the
reference rows of the runs that have them: ``sim.reference_interval``); the
figures also go to a TensorBoard file in DIR/report (``tensorboard --logdir runs`` shows them).
"""
from __future__ import annotations

import argparse
import csv
import glob
import json
import os
import sys

import numpy as np

COLUMNS = ("telescope", "noise_variance", "controller", "members", "rank", "piston", "gain", "kf_mode", "ar1",
           "driving_noise", "profiler", "seed", "steps", "coherent_energy", "residual_variance", "ms_per_step",
           "reference_actuator_phase_minimum_variance", "reference_actuator_phase_interpolate",
           "reference_fitting_limit")         # the reference rows, where a run has them (sim.reference_interval)
MISSING_NOTE = "no summary.json: the job failed or has not finished"


def load(paths: list[str]) -> list[dict]:
    rows = []
    for path in paths:
        for f in sorted(glob.glob(os.path.join(path, "**", "summary.json"), recursive=True)):
            with open(f) as fh:
                row = json.load(fh)
            row["_path"] = os.path.dirname(f)
            rows.append(row)
    return rows


def missing_jobs(paths: list[str]) -> list[str]:
    """Job folders under ``paths`` (those holding Hydra's .hydra/config.yaml) without a summary.json, sorted."""
    jobs = set()
    for path in paths:
        for f in glob.glob(os.path.join(path, "**", ".hydra", "config.yaml"), recursive=True):
            job = os.path.dirname(os.path.dirname(f))
            if not os.path.exists(os.path.join(job, "summary.json")):
                jobs.add(job)
    return sorted(jobs)


def with_loss(rows: list[dict], reference: str) -> list[dict]:
    """Add ``loss_vs_<reference>`` = (E_ref - E) / E_ref where exactly one reference run shares the row's setup
    (``setup_id``, and ``model_id`` when the row has one: a law without a turbulence model, e.g. the integrator,
    is compared when exactly one reference model ran on its setup); otherwise a ``note``."""
    refs: dict[str, list[dict]] = {}
    for r in rows:
        if r.get("controller") == reference and "coherent_energy" in r and "setup_id" in r:
            refs.setdefault(r["setup_id"], []).append(r)
    for r in rows:
        if "coherent_energy" not in r:
            continue
        if "setup_id" not in r:
            r["note"] = "no setup_id (older run): no loss"
            continue
        same = refs.get(r["setup_id"], [])
        if "model_id" in r:
            same = [ref for ref in same if ref.get("model_id") == r["model_id"]]
        if not same:
            r["note"] = f"no {reference} run with the same setup"
        elif len(same) > 1:
            r["note"] = f"{len(same)} {reference} runs share this setup: no unique reference"
        else:
            e_ref = same[0]["coherent_energy"]
            r[f"loss_vs_{reference}"] = (e_ref - r["coherent_energy"]) / e_ref
    return rows


def value(row: dict, column: str):
    """A row's value in ``column`` (None where it has none); the column ``path`` is the run folder."""
    return row.get("_path") if column == "path" else row.get(column)


def table(rows: list[dict], columns) -> str:
    """Markdown table of ``rows`` in the ``columns`` some row has (``path``: the rows read from a folder)."""
    cols = [c for c in columns if any(c in r or value(r, c) is not None for r in rows)]

    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(value(r, c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def loss_note(rows: list[dict], reference: str) -> str:
    """The line under the table saying the loss column is a fraction ('' when no row has a loss)."""
    key = f"loss_vs_{reference}"
    if not any(key in r for r in rows):
        return ""
    return f"\n{key}: (E_{reference} - E) / E_{reference} as a fraction (0.01 = 1 %; the loss figure plots it in %)"


def why_no_loss(rows: list[dict], reference: str) -> str | None:
    """Why the loss figure has no point (no run with members has a loss against ``reference``); None when it has."""
    from .figures import loss_curves

    if loss_curves(rows, f"loss_vs_{reference}"):
        return None
    ensembles = [r for r in rows if r.get("members") is not None]
    refs: dict[tuple, list[dict]] = {}
    for r in rows:
        if r.get("controller") == reference and "coherent_energy" in r:
            refs.setdefault((r.get("setup_id"), r.get("model_id")), []).append(r)
    if not ensembles:
        return "no run has members (an etkf or letkf run)"
    if not refs:
        return f"no {reference} run, so no run has a loss against {reference} (--reference names another law)"
    if not any("setup_id" in r for r in ensembles):
        return "the summaries have no setup_id (older runs)"
    shared = max((refs.get((r.get("setup_id"), r.get("model_id")), []) for r in ensembles), key=len)
    labels = sorted({run_label(r) for r in shared})
    if len(shared) > 1 and len(labels) == 1:    # with_loss pairs a unique reference only: reruns leave none
        return (f"{len(shared)} {reference} runs share one setup (identical reruns?); keep one per setup or pass a "
                f"folder per sweep")
    if len(shared) > 1:                          # e.g. the KF stale and retune of a non-stationary sweep
        return f"{len(shared)} {reference} runs share one setup ({', '.join(labels)}): no unique reference"
    return f"no {reference} run shares its setup (setup_id, model_id) with a run that has members"


def run_label(row: dict) -> str:
    """A run's law and what distinguishes it in a sweep ('kf retune', 'letkf m 64 piston none')."""
    parts = [row["controller"]]
    for key, name in (("gain", "g"), ("kf_mode", ""), ("members", "m"), ("rank", "r")):
        if row.get(key) is not None:
            parts.append(f"{name} {row[key]}".strip())
    if row.get("piston") == "none":
        parts.append("piston none")
    return " ".join(parts)


def describe_change(config) -> str:
    """A run's ``atmosphere.change`` in words, from its config (the values before the change: atmosphere.r0,
    wfs.noise_variance): 'r0 0.525 -> 0.35 m, wind x1.5 at frame 1500', 'r0 0.525 -> 0.35 m ramped over frames
    0-4000', 'noise 0.1 -> 1 rad^2 per slope at frame 1500', 'layer 12.5 m/s at 90 deg -> 18.75 m/s at 180 deg at
    frame 1500' (each layer whose velocity changes)."""
    change, atm = config["atmosphere"]["change"], config["atmosphere"]
    what = []
    if change.get("r0") is not None:
        what.append(f"r0 {atm['r0']:g} -> {change['r0']:g} m")
    if change.get("wind_scale") is not None:
        what.append(f"wind x{change['wind_scale']:g}")
    if change.get("speeds") is not None or change.get("directions") is not None:
        scale = change.get("wind_scale") or 1.0
        speeds = change.get("speeds") or [scale * v for v in atm["speeds"]]
        directions = change.get("directions") or atm["directions"]
        what += [f"layer {v0:g} m/s at {d0:g} deg -> {v1:g} m/s at {d1:g} deg"
                 for v0, d0, v1, d1 in zip(atm["speeds"], atm["directions"], speeds, directions)
                 if (v1, d1) != (scale * v0, d0)]
    if change.get("noise_variance") is not None:
        what.append(f"noise {config['wfs']['noise_variance']:g} -> {change['noise_variance']:g} rad^2 per slope")
    at, ramp = int(change["at_step"]), int(change.get("ramp_steps") or 0)
    return ", ".join(what) + (f" ramped over frames {at}-{at + ramp}" if ramp else f" at frame {at}")


def energy_traces(rows: list[dict]):
    """E_k per frame (TensorBoard tag coherent_energy/frame) of the runs whose .hydra/config.yaml sets
    atmosphere.change, with the change frame, ramp and description; one panel per telescope and profiler."""
    from omegaconf import OmegaConf
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from .figures import EnergyTrace

    traces = []
    for r in rows:
        path = os.path.join(r["_path"], ".hydra", "config.yaml")
        config = OmegaConf.load(path) if os.path.exists(path) else None
        change = config.atmosphere.get("change") if config is not None else None
        # no change: null, or (newer configs) a node of nulls; a run's change always has its at_step
        if change is None or change.get("at_step") is None or "coherent_energy" not in r:
            continue
        events = EventAccumulator(r["_path"], size_guidance={"scalars": 0})    # 0: every frame
        events.Reload()
        if "coherent_energy/frame" not in events.Tags()["scalars"]:
            continue
        scalars = events.Scalars("coherent_energy/frame")
        traces.append(EnergyTrace(run_label(r), f"{r['telescope']}, profiler {r.get('profiler', 'oracle')}",
                                  np.array([e.step for e in scalars]), np.array([e.value for e in scalars]),
                                  int(change.at_step), int(change.get("ramp_steps") or 0), describe_change(config)))
    return traces


# where a failed job's loss-curve key (figures.CURVE_KEYS) and members are in its .hydra/config.yaml
FAILED_FIELDS = {"telescope": "telescope.name", "controller": "controller.name", "members": "controller.members",
                 "piston": "controller.piston", "partitions": "controller.partitions",
                 "noise_variance": "wfs.noise_variance", "driving_noise": "model.driving_noise"}


def failed_points(missing: list[str]) -> list[dict]:
    """The FAILED_FIELDS of the missing jobs that have members, read from their .hydra/config.yaml: a diverged
    run writes no summary.json, so its loss-curve point is marked from its config. Unreadable configs are skipped."""
    import yaml
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    points = []
    for job in missing:
        try:
            config = OmegaConf.load(os.path.join(job, ".hydra", "config.yaml"))
            point = {k: OmegaConf.select(config, v, throw_on_resolution_failure=False)
                     for k, v in FAILED_FIELDS.items()}
        except (OSError, ValueError, yaml.YAMLError, OmegaConfBaseException):
            continue
        if point["members"] is not None:
            points.append(point)
    return points


def missing_list(missing: list[str]) -> str:
    """The lines naming the job folders without summary.json ('' when none)."""
    if not missing:
        return ""
    return "\n".join([f"\n{len(missing)} job(s) without summary.json (failed or not finished):"] +
                     [f"- {job}" for job in missing])


def write_csv(path: str, rows: list[dict], missing: list[str], columns) -> None:
    """One row per run (``columns``, the run folder as ``path``) and one per missing job (its note and folder)."""
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(columns)
        for r in rows:
            out.writerow(["" if value(r, c) is None else value(r, c) for c in columns])
        for job in missing:
            out.writerow([{"note": MISSING_NOTE, "path": job}.get(c, "") for c in columns])


def write_report(out_dir: str, text: str, rows: list[dict], missing: list[str], columns, reference: str) -> list[str]:
    """``out_dir``/table.md (``text``), rows.csv and the figures (PNG, SVG and a TensorBoard file in ``out_dir``);
    returns the files written."""
    from torch.utils.tensorboard import SummaryWriter

    from .figures import energy_figure, energy_noise_figure, loss_figure, save

    os.makedirs(out_dir, exist_ok=True)
    written = [os.path.join(out_dir, "table.md"), os.path.join(out_dir, "rows.csv")]
    with open(written[0], "w") as fh:
        fh.write(text + "\n")
    write_csv(written[1], rows, missing, columns)
    figures = {"loss_vs_members": loss_figure(rows, reference, failed_points(missing)),
               "energy_vs_frame": energy_figure(energy_traces(rows)),
               "energy_vs_noise": energy_noise_figure(rows)}
    for stale in glob.glob(os.path.join(out_dir, "events.out.tfevents.*")):     # a report run again replaces its own
        os.remove(stale)
    writer = SummaryWriter(log_dir=out_dir)
    for name, fig in figures.items():
        if fig is not None:
            written += save(fig, os.path.join(out_dir, name))
            writer.add_figure(f"report/{name}", fig)        # closes the figure
    writer.close()
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aotorch.report", description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", help="folders searched recursively for summary.json")
    ap.add_argument("--by", default="telescope,noise_variance,driving_noise,controller,piston,members,gain,ar1,"
                                    "kf_mode,profiler,seed")
    ap.add_argument("--reference", default="kf", help="law the losses are measured against")
    ap.add_argument("--plot", action="store_true", help="also write <first path>/report/: table.md, rows.csv, the "
                                                        "figures (PNG, SVG, TensorBoard); needs matplotlib")
    args = ap.parse_args(argv)
    if args.plot:
        from .figures import MissingMatplotlib, pyplot
        try:
            pyplot()
        except MissingMatplotlib as err:
            print(f"aotorch.report: error: --plot: {err}", file=sys.stderr)
            return 2
    rows, missing = load(args.paths), missing_jobs(args.paths)
    if not rows:
        print(f"aotorch.report: error: no summary.json under {', '.join(args.paths)}{missing_list(missing)}",
              file=sys.stderr)
        return 2
    rows = with_loss(rows, args.reference)
    keys = [k for k in args.by.split(",") if k]
    rows.sort(key=lambda r: tuple((str(type(r.get(k))), r.get(k) if r.get(k) is not None else "") for k in keys))
    columns = COLUMNS + (f"loss_vs_{args.reference}", "note", "path")
    text = table(rows, columns) + loss_note(rows, args.reference) + missing_list(missing)
    print(text)
    if args.plot:
        written = write_report(os.path.join(args.paths[0], "report"), text, rows, missing, columns, args.reference)
        print(f"\nwrote {', '.join(written)}")
        why = why_no_loss(rows, args.reference)
        if why is not None:
            print(f"aotorch.report: no loss figure: {why}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
