"""No result depends on scheduling: the same fixed-seed run gives the same bits whatever the number of worker
threads of the batched eigendecompositions, the order in which they take their matrices (random delays injected
into the workers), or the load. The intra-op thread count ``sim.threads`` is
a setting of the numerics (torch's reductions split their sums by thread), recorded in summary.json; at its
default, 1, no dynamic thread adjustment (MKL_DYNAMIC, OMP_DYNAMIC) has anything to lower."""
from __future__ import annotations

import random
import threading
import time

from conftest import load_run

import aotorch.linalg as linalg
from aotorch.run import run_experiment, set_threads

# 9 domains of 128 members: batch m^3 above the law's threshold, so the eigendecompositions go to the workers
LETKF = ("controller=letkf", "controller.members=128", "sim.steps=40", "sim.burn_in=10", "sim.image_interval=0")
KEYS = ("coherent_energy", "residual_variance", "open_loop_variance")


def _run(tmp_path, tag: str, *overrides: str) -> dict:
    summary = run_experiment(load_run(tmp_path / "cache", [*LETKF, *overrides]), str(tmp_path / tag))
    return {k: summary[k] for k in KEYS} | {"workers": summary["workers"], "threads": summary["threads"]}


def test_worker_counts_and_delays_change_no_bit(tmp_path, monkeypatch):
    ref = _run(tmp_path, "w1", "sim.threads=1", "sim.workers=1")
    assert ref["workers"] == 1 and ref["threads"] == 1
    for workers in (2, 3):
        got = _run(tmp_path, f"w{workers}", "sim.threads=1", f"sim.workers={workers}")
        assert got["workers"] == workers
        assert {k: got[k] for k in KEYS} == {k: ref[k] for k in KEYS}
    # random delays in every worker: other threads take the matrices
    pause, lock, solvers = random.Random(1), threading.Lock(), set()
    solve = linalg._eigh_into

    def sleep() -> None:
        with lock:
            seconds = pause.uniform(0, 0.003)
        time.sleep(seconds)

    def slow_solve(a, d, V):
        sleep()
        solvers.add(threading.get_ident())
        solve(a, d, V)

    monkeypatch.setattr(linalg, "_eigh_into", slow_solve)
    got = _run(tmp_path, "delays", "sim.threads=1", "sim.workers=2")
    assert {k: got[k] for k in KEYS} == {k: ref[k] for k in KEYS}
    assert len(solvers) == 2                                           # both workers solved matrices


def test_intra_op_threads_agree_to_rounding(tmp_path):
    # more intra-op threads split torch's reductions differently: the same run to rounding, not bit for bit
    one = _run(tmp_path, "t1", "sim.threads=1")
    try:
        two = _run(tmp_path, "t2", "sim.threads=2")
    finally:
        set_threads(1)                 # the suite's other tests run on one thread (conftest)
    assert two["threads"] == 2
    for k in KEYS:
        assert abs(one[k] - two[k]) <= 1e-9 * abs(one[k])
