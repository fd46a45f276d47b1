"""Step 0, what grid and narrow-angle schedules share: the :class:`Schedule` container and the
tile geometry (body axes, guide choice, the observation table's positions of date).

In: field centres or boresights, position angles, catalogs' parameter vectors and tile times.
Out: unit vectors and the columns of the observation tables of ``docs/schemas.md``.  Used by
:mod:`fullsim.mission.schedule` (grid, model §3) and :mod:`fullsim.mission.narrow` (§17).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from fullsim.mission.sky import east_north, position_of_date

__all__ = ["Schedule", "SCIENCE_BASELINE_M", "body_axes", "candidates", "pairs_for_tiles",
           "choose_guides", "with_positions", "lonlat"]  # fmt: skip

# Design length of the science baseline S1 -> S7 (model §4); B_reg has this length.
SCIENCE_BASELINE_M = 10.0


@dataclass
class Schedule:
    """A generated schedule: catalogs, observation tables and their summary."""

    catalog_true: pd.DataFrame
    catalog_apriori: pd.DataFrame
    obs_true: pd.DataFrame
    obs_apriori: pd.DataFrame
    fields: np.ndarray
    t_ref_s: float
    summary: dict = field(default_factory=dict)


def lonlat(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.arctan2(v[..., 1], v[..., 0]), np.arcsin(np.clip(v[..., 2], -1.0, 1.0))


def body_axes(boresight: np.ndarray, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lon, lat = lonlat(boresight)
    e, n = east_north(lon, lat)
    x = np.cos(psi)[:, None] * e + np.sin(psi)[:, None] * n
    y = np.cross(boresight, x)
    return x, y


def candidates(
    fields: np.ndarray, stars_ref: np.ndarray, radius_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """(field, star) pairs with the star within ``radius`` of the field centre at t_ref."""
    cos_r = np.cos(radius_rad)
    f_idx, s_idx = [], []
    chunk = max(1, 2_000_000 // max(1, len(stars_ref)))
    for a in range(0, len(fields), chunk):
        dots = fields[a : a + chunk] @ stars_ref.T
        ff, ss = np.nonzero(dots >= cos_r)
        f_idx.append(ff + a)
        s_idx.append(ss)
    return np.concatenate(f_idx), np.concatenate(s_idx)


def pairs_for_tiles(field_of_tile: np.ndarray, cand_f: np.ndarray, cand_s: np.ndarray):
    """Expand field candidates to (tile, star) pairs."""
    order = np.argsort(cand_f, kind="stable")
    cand_f, cand_s = cand_f[order], cand_s[order]
    n_f = int(max(field_of_tile.max(), cand_f.max() if len(cand_f) else 0)) + 1
    starts = np.searchsorted(cand_f, np.arange(n_f))
    counts = np.bincount(cand_f, minlength=n_f)
    per_tile = counts[field_of_tile]
    tile_idx = np.repeat(np.arange(len(field_of_tile)), per_tile)
    offs = np.arange(per_tile.sum()) - np.repeat(np.cumsum(per_tile) - per_tile, per_tile)
    star_idx = cand_s[np.repeat(starts[field_of_tile], per_tile) + offs]
    return tile_idx, star_idx


def choose_guides(cfg, fields, field_of_tile, u_ref, p_ap, guide_ids, t_tile, bore, yb, t_ref,
                  reach, inner):  # fmt: skip
    """Each tile's two guides: extremes of the ŷ_body coordinate among those inside its FoR."""
    s = cfg.schedule
    gf, gs = candidates(fields, u_ref[guide_ids], reach)
    gti, gsi = pairs_for_tiles(field_of_tile, gf, guide_ids[gs])
    ug = position_of_date(p_ap[gsi], t_tile[gti], t_ref)
    gin = np.sum(ug * bore[gti], axis=-1) >= np.cos(inner)
    gti, gsi, ug = gti[gin], gsi[gin], ug[gin]
    n_in = np.bincount(gti, minlength=s.n_tiles)
    if (n_in < 2).any():
        bad = int(np.flatnonzero(n_in < 2)[0])
        raise ValueError(
            f"tile {bad} has {n_in[bad]} guide star(s) inside its FoR; two are needed "
            f"(raise sky.n_guide = {cfg.sky.n_guide})"
        )
    ycoord = np.sum(ug * yb[gti], axis=-1)
    order = np.lexsort((ycoord, gti))
    first = np.searchsorted(gti[order], np.arange(s.n_tiles))
    last = np.searchsorted(gti[order], np.arange(s.n_tiles), side="right") - 1
    guide_a = gsi[order][first]
    guide_b = gsi[order][last]

    return guide_a, guide_b


def with_positions(base, params, si, ga, gb, t_mid, t_ref, xb, yb, radius) -> pd.DataFrame:
    """The observation table with the star and guide directions of date of ``params``."""
    df = base.copy()
    us = position_of_date(params[si], t_mid, t_ref)
    ua = position_of_date(params[ga], t_mid, t_ref)
    ub = position_of_date(params[gb], t_mid, t_ref)
    for j, c in enumerate("xyz"):
        df[f"star_{c}"] = us[:, j]
    df["offset_az"] = np.sum(us * xb, axis=-1) / np.sin(radius)
    df["offset_el"] = np.sum(us * yb, axis=-1) / np.sin(radius)
    df["guide_a_id"] = ga.astype(np.int64)
    df["guide_b_id"] = gb.astype(np.int64)
    for j, c in enumerate("xyz"):
        df[f"guide_a_{c}"] = ua[:, j]
    for j, c in enumerate("xyz"):
        df[f"guide_b_{c}"] = ub[:, j]
    return df
