"""The delay-measurement file (model §11): its columns, flags and checks.

In: a delay table as both fidelities write it (``delays.parquet``, docs/schemas.md), the
a-priori catalog and optionally the a-priori schedule.  Out: ``ValueError`` naming the first
problem found (before anything is computed or written) and the selection of usable
observations.  This is the contract between the simulators and the grid fit; both sides import
it from here.

Flags (bit field ``flags``): bit 0 lock loss, bit 1 structure closure, bit 2 synthetic.  The grid
fit leaves out observations flagged for lock loss or structure closure and counts them; bit 2 is
informational.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = [
    "FLAG_LOCK_LOSS",
    "FLAG_CLOSURE",
    "FLAG_SYNTHETIC",
    "DELAY_COLUMNS",
    "EXCLUDE_FLAGS",
    "validate_delays",
    "validate_against_schedule",
    "usable_observations",
]

FLAG_LOCK_LOSS = 1
FLAG_CLOSURE = 2
FLAG_SYNTHETIC = 4
# Columns the grid fit reads; it never reads ``true_*`` columns.
DELAY_COLUMNS = (
    "obs_id",
    "tile_id",
    "star_id",
    "t_mid_s",
    "delay_m",
    "sigma_m",
    "breg_x_m",
    "breg_y_m",
    "breg_z_m",
)
# Columns that must be float64 (delays, positions and times need its precision).
FLOAT64_COLUMNS = ("t_mid_s", "delay_m", "sigma_m", "breg_x_m", "breg_y_m", "breg_z_m")
# Lock loss (bit 0) and structure closure (bit 1).
EXCLUDE_FLAGS = FLAG_LOCK_LOSS | FLAG_CLOSURE
_CATALOG_COLUMNS = (
    "star_id",
    "lon_rad",
    "lat_rad",
    "pm_lon_mas_per_yr",
    "pm_lat_mas_per_yr",
    "plx_mas",
)


def _ids(values: np.ndarray, limit: int = 5) -> str:
    shown = ", ".join(str(int(v)) for v in values[:limit])
    return shown + (", ..." if len(values) > limit else "")


def validate_delays(
    delays: pd.DataFrame,
    catalog: pd.DataFrame,
    schedule: pd.DataFrame | None = None,
    exclude_flags: int = EXCLUDE_FLAGS,
) -> None:
    """Check a delay table against the catalog (and schedule); raise on the first problem.

    Parameters
    ----------
    delays : DataFrame
        Delay-measurement table (docs/schemas.md).
    catalog : DataFrame
        A-priori catalog holding every observed star.
    schedule : DataFrame, optional
        Schedule table; when given every tile id must be in it.
    exclude_flags : int
        Flag bits of the observations the fit leaves out: their ``delay_m`` and ``sigma_m``
        may be NaN (an observation with fewer than two good readouts has no measurement).

    Raises
    ------
    ValueError
        Missing columns, an empty table, NaN or infinite values, non-positive formal errors,
        duplicate observation ids, star ids absent from the catalog (or with NaN parameters),
        tile ids absent from the schedule, or a scheduled baseline that is zero or varies
        inside a tile.  The message names the column and the offending ids.
    """
    missing = [c for c in DELAY_COLUMNS if c not in delays.columns]
    if missing:
        raise ValueError(f"delay table lacks column(s) {', '.join(missing)}")
    if len(delays) == 0:
        raise ValueError("delay table has no observations")
    obs_id = delays["obs_id"].to_numpy()
    # The measurement of an observation the fit leaves out (lock loss, closure) may be NaN
    # (fewer than two good readouts): it must not block the fit of all the others.
    used = usable_observations(delays, exclude_flags)
    for col in DELAY_COLUMNS:
        v = delays[col].to_numpy()
        if not np.issubdtype(v.dtype, np.number):
            raise ValueError(f"delay table column {col!r} is not numeric (dtype {v.dtype})")
        if col in FLOAT64_COLUMNS and v.dtype != np.float64:
            # float32 keeps ~7 digits: a 1 m delay would lose everything below 0.1 µm.
            raise ValueError(f"delay table column {col!r} is {v.dtype}; it must be float64")
        bad = ~np.isfinite(v.astype(np.float64))
        if col in ("delay_m", "sigma_m"):
            bad &= used
        if bad.any():
            raise ValueError(
                f"delay table column {col!r} has {int(bad.sum())} NaN or infinite value(s) "
                f"(obs_id {_ids(obs_id[bad])})"
            )
    sigma = delays["sigma_m"].to_numpy(np.float64)
    bad = (sigma <= 0) & used
    if bad.any():
        raise ValueError(
            f"delay table column 'sigma_m' has {int(bad.sum())} non-positive formal error(s) "
            f"(obs_id {_ids(obs_id[bad])}); formal errors must be > 0"
        )
    uniq, counts = np.unique(obs_id, return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"delay table has duplicate obs_id {_ids(uniq[counts > 1])}")
    missing_cat = [c for c in _CATALOG_COLUMNS if c not in catalog.columns]
    if missing_cat:
        raise ValueError(f"catalog lacks column(s) {', '.join(missing_cat)}")
    star_id = delays["star_id"].to_numpy()
    known = catalog["star_id"].to_numpy()
    unknown = np.setdiff1d(np.unique(star_id), known)
    if len(unknown):
        raise ValueError(
            f"delay table has {len(unknown)} unknown star id(s) not in the catalog: {_ids(unknown)}"
        )
    used = catalog[catalog["star_id"].isin(np.unique(star_id))]
    vals = used[list(_CATALOG_COLUMNS[1:])].to_numpy(np.float64)
    bad_rows = ~np.isfinite(vals).all(axis=1)
    if bad_rows.any():
        raise ValueError(
            f"catalog has NaN or infinite parameters for observed star id(s) "
            f"{_ids(used['star_id'].to_numpy()[bad_rows])}"
        )
    if schedule is not None:
        unknown_t = np.setdiff1d(np.unique(delays["tile_id"].to_numpy()), schedule["tile_id"])
        if len(unknown_t):
            raise ValueError(
                f"delay table has {len(unknown_t)} unknown tile id(s) not in the schedule: "
                f"{_ids(unknown_t)}"
            )
    breg = delays[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy(np.float64)
    length = np.linalg.norm(breg, axis=1)
    if (length <= 0).any():
        raise ValueError(f"scheduled baseline B_reg is zero for obs_id {_ids(obs_id[length <= 0])}")
    tile = delays["tile_id"].to_numpy()
    order = np.argsort(tile, kind="stable")
    ts, bs = tile[order], breg[order]
    first = np.searchsorted(ts, ts)
    dev = np.max(np.abs(bs - bs[first]), axis=1)
    # B_reg is the scheduled baseline of the whole tile: it must not vary between its
    # observations beyond rounding.
    bad = dev > 1e-12 * np.maximum(length[order], 1.0)
    if bad.any():
        raise ValueError(
            f"scheduled baseline B_reg varies inside tile(s) {_ids(np.unique(ts[bad]))}; "
            "it must be constant over a tile"
        )


def usable_observations(delays: pd.DataFrame, exclude_flags: int = EXCLUDE_FLAGS) -> np.ndarray:
    """Boolean mask of observations whose ``flags`` carry none of ``exclude_flags``."""
    if "flags" not in delays.columns:
        return np.ones(len(delays), dtype=bool)
    return (delays["flags"].to_numpy(np.int64) & int(exclude_flags)) == 0


def validate_against_schedule(
    delays: pd.DataFrame,
    schedule: pd.DataFrame,
    delays_meta: dict | None = None,
    schedule_sha256: str | None = None,
) -> None:
    """Check that a delay table belongs to a schedule; raise on the first mismatch.

    Parameters
    ----------
    delays : DataFrame
        Delay-measurement table.
    schedule : DataFrame
        The a-priori (or true) schedule table of the schedule directory.
    delays_meta : dict, optional
        The delay file's provenance; its ``schedule_sha256`` (written by every run) must equal
        ``schedule_sha256`` when both are known.
    schedule_sha256 : str, optional
        The schedule directory's digest (:func:`fullsim.mission.schedule.schedule_digest`).

    Raises
    ------
    ValueError
        Another schedule's digest, an ``obs_id`` not in the schedule, or a row whose tile,
        star or mid-time differs from the schedule's; one line naming the first such row.
    """
    recorded = (delays_meta or {}).get("schedule_sha256")
    if recorded and schedule_sha256 and recorded != schedule_sha256:
        raise ValueError(
            f"the delay file was made from schedule {recorded[:16]}..., not from this one "
            f"({schedule_sha256[:16]}...)"
        )
    pos = pd.Index(schedule["obs_id"].to_numpy()).get_indexer(delays["obs_id"].to_numpy())
    if (pos < 0).any():
        first = int(np.flatnonzero(pos < 0)[0])
        raise ValueError(
            f"delay table row {first}: obs_id {int(delays['obs_id'].iloc[first])} is not in the "
            f"schedule (obs_id {int(schedule['obs_id'].min())}..{int(schedule['obs_id'].max())})"
        )
    for col, tol in (("tile_id", 0), ("star_id", 0), ("t_mid_s", 1e-6)):
        mine = delays[col].to_numpy()
        theirs = schedule[col].to_numpy()[pos]
        bad = np.abs(mine.astype(np.float64) - theirs.astype(np.float64)) > tol
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"delay table row {first} (obs_id {int(delays['obs_id'].iloc[first])}): "
                f"{col} = {mine[first]} but the schedule has {theirs[first]}"
            )
