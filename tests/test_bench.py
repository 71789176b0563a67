"""python -m aotorch.bench: the JSON row of every configuration (the keys issue 11 lists), the LETKF partitions
option, and its argument errors (one line, exit 2). Tiny sizes, one repeat: a smoke test of the tool, not a
timing."""
from __future__ import annotations

import json

from aotorch.bench import main

KEYS = {"step_ms", "analysis_ms", "stages_ms", "gemm_gflops", "floor_ms", "loop_torch_ms", "loop_numpy_ms",
        "peak_rss_mb", "threads", "solver", "domains", "n_rows", "p_rows", "domains_per_side"}


def test_bench_rows_and_partitions(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["--telescope", "8m", "--laws", "etkf,letkf", "--members", "8", "--repeats", "1", "--warmup", "0",
                 "--threads", "1", "--domains-per-side", "2,3", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["law"], r["domains_per_side"]) for r in rows] == [("etkf", None), ("letkf", 2), ("letkf", 3)]
    for r in rows:
        assert KEYS <= set(r), KEYS - set(r)
        assert r["threads"] == 1 and r["solver"] == "eigh" and r["analysis_ms"] > 0 and r["floor_ms"] > 0
        assert {"simulate frame", "pol", "fried", "gram", "sqrt", "transform", "draw", "forecast", "fit"} <= set(
            r["stages_ms"])
        assert ({"gather", "scatter", "piston"} <= set(r["stages_ms"])) == (r["law"] == "letkf")   # its own stages
    etkf, two, three = rows
    assert etkf["domains"] == 1 and etkf["n_rows"] == 241          # the 8 m telescope's 241 actuators, one domain
    assert two["domains"] < three["domains"] <= 9 and two["n_rows"] > three["n_rows"]   # more domains, smaller
    table = capsys.readouterr().out
    assert table.count("| 8m | letkf |") == 4                      # two rows in each of the two tables


def test_bench_times_the_layered_state(tmp_path):
    """--models frozen_flow,layered: one row per model; the layered LETKF's domains hold the cells of three layers
    (more rows than the actuator state's [phi_k; phi_{k-1}]) and its stages are the LETKF's."""
    out = tmp_path / "bench.json"
    assert main(["--telescope", "8m", "--laws", "letkf", "--models", "frozen_flow,layered", "--members", "8",
                 "--repeats", "1", "--warmup", "0", "--threads", "1", "--no-loops", "--json", str(out)]) == 0
    flow, layered = json.loads(out.read_text())["rows"]
    assert (flow["law"], layered["law"]) == ("letkf", "letkf (layered)")
    assert layered["model"] == "layered" and layered["n_rows"] > flow["n_rows"]
    assert set(flow["stages_ms"]) == set(layered["stages_ms"])


def test_bench_argument_errors(capsys):
    for argv in (["--domains-per-side", "0"], ["--domains-per-side", "x"], ["--laws", "kf"], ["--members", "1"],
                 ["--models", "layered,foo"], ["--laws", "kf", "--models", "frozen_flow,layered"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("aotorch.bench: error: ") and len(err) == 1, err
