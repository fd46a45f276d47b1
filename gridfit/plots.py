"""Grid solution (model §13) figure: errors on the sky and against the formal errors.

In: the estimated catalog table of :mod:`gridfit.app` (positions, formal errors, errors against
the truth).  Out: ``errors.png`` — sky maps (Hammer projection, ecliptic) of the position errors
in λ cos β, β and of the parallax error, and histograms of error / formal error for positions,
proper motions and parallax beside N(0, 1).  Uses a bare matplotlib ``Figure`` (Agg canvas), so
it never touches pyplot's global state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["plot_errors"]


def plot_errors(path: str | Path, cat: pd.DataFrame, title: str = "") -> Path:
    """Draw the error maps and histograms of an estimated catalog.

    Parameters
    ----------
    path : str or Path
        Output PNG.
    cat : DataFrame
        Columns ``lon_rad, lat_rad, err_lon_uas, err_lat_uas, err_pm_lon_uas_per_yr,
        err_pm_lat_uas_per_yr, err_plx_uas`` and the matching ``sigma_*`` columns.
    title : str
        Figure title.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    fig = Figure(figsize=(15, 8.5))
    FigureCanvasAgg(fig)
    # A fixed layout: matplotlib's constrained layout measured every tick label of the six
    # panels twice and took half of this function's time (~1 s of the grid fit's command).
    fig.subplots_adjust(left=0.035, right=0.99, bottom=0.065, top=0.92, wspace=0.14, hspace=0.22)
    lon = np.mod(cat["lon_rad"].to_numpy() + np.pi, 2 * np.pi) - np.pi
    lat = cat["lat_rad"].to_numpy()
    maps = [
        ("err_lon_uas", "error in λ cos β [µas]"),
        ("err_lat_uas", "error in β [µas]"),
        ("err_plx_uas", "parallax error [µas]"),
    ]
    for k, (col, label) in enumerate(maps):
        ax = fig.add_subplot(2, 3, k + 1, projection="hammer")
        v = cat[col].to_numpy()
        lim = float(np.nanpercentile(np.abs(v), 98)) or 1.0
        sc = ax.scatter(-lon, lat, c=v, s=6, cmap="coolwarm", vmin=-lim, vmax=lim)
        ax.set_title(label, fontsize=10, pad=14)  # above the top latitude labels
        ax.grid(True, alpha=0.3)
        ax.set_xticklabels([])
        fig.colorbar(sc, ax=ax, orientation="horizontal", shrink=0.7, pad=0.07)
    hists = [
        (["err_lon_uas", "err_lat_uas"], ["sigma_lon_uas", "sigma_lat_uas"], "positions"),
        (
            ["err_pm_lon_uas_per_yr", "err_pm_lat_uas_per_yr"],
            ["sigma_pm_lon_uas_per_yr", "sigma_pm_lat_uas_per_yr"],
            "proper motions",
        ),
        (["err_plx_uas"], ["sigma_plx_uas"], "parallax"),
    ]
    x = np.linspace(-5, 5, 201)
    for k, (errs, sigs, label) in enumerate(hists):
        ax = fig.add_subplot(2, 3, 4 + k)
        z = np.concatenate(
            [cat[e].to_numpy() / cat[s].to_numpy() for e, s in zip(errs, sigs, strict=True)]
        )
        rms = float(np.sqrt(np.mean(z**2)))
        ax.hist(
            z,
            bins=np.linspace(-5, 5, 51),
            density=True,
            alpha=0.6,
            label=f"actual/formal, RMS {rms:.3f}",
        )
        ax.plot(x, np.exp(-0.5 * x**2) / np.sqrt(2 * np.pi), "k-", lw=1, label="N(0, 1)")
        med = np.median(np.concatenate([cat[s].to_numpy() for s in sigs]))
        unit = "µas/yr" if "pm" in errs[0] else "µas"
        ax.set_title(f"{label}: error / formal error (median σ {med:.3g} {unit})", fontsize=10)
        ax.set_xlabel("error / formal error")
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110, format="png")
    return path
