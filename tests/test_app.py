"""``python -m aotorch`` (the Hydra app) end to end, as a user runs it: exit status, summary.json, TensorBoard
events (read back with tensorboard's own reader), config errors and multirun sweeps.

Every run writes under a pytest tmp dir (hydra.run.dir / hydra.sweep.dir, sim.cache_dir); the repository is
the working directory, so the app finds conf/ exactly as from a checkout. Each invocation costs mostly
interpreter + torch start-up, so all of them are launched once, concurrently (one per core), by the module
fixture ``app_runs``; the tests then inspect the results.
"""
from __future__ import annotations

import glob
import json
import math
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
from conftest import load_run, state_of

from aotorch.run import run_experiment
from aotorch.schema import ConfigError

REPO = Path(__file__).resolve().parent.parent
SUMMARY_KEYS = {"telescope", "controller", "n_actuators", "n_subaps", "n", "p", "steps", "burn_in",
                "coherent_energy", "residual_variance", "open_loop_variance", "wall_s", "ms_per_step", "device",
                "dtype", "seed"}
STEPS, BURN_IN = 300, 50
CUDA = torch.cuda.is_available()


def app_env() -> dict:
    env = dict(os.environ)
    env.pop("HYDRA_FULL_ERROR", None)          # the default user experience: no stack traces
    env.setdefault("OMP_NUM_THREADS", "1")     # small 8 m runs: intra-op threads only add contention
    return env


def summaries(folder: Path) -> list[Path]:
    return sorted(Path(p) for p in glob.glob(str(folder / "**" / "summary.json"), recursive=True))


# ---------------------------------------------------------------------------------------------- the runs

SHORT = ("sim.steps=50", "sim.burn_in=10")
# (id, overrides, the field the one-line error must name, or a tuple of acceptable fields). The app runs the ids
# of BAD_CLI as a user would (one subprocess each: one line on stderr, exit 2, nothing written); every other case
# goes through the same parse_config / run_experiment in-process (test_bad_input_is_one_config_error_line), which
# costs no interpreter start-up. The CLI cases cover each way an error reaches the user: a range, a type, an
# unknown key, a cross-field check, a failure found while building (a file as the cache dir, CUDA, a Riccati
# solve that cannot converge) and Hydra's own override parser (controller=null).
BAD_CLI = ("gain", "gain_text", "unknown_field", "burn_in", "cache_dir_file", "controller_null", "cuda",
           "kf_max_iter", "steps_huge", "change_typo", "change_below_null", "sweep_without_m", "law_sweep_field")
