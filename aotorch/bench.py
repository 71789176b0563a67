"""Device-agnostic benchmark of one control step of a law, stage by stage, against the cost model.

    python -m aotorch.bench --telescope 40m --members 197 --device cpu --dtype float32 --solver eigh

For each law that names its stages (:meth:`aotorch.controllers.base.Controller.stages`: the ensemble laws) it
builds the real system and controller (timing the build), feeds random slopes, and times ``controller.step``
(warm-up, then ``--repeats`` timed steps, each synchronised on CUDA, interleaved with as many timings of the
batched analysis alone so that both medians see the same machine) as a whole and stage by stage (the ensemble
laws: POL slopes, Fried model on the ensemble, gather to domains, Gram, square root, transform, scatter, piston
fit, driving-noise draw, forecast, command fit; the law's timers wrap its stage methods from outside,
:meth:`~aotorch.controllers.base.Controller.timed`), the simulated frame around it (atmosphere, DM, WFS) and the
batched analysis alone (:meth:`~aotorch.controllers.base.Controller.update`). Next to it, from the law's own
:meth:`~aotorch.controllers.base.Controller.local_problem`: the machine's batched-GEMM rate on the Gram's shapes,
the cost-model floor of the analysis at that rate (:func:`aotorch.linalg.analysis_flops`), and the same analysis
as a Python loop over domains in torch and in numpy / scipy (what a user would otherwise write), with the
speed-ups. Medians of the timed repeats (stage times: means over the staged steps); ratios are within one run.
Results print as markdown tables and, with ``--json``, to a file.
"""
from __future__ import annotations

import argparse
import dataclasses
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
from omegaconf import OmegaConf

from .cache import write_json_atomic
from .config import compose, parse_config
from .controllers import CONTROLLERS
from .controllers.layered import layered_form
from .estimation.models import DRIVING_NOISE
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


def timed_laws(model: str = "frozen_flow") -> list[str]:
    """The registered laws that name their stages on ``model`` (the ones the bench times: on the layered state,
    the law's layered form), in the registry's order."""
    out = []
    for name, law in CONTROLLERS.items():
        cls = layered_form(law.cls) if model == "layered" else law.cls
        if cls is not None and cls.stages():
            out.append(name)
    return out


def _fields(law: str) -> set[str]:
    return {f.name for f in dataclasses.fields(CONTROLLERS[law].schema)}


def _config(telescope: str, law: str, members: int, device: str, dtype: str, solver: str,
            domains_per_side: int | None = None, model: str = "frozen_flow") -> dict:
    """The app's own config (conf/) with the law's schema and the turbulence ``model`` (conf/model), each bench
    setting applied where the schema declares its field: ``members``, ``solver``, divergence checks off (random
    slopes are not turbulence) and ``domains_per_side`` (None: the telescope's)."""
    settings = {"members": members, "solver": solver, "divergence_ratio": 1e30, "collapse_ratio": 0,
                "domains_per_side": domains_per_side}
    cfg = OmegaConf.to_container(compose([f"telescope={telescope}", f"model={model}", f"sim.device={device}",
                                          f"sim.dtype={dtype}", "sim.steps=2", "sim.burn_in=0",
                                          "sim.progress=false"]), resolve=False)
    fields = _fields(law)
    cfg["controller"] = {"name": law, **{k: v for k, v in settings.items() if k in fields and v is not None}}
    return cfg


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


def numpy_analysis(Xf: np.ndarray, HXf: np.ndarray, y: np.ndarray, r_inv: np.ndarray, rho: float) -> np.ndarray:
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


def _frame(system, u: torch.Tensor):
    """What the loop does per frame around the law: turbulence, DM, residual variance, WFS slopes."""
    plant = system.plant
    residual = system.atmosphere.step() - plant.dm.surface(u)
    return residual_variance(residual, plant.pupil_index), plant.wfs.slopes(residual)


