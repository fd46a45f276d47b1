"""The tile terms of the grid fit (model §13) as the studies use them: what they absorb and leave.

In: per-observation errors or delays with their formal errors, tile ids and the observations'
schedule rows.  Out: residuals after each tile's terms are fitted away by weighted least
squares, and the truth-based χ²/dof of a delay file after them (before and with the grid fit's
excess noise).  Two tile models: the grid fit's own (an offset and two baseline rotations,
:func:`tile_projection`) and the wider [1, S] (an offset and the full δB·S, a per-tile
baseline-length change included, :func:`tile_fit_residuals`).  Used by the uncalibrated-delay
study (its delay-level columns) and the knee study (the projection of each case and the σ_u = 0
diagnostics); pure numpy, no simulation.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

__all__ = ["tile_fit_residuals", "tile_projection", "delay_chi2_after_tiles"]


def _per_tile_wls(err, sigma_m, tile_id, a) -> tuple[np.ndarray, np.ndarray, int]:
    """Residuals of ``err`` after a weighted least-squares fit on the columns ``a [N, p]`` tile
    by tile (weights 1/σ²); tiles with p observations or fewer are left out (NaN).  Returns
    (residuals, used, degrees of freedom of the used rows)."""
    err = np.asarray(err, np.float64)
    p = a.shape[1]
    w = 1.0 / np.asarray(sigma_m, np.float64) ** 2
    tiles, inv = np.unique(np.asarray(tile_id), return_inverse=True)
    normal = np.zeros((len(tiles), p, p))
    np.add.at(normal, inv, w[:, None, None] * a[:, :, None] * a[:, None, :])
    rhs = np.zeros((len(tiles), p))
    np.add.at(rhs, inv, (w * err)[:, None] * a)
    fitted = np.bincount(inv, minlength=len(tiles)) > p
    coef = np.zeros((len(tiles), p))
    coef[fitted] = np.linalg.solve(normal[fitted], rhs[fitted][..., None])[..., 0]
    used = fitted[inv]
    resid = np.where(used, err - np.einsum("ij,ij->i", a, coef[inv]), np.nan)
    return resid, used, int(used.sum() - p * fitted.sum())


def tile_fit_residuals(
    err_m: np.ndarray, sigma_m: np.ndarray, tile_id: np.ndarray, s_true: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """Residuals of delay errors after each tile's offset and full baseline error are fitted away.

    A tile's delays carry a constant C (zero points) and the baseline error δB·S.  Per tile,
    weighted least squares of ``err_m`` on [1, S_x, S_y, S_z] (4 parameters: the grid fit's
    offset and two rotations, :func:`tile_projection`, plus a baseline-length change, which the
    grid fit does not free per tile); tiles with four observations or fewer (no residual degree
    of freedom) are left out.

    Parameters
    ----------
    err_m : ndarray[N]
        Reported minus true delay, metres.
    sigma_m : ndarray[N]
        Formal errors of the reported delays, metres (weights 1/σ²).
    tile_id : ndarray[N]
        Tile of each delay.
    s_true : ndarray[N, 3]
        Unit direction of each observed star (ecliptic frame of the catalog).

    Returns
    -------
    resid_m : ndarray[N]
        Residual of each delay, metres (NaN in left-out tiles).
    used : ndarray[N] of bool
        Whether the delay's tile was fitted.
    dof : int
        Degrees of freedom of the used delays (their count minus four per fitted tile).
    """
    err = np.asarray(err_m, np.float64)
    a = np.column_stack([np.ones(len(err)), np.asarray(s_true, np.float64)])  # [N, 4]
    return _per_tile_wls(err, sigma_m, tile_id, a)


def tile_projection(
    err: np.ndarray, sigma_m: np.ndarray, tile_id: np.ndarray, obs: pd.DataFrame
) -> np.ndarray:
    """What each tile's grid parameters leave of an error: weighted residual per observation.

    The tile model of model §13: a delay offset and two small rotations of the baseline about
    ŷ and ẑ of the tile (the derivative of B·s is (ω × B)·s), fitted tile by tile by weighted
    least squares (weights 1/σ²).

    Parameters
    ----------
    err : ndarray[N]
        The error at each observation (any unit).
    sigma_m : ndarray[N]
        Formal errors, m (weights).
    tile_id : ndarray[N]
    obs : DataFrame
        The observations' schedule rows (``breg_*``, ``boresight_*``, ``star_*``), [N].

    Returns
    -------
    ndarray[N]
        The residual of each observation after its tile's fit (NaN in tiles of three or fewer).
    """
    return _per_tile_wls(err, sigma_m, tile_id, _grid_tile_columns(obs))[0]


def _grid_tile_columns(obs: pd.DataFrame) -> np.ndarray:
    """Partials [N, 3] of the grid fit's tile model: the offset, then (ω × B)·s for ω along ŷ
    and ẑ of the tile (from the observations' ``breg_*``, ``boresight_*``, ``star_*``)."""
    B = obs[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy(np.float64)
    z = obs[["boresight_x", "boresight_y", "boresight_z"]].to_numpy(np.float64)
    s = obs[["star_x", "star_y", "star_z"]].to_numpy(np.float64)
    y = np.cross(z, B / np.linalg.norm(B, axis=1)[:, None])
    return np.column_stack(
        [np.ones(len(B)), np.sum(np.cross(y, B) * s, 1), np.sum(np.cross(z, B) * s, 1)]
    )


def delay_chi2_after_tiles(
    delays: pd.DataFrame, obs_true: pd.DataFrame, excess_m: float
) -> dict[str, float]:
    """Truth-based χ²/dof of the delays after each tile's terms are fitted away (model §13).

    The reported minus the true delay of every observation, each tile's terms fitted by
    weighted least squares (1/σ², σ the file's formal error), under two tile models:

    - ``delay_err_grid_*``: the grid fit's own tile model, an offset and the two baseline
      rotations (:func:`tile_projection`, 3 parameters; the baseline length is not free per
      tile).  This is the model the grid fit's excess noise ε is estimated under, so with
      weights 1/(σ² + ε²) its χ²/dof tests whether ε makes the formal errors honest.
    - ``delay_err_tile_*``: an offset and the full δB·S
      (:func:`tile_fit_residuals`, 4 parameters: a per-tile length change
      as well).  It also absorbs the along-baseline part of the metrology walk, which the grid
      fit cannot, so with the grid fit's ε its χ²/dof falls below 1.

    Parameters
    ----------
    delays : DataFrame
        Delay-measurement table (model §11): ``obs_id``, ``tile_id``, ``delay_m``,
        ``true_delay_m``, ``sigma_m`` (m), [N].
    obs_true : DataFrame
        The true schedule (``obs_id``, ``breg_*``, ``boresight_*``, ``star_*``).
    excess_m : float
        The grid fit's excess noise ε, m.

    Returns
    -------
    dict
        ``delay_err_{grid,tile}_chi2_reduced`` (weights 1/σ²), ``…_chi2_reduced_eff``
        (weights 1/(σ² + ε²)), ``…_chi2_se`` = √(2/dof), and ``delay_err_{grid,tile}_rms_nm``
        (the RMS of the residuals, nm).
    """
    pos = pd.Index(obs_true["obs_id"].to_numpy()).get_indexer(delays["obs_id"].to_numpy())
    rows = obs_true.iloc[pos].reset_index(drop=True)
    err = delays["delay_m"].to_numpy() - delays["true_delay_m"].to_numpy()
    sigma, tile = delays["sigma_m"].to_numpy(), delays["tile_id"].to_numpy()
    r_grid, used_grid, dof_grid = _per_tile_wls(err, sigma, tile, _grid_tile_columns(rows))
    r_tile, used_tile, dof_tile = tile_fit_residuals(
        err, sigma, tile, rows[["star_x", "star_y", "star_z"]].to_numpy()
    )
    out: dict[str, float] = {}
    for name, r, used, dof in (("grid", r_grid, used_grid, dof_grid),
                               ("tile", r_tile, used_tile, dof_tile)):  # fmt: skip
        ru, s2 = r[used], sigma[used] ** 2
        out[f"delay_err_{name}_rms_nm"] = float(np.sqrt(np.mean(ru**2)) * 1e9)
        out[f"delay_err_{name}_chi2_reduced"] = float(np.sum(ru**2 / s2) / dof)
        out[f"delay_err_{name}_chi2_reduced_eff"] = float(np.sum(ru**2 / (s2 + excess_m**2)) / dof)
        out[f"delay_err_{name}_chi2_se"] = math.sqrt(2.0 / dof)
    return out
