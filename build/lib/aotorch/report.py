"""Tables from finished runs: ``python -m aotorch.report DIR [--by key,key] [--reference kf]``.

Collects every summary.json under DIR (a Hydra multirun folder, or several), prints one markdown row per run
sorted by the ``--by`` keys, and the loss of coherent energy against the reference law, (E_ref - E) / E_ref, as
in the paper's figures 2 and 3, for runs that share everything but the law: the same ``setup_id`` (telescope,
atmosphere with its change, WFS, DM, noise, steps, burn-in, seed, dtype) and, for laws on a turbulence model,
the same ``model_id``. A run without a unique reference gets no loss and a note saying why.
"""
from __future__ import annotations

import argparse
import glob
import json
import os

COLUMNS = ("telescope", "noise_variance", "controller", "members", "piston", "gain", "ar1", "driving_noise", "seed",
           "steps", "coherent_energy", "residual_variance", "ms_per_step")


def load(paths: list[str]) -> list[dict]:
    rows = []
    for path in paths:
        for f in sorted(glob.glob(os.path.join(path, "**", "summary.json"), recursive=True)):
            with open(f) as fh:
                row = json.load(fh)
            row["_path"] = os.path.dirname(f)
            rows.append(row)
    return rows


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aotorch.report", description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", help="folders searched recursively for summary.json")
    ap.add_argument("--by", default="telescope,noise_variance,driving_noise,controller,members,gain,ar1")
    ap.add_argument("--reference", default="kf", help="law the losses are measured against")
    args = ap.parse_args(argv)
    rows = load(args.paths)
    if not rows:
        print(f"aotorch.report: error: no summary.json under {', '.join(args.paths)}")
        return 2
    rows = with_loss(rows, args.reference)
    keys = [k for k in args.by.split(",") if k]
    rows.sort(key=lambda r: tuple((str(type(r.get(k))), r.get(k) if r.get(k) is not None else "") for k in keys))
    print(table(rows, COLUMNS + (f"loss_vs_{args.reference}", "note")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