BAD = [
    ("gain", ("controller.gain=-1",), "controller.gain"),
    ("noise", ("wfs.noise_variance=-0.1",), "wfs.noise_variance"),
    ("threshold0", ("telescope.transmission_threshold=0",), "telescope.transmission_threshold"),
    ("threshold1.5", ("telescope.transmission_threshold=1.5",), "telescope.transmission_threshold"),
    ("burn_in", ("sim.steps=10", "sim.burn_in=20"), "sim.burn_in"),
    ("dtype", ("sim.dtype=float16",), "sim.dtype"),
    ("steps", ("sim.steps=-5",), "sim.steps"),
    ("kf_ar1", ("controller=kf", "controller.ar1=1.0"), "controller.ar1"),    # unknown: it is model.ar1
    ("model_ar1", ("controller=kf", "model.ar1=1.0"), "model.ar1"),
    ("gain_text", ("controller.gain=abc",), "controller.gain"),
    ("unknown_field", ("controller.foo=1",), "controller.foo"),
    ("cache_dir_file", ("controller=kf", "sim.cache_dir=/etc/hostname"), "sim.cache_dir"),
    ("controller_null", ("controller=null",), "controller"),
    ("kf_no_noise", ("controller=kf", "wfs.noise_variance=0"), "wfs.noise_variance"),
    ("fractions", ("atmosphere.fractions=[0.5,0.5,0.5]",), "atmosphere.fractions"),
    ("cuda", ("sim.device=cuda",), "sim.device"),
    # beyond the obvious ranges: malformed lists, non-finite layer parameters, an impossible geometry and a
    # Riccati solve that cannot converge; config.py promises a one-line ConfigError naming the field for
    # "every error a user can make"
    ("fractions_text", ("atmosphere.fractions=[a,b,c]",), "atmosphere.fractions"),
    ("speeds_scalar", ("atmosphere.speeds=5",), "atmosphere.speeds"),
    ("speeds_inf", ("atmosphere.speeds=[inf,1,1]",), "atmosphere.speeds"),
    ("pixels_per_subap", ("telescope.pixels_per_subap=2",),
     ("telescope.pixels_per_subap", "telescope.transmission_threshold")),
    ("kf_max_iter", ("controller=kf", "controller.max_iter=1"), ("controller.max_iter", "controller.tol")),
    # what grows with the run length is under the memory guard (the estimate names sim.steps)
    ("steps_huge", ("sim.steps=1000000000",), "sim.steps"),
    ("steps_limit", ("sim.steps=100000000", "sim.max_memory_gb=1"), "sim.steps"),
    # a turbulence change typed on the command line: bad values and keys name the change's field
    ("change_typo", ("atmosphere.change={at_step:10,r00:0.3}",), "atmosphere.change.r00"),
    ("change_nan", ("atmosphere.change={at_step:10,r0:nan}",), "atmosphere.change.r0"),
    ("change_wind0", ("atmosphere.change={at_step:10,wind_scale:0}",), "atmosphere.change.wind_scale"),
    ("change_no_step", ("atmosphere.change.r0=0.3",), "atmosphere.change.at_step"),
    ("change_nothing", ("atmosphere.change.at_step=10",), "atmosphere.change"),
    ("change_late", ("atmosphere.change={at_step:60,r0:0.3}",), "atmosphere.change.at_step"),
    ("change_below_null", ("atmosphere.change=null", "atmosphere.change.at_step=10"), "atmosphere.change.at_step"),
    ("change_speeds_per_layer", ("atmosphere.change={at_step:10,speeds:[1.0]}",), "atmosphere.change.speeds"),
    ("change_speeds_and_scale", ("atmosphere.change={at_step:10,speeds:[1,2,3],wind_scale:2}",),
     "atmosphere.change.speeds"),
    ("change_directions_per_layer", ("atmosphere.change={at_step:10,directions:[0,90]}",),
     "atmosphere.change.directions"),
    # a sweep preset needs -m; a law's field in a sweep over laws gets the hint that works
    ("sweep_without_m", ("experiment=fig2_quick",), "-m"),
    ("law_sweep_field", ("-m", "controller=etkf,letkf", "controller.members=32"), "++controller.members"),
]
BAD_SUBPROCESS = [c for c in BAD if c[0] in BAD_CLI]
BAD_IN_PROCESS = [c for c in BAD if c[0] not in BAD_CLI]
# Hydra rejects these itself (unknown option of a config group): non-zero exit, names the group
HYDRA_BAD = [("telescope99m", ("telescope=99m",), "telescope"), ("controller_foo", ("controller=foo",), "controller")]


def with_short(overrides):
    touches_steps = any(o.startswith(("sim.steps=", "sim.burn_in=")) for o in overrides)
    flags = tuple(o for o in overrides if o.startswith("-"))           # -m before the overrides, as typed
    return (*flags, *(() if touches_steps else SHORT), *(o for o in overrides if not o.startswith("-")))


def jobs() -> dict[str, tuple[str, ...]]:
    """name -> the app's arguments (after the common hydra.run.dir / sim.progress / sim.cache_dir)."""
    out = {
        "default": (f"sim.steps={STEPS}", f"sim.burn_in={BURN_IN}"),
        "steps0_40m": ("telescope=40m", "sim.steps=0"),
        "multirun": ("-m", "controller.gain=0.3,0.5", "sim.steps=100", "sim.burn_in=10"),
        "short": ("sim.steps=10",),
        "help": ("--help",),
        "change_cli": ("atmosphere.change={at_step:20,r0:0.3,wind_scale:1.5}", "sim.steps=50", "sim.burn_in=10"),
        "change_dotted": ("atmosphere.change.at_step=20", "atmosphere.change.r0=0.3",
                          "atmosphere.change.wind_scale=1.5", "sim.steps=50", "sim.burn_in=10"),
        "law_sweep": ("-m", "controller=etkf,letkf", "++controller.members=8", "sim.steps=30", "sim.burn_in=5"),
    }
    for name, overrides, _ in BAD_SUBPROCESS + HYDRA_BAD:
        if name == "cuda" and CUDA:
            continue
        out[name] = with_short(overrides)
    return out


