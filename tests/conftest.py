"""Shared fixtures: headless plotting, a seeded test-scale schedule, and the gpu marker."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def pytest_configure(config):
    """One torch thread: the kernels are batched, and two cores are shared with BLAS."""
    import torch

    torch.set_num_threads(1)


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
def test_config():
    """The test-scale configuration (configs/test.toml)."""
    from fullsim.config import load_config

    return load_config(CONFIGS / "test.toml")


@pytest.fixture(scope="session")
def test_schedule(test_config):
    """The test-scale schedule, generated once per session."""
    from fullsim.schedule import make_schedule

    return make_schedule(test_config)
