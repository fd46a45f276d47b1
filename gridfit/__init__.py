"""The global grid solution (model §13): delay measurements in, five-parameter catalog out.

``solve`` fits stars and tiles by Gauss–Newton with per-tile elimination and a supernodal
Cholesky of the star system in a nested-dissection order; ``score`` compares a solution with
the truth and ``catalog_table`` gives the estimated catalog with its per-star errors;
``fit_schedule`` does both for a schedule; ``run_gridfit`` is the ``simsim gridfit`` command;
``synthetic_delays`` makes exact (plus noise) delays for tests.
"""

from gridfit.app import fit_schedule, run_gridfit
from gridfit.score import catalog_table, score
from gridfit.solver import GridFitError, GridSolution, solve
from gridfit.synthetic import synthetic_delays

__all__ = [
    "solve",
    "GridSolution",
    "GridFitError",
    "score",
    "catalog_table",
    "synthetic_delays",
    "run_gridfit",
    "fit_schedule",
]
