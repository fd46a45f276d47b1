"""Shared tables and paths of the test suite (imported by test modules; fixtures are in
conftest.py)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
TESTS_DIR = ROOT / "tests"
VENV_BIN = Path(sys.executable).parent

#: Every error source but the white-light process switched off (errors section overrides).
NO_ERRORS = {
    "gauge_white_m": 0.0,
    "gauge_walk_m": 0.0,
    "delay_line_white_m": 0.0,
    "delay_line_walk_m": 0.0,
    "delay_line_zero_sigma_m": 0.0,
    "roll": False,
    "catalog": False,
    "photon": False,
    "readout": False,
    "as_built": False,
}
