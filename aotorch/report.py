"""Tables from finished runs: ``python -m aotorch.report DIR [--by key,key] [--reference kf]``.

Collects every summary.json under DIR (a Hydra multirun folder, or several), prints one markdown row per run
sorted by the ``--by`` keys, and, when runs of the reference law exist with the same telescope, noise, seed
and turbulence model, the loss of coherent energy against it, (E_ref - E) / E_ref, as in the paper's figures 2 and 3.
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


def _model(r: dict):
    """The turbulence model of a Kalman-type run (None for laws without one, e.g. the integrator)."""
    return (r["driving_noise"], r.get("ar1"), r.get("horizon")) if "driving_noise" in r else None


def with_loss(rows: list[dict], reference: str) -> list[dict]:
    """Add ``loss_vs_<reference>`` = (E_ref - E) / E_ref for runs sharing telescope, noise, seed and turbulence
    model (driving_noise, ar1, horizon), where exactly one reference run has that key (a sweep of the reference
    itself gets no loss column). A law without a model (integrator) is compared when exactly one reference
    model ran on its telescope, noise and seed."""
    refs, seen = {}, set()
    for r in rows:
        if r["controller"] == reference and "coherent_energy" in r:
            key = (r["telescope"], r.get("noise_variance"), r["seed"], _model(r))
            if key in refs:
                seen.add(key)
            refs[key] = r["coherent_energy"]
    refs = {k: v for k, v in refs.items() if k not in seen}
    for r in rows:
        base = (r["telescope"], r.get("noise_variance"), r["seed"])
        if _model(r) is None:
            matches = [v for k, v in refs.items() if k[:3] == base]
            e_ref = matches[0] if len(matches) == 1 else None
        else:
            e_ref = refs.get(base + (_model(r),))
        if e_ref and "coherent_energy" in r:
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
    print(table(rows, COLUMNS + (f"loss_vs_{args.reference}",)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
