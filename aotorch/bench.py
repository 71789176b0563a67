"""Device-agnostic benchmark of one control step of the ensemble laws, stage by stage, against the cost model.

    python -m aotorch.bench --telescope 40m --members 197 --device cpu --dtype float32 --solver eigh

For each law it builds the real system and controller (timing the build), feeds random slopes, and times
``controller.step`` (warm-up, then ``--repeats`` timed steps, each synchronised on CUDA, interleaved with as many
timings of the batched analysis alone so that both medians see the same machine) as a whole and stage by
stage (POL slopes, Fried model on the ensemble, gather to domains, Gram, square root, transform, scatter, piston
fit, driving-noise draw, forecast, command fit), the simulated frame around it (atmosphere, DM, WFS) and the
batched analysis alone. Next to it: the machine's batched-GEMM rate on the Gram's shapes, the cost-model floor of
the analysis at that rate (:func:`aotorch.linalg.analysis_flops`), and the same analysis as a Python loop over
domains in torch and in numpy / scipy (what a user would otherwise write), with the speed-ups. Medians of the
timed repeats (stage times: means over the staged steps); ratios are within one run. Results print as markdown
tables and, with ``--json``, to a file.
"""
from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import time
from datetime import date

import numpy as np
import scipy.linalg
import torch

from .cache import write_json_atomic
from .config import compose, parse_config
from .linalg import (
    SOLVERS,
    analysis_flops,
    apply_transform,
    ensemble_gram,
    etkf_analysis,
    get_workers,
    newton_schulz_root,
    set_workers,
    square_root,
)
from .metrics import residual_variance
from .run import build_run, default_threads
from .schema import ConfigError
from .timing import Stages, sync

TELESCOPES = ("8m", "16m", "40m")
LAWS = ("etkf", "letkf")


def _config(telescope: str, law: str, members: int, device: str, dtype: str, solver: str,
            domains_per_side: int | None = None):
    """The app's own config (conf/) for this law, with divergence checks off (random slopes are not turbulence);
    ``domains_per_side`` (LETKF) None: the telescope's."""
    partition = [f"controller.domains_per_side={domains_per_side}"] if domains_per_side else []
    return compose([f"telescope={telescope}", f"controller={law}", f"controller.members={members}",
                    f"controller.solver={solver}", "controller.divergence_ratio=1e30", "controller.collapse_ratio=0",
                    f"sim.device={device}", f"sim.dtype={dtype}", "sim.steps=2", "sim.burn_in=0",
                    "sim.progress=false", *partition])


def _time(fn, device: torch.device, warmup: int, repeats: int) -> list[float]:
    """ms of each of ``repeats`` calls of fn() after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        out.append(1e3 * (time.perf_counter() - t0))
    return out


def gemm_gflops(B: int, p: int, m: int, device, dtype, warmup: int = 2, repeats: int = 5) -> float:
    """Batched-GEMM rate (GFLOP/s) of the Gram product Y^T Y on [B, p, m] batches on this machine."""
    g = torch.Generator(device=device).manual_seed(0)
    Y = torch.randn(B, p, m, generator=g, device=device, dtype=dtype)
    ms = statistics.median(_time(lambda: Y.mT @ Y, torch.device(device), warmup, repeats))
    return 2.0 * B * p * m * m / ms / 1e6


def numpy_etkf(Xf: np.ndarray, HXf: np.ndarray, y: np.ndarray, r_inv: np.ndarray, rho: float) -> np.ndarray:
    """One domain's ETKF analysis in numpy / scipy (Hunt et al. 2007), the reference a user would write."""
    m = Xf.shape[1]
    ym = HXf.mean(axis=1)
    Yp = HXf - ym[:, None]
    C = Yp.T * r_inv
    A = C @ Yp + (m - 1) / rho * np.eye(m)
    d, V = scipy.linalg.eigh(A)
    w = V @ ((V.T @ (C @ (y - ym))) / d)
    W = (V * np.sqrt((m - 1) / d)) @ V.T
    xm = Xf.mean(axis=1, keepdims=True)
    return xm + (Xf - xm) @ (w[:, None] + W)