@pytest.fixture(scope="module")
def app_runs(tmp_path_factory, cache_dir):
    """name -> (tmp dir of the run, CompletedProcess); the runs go concurrently, one per core. The 40 m build
    writes its offline results to the session's cache, where the README's 40 m block (tests/test_docs.py) reads
    them, checksums checked, instead of forming the 40 m reconstructor a second time."""
    root = tmp_path_factory.mktemp("app")

    def one(item):
        name, args = item
        tmp = root / name
        tmp.mkdir()
        out_dir = f"hydra.sweep.dir={tmp / 'multi'}" if "-m" in args else f"hydra.run.dir={tmp / 'run'}"
        own = cache_dir if name == "steps0_40m" else tmp / "cache"
        cache = [] if any(a.startswith("sim.cache_dir=") for a in args) else [f"sim.cache_dir={own}"]
        cmd = [sys.executable, "-m", "aotorch", *args, out_dir, "sim.progress=false", *cache]
        proc = subprocess.run(cmd, cwd=REPO, env=app_env(), capture_output=True, text=True, timeout=300)
        return name, (tmp, proc)

    # longest first, so that the pool does not end on a long run alone
    order = sorted(jobs().items(), key=lambda kv: kv[0] not in ("default", "multirun", "steps0_40m"))
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        return dict(pool.map(one, order))


# ---------------------------------------------------------------------------------------------- default run


@pytest.fixture(scope="module")
def default_run(app_runs):
    tmp, proc = app_runs["default"]
    return tmp / "run", proc


@pytest.fixture(scope="module")
def default_summary(default_run):
    run_dir, proc = default_run
    assert proc.returncode == 0, proc.stderr
    return json.loads((run_dir / "summary.json").read_text())


@pytest.fixture(scope="module")
def events(default_run, default_summary):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(default_run[0]), size_guidance={"scalars": 0})   # 0: keep every event
    acc.Reload()
    return acc


def test_default_run_exits_0_and_prints_the_result(default_run):
    _, proc = default_run
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "telescope=8m" in proc.stdout and "controller=integrator" in proc.stdout
    assert f"steps={STEPS}" in proc.stdout and "coherent_energy=" in proc.stdout


def test_summary_keys_and_geometry(default_summary):
    s = default_summary
    assert SUMMARY_KEYS <= set(s), SUMMARY_KEYS - set(s)
    assert (s["telescope"], s["controller"]) == ("8m", "integrator")
    assert (s["n_actuators"], s["n_subaps"], s["n"], s["p"]) == (241, 208, 482, 416)
    assert (s["steps"], s["burn_in"], s["seed"]) == (STEPS, BURN_IN, 0)
    assert (s["device"], s["dtype"]) == ("cpu", "float64")


def test_summary_metrics_are_consistent(default_summary):
    s = default_summary
    assert 0.5 < s["coherent_energy"] <= 1.0                      # the default 8 m loop is closed
    assert 0 < s["residual_variance"] < 0.05 * s["open_loop_variance"]
    # Jensen: mean(exp(-s2)) >= exp(-mean(s2))
    assert s["coherent_energy"] >= math.exp(-s["residual_variance"]) * (1 - 1e-12)
    assert s["wall_s"] > 0 and s["ms_per_step"] > 0
    assert s["ms_per_step"] <= 1e3 * s["wall_s"]


def test_tensorboard_event_file_is_written(default_run, default_summary):
    assert glob.glob(str(default_run[0] / "events.out.tfevents.*"))


