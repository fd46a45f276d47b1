"""Step 0, the observing schedule (model §3).

In: the configuration (sky and schedule sections) and a seed.  Out: a :class:`Schedule` with
the truth and a-priori catalogs and the true and a-priori observation tables of
``docs/schemas.md`` (one row per observation, tile columns repeated), plus a summary.

Choices where the model leaves room (also in ``docs/model.md``):

- Field centres: a Fibonacci lattice on the sphere (near-uniform for any count; 768 points give
  a spacing of ~7.3°).
- Tile start times: evenly spaced over the mission.  Each tile observes, among the fields whose
  boresight is at least the Sun-avoidance angle from the Sun over the whole tile, the one with
  the fewest visits so far (ties: the least recently visited, then the lowest id) — fields are
  visited in turn and every field gets the same number of tiles to within one.
- Position angle of the k-th visit of field f: ψ = π·frac(h_f + k·φ⁻¹), with φ⁻¹ the golden
  ratio conjugate and h_f a random per-field phase: a low-discrepancy sequence that spreads the
  visits over [0, π) whatever their number.
- Targets and guides are chosen from a-priori positions of date at the tile start (the planner
  knows no better), inside the FoR less ``edge_margin_arcsec`` so that true positions are inside
  too; targets nearest the boresight first, at most ``max_targets``; guides: among the guide
  stars inside, the two with the smallest and largest ŷ_body coordinate (largest separation
  along ŷ_body, the attitude leverage of two x̂-baselines).
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from fullsim.mission.config import Config
from fullsim.mission.narrow import make_narrow_schedule
from fullsim.mission.rng import stream
from fullsim.mission.sky import (
    YEAR_S,
    catalog_params,
    make_catalogs,
    position_of_date,
    sun_direction,
    unit_vector,
)
from fullsim.mission.tiles import (
    SCIENCE_BASELINE_M,
    Schedule,
    body_axes,
    candidates,
    choose_guides,
    pairs_for_tiles,
    with_positions,
)

__all__ = ["Schedule", "make_schedule", "fibonacci_sphere", "SCIENCE_BASELINE_M"]

_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors ``[n, 3]`` (Fibonacci lattice, equal-area in z)."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    lon = np.mod(2.0 * np.pi * i * _GOLDEN, 2.0 * np.pi)
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(lon), r * np.sin(lon), z], axis=-1)


def _assign_fields(cfg: Config, fields: np.ndarray, seed: int):
    """Tile start times, field per tile and position angle per tile."""
    s = cfg.schedule
    mission_s = s.mission_years * YEAR_S
    tile_max_s = s.guide_acquisition_s + s.max_targets * (s.slew_s + s.integration_s)
    spacing = mission_s / s.n_tiles
    t_tile = (np.arange(s.n_tiles) + 0.5) * spacing - 0.5 * min(spacing, tile_max_s)
    t_tile = np.maximum(t_tile, 0.0)
    cos_limit = np.cos(np.radians(s.sun_avoidance_deg))
    sun0 = sun_direction(t_tile)
    sun1 = sun_direction(t_tile + tile_max_s)
    # Allowed when the boresight is far enough from the Sun at tile start and end (the Sun
    # moves ~0.04° in a tile, so the two ends bound the whole tile).
    allowed = (sun0 @ fields.T <= cos_limit) & (sun1 @ fields.T <= cos_limit)
    n_f = len(fields)
    visits = np.zeros(n_f, dtype=np.int64)
    last = np.full(n_f, -np.inf)
    field_of_tile = np.empty(s.n_tiles, dtype=np.int64)
    visit_index = np.empty(s.n_tiles, dtype=np.int64)
    big = np.iinfo(np.int64).max // 4
    for k in range(s.n_tiles):
        ok = allowed[k]
        if not ok.any():
            raise ValueError(
                f"schedule.sun_avoidance_deg = {s.sun_avoidance_deg}: no field is allowed at "
                f"tile {k}; lower it or add fields"
            )
        score = np.where(ok, visits, big)
        cand = np.flatnonzero(score == score.min())
        f = cand[np.argmin(last[cand])] if len(cand) > 1 else cand[0]
        field_of_tile[k] = f
        visit_index[k] = visits[f]
        visits[f] += 1
        last[f] = t_tile[k]
    phase = stream(seed, "schedule.position_angle").uniform(0.0, 1.0, n_f)
    psi = np.pi * np.mod(phase[field_of_tile] + visit_index * _GOLDEN, 1.0)
    return t_tile, field_of_tile, psi


def make_schedule(cfg: Config, seed: int | None = None, progress: bool = False) -> Schedule:
    """Generate catalogs and the five-year schedule (model §2–3), or, when
    ``schedule.mode = "narrow_angle"``, the narrow-angle visits (model §17,
    :func:`fullsim.mission.narrow.make_narrow_schedule`).

    Parameters
    ----------
    cfg : Config
        Resolved configuration.
    seed : int, optional
        Run seed; defaults to ``cfg.run.seed``.
    progress : bool
        Print nothing (the schedule takes seconds); kept for a uniform interface.

    Returns
    -------
    Schedule
    """
    if cfg.schedule.mode == "narrow_angle":
        return make_narrow_schedule(cfg, seed)
    t0 = time.perf_counter()
    seed = cfg.run.seed if seed is None else int(seed)
    s = cfg.schedule
    mission_s = s.mission_years * YEAR_S
    t_ref = 0.5 * mission_s
    truth, apriori = make_catalogs(cfg.sky, seed)
    p_true = catalog_params(truth)
    p_ap = catalog_params(apriori)
    is_guide = truth["is_guide"].to_numpy()
    grid_ids = np.flatnonzero(~is_guide)
    guide_ids = np.flatnonzero(is_guide)

    fields = fibonacci_sphere(s.n_fields)
    t_tile, field_of_tile, psi = _assign_fields(cfg, fields, seed)
    bore = fields[field_of_tile]
    xb, yb = body_axes(bore, psi)

    radius = np.radians(s.for_radius_deg)
    inner = radius - np.radians(s.edge_margin_arcsec / 3600.0)
    # Candidates by t_ref positions with a generous pad: stars move < 0.1" over the mission.
    pad = np.radians(0.05)
    u_ref = unit_vector(p_ap[:, 0], p_ap[:, 1])

    # Targets.
    cf, cs = candidates(fields, u_ref[grid_ids], radius + pad)
    ti, si = pairs_for_tiles(field_of_tile, cf, grid_ids[cs])
    u_t = position_of_date(p_ap[si], t_tile[ti], t_ref)
    cosd = np.sum(u_t * bore[ti], axis=-1)
    keep = cosd >= np.cos(inner)
    ti, si, cosd = ti[keep], si[keep], cosd[keep]
    order = np.lexsort((si, -cosd, ti))
    ti, si = ti[order], si[order]
    rank = np.arange(len(ti)) - np.searchsorted(ti, ti)
    keep = rank < s.max_targets
    ti, si, rank = ti[keep], si[keep], rank[keep]
    if len(ti) == 0:
        raise ValueError("the schedule has no observations: no grid star falls inside any FoR")

    guide_a, guide_b = choose_guides(cfg, fields, field_of_tile, u_ref, p_ap, guide_ids, t_tile,
                                     bore, yb, t_ref, radius + pad, inner)  # fmt: skip

    # Timing inside each tile.
    per_obs = s.slew_s + s.integration_s
    t_start = t_tile[ti] + s.guide_acquisition_s + rank * per_obs + s.slew_s
    t_mid = t_start + 0.5 * s.integration_s
    t_end = t_start + s.integration_s

    base = pd.DataFrame(
        {
            "obs_id": np.arange(len(ti), dtype=np.int64),
            "tile_id": ti.astype(np.int64),
            "field_id": field_of_tile[ti].astype(np.int64),
            "slot": rank.astype(np.int64),
            "star_id": si.astype(np.int64),
            "mag": truth["mag"].to_numpy()[si],
            "t_tile_s": t_tile[ti],
            "t_start_s": t_start,
            "t_mid_s": t_mid,
            "t_end_s": t_end,
            "boresight_x": bore[ti, 0],
            "boresight_y": bore[ti, 1],
            "boresight_z": bore[ti, 2],
            "psi_rad": psi[ti],
            "xbody_x": xb[ti, 0],
            "xbody_y": xb[ti, 1],
            "xbody_z": xb[ti, 2],
            "ybody_x": yb[ti, 0],
            "ybody_y": yb[ti, 1],
            "ybody_z": yb[ti, 2],
            "breg_x_m": SCIENCE_BASELINE_M * xb[ti, 0],
            "breg_y_m": SCIENCE_BASELINE_M * xb[ti, 1],
            "breg_z_m": SCIENCE_BASELINE_M * xb[ti, 2],
        }
    )
    ga, gb = guide_a[ti], guide_b[ti]

    pos = (si, ga, gb, t_mid, t_ref, xb[ti], yb[ti], radius)
    obs_true = with_positions(base, p_true, *pos)
    obs_ap = with_positions(base, p_ap, *pos)
    sched = Schedule(truth, apriori, obs_true, obs_ap, fields, t_ref)
    sched.summary = summarize(sched, cfg, time.perf_counter() - t0)
    return sched


def summarize(sched: Schedule, cfg: Config, wall_s: float) -> dict:
    """The schedule's summary figures (the keys of ``summary.json``)."""
    o = sched.obs_true
    n_grid = int((~sched.catalog_true["is_guide"]).sum())
    n_guide = int(sched.catalog_true["is_guide"].sum())
    counts = np.bincount(o["star_id"].to_numpy(), minlength=n_grid)[:n_grid]
    tiles = o.drop_duplicates("tile_id")
    n_tiles = cfg.schedule.n_tiles
    bore = o[["boresight_x", "boresight_y", "boresight_z"]].to_numpy()
    star = o[["star_x", "star_y", "star_z"]].to_numpy()
    off = np.degrees(np.arccos(np.clip(np.sum(bore * star, axis=-1), -1.0, 1.0)))
    ga = o[["guide_a_x", "guide_a_y", "guide_a_z"]].to_numpy()
    gb = o[["guide_b_x", "guide_b_y", "guide_b_z"]].to_numpy()
    goff = np.degrees(
        np.arccos(np.clip(np.concatenate([np.sum(bore * ga, -1), np.sum(bore * gb, -1)]), -1, 1))
    )
    # Sun angle over every integration's start and end (and, through them, the whole tile).
    sun_s = sun_direction(o["t_start_s"].to_numpy())
    sun_e = sun_direction(o["t_end_s"].to_numpy())
    tb = tiles[["boresight_x", "boresight_y", "boresight_z"]].to_numpy()
    sun_t = sun_direction(tiles["t_tile_s"].to_numpy())
    cos_all = np.concatenate(
        [np.sum(bore * sun_s, -1), np.sum(bore * sun_e, -1), np.sum(tb * sun_t, -1)]
    )
    min_sun = float(np.degrees(np.arccos(np.clip(cos_all.max(), -1, 1))))
    pa_bins = np.floor(np.degrees(tiles["psi_rad"].to_numpy()) / 10.0).astype(int)
    cover = (
        pd.DataFrame({"f": tiles["field_id"].to_numpy(), "b": pa_bins})
        .groupby("f")["b"]
        .nunique()
        .to_numpy()
        / 18.0
    )
    per_tile = o.groupby("tile_id").size()
    tiles_per_field = np.bincount(tiles["field_id"].to_numpy(), minlength=len(sched.fields))
    return {
        "n_tiles": int(n_tiles),
        "n_tiles_with_targets": int(len(tiles)),
        "n_fields": int(len(sched.fields)),
        "n_observations": int(len(o)),
        "n_grid_stars": n_grid,
        "n_guide_stars": n_guide,
        "n_grid_stars_unobserved": int((counts == 0).sum()),
        "obs_per_star_min": int(counts.min()),
        "obs_per_star_median": float(np.median(counts)),
        "obs_per_star_max": int(counts.max()),
        "targets_per_tile_mean": float(len(o) / n_tiles),
        "targets_per_tile_min": int(per_tile.min()) if len(tiles) == n_tiles else 0,
        "targets_per_tile_max": int(per_tile.max()),
        "tiles_per_field_min": int(tiles_per_field.min()),
        "tiles_per_field_max": int(tiles_per_field.max()),
        "min_sun_angle_deg": min_sun,
        "max_target_offset_deg": float(off.max()),
        "max_guide_offset_deg": float(goff.max()),
        "position_angle_coverage": float(cover.mean()),
        "mission_span_s": [float(o["t_start_s"].min()), float(o["t_end_s"].max())],
        "t_ref_s": float(sched.t_ref_s),
        "wall_s": float(wall_s),
    }


