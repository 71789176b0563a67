"""Shared fixtures: the composed configs of the real Hydra tree, one cache per session, one thread per test.

The small matrix work of the tests gains nothing from intra-op threads, and on a busy 2-core machine torch's and
BLAS's busy-waiting threads slow it down by an order of magnitude: every test runs with one torch thread and one
BLAS/OpenMP thread (threadpoolctl). Results do not depend on it (determinism is checked as set).
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest
import torch
from threadpoolctl import threadpool_limits

from aotorch.config import RunConfig, compose, parse_config
from aotorch.run import build_run, build_system

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    with threadpool_limits(limits=1):
        yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="session", autouse=True)
def user_cache(cache_dir):
    """The default ``sim.cache_dir`` (the per-user cache) of every run in the tests, subprocesses included, is the
    session's cache folder: the suite never reads or writes the user's own cache."""
    before = os.environ.get("AOTORCH_CACHE_DIR")
    os.environ["AOTORCH_CACHE_DIR"] = str(cache_dir)
    yield
    if before is None:
        os.environ.pop("AOTORCH_CACHE_DIR")
    else:
        os.environ["AOTORCH_CACHE_DIR"] = before


def load_run(cache_dir, overrides=()) -> RunConfig:
    """conf/config.yaml composed with ``overrides`` (as on the command line) and validated."""
    return parse_config(compose([f"sim.cache_dir={cache_dir}", "sim.progress=false", *overrides]))


def state_of(law: str) -> list[str]:
    """The overrides a law needs beside ``controller=<law>``: ``model=layered`` for a law that runs on the layered
    state only."""
    from aotorch.controllers import CONTROLLERS
    return ["model=layered"] if getattr(CONTROLLERS[law].cls, "layered_only", False) else []


def with_controller(run: RunConfig, **fields) -> RunConfig:
    """``run`` with controller fields replaced (validated again)."""
    return parse_config(dataclasses.asdict(dataclasses.replace(run, controller=dataclasses.replace(run.controller,
                                                                                                  **fields))))


__all__ = ["load_run", "state_of", "with_controller", "build_run", "build_system", "REPO"]