def test_tensorboard_per_frame_coherent_energy(events):
    tags = events.Tags()["scalars"]
    assert "coherent_energy/frame" in tags and "residual_variance/frame" in tags
    ce = events.Scalars("coherent_energy/frame")
    rv = events.Scalars("residual_variance/frame")
    assert [e.step for e in ce] == list(range(STEPS))            # one value per frame, every frame
    assert [e.step for e in rv] == list(range(STEPS))
    for e, r in zip(ce, rv):
        # both stored as float32: the rounding of sigma^2 (relative 6e-8) moves exp(-sigma^2) by sigma^2 * 6e-8
        assert e.value == pytest.approx(math.exp(-r.value), rel=1e-6 * (1 + r.value))


def test_tensorboard_running_mean_matches_summary(events, default_summary):
    tags = events.Tags()["scalars"]
    assert "coherent_energy/running_mean" in tags
    rm = events.Scalars("coherent_energy/running_mean")
    assert [e.step for e in rm] == list(range(BURN_IN, STEPS))   # after the burn-in only
    assert rm[-1].value == pytest.approx(default_summary["coherent_energy"], abs=1e-6)
    # and the summary is the mean of the logged per-frame values (float32 in the event file)
    ce = [e.value for e in events.Scalars("coherent_energy/frame")][BURN_IN:]
    assert sum(ce) / len(ce) == pytest.approx(default_summary["coherent_energy"], rel=1e-6)
    rv = [e.value for e in events.Scalars("residual_variance/frame")][BURN_IN:]
    assert sum(rv) / len(rv) == pytest.approx(default_summary["residual_variance"], rel=1e-6)


# ---------------------------------------------------------------------------------------------- steps = 0


def test_steps_0_at_40m_writes_the_geometry_only(app_runs):
    tmp, proc = app_runs["steps0_40m"]
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp / "run" / "summary.json").read_text())
    assert s["telescope"] == "40m" and s["steps"] == 0
    assert (s["n_actuators"], s["n_subaps"], s["n"], s["p"]) == (5177, 5016, 10354, 10032)
    assert "coherent_energy" not in s                              # nothing was simulated
    assert not glob.glob(str(tmp / "run" / "events.out.tfevents.*"))


# ---------------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("name, overrides, field", BAD_SUBPROCESS, ids=[c[0] for c in BAD_SUBPROCESS])
def test_bad_input_fails_with_one_clear_line(app_runs, name, overrides, field):
    if name == "cuda" and CUDA:
        pytest.skip("a CUDA device is available: sim.device=cuda is valid here")
    tmp, proc = app_runs[name]
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("aotorch: error: "), lines[0]
    fields = (field,) if isinstance(field, str) else field
    assert any(f in lines[0] for f in fields), lines[0]
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert not summaries(tmp), summaries(tmp)
    assert not (tmp / "run").exists(), list((tmp / "run").rglob("*"))        # nothing half-written: no run folder


@pytest.mark.parametrize("name, overrides, field", BAD_IN_PROCESS, ids=[c[0] for c in BAD_IN_PROCESS])
def test_bad_input_is_one_config_error_line(tmp_path, name, overrides, field):
    """What main() turns into 'aotorch: error: <line>' and exit 2: a ConfigError of one line that names the field,
    raised before anything is written."""
    with pytest.raises(ConfigError) as err:
        run_experiment(load_run(tmp_path / "cache", with_short(overrides)), str(tmp_path / "run"))
    line = str(err.value)
    assert "\n" not in line, line
    fields = (field,) if isinstance(field, str) else field
    assert any(f in line for f in fields), line
    assert not (tmp_path / "run").exists() or not list((tmp_path / "run").iterdir())


@pytest.mark.parametrize("name, overrides, group", HYDRA_BAD, ids=[c[0] for c in HYDRA_BAD])
def test_unknown_preset_is_rejected_by_hydra(app_runs, name, overrides, group):
    tmp, proc = app_runs[name]
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr
    assert group in proc.stderr
    assert not summaries(tmp)


def test_help_lists_every_field(app_runs):
    from aotorch.config import RunConfig
    _, proc = app_runs["help"]
    assert proc.returncode == 0, proc.stderr
    for group in ("telescope", "atmosphere", "wfs", "dm", "sim", "model", "profiler"):
        schema = RunConfig.__dataclass_fields__[group].default_factory
        for name in schema.__dataclass_fields__:
            assert f"    {group}.{name} (" in proc.stdout, f"{group}.{name}"