def bench_law(telescope: str, law: str, members: int, device: str, dtype: str, solver: str, warmup: int,
              repeats: int, loops: bool, domains_per_side: int | None = None, model: str = "frozen_flow") -> dict:
    """One row: build, step, stages and, for a law with a local problem, the analysis, its kernels, the loops over
    domains, the GEMM rate and the floor (None for a law without one)."""
    t0 = time.perf_counter()
    built = build_run(parse_config(_config(telescope, law, members, device, dtype, solver, domains_per_side, model)))
    build_s = time.perf_counter() - t0
    system, ctrl = built.system, built.controller
    plant = system.plant
    dev, g = plant.device, plant.geometry
    gen = torch.Generator(device=dev).manual_seed(1)
    y = torch.randn(g.n_slopes, generator=gen, device=dev, dtype=plant.dtype)
    for _ in range(warmup):
        ctrl.step(y)
    problem = ctrl.local_problem(y)
    # steps and analyses interleaved, so that both medians see the same machine (its speed drifts)
    step_ms, analysis_ms = [], []
    for _ in range(repeats):
        step_ms += _time(lambda: ctrl.step(y), dev, 0, 1)
        if problem is not None:
            analysis_ms += _time(lambda: ctrl.update(y), dev, 1 if not analysis_ms else 0, 1)
    frame_ms = _time(lambda: _frame(system, ctrl.zeros_command()), dev, warmup, repeats)
    stages = Stages(dev)
    with ctrl.timed(stages):
        _time(lambda: ctrl.step(y), dev, 0, repeats)
    per_step = stages.per_step(repeats)
    stages_ms = {"simulate frame": statistics.median(frame_ms),
                 **{name: per_step[name] for name in ctrl.stages() if name in per_step}}
    row = {"telescope": telescope, "law": law if model == "frozen_flow" else f"{law} ({model})", "model": model,
           "members": getattr(ctrl.cfg, "members", None), "device": str(dev),
           "dtype": dtype, "solver": getattr(ctrl.cfg, "solver", None), "threads": torch.get_num_threads(),
           "workers": get_workers(), "domains_per_side": getattr(ctrl.cfg, "domains_per_side", None),
           "build_s": build_s, "step_ms": statistics.median(step_ms), "stages_ms": stages_ms,
           "step_hz": 1e3 / statistics.median(step_ms), "repeats": repeats}
    row.update(_analysis(ctrl, problem, statistics.median(analysis_ms) if analysis_ms else None, dev, warmup,
                         repeats))
    if loops and problem is not None:
        row.update(_domain_loops(problem, dev, max(1, min(repeats, 3))))
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def _analysis(ctrl, problem, analysis_ms: float | None, dev, warmup: int, repeats: int) -> dict:
    """The analysis of the law's :meth:`local_problem`: its kernels (Gram, square root, transform) on the law's own
    path, the GEMM rate on the Gram's shapes, the cost model and its floor; None where the law has none."""
    keys = ("domains", "n_rows", "p_rows", "analysis_ms", "kernels_ms", "analysis_gflop", "gflops", "gemm_gflops",
            "floor_ms", "iterations")
    if problem is None:
        return dict.fromkeys(keys)
    B, n_rows, p_rows, members = problem.batch, problem.X.shape[-2], problem.HX.shape[-2], problem.HX.shape[-1]
    solver = ctrl.cfg.solver
    prior = (members - 1) / problem.inflation
    A, Cd = ensemble_gram(problem.HX, problem.y, problem.r_inv, prior)
    workers = ctrl.eigh_workers(A.shape[:-2].numel())      # the square root on the law's own path
    w, W = square_root(A, Cd, prior, solver=solver, workers=workers)
    kernels = {"gram": lambda: ensemble_gram(problem.HX, problem.y, problem.r_inv, prior),
               "sqrt": lambda: square_root(A, Cd, prior, solver=solver, workers=workers),
               "transform": lambda: apply_transform(problem.X, w, W)}
    kernel_ms = {k: statistics.median(_time(fn, dev, warmup, repeats)) for k, fn in kernels.items()}
    rate = gemm_gflops(B, p_rows, members, dev, problem.HX.dtype)
    # Newton-Schulz: the iterations this batch takes (the slowest entry sets them: the batch runs its GEMMs)
    iterations = int(newton_schulz_root(A, prior)[1].max()) if solver == "newton_schulz" else 0
    flops = analysis_flops(B, n_rows, p_rows, members, solver, iterations=iterations)
    return {"domains": B, "n_rows": n_rows, "p_rows": p_rows, "analysis_ms": analysis_ms, "kernels_ms": kernel_ms,
            "analysis_gflop": flops / 1e9, "gflops": flops / 1e6 / sum(kernel_ms.values()), "gemm_gflops": rate,
            "floor_ms": flops / 1e6 / rate, "iterations": iterations if solver == "newton_schulz" else None}


def _domain_loops(problem, dev, repeats) -> dict:
    """The batched analysis again as a Python loop over the unpadded domains: torch, then numpy / scipy."""
    b = problem.batched()
    sizes, rho = list(zip(b.rows, b.obs)), b.inflation

    def torch_loop():
        return [etkf_analysis(b.X[i, :r], b.HX[i, :q], b.y[i, :q], b.r_inv[i, :q], rho, validate=False)
                for i, (r, q) in enumerate(sizes)]

    Xn, HXn, yn, rn = (t.detach().cpu().double().numpy() for t in (b.X, b.HX, b.y, b.r_inv))

    def numpy_loop():
        return [numpy_analysis(Xn[i, :r], HXn[i, :q], yn[i, :q], rn[i, :q], rho) for i, (r, q) in enumerate(sizes)]

    return {"loop_torch_ms": statistics.median(_time(torch_loop, dev, 1, repeats)),
            "loop_numpy_ms": statistics.median(_time(numpy_loop, torch.device("cpu"), 1, repeats))}


