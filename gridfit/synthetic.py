"""Synthetic delay measurements for the grid fit (model §13 tests and benchmarks).

In: a schedule table (true or a-priori: only its tile columns and the target ids are read), the
truth catalog, the catalog epoch, a noise level and a seed.  Out: a delay table in the schema
of the delay-measurement file (docs/schemas.md, ``flags`` bit 2 set) whose delays are exactly
``d = L x̂_tile · u_true(t_mid) + C_tile`` plus Gaussian noise, and the planted tile table.

Planted tile parameters (choices): rotation angles about the scheduled ŷ and ẑ axes drawn
N(0, 0.1″) each, offsets N(0, 3 µm), optional length errors N(0, σ_L) per tile and one global
length offset; all from the keyed stream ``("gridfit.synthetic", tile_id)``, which yields the
four tile draws and then the tile's noise draws in slot order — so any subset of tiles gets the
same numbers, and the tile parameters do not depend on the noise level.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from fullsim.mission.rng import streams
from fullsim.mission.sky import ARCSEC_RAD, catalog_params, position_of_date
from gridfit.model import orthonormal_axes, rotate_axes

__all__ = ["plant_tiles", "synthetic_delays", "SYNTHETIC_FLAG"]

SYNTHETIC_FLAG = 0b100


def _tile_rows(schedule: pd.DataFrame) -> pd.DataFrame:
    return schedule.drop_duplicates("tile_id").sort_values("tile_id").reset_index(drop=True)


def plant_tiles(
    schedule: pd.DataFrame,
    seed: int,
    rot_sigma_arcsec: float = 0.1,
    offset_sigma_m: float = 3e-6,
    length_sigma_m: float = 0.0,
    global_length_offset_m: float = 0.0,
) -> pd.DataFrame:
    """Draw the planted parameters of every tile of a schedule.

    Parameters
    ----------
    schedule : DataFrame
        Schedule table (one row per observation; ``tile_id``, ``breg_*`` read).
    seed : int
        Run seed.
    rot_sigma_arcsec, offset_sigma_m, length_sigma_m : float
        Standard deviations of the two rotation angles, the offset and the per-tile length
        error.
    global_length_offset_m : float
        Added to every tile's length.

    Returns
    -------
    DataFrame
        ``tile_id, rot_y_rad, rot_z_rad, offset_m, length_m``.
    """
    tiles = _tile_rows(schedule)
    ids = tiles["tile_id"].to_numpy(np.int64)
    draws = np.array([g.normal(size=4) for g in streams(seed, "gridfit.synthetic", ids)])
    return _planted(tiles, draws.reshape(len(ids), 4), rot_sigma_arcsec, offset_sigma_m,
                    length_sigma_m, global_length_offset_m)  # fmt: skip


def _planted(
    tiles: pd.DataFrame,
    draws: np.ndarray,
    rot_sigma_arcsec: float = 0.1,
    offset_sigma_m: float = 3e-6,
    length_sigma_m: float = 0.0,
    global_length_offset_m: float = 0.0,
) -> pd.DataFrame:
    """The planted tile table from the tiles' rows (sorted by id) and their draws [n_t, 4]."""
    ids = tiles["tile_id"].to_numpy(np.int64)
    L0 = np.linalg.norm(tiles[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy(np.float64), axis=1)
    return pd.DataFrame(
        {
            "tile_id": ids,
            "rot_y_rad": draws[:, 0] * rot_sigma_arcsec * ARCSEC_RAD,
            "rot_z_rad": draws[:, 1] * rot_sigma_arcsec * ARCSEC_RAD,
            "offset_m": draws[:, 2] * offset_sigma_m,
            "length_m": L0 + draws[:, 3] * length_sigma_m + global_length_offset_m,
        }
    )


def _tile_draws(seed: int, tile_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each tile's stream: its four planted draws, then one unit normal per observation.

    Parameters
    ----------
    seed : int
        Run seed.
    tile_id : ndarray[N] of int
        Tile of each observation, sorted (observations of a tile in slot order).

    Returns
    -------
    draws : ndarray[n_t, 4]
        The planted draws of the tiles in id order.
    noise : ndarray[N]
        Unit-variance noise of each observation.
    """
    bounds = np.flatnonzero(np.diff(tile_id)) + 1
    starts = np.concatenate([[0], bounds])
    stops = np.concatenate([bounds, [len(tile_id)]])
    draws = np.empty((len(starts), 4))
    noise = np.empty(len(tile_id))
    gens = streams(seed, "gridfit.synthetic", tile_id[starts])
    for k, (a, b, g) in enumerate(zip(starts, stops, gens, strict=True)):
        draws[k] = g.normal(size=4)  # the tile's planted draws come first in its stream
        noise[a:b] = g.normal(size=b - a)
    return draws, noise


def synthetic_delays(
    schedule: pd.DataFrame,
    catalog_true: pd.DataFrame,
    t_ref_s: float,
    sigma_m: float,
    seed: int,
    *,
    tiles: pd.DataFrame | None = None,
    add_noise: bool = True,
    **plant_kw,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Exact delays from a truth catalog and planted tiles, plus Gaussian noise.

    Parameters
    ----------
    schedule : DataFrame
        Schedule table with ``obs_id, tile_id, slot, star_id, mag, t_mid_s, xbody_*,
        ybody_*, boresight_*, breg_*``.
    catalog_true : DataFrame
        Truth catalog (catalog schema).
    t_ref_s : float
        Catalog reference epoch, seconds.
    sigma_m : float
        Noise standard deviation, metres; also written as every formal error ``sigma_m``.
    seed : int
        Run seed (stream ``gridfit.synthetic`` keyed by tile id).
    tiles : DataFrame, optional
        Planted tile parameters (as returned by :func:`plant_tiles`); drawn when omitted.
    add_noise : bool
        Add the noise (otherwise the delays are exact and ``sigma_m`` only sets weights).
    **plant_kw
        Passed to :func:`plant_tiles`.

    Returns
    -------
    delays : DataFrame
        Delay-measurement table, in observation order, ``flags`` = 4 (synthetic).
    tiles : DataFrame
        The planted tile parameters.
    """
    if not sigma_m > 0:
        raise ValueError(f"sigma_m = {sigma_m}: the synthetic formal error must be > 0")
    sched = schedule.sort_values(["tile_id", "slot"]).reset_index(drop=True)
    tile_id = sched["tile_id"].to_numpy(np.int64)
    noise = np.zeros(len(sched))
    if add_noise:
        # One stream per tile gives its four planted draws and then its noise: building the
        # ~27 000 generators once, not once for the tiles and again for the noise.
        draws, noise = _tile_draws(seed, tile_id)
        noise *= sigma_m
        if tiles is None:
            tiles = _planted(_tile_rows(sched), draws, **plant_kw)
    if tiles is None:
        tiles = plant_tiles(sched, seed, **plant_kw)
    tp = tiles.set_index("tile_id").loc[sched["tile_id"].to_numpy()]
    xb = sched[["xbody_x", "xbody_y", "xbody_z"]].to_numpy(np.float64)
    zb = sched[["boresight_x", "boresight_y", "boresight_z"]].to_numpy(np.float64)
    x0, y0, z0 = orthonormal_axes(xb, zb)
    x = rotate_axes(
        x0, y0, z0, tp["rot_y_rad"].to_numpy(np.float64), tp["rot_z_rad"].to_numpy(np.float64)
    )[0]
    truth = catalog_true.set_index("star_id").loc[sched["star_id"].to_numpy()].reset_index()
    t = sched["t_mid_s"].to_numpy(np.float64)
    u = position_of_date(catalog_params(truth), t, t_ref_s)
    exact = tp["length_m"].to_numpy(np.float64) * np.sum(x * u, axis=1) + tp["offset_m"].to_numpy(
        np.float64
    )
    breg = sched[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy(np.float64)
    out = pd.DataFrame(
        {
            "obs_id": sched["obs_id"].to_numpy(np.int64),
            "tile_id": sched["tile_id"].to_numpy(np.int64),
            "star_id": sched["star_id"].to_numpy(np.int64),
            "t_mid_s": t,
            "delay_m": exact + noise,
            "sigma_m": np.full(len(sched), float(sigma_m)),
            "mag": sched["mag"].to_numpy(np.float64),
            "n_readouts": np.ones(len(sched), dtype=np.int64),
            "flags": np.full(len(sched), SYNTHETIC_FLAG, dtype=np.int64),
            "breg_x_m": breg[:, 0],
            "breg_y_m": breg[:, 1],
            "breg_z_m": breg[:, 2],
            "true_delay_m": exact,
            "true_catalog_delay_m": np.sum(breg * u, axis=1),
        }
    )
    out = out.sort_values("obs_id").reset_index(drop=True)
    return out, tiles.reset_index(drop=True)