def test_a_short_run_halves_the_default_burn_in(app_runs):
    tmp, proc = app_runs["short"]
    assert proc.returncode == 0, proc.stderr
    assert "aotorch: note: sim.burn_in = 5 " in proc.stdout
    (summary,) = summaries(tmp)
    assert json.loads(summary.read_text())["burn_in"] == 5


def test_a_change_typed_on_the_command_line_runs(app_runs):
    # the whole node and its dotted fields (a null change is created with its defaults) give the same run
    got = []
    for name in ("change_cli", "change_dotted"):
        tmp, proc = app_runs[name]
        assert proc.returncode == 0, proc.stderr
        (summary,) = summaries(tmp)
        got.append(json.loads(summary.read_text()))
    assert got[0]["coherent_energy"] == got[1]["coherent_energy"]
    assert got[0]["setup_id"] == got[1]["setup_id"] != app_runs_setup(app_runs)


def app_runs_setup(app_runs) -> str:
    """setup_id of the stationary default run (a change must change it)."""
    (summary,) = summaries(app_runs["default"][0])
    return json.loads(summary.read_text())["setup_id"]


# ---------------------------------------------------------------------------------------------- multirun


def test_a_sweep_over_laws_names_its_jobs_without_override_grammar(app_runs):
    tmp, proc = app_runs["law_sweep"]
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.parent.name for p in summaries(tmp / "multi"))
    assert names == [f"{j}_controller.members=8,controller={law},sim.burn_in=5,sim.steps=30"
                     for j, law in enumerate(("etkf", "letkf"))], names


def test_multirun_sweep_writes_one_summary_per_job(app_runs):
    tmp, proc = app_runs["multirun"]
    assert proc.returncode == 0, proc.stderr
    found = summaries(tmp / "multi")
    assert len(found) == 2, found
    runs = [json.loads(p.read_text()) for p in found]
    assert sorted(s["gain"] for s in runs) == [0.3, 0.5]
    for s in runs:
        assert s["steps"] == 100 and s["burn_in"] == 10 and 0 < s["coherent_energy"] <= 1
    assert not (tmp / "run").exists()                               # a sweep writes only under its sweep dir


# ---------------------------------------------------------------------------------------------- TensorBoard hparams


def _hparam_keys(folder: Path) -> set[str]:
    """The hparams of the session start info that the run wrote into ``folder``'s TensorBoard files."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.hparams import plugin_data_pb2

    keys: set[str] = set()
    for path in glob.glob(str(folder / "events.out.tfevents.*")):
        for event in EventFileLoader(path).Load():
            for value in event.summary.value:
                if value.metadata.plugin_data.plugin_name == "hparams":
                    data = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
                    if data.HasField("session_start_info"):
                        keys |= set(data.session_start_info.hparams)
    return keys


def test_every_law_writes_the_same_hparams(tmp_path, default_run):
    # TensorBoard's HParams table of a logdir with several laws takes its columns from one run's keys: every run
    # writes the union of every law's fields, the model and the profiler, so a frozen_flow KF and an AR1 KF differ
    from aotorch.controllers import CONTROLLERS
    from aotorch.run import hparams

    runs = {law: load_run(tmp_path / "cache", [f"controller={law}", *state_of(law)]) for law in CONTROLLERS}
    keys = {law: set(hparams(run)) for law, run in runs.items()}
    assert all(k == keys["kf"] for k in keys.values())
    assert {"model.driving_noise", "model.ar1", "profiler", "dtype", "burn_in", "controller.gain",
            "controller.members", "controller.mode"} <= keys["kf"]
    integrator, etkf = hparams(runs["integrator"]), hparams(runs["etkf"])
    assert math.isnan(integrator["controller.members"])
    assert etkf["controller.members"] == runs["etkf"].controller.members
    assert integrator["model.driving_noise"] == "" and etkf["model.driving_noise"] == "frozen_flow"
    ar1 = hparams(load_run(tmp_path / "cache", ["controller=kf", "model=ar1"]))
    assert ar1["model.driving_noise"] == "ar1" != hparams(runs["kf"])["model.driving_noise"]
    assert _hparam_keys(default_run[0]) == keys["integrator"]          # what the run itself wrote