def _domain_sizes(ctrl) -> tuple[list[int], list[int]]:
    """Per domain: rows of the observed block (its actuators) and observations (2 x its subapertures)."""
    rows = [len(a) for d in ctrl.decs for a in d.actuators]
    obs = [2 * len(s) for d in ctrl.decs for s in d.subaps]
    return rows, obs


def _frame(system, u: torch.Tensor):
    """What the loop does per frame around the law: turbulence, DM, residual variance, WFS slopes."""
    plant = system.plant
    residual = system.atmosphere.step() - plant.dm.surface(u)
    return residual_variance(residual, plant.pupil_index), plant.wfs.slopes(residual)


def bench_law(telescope: str, law: str, members: int, device: str, dtype: str, solver: str, warmup: int,
              repeats: int, loops: bool, domains_per_side: int | None = None) -> dict:
    """One row: build, step, stages, analysis, loops over domains, GEMM rate and floor."""
    t0 = time.perf_counter()
    built = build_run(parse_config(_config(telescope, law, members, device, dtype, solver, domains_per_side)))
    build_s = time.perf_counter() - t0
    system, ctrl = built.system, built.controller
    plant = system.plant
    dev, g = plant.device, plant.geometry
    gen = torch.Generator(device=dev).manual_seed(1)
    y = torch.randn(g.n_slopes, generator=gen, device=dev, dtype=plant.dtype)
    for _ in range(warmup):
        ctrl.step(y)
    f, n = ctrl.forecast, g.n_actuators
    HX = plant.fried.apply(f.X[n:])

    def analysis():
        ctrl.transform(f.X[n:], HX, y, f.a)

    # steps and analyses interleaved, so that both medians see the same machine (its speed drifts by up to 1.5x)
    step_ms, analysis_ms = [], []
    for _ in range(repeats):
        step_ms += _time(lambda: ctrl.step(y), dev, 0, 1)
        analysis_ms += _time(analysis, dev, 1 if not analysis_ms else 0, 1)
    analysis_ms = statistics.median(analysis_ms)
    frame_ms = _time(lambda: _frame(system, ctrl.zeros_command()), dev, warmup, repeats)
    stages = Stages(dev)
    ctrl.stage = stages
    _time(lambda: ctrl.step(y), dev, 0, repeats)
    del ctrl.stage
    stages_ms = stages.per_step(repeats)
    stages_ms["simulate frame"] = statistics.median(frame_ms)
    if law == "letkf":
        B, n_rows, p_rows = ctrl.n_domains, ctrl.n_max // 2, ctrl.p_max
        gather, _, _ = ctrl._layout[n]
        Xl, HXl, yl, r_inv = f.X[n:][gather], HX[ctrl.obs_gather], y[ctrl.obs_gather], ctrl.r_inv_local
    else:
        B, n_rows, p_rows = 1, n, g.n_slopes
        Xl, HXl, yl, r_inv = f.X[n:][None], HX[None], y[None], ctrl.r_inv[None]
    prior = (members - 1) / ctrl.cfg.inflation
    A, Cd = ensemble_gram(HXl, yl, r_inv, prior)
    workers = ctrl.eigh_workers(A.shape[:-2].numel())      # the square root on the law's own path
    w, W = square_root(A, Cd, prior, solver=solver, workers=workers)
    kernels = {"gram": lambda: ensemble_gram(HXl, yl, r_inv, prior),
               "sqrt": lambda: square_root(A, Cd, prior, solver=solver, workers=workers),
               "transform": lambda: apply_transform(Xl, w, W)}
    kernel_ms = {k: statistics.median(_time(fn, dev, warmup, repeats)) for k, fn in kernels.items()}
    rate = gemm_gflops(B, p_rows, members, dev, plant.dtype)
    # Newton-Schulz: the iterations this batch takes (the slowest entry sets them: the batch runs its GEMMs)
    iterations = int(newton_schulz_root(A, prior)[1].max()) if solver == "newton_schulz" else 0
    flops = analysis_flops(B, n_rows, p_rows, members, solver, iterations=iterations)
    row = {"telescope": telescope, "law": law, "members": members, "device": str(dev), "dtype": dtype,
           "solver": solver, "threads": torch.get_num_threads(), "workers": get_workers(), "domains": B,
           "n_rows": n_rows, "p_rows": p_rows,
           "domains_per_side": ctrl.cfg.domains_per_side if law == "letkf" else None,
           "build_s": build_s, "step_ms": statistics.median(step_ms), "analysis_ms": analysis_ms,
           "kernels_ms": kernel_ms, "stages_ms": stages_ms, "analysis_gflop": flops / 1e9,
           "gflops": flops / 1e6 / sum(kernel_ms.values()), "gemm_gflops": rate, "floor_ms": flops / 1e6 / rate,
           "step_hz": 1e3 / statistics.median(step_ms), "repeats": repeats,
           "iterations": iterations if solver == "newton_schulz" else None}
    if loops:
        row.update(_domain_loops(ctrl, law, Xl, HXl, yl, r_inv, dev, max(1, min(repeats, 3))))
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def _domain_loops(ctrl, law, Xl, HXl, yl, r_inv, dev, repeats) -> dict:
    """The batched analysis again as a Python loop over the unpadded domains: torch, then numpy / scipy."""
    rows, obs = _domain_sizes(ctrl) if law == "letkf" else ([Xl.shape[1]], [HXl.shape[1]])
    rho = ctrl.cfg.inflation

    def torch_loop():
        return [etkf_analysis(Xl[b, :r], HXl[b, :q], yl[b, :q], r_inv[b, :q], rho, validate=False)
                for b, (r, q) in enumerate(zip(rows, obs))]

    Xn, HXn, yn, rn = (t.detach().cpu().double().numpy() for t in (Xl, HXl, yl, r_inv))

    def numpy_loop():
        return [numpy_etkf(Xn[b, :r], HXn[b, :q], yn[b, :q], rn[b, :q], rho) for b, (r, q) in enumerate(zip(rows,
                                                                                                            obs))]

    return {"loop_torch_ms": statistics.median(_time(torch_loop, dev, 1, repeats)),
            "loop_numpy_ms": statistics.median(_time(numpy_loop, torch.device("cpu"), 1, repeats))}