SCHEDULE_FILES = (
    "catalog_true.parquet",
    "catalog_apriori.parquet",
    "schedule_true.parquet",
    "schedule_apriori.parquet",
)


def write_schedule(sched: Schedule, cfg: Config, out_dir, seed: int) -> dict[str, str]:
    """Write the four tables of a schedule with provenance; return {name: path}.

    Every table is written atomically; the metadata holds the resolved configuration, the
    seed, the code version, ``t_ref_s``, ``for_radius_deg`` and the science baseline length.
    """
    from pathlib import Path

    from fullsim.mission.io import provenance, write_parquet

    out = Path(out_dir)
    meta = provenance(
        cfg,
        seed,
        "schedule",
        t_ref_s=float(sched.t_ref_s),
        for_radius_deg=float(cfg.schedule.for_radius_deg),
        science_baseline_m=SCIENCE_BASELINE_M,
    )
    tables = dict(
        zip(
            SCHEDULE_FILES,
            (sched.catalog_true, sched.catalog_apriori, sched.obs_true, sched.obs_apriori),
            strict=True,
        )
    )
    paths = {}
    for name, df in tables.items():
        kind = "truth" if "true" in name else "apriori"
        paths[name] = str(write_parquet(df, out / name, {**meta, "table": name, "kind": kind}))
    return paths


