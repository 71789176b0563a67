"""Tables and figures from finished runs: ``python -m aotorch.report DIR [--by key,key] [--reference kf] [--plot]``.

Collects every summary.json under DIR (a Hydra multirun folder, or several), prints one markdown row per run
sorted by the ``--by`` keys, and the loss of coherent energy against the reference law, (E_ref - E) / E_ref, as
in the paper's figures 2 and 3, for runs that share everything but the law: the same ``setup_id`` (telescope,
atmosphere with its change, WFS, DM, noise, steps, burn-in, seed, dtype) and, for laws on a turbulence model,
the same ``model_id``. A run without a unique reference gets no loss and a note saying why. Job folders (those
with a ``.hydra`` config) without summary.json, failed or unfinished jobs, are listed after the table.

``--plot`` (needs matplotlib, ``.[plots]``) also writes DIR/report/ (DIR: the first folder given): table.md,
rows.csv (one row per run and per missing job), loss_vs_members.png / .svg (figures 2 and 3) and, for runs with
``atmosphere.change``, energy_vs_frame.png / .svg (E_k from each run's TensorBoard file, the change marked); the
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

COLUMNS = ("telescope", "noise_variance", "controller", "members", "piston", "gain", "kf_mode", "ar1",
           "driving_noise", "profiler", "seed", "steps", "coherent_energy", "residual_variance", "ms_per_step")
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


def table(rows: list[dict], columns) -> str:
    cols = [c for c in columns if any(c in r for r in rows)]

    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def run_label(row: dict) -> str:
    """A run's law and what distinguishes it in a sweep ('kf retune', 'letkf m 64 piston none')."""
    parts = [row["controller"]]
    for key, name in (("gain", "g"), ("kf_mode", ""), ("members", "m")):
        if row.get(key) is not None:
            parts.append(f"{name} {row[key]}".strip())
    if row.get("piston") == "none":
        parts.append("piston none")
    return " ".join(parts)


def energy_traces(rows: list[dict]):
    """E_k per frame (TensorBoard tag coherent_energy/frame) of the runs whose .hydra/config.yaml sets
    atmosphere.change, with the change frame and ramp; one panel per telescope and profiler."""
    from omegaconf import OmegaConf
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from .figures import EnergyTrace

    traces = []
    for r in rows:
        config = os.path.join(r["_path"], ".hydra", "config.yaml")
        change = OmegaConf.load(config).atmosphere.get("change") if os.path.exists(config) else None
        if change is None or "coherent_energy" not in r:
            continue
        events = EventAccumulator(r["_path"], size_guidance={"scalars": 0})    # 0: every frame
        events.Reload()
        if "coherent_energy/frame" not in events.Tags()["scalars"]:
            continue
        scalars = events.Scalars("coherent_energy/frame")
        traces.append(EnergyTrace(run_label(r), f"{r['telescope']}, profiler {r.get('profiler', 'oracle')}",
                                  np.array([e.step for e in scalars]), np.array([e.value for e in scalars]),
                                  int(change.at_step), int(change.get("ramp_steps") or 0)))
    return traces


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
        out.writerow([*columns, "path"])
        for r in rows:
            out.writerow(["" if r.get(c) is None else r.get(c) for c in columns] + [r["_path"]])
        for job in missing:
            out.writerow(["" if c != "note" else MISSING_NOTE for c in columns] + [job])


def write_report(out_dir: str, text: str, rows: list[dict], missing: list[str], columns, reference: str) -> list[str]:
    """``out_dir``/table.md (``text``), rows.csv and the figures (PNG, SVG and a TensorBoard file in ``out_dir``);
    returns the files written."""
    from torch.utils.tensorboard import SummaryWriter

    from .figures import energy_figure, loss_figure, save

    os.makedirs(out_dir, exist_ok=True)
    written = [os.path.join(out_dir, "table.md"), os.path.join(out_dir, "rows.csv")]
    with open(written[0], "w") as fh:
        fh.write(text + "\n")
    write_csv(written[1], rows, missing, columns)
    figures = {"loss_vs_members": loss_figure(rows, reference), "energy_vs_frame": energy_figure(energy_traces(rows))}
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
    columns = COLUMNS + (f"loss_vs_{args.reference}", "note")
    text = table(rows, columns) + missing_list(missing)
    print(text)
    if args.plot:
        written = write_report(os.path.join(args.paths[0], "report"), text, rows, missing, columns, args.reference)
        print(f"\nwrote {', '.join(written)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
