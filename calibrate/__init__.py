"""Calibration of the surrogate's white-light law from full-simulator runs (SPEC 14)."""

from calibrate.core import calibration_config, fit_law, run_calibration

__all__ = ["calibration_config", "fit_law", "run_calibration"]
