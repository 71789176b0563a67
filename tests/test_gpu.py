"""CUDA runs agree with CPU runs (skipped without a GPU)."""
import pytest
import torch

from aotorch.config import compose, parse_config
from aotorch.loop import run_loop
from aotorch.run import build_run

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def _run(device, controller, steps, tmp_path, extra=()):
    cfg = parse_config(compose([f"controller={controller}", f"sim.device={device}", f"sim.steps={steps}",
                                "sim.burn_in=50", f"sim.cache_dir={tmp_path}", *extra]))
    built = build_run(cfg)
    return run_loop(built.system, built.controller, steps, seed=0)


def test_kf_run_on_cuda_equals_cpu(tmp_path):
    """Same seed, same host-drawn WFS noise, no other randomness: the runs agree to rounding (float64)."""
    cpu = _run("cpu", "kf", 200, tmp_path)
    gpu = _run("cuda", "kf", 200, tmp_path)
    torch.testing.assert_close(gpu.sigma2, cpu.sigma2, rtol=1e-6, atol=1e-9)


def test_letkf_run_on_cuda_matches_cpu_statistically(tmp_path):
    """The ensemble noise comes from each device's own generator, so only the statistics agree."""
    cpu = _run("cpu", "letkf", 600, tmp_path, ["controller.members=32"])
    gpu = _run("cuda", "letkf", 600, tmp_path, ["controller.members=32"])
    e_cpu = torch.exp(-cpu.sigma2[100:]).mean()
    e_gpu = torch.exp(-gpu.sigma2[100:]).mean()
    assert abs(float(e_cpu - e_gpu)) < 0.05, (float(e_cpu), float(e_gpu))
