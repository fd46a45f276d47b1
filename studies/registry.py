"""The studies of model §15 (``simsim study NAME``): the registry and its one entry point.

In: a study name, a resolved configuration (or a study TOML file: an ordinary run file plus an
optional ``[study]`` table of study options), an output directory, a seed, where to run (Dask
scheduler address, workers) and study options.  Out, in the output directory, for every study:
a results table (``results.parquet`` and ``results.csv``), ``summary.json``, PNG plots and the
resolved configuration ``config.toml``; each study's module lists its own further files.

Studies (:data:`STUDIES`, name → function ``f(cfg, out_dir, seed, scheduler, n_workers,
progress, **options) -> summary``):

- ``uncalibrated-delay`` (model §15.1): :func:`studies.uncalibrated.run_uncalibrated`;
- ``white-light-bias`` (model §15.2): :func:`studies.wl_bias.run_wl_bias`;
- ``feed-forward`` (model §15.3): :func:`studies.feedforward.run_feedforward`;
- ``calibration`` (model §14): :func:`studies.calibration.study_calibration`;
- ``knee`` (model §15.4): :func:`studies.knee.run_knee`;
- ``narrow-angle`` (model §17): :func:`studies.narrow_angle.run_narrow_angle`.

This module imports the studies; no study imports it (shared helpers are in
:mod:`studies.common`).  A study TOML file keeps the physical configuration (validated by
:mod:`fullsim.mission.config`, every key known) apart from the study's own options, which live
under ``[study]`` and are validated by the study.  Options passed as keyword arguments override
those of the file; on the command line each ``--option KEY=VALUE`` goes through
:func:`studies.common.parse_option`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from fullsim.mission.config import Config
from studies.calibration import study_calibration
from studies.common import load_study_config, merge_options
from studies.feedforward import run_feedforward
from studies.knee import run_knee
from studies.narrow_angle import run_narrow_angle
from studies.uncalibrated import run_uncalibrated
from studies.wl_bias import run_wl_bias

__all__ = ["STUDIES", "run_study"]

#: The studies of the global grid campaign (they refuse a narrow-angle configuration).
GRID_STUDIES = ("uncalibrated-delay", "knee", "calibration")

#: Every packaged study by its command-line name.
STUDIES: dict[str, Callable[..., dict[str, Any]]] = {
    "uncalibrated-delay": run_uncalibrated,
    "white-light-bias": run_wl_bias,
    "feed-forward": run_feedforward,
    "calibration": study_calibration,
    "knee": run_knee,
    "narrow-angle": run_narrow_angle,
}


def run_study(
    name: str,
    cfg: Config | str | Path | None,
    out_dir: str | Path,
    seed: int | None = None,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Run one study of model §15 and write its outputs in ``out_dir``.

    Parameters
    ----------
    name : str
        One of :data:`STUDIES`.
    cfg : Config, path or None
        The resolved configuration, or a study TOML file (its ``[study]`` table gives
        options), or None for the model defaults.
    out_dir : str or Path
        Output directory (created).  Rerunning the same command in it resumes: finished
        simulator batches and sweep points are reused.
    seed : int, optional
        Run seed (default ``run.seed`` of the configuration).
    scheduler : None, "synchronous", address or distributed.Client
        Where the parallel work runs (see :func:`studies.runner.run_tasks`): default an
        embedded loopback ``LocalCluster``.
    n_workers : int, optional
        Workers of the embedded cluster (default: one per usable core).
    progress : bool
        Progress bars.
    **options
        Study options (see each study's module); dotted keys reach nested tables
        (``**{"check.enabled": False}``).  They override the file's ``[study]`` table.

    Returns
    -------
    dict
        The summary written to ``summary.json``, with ``outputs`` ({file: path}).

    Raises
    ------
    ValueError
        Unknown study or option, or invalid option values (before anything is written).
    ConfigError
        Invalid configuration.
    """
    if name not in STUDIES:
        raise ValueError(f"unknown study {name!r}; allowed: {', '.join(STUDIES)}")
    file_options: dict[str, Any] = {}
    if cfg is None or isinstance(cfg, (str, Path)):
        cfg, file_options = load_study_config(cfg)
    elif not isinstance(cfg, Config):
        raise TypeError(f"cfg must be a Config or a path, got {type(cfg).__name__}")
    if name in GRID_STUDIES and cfg.schedule.mode != "grid":
        raise ValueError(
            f"study {name!r} needs a grid configuration (schedule.mode = 'grid'); this one has "
            f"schedule.mode = {cfg.schedule.mode!r} (its study is narrow-angle)"
        )
    opts = merge_options(file_options, options)
    seed = cfg.run.seed if seed is None else int(seed)
    if seed != cfg.run.seed:
        cfg = cfg.with_overrides(run={"seed": seed})
    common = dict(scheduler=scheduler, n_workers=n_workers, progress=progress)
    return STUDIES[name](cfg, out_dir, seed, **common, **opts)