def write_schedule_dir(sched: Schedule, cfg: Config, out_dir, seed: int, **summary_extra) -> dict:
    """Write a complete schedule directory: the four tables, ``summary.json``, ``config.toml``.

    The one writer of schedule directories (``simsim schedule``, the demo, the studies).  The
    resolved ``config.toml`` is written last: its presence with the right text marks a complete
    directory (:func:`studies.common.ensure_schedule` reuses such a directory).

    Returns
    -------
    dict
        The summary written: the schedule's figures (:func:`summarize`), ``seed`` and
        ``summary_extra`` (e.g. the command line and the creation time).
    """
    from pathlib import Path

    from fullsim.mission.config import dump_config
    from fullsim.mission.io import write_json_atomic, write_text_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").unlink(missing_ok=True)
    write_schedule(sched, cfg, out, seed)
    summary = {**sched.summary, "seed": int(seed), **summary_extra}
    write_json_atomic(out / "summary.json", summary)
    write_text_atomic(out / "config.toml", dump_config(cfg))
    return summary


def read_schedule(sched_dir, validate: bool = True):
    """Read a schedule directory written by ``simsim schedule``.

    Parameters
    ----------
    sched_dir : path
        The directory.
    validate : bool
        Refuse tables that are unreadable, lack their provenance or hold NaN or infinite
        numbers (:func:`validate_schedule`).

    Returns
    -------
    dict
        ``catalog_true``, ``catalog_apriori``, ``obs_true``, ``obs_apriori`` DataFrames and
        ``meta`` (the provenance of ``schedule_apriori.parquet``).

    Raises
    ------
    FileNotFoundError
        A table is missing.
    ValueError
        A table is not a readable SIMsim Parquet table, or (``validate``) holds non-finite
        values; the message names the file and the column.
    """
    from pathlib import Path

    from fullsim.mission.io import read_parquet, read_provenance

    d = Path(sched_dir)
    missing = [n for n in SCHEDULE_FILES if not (d / n).is_file()]
    if missing:
        raise FileNotFoundError(f"schedule directory {str(d)!r} lacks {', '.join(missing)}")
    out = {}
    for n in SCHEDULE_FILES:
        try:
            out[n.split(".")[0].replace("schedule_", "obs_")] = read_parquet(d / n)
        except Exception as exc:  # pyarrow raises several types for a damaged file
            raise ValueError(f"{d / n}: not a readable Parquet table ({exc})") from None
    out["meta"] = read_provenance(d / "schedule_apriori.parquet")
    if validate:
        validate_schedule(out, str(d))
    return out


def validate_schedule(sched: dict, where: str = "schedule") -> None:
    """Refuse schedule tables with NaN or infinite numbers, or true and a-priori tables that
    do not list the same observations (``ValueError`` naming the table and column)."""
    for name in ("catalog_true", "catalog_apriori", "obs_true", "obs_apriori"):
        df = sched[name]
        for col in df.columns:
            v = df[col].to_numpy()
            if np.issubdtype(v.dtype, np.floating) and not np.isfinite(v).all():
                n = int((~np.isfinite(v)).sum())
                raise ValueError(f"{where}: {name}.{col} has {n} NaN or infinite value(s)")
    if not np.array_equal(sched["obs_true"]["obs_id"], sched["obs_apriori"]["obs_id"]):
        raise ValueError(f"{where}: the true and a-priori schedules list different observations")


def schedule_digest(sched_dir) -> str:
    """SHA-256 over the four schedule tables' bytes: the identity of a schedule.

    Runs record it in the delay file's provenance (``schedule_sha256``); the grid fit refuses
    a delay file whose schedule is not the one it is given.
    """
    import hashlib
    from pathlib import Path

    h = hashlib.sha256()
    for name in SCHEDULE_FILES:
        h.update(name.encode())
        with open(Path(sched_dir) / name, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()
