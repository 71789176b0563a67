"""Device-agnostic benchmark of one control step of the ensemble laws, against the paper's cost model.

    python -m aotorch.bench --telescope 40m --members 197 --device cpu --dtype float32

For each law it builds the real system and controller, feeds random slopes, and times ``controller.step``
(warm-up, then ``--repeats`` timed steps, each synchronised on CUDA) and the batched analysis alone; it
reports medians, the cost-model flop counts and the achieved GFLOP/s, and ratios against the first law
(the baseline) measured in the same run. Results print as a markdown table and, with ``--json``, to a file.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from datetime import date

import torch

from .cache import write_json_atomic
from .config import compose, parse_config
from .run import build_run
from .schema import ConfigError

TELESCOPES = ("8m", "16m", "40m")


def analysis_flops(B: int, n: int, p: int, m: int) -> float:
    """Cost model of B ETKF analyses of n state rows and p observations with m members:
    Gram Y'^T R^-1 Y' 2 p m^2, eigh ~9 m^3, P and W 4 m^3, mean weights 2 p m + 2 m^2, update X'(w + W) 2 n m^2."""
    return B * (2 * p * m * m + 13 * m ** 3 + 2 * p * m + 2 * m * m + 2 * n * m * m)


def _config(telescope: str, law: str, members: int, device: str, dtype: str):
    """The app's own config (conf/) for this law, with divergence checks off (random slopes are not turbulence)."""
    return compose([f"telescope={telescope}", f"controller={law}", f"controller.members={members}",
                    "controller.divergence_ratio=1e30", "controller.collapse_ratio=0", f"sim.device={device}",
                    f"sim.dtype={dtype}", "sim.steps=2", "sim.burn_in=0"])


def _time(fn, device: torch.device, warmup: int, repeats: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        out.append(1e3 * (time.perf_counter() - t0))
    return out


def bench_law(telescope: str, law: str, members: int, device: str, dtype: str, warmup: int, repeats: int) -> dict:
    """Median ms of one full control step and of the analysis alone, with the cost-model flop count."""
    plant = (built := build_run(parse_config(_config(telescope, law, members, device, dtype)))).system.plant
    ctrl = built.controller
    g = plant.geometry
    gen = torch.Generator(device=plant.device).manual_seed(1)
    y = torch.randn(g.n_slopes, generator=gen, device=plant.device, dtype=plant.dtype)
    step_ms = _time(lambda: ctrl.step(y), plant.device, warmup, repeats)
    f, n = ctrl.forecast, g.n_actuators
    HX = plant.fried.apply(f.X[n:])
    analysis_ms = _time(lambda: ctrl.transform(f.X[n:], HX, y, f.a), plant.device, warmup, repeats)
    if law == "letkf":
        B, n_rows, p_rows = ctrl.n_domains, ctrl.n_max // 2, ctrl.p_max
    else:
        B, n_rows, p_rows = 1, n, g.n_slopes
    flops = analysis_flops(B, n_rows, p_rows, members)
    med = statistics.median(analysis_ms)
    return {"telescope": telescope, "law": law, "members": members, "device": str(plant.device), "dtype": dtype,
            "domains": B, "n_rows": n_rows, "p_rows": p_rows, "step_ms": statistics.median(step_ms),
            "analysis_ms": med, "analysis_gflop": flops / 1e9, "gflops": flops / 1e6 / med,
            "step_hz": 1e3 / statistics.median(step_ms), "repeats": repeats}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aotorch.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--telescope", choices=TELESCOPES, default="16m")
    ap.add_argument("--laws", default="etkf,letkf", help="comma list; the first is the baseline")
    ap.add_argument("--members", type=int, default=197)
    ap.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", help="write the results to this file (atomically)")
    args = ap.parse_args(argv)
    laws = [s for s in args.laws.split(",") if s]
    try:
        if not laws or any(law not in ("etkf", "letkf") for law in laws):
            raise ConfigError(f"--laws: must list etkf and/or letkf, got {args.laws!r}")
        if args.members < 2 or args.repeats < 1 or args.warmup < 0:
            raise ConfigError("--members must be >= 2, --repeats >= 1, --warmup >= 0")
        rows = [bench_law(args.telescope, law, args.members, args.device, args.dtype, args.warmup, args.repeats)
                for law in laws]
    except ConfigError as err:
        print(f"aotorch.bench: error: {err}")
        return 2
    base = rows[0]
    print(f"# {date.today()} {platform.processor() or platform.machine()} torch {torch.__version__} "
          f"threads {torch.get_num_threads()} {rows[0]['device']} {args.dtype}")
    print("| law | domains | rows n | obs p | m | analysis ms | cost-model GFLOP | GFLOP/s | step ms | "
          "step Hz | speed-up vs " + base["law"] + " |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['law']} | {r['domains']} | {r['n_rows']} | {r['p_rows']} | {r['members']} | "
              f"{r['analysis_ms']:.2f} | {r['analysis_gflop']:.3f} | {r['gflops']:.1f} | {r['step_ms']:.2f} | "
              f"{r['step_hz']:.0f} | {base['step_ms'] / r['step_ms']:.2f} |")
    if args.json:
        write_json_atomic(args.json, {"rows": rows, "argv": vars(args), "date": str(date.today()),
                                      "cpu_count": os.cpu_count()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