STAGES = ("simulate frame", "pol", "fried", "gather", "gram", "sqrt", "transform", "scatter", "piston", "draw",
          "forecast", "fit")


def report(rows: list[dict]) -> str:
    """Markdown tables of the rows (the first row is the baseline of the speed-ups)."""
    r0 = rows[0]
    head = (f"# {date.today()} {platform.processor() or platform.machine()} torch {torch.__version__} "
            f"threads {r0['threads']} {r0['device']} {r0['dtype']} solver {r0['solver']}")
    lines = [head, "",
             "| telescope | law | domains | rows n | obs p | m | build s | step ms | analysis ms | outside / analysis |"
             " cost-model GFLOP | GEMM GFLOP/s | floor ms | analysis / floor | loop torch ms | loop numpy ms |"
             " speed-up vs numpy | peak RSS MB |",
             "|" + "---|" * 18]
    for r in rows:
        outside = r["step_ms"] - r["analysis_ms"]
        loops = (f"{r['loop_torch_ms']:.1f} | {r['loop_numpy_ms']:.1f} | {r['loop_numpy_ms'] / r['analysis_ms']:.1f}"
                 if "loop_numpy_ms" in r else " | | ")
        lines.append(f"| {r['telescope']} | {r['law']} | {r['domains']} | {r['n_rows']} | {r['p_rows']} | "
                     f"{r['members']} | {r['build_s']:.2f} | {r['step_ms']:.1f} | {r['analysis_ms']:.1f} | "
                     f"{outside / r['analysis_ms']:.2f} | {r['analysis_gflop']:.2f} | {r['gemm_gflops']:.0f} | "
                     f"{r['floor_ms']:.1f} | {r['analysis_ms'] / r['floor_ms']:.2f} | {loops} | "
                     f"{r['peak_rss_mb']:.0f} |")
    lines += ["", "| telescope | law | " + " | ".join(STAGES) + " |", "|" + "---|" * (len(STAGES) + 2)]
    for r in rows:
        cells = [f"{r['stages_ms'][s]:.2f}" if s in r["stages_ms"] else "" for s in STAGES]
        lines.append(f"| {r['telescope']} | {r['law']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aotorch.bench", description=__doc__.split("\n")[0],
                                 epilog="Time on a quiet machine: other processes slow 2-thread runs 5-45x.")
    ap.add_argument("--telescope", default="16m", help=f"comma list of {', '.join(TELESCOPES)} (default 16m)")
    ap.add_argument("--laws", default="etkf,letkf", help="comma list of etkf, letkf; the first row is the baseline")
    ap.add_argument("--members", type=int, default=197, help="ensemble size m (default 197, the paper's)")
    ap.add_argument("--solver", default="eigh", help=f"square root: {', '.join(SOLVERS)} (default eigh)")
    ap.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--workers", type=int, default=None, help="threads of the batched eigendecompositions, as the "
                    "app's sim.workers (default: the cores)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps first (default 3)")
    ap.add_argument("--repeats", type=int, default=20, help="timed steps, median reported (default 20)")
    ap.add_argument("--no-loops", action="store_true", help="skip the per-domain loops (torch, numpy)")
    ap.add_argument("--domains-per-side", default="", help="comma list of LETKF partitions to time (default: the "
                    "telescope's; e.g. 9,12,16 at 40 m)")
    ap.add_argument("--json", help="write the results to this file (atomically)")
    args = ap.parse_args(argv)
    telescopes = [t for t in args.telescope.split(",") if t]
    laws = [s for s in args.laws.split(",") if s]
    try:
        if not telescopes or any(t not in TELESCOPES for t in telescopes):
            raise ConfigError(f"--telescope: must list {', '.join(TELESCOPES)}, got {args.telescope!r}")
        if not laws or any(law not in LAWS for law in laws):
            raise ConfigError(f"--laws: must list etkf and/or letkf, got {args.laws!r}")
        if args.solver not in SOLVERS:
            raise ConfigError(f"--solver: must be one of {', '.join(SOLVERS)}, got {args.solver!r}")
        if args.members < 2 or args.repeats < 1 or args.warmup < 0 or any(
                n is not None and n < 1 for n in (args.threads, args.workers)):
            raise ConfigError("--members must be >= 2, --repeats >= 1, --warmup >= 0, --threads and --workers >= 1")
        sides = [d.strip() for d in args.domains_per_side.split(",") if d.strip()]
        if not all(d.isdigit() and int(d) >= 1 for d in sides):
            raise ConfigError(f"--domains-per-side: must list integers >= 1, got {args.domains_per_side!r}")
        partitions = [int(d) for d in sides] or [None]
        if args.threads:
            torch.set_num_threads(args.threads)
        set_workers(args.workers or default_threads())
        configs = len(telescopes) * sum(len(partitions) if law == "letkf" else 1 for law in laws)
        print(f"aotorch.bench: building and timing {configs} configurations", file=sys.stderr, flush=True)
        rows = []
        for t in telescopes:
            for law in laws:
                for d in partitions if law == "letkf" else [None]:
                    rows.append(bench_law(t, law, args.members, args.device, args.dtype, args.solver, args.warmup,
                                          args.repeats, not args.no_loops, d))
                    print(f"aotorch.bench: {t} {law} {d or ''} done", file=sys.stderr, flush=True)
    except ConfigError as err:
        print(f"aotorch.bench: error: {err}", file=sys.stderr)
        return 2
    print(report(rows))
    if args.json:
        write_json_atomic(args.json, {"rows": rows, "argv": vars(args), "date": str(date.today()),
                                      "cpu_count": os.cpu_count(), "machine": platform.machine(),
                                      "torch": torch.__version__})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
