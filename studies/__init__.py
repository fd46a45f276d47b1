"""SIMsim's studies: sweeps, the parallel resumable runner, plots and the command line.

Public surface for study scripts (:mod:`studies.api`, imported on first use): schedules
(:func:`make_schedule_dir`, :func:`ensure_schedule`), campaigns (:func:`run_mission`), a
user-defined field error (:func:`add_field_error`), grid fits scored against the truth
(:func:`grid_fit`), the catalog-error law (:func:`fit_catalog_law`, :func:`catalog_law`), plots
(:func:`plot_catalog_error`), the narrow-angle solution (:func:`narrow_angle_fit`) and the
packaged studies (:func:`run_study`, :data:`STUDIES`).
"""

from __future__ import annotations

from fullsim.mission.lazy import lazy_exports

_EXPORTS = {
    "load_study_config": "studies.api",
    "make_schedule_dir": "studies.api",
    "ensure_schedule": "studies.api",
    "run_mission": "studies.api",
    "add_field_error": "studies.api",
    "GridFit": "studies.api",
    "grid_fit": "studies.api",
    "fit_catalog_law": "studies.api",
    "catalog_law": "studies.api",
    "plot_catalog_error": "studies.api",
    "narrow_angle_fit": "studies.api",
    "run_study": "studies.registry",
    "STUDIES": "studies.registry",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports("studies", _EXPORTS)
