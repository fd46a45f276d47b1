"""A Python API for study scripts: schedule → simulation → grid fit → catalog error → plot.

In: configurations (load one, override what the study varies), schedule folders, delay
tables.  Out: catalog errors with their uncertainty, fitted laws and plots.  The command-line
studies are built from the same pieces; a user's own study is a short script of these calls
(``examples/`` holds two, run by the tests at the test scale).

- :func:`load_study_config` — a run or study TOML file (its ``[study]`` table apart);
- :func:`make_schedule_dir` — make and write a schedule (reused when already there:
  :func:`ensure_schedule`);
- :func:`run_mission` — a campaign at either fidelity on the parallel, resumable runner;
- :func:`add_field_error` — a user-defined field-dependent delay-line error (a Python callable
  of the normalised offsets) added to a run's delays, exact by linearity;
- :func:`grid_fit` — the grid solution of a delay table scored against the truth;
- :func:`fit_catalog_law`, :func:`catalog_law` — σ_catalog = σ₀ √(1 + (σ_u/σ_k)²);
- :func:`plot_catalog_error` — catalog error against a swept parameter, on a path or an Axes;
- :func:`narrow_angle_fit` — the per-visit narrow-angle solution (model §17) of a delay table.

For a single batch of observations in memory, :func:`fullsim.simulate_batch` and
:func:`fastsim.simulate_batch_fast` take schedule rows directly (and a ``field_error`` too).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fullsim.mission.config import Config
from studies.common import add_field_error, ensure_schedule, load_study_config, make_schedule_dir
from studies.mission import run_mission
from studies.uncalibrated import catalog_law, fit_catalog_law

__all__ = [
    "load_study_config",
    "make_schedule_dir",
    "ensure_schedule",
    "run_mission",
    "add_field_error",
    "GridFit",
    "grid_fit",
    "fit_catalog_law",
    "catalog_law",
    "plot_catalog_error",
    "narrow_angle_fit",
]


@dataclass
class GridFit:
    """A grid solution with its catalog and score (see :func:`grid_fit`).

    Attributes
    ----------
    solution : gridfit.GridSolution
    catalog : DataFrame
        Estimated catalog with per-star errors against the truth (µas, µas/yr).
    score : dict
        The catalog error (``err_pos_uas``, ``err_lon_uas``, ..., ``actual_over_formal_pos``)
        after the frame rotation and spin are removed, and what was removed.
    """

    solution: Any
    catalog: pd.DataFrame
    score: dict

    @property
    def err_pos_uas(self) -> float:
        """RMS position error per coordinate, µas."""
        return float(self.score["err_pos_uas"])

    @property
    def err_pos_err_uas(self) -> float:
        """Statistical error of :attr:`err_pos_uas` (RMS of 2N values: err/√(2N)), µas."""
        return self.err_pos_uas / np.sqrt(2.0 * self.solution.n_stars)


def grid_fit(
    delays: pd.DataFrame | str | Path, schedule: str | Path | dict, cfg: Config | None = None
) -> GridFit:
    """Solve the grid of a delay table and score it against the schedule's truth catalog.

    Parameters
    ----------
    delays : DataFrame or path
        Delay-measurement table (model §11) or its Parquet file.
    schedule : path or dict
        A schedule directory, or what :func:`fullsim.mission.schedule.read_schedule` returns.
    cfg : Config, optional
        Its ``gridfit`` section sets the solver options (default: the model's).

    Returns
    -------
    GridFit
    """
    from fullsim.mission.io import read_parquet
    from fullsim.mission.schedule import read_schedule
    from gridfit import fit_schedule

    sched = read_schedule(schedule) if isinstance(schedule, (str, Path)) else schedule
    if not isinstance(delays, pd.DataFrame):
        delays = read_parquet(delays)
    sol, cat, sc = fit_schedule(delays, sched, (cfg or Config()).gridfit)
    return GridFit(sol, cat, sc)


def narrow_angle_fit(
    delays: pd.DataFrame | str | Path,
    schedule: str | Path | dict,
    order: int = 2,
    rotation: bool = False,
):
    """Solve every visit of a narrow-angle delay table and score it against the truth.

    Parameters
    ----------
    delays : DataFrame or path
        Delay-measurement table (model §11) of a narrow-angle schedule, or its Parquet file.
    schedule : path or dict
        The narrow-angle schedule directory, or what ``read_schedule`` returns.
    order : int
        Polynomial order per orientation (0..6).
    rotation : bool
        Also fit a rotation of each orientation's baseline about the line of sight, with the
        references fixing the frame's orientation (docs/model/17_narrow_angle.md).

    Returns
    -------
    gridfit.narrow.NarrowSolution
        ``visits`` (one row per visit: the target's offset, formal and actual errors, µas),
        ``stars`` and ``summary`` (RMS target errors with uncertainties, actual/formal).
    """
    from fullsim.mission.io import read_parquet
    from fullsim.mission.schedule import read_schedule
    from gridfit.narrow import fit_narrow_angle

    sched = read_schedule(schedule) if isinstance(schedule, (str, Path)) else schedule
    if not isinstance(delays, pd.DataFrame):
        delays = read_parquet(delays)
    return fit_narrow_angle(delays, sched, order=order, rotation=rotation)


def plot_catalog_error(
    target,
    x: Sequence[float],
    err_uas: Sequence[float],
    err_err_uas: Sequence[float] | None = None,
    *,
    xlabel: str,
    label: str | None = None,
    title: str = "",
    logx: bool = False,
):
    """Catalog position error against a swept parameter, with error bars.

    Parameters
    ----------
    target : str, Path or matplotlib Axes
        A PNG path (a new figure is drawn and saved) or an Axes to draw on.
    x, err_uas, err_err_uas : sequences
        The parameter values, the catalog errors (µas) and their uncertainties.
    xlabel, label, title : str
        Axis label, legend label, title.
    logx : bool
        Logarithmic x axis (zeros are drawn at the left edge).

    Returns
    -------
    Path or Axes
        The file written, or the Axes drawn on.
    """
    from matplotlib.figure import Figure

    path = None
    if isinstance(target, (str, Path)):
        path = Path(target)
        fig = Figure(figsize=(6.4, 4.4), dpi=100, layout="constrained")
        ax = fig.subplots()
    else:
        ax = target
    x = np.asarray(x, dtype=np.float64)
    if logx:
        pos = x[x > 0]
        x = np.where(x > 0, x, pos.min() / 3.0 if len(pos) else 1.0)
        ax.set_xscale("log")
    ax.errorbar(x, err_uas, yerr=err_err_uas, fmt="o-", capsize=3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("catalog position error (µas)")
    ax.grid(True, lw=0.3)
    if title:
        ax.set_title(title, fontsize=9)
    if label:
        ax.legend()
    if path is None:
        return ax
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
