"""Plots people look at (headless, Agg): the schedule's sky map, and the studies' figures.

In: tables of the schedule, catalogs and study results.  Out: PNG files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure

__all__ = ["plot_sky", "wrap_lon"]


def wrap_lon(lon_rad: np.ndarray) -> np.ndarray:
    """Longitude in (−π, π] for Mollweide axes, east to the left as on the sky."""
    return -np.angle(np.exp(1j * np.asarray(lon_rad)))


def plot_sky(
    target,
    fields: np.ndarray,
    catalog: pd.DataFrame,
    obs: pd.DataFrame,
    title: str = "",
):
    """Sky map of the schedule: field centres and grid stars coloured by observation count.

    Parameters
    ----------
    target : path or matplotlib Axes
        A PNG to write (a new figure), or an Axes with the ``"mollweide"`` projection to draw
        on (e.g. ``fig.add_subplot(projection="mollweide")``).
    fields : ndarray[n_fields, 3]
        Field-centre unit vectors (ecliptic).
    catalog : DataFrame
        Catalog table (``lon_rad``, ``lat_rad``, ``is_guide``).
    obs : DataFrame
        Observation table (``star_id``).
    """
    grid = catalog[~catalog["is_guide"]]
    counts = np.bincount(obs["star_id"].to_numpy(), minlength=len(catalog))[
        grid["star_id"].to_numpy()
    ]
    f_lon = np.arctan2(fields[:, 1], fields[:, 0])
    f_lat = np.arcsin(np.clip(fields[:, 2], -1, 1))
    if isinstance(target, (str, Path)):
        fig = Figure(figsize=(10, 5.6), dpi=100)
        ax = fig.add_subplot(111, projection="mollweide")
    else:
        ax, fig = target, target.figure
    ax.scatter(wrap_lon(f_lon), f_lat, s=6, marker="+", c="0.6", lw=0.6, label="field centres")
    sc = ax.scatter(
        wrap_lon(grid["lon_rad"].to_numpy()),
        grid["lat_rad"].to_numpy(),
        s=4,
        c=counts,
        cmap="viridis",
        label="grid stars",
    )
    fig.colorbar(sc, ax=ax, orientation="horizontal", fraction=0.05, pad=0.06).set_label(
        "observations per grid star"
    )
    ax.grid(True, lw=0.3)
    ax.set_xticklabels([])
    ax.set_title(title or "Schedule: fields and grid stars (ecliptic, Mollweide)")
    ax.legend(loc="lower right", fontsize=7, markerscale=2)
    if not isinstance(target, (str, Path)):
        return ax
    path = Path(target)
    fig.savefig(path)
    return path
