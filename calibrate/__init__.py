"""Calibration of the surrogate's white-light law from full-simulator runs (model §14).

Public surface: :func:`run_calibration` (simulate, fit, write the calibration file),
:func:`fit_law` (the weighted fit of pooled block statistics), :func:`plot_law`,
:func:`calibration_config` (every error but the white-light process off).
"""

from calibrate.core import calibration_config, fit_law, plot_law, run_calibration

__all__ = ["calibration_config", "fit_law", "plot_law", "run_calibration"]