def stage_columns(rows: list[dict]) -> list[str]:
    """The stages of every row, each after the stage it follows in its row's order (so that one law's extra
    stages sit between the shared ones)."""
    out: list[str] = []
    for r in rows:
        prev = None
        for name in r["stages_ms"]:
            if name not in out:
                out.insert(out.index(prev) + 1 if prev is not None else 0, name)
            prev = name
    return out


def _fmt(value, spec: str) -> str:
    return "" if value is None else format(value, spec)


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
        analysis = r["analysis_ms"]
        ratios = (" | ".join([f"{(r['step_ms'] - analysis) / analysis:.2f}", f"{r['analysis_gflop']:.2f}",
                              f"{r['gemm_gflops']:.0f}", f"{r['floor_ms']:.1f}", f"{analysis / r['floor_ms']:.2f}"])
                  if analysis is not None else " | | | | ")
        loops = (f"{r['loop_torch_ms']:.1f} | {r['loop_numpy_ms']:.1f} | {r['loop_numpy_ms'] / analysis:.1f}"
                 if "loop_numpy_ms" in r else " | | ")
        lines.append(f"| {r['telescope']} | {r['law']} | {_fmt(r['domains'], '')} | {_fmt(r['n_rows'], '')} | "
                     f"{_fmt(r['p_rows'], '')} | {_fmt(r['members'], '')} | {r['build_s']:.2f} | {r['step_ms']:.1f} | "
                     f"{_fmt(analysis, '.1f')} | {ratios} | {loops} | {r['peak_rss_mb']:.0f} |")
    columns = stage_columns(rows)
    lines += ["", "| telescope | law | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 2)]
    for r in rows:
        cells = [f"{r['stages_ms'][s]:.2f}" if s in r["stages_ms"] else "" for s in columns]
        lines.append(f"| {r['telescope']} | {r['law']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aotorch.bench", description=__doc__.split("\n")[0],
                                 epilog="Time on a quiet machine: other processes slow threaded runs.")
    ap.add_argument("--telescope", default="16m", help=f"comma list of {', '.join(TELESCOPES)} (default 16m)")
    timed = timed_laws()
    ap.add_argument("--laws", default=",".join(timed), help=f"comma list of {', '.join(timed)} (the laws with "
                    f"stages; with --models layered: {', '.join(timed_laws('layered'))}; default "
                    f"{', '.join(timed)}); the first row is the baseline")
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
    ap.add_argument("--models", default="frozen_flow", help="comma list of turbulence models (conf/model: "
                    "frozen_flow, ar1, layered; default frozen_flow), each timed for every law")
    ap.add_argument("--json", help="write the results to this file (atomically)")
    args = ap.parse_args(argv)
    telescopes = [t for t in args.telescope.split(",") if t]
    laws = [s for s in args.laws.split(",") if s]
    models = [s for s in args.models.split(",") if s]
    try:
        if not telescopes or any(t not in TELESCOPES for t in telescopes):
            raise ConfigError(f"--telescope: must list {', '.join(TELESCOPES)}, got {args.telescope!r}")
        if not models or any(m not in DRIVING_NOISE for m in models):
            raise ConfigError(f"--models: must list {', '.join(DRIVING_NOISE)}, got {args.models!r}")
        for model in models:
            if not laws or any(law not in timed_laws(model) for law in laws):
                raise ConfigError(f"--laws: must list laws with stages on model {model} "
                                  f"({', '.join(timed_laws(model))}), got {args.laws!r}")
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
        # the --domains-per-side sweep applies to the laws that have the field
        sweeps = {law: partitions if "domains_per_side" in _fields(law) else [None] for law in laws}
        configs = len(telescopes) * len(models) * sum(len(sweep) for sweep in sweeps.values())
        print(f"aotorch.bench: building and timing {configs} configurations", file=sys.stderr, flush=True)
        rows = []
        for t in telescopes:
            for model in models:
                for law in laws:
                    for d in sweeps[law]:
                        rows.append(bench_law(t, law, args.members, args.device, args.dtype, args.solver,
                                              args.warmup, args.repeats, not args.no_loops, d, model))
                        print(f"aotorch.bench: {t} {model} {law} {d or ''} done", file=sys.stderr, flush=True)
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
