"""Shared fixtures: headless plotting, a seeded test-scale schedule, the gpu marker, and an
external Dask scheduler with one worker started as separate processes on localhost."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import matplotlib
import pytest

matplotlib.use("Agg")

from tests.helpers import CONFIGS, ROOT, TESTS_DIR, VENV_BIN  # noqa: F401


def pytest_configure(config):
    """One torch thread: the kernels are batched, and two cores are shared with BLAS.  No
    compiled kernels unless a test asks (tests/fastsim/test_compiled.py): they give the same
    bits, and the suite's process would otherwise compile once its work passes the default's
    threshold (fullsim.compiled), at a cost of tens of seconds in whichever test that is."""
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("SIMSIM_COMPILE", "0")


def pytest_collection_modifyitems(config, items):
    """Skip `gpu` tests where CUDA is absent."""
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except ImportError:
        has_cuda = False
    if has_cuda:
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def config_test_scale():
    """The test-scale configuration (configs/test.toml)."""
    from fullsim.mission.config import load_config

    return load_config(CONFIGS / "test.toml")


@pytest.fixture(scope="session")
def schedule_test_scale(config_test_scale):
    """The test-scale schedule, generated once per session."""
    from fullsim.mission.schedule import make_schedule

    return make_schedule(config_test_scale)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=15)


@pytest.fixture(scope="module")
def external_scheduler(tmp_path_factory):
    """The address of a Dask scheduler and one 1-thread worker, started with the ``dask`` CLI
    as separate processes bound to 127.0.0.1 (module scope: each test module gets fresh ones).

    The worker imports the project from this checkout and the runner's test task functions
    (tests.runner_tasks) by name, so the repository root goes on its PYTHONPATH (not tests/,
    whose subpackages are named after the packages they test).
    """
    d = tmp_path_factory.mktemp("dask")
    sched_file = d / "scheduler.json"
    dask_cli = str(VENV_BIN / "dask")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT)
    common = dict(env=env, cwd=d, start_new_session=True, stdout=subprocess.DEVNULL)
    procs = []
    try:
        with open(d / "scheduler.log", "wb") as log:
            procs.append(
                subprocess.Popen(
                    [dask_cli, "scheduler", "--host", "127.0.0.1", "--port", "0"]
                    + ["--scheduler-file", str(sched_file), "--no-dashboard"],
                    stderr=log,
                    **common,
                )
            )
        deadline = time.monotonic() + 60.0
        while not sched_file.exists() and time.monotonic() < deadline:
            assert procs[0].poll() is None, (d / "scheduler.log").read_text()
            time.sleep(0.05)
        with open(d / "worker.log", "wb") as log:
            procs.append(
                subprocess.Popen(
                    [dask_cli, "worker", "--scheduler-file", str(sched_file), "--host"]
                    + ["127.0.0.1", "--nthreads", "1", "--nworkers", "1", "--no-dashboard"],
                    stderr=log,
                    **common,
                )
            )
        from distributed import Client

        address = json.loads(sched_file.read_text())["address"]
        with Client(address, set_as_default=False) as client:
            client.wait_for_workers(1, timeout=60)
        yield address
    finally:
        for proc in reversed(procs):
            _stop(proc)
