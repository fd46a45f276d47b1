"""Step 0 in narrow-angle mode: the visits' catalogs and schedule (model §17).

In: the configuration (``schedule.mode = "narrow_angle"``, the ``[narrow_angle]``, ``[sky]``
and ``[schedule]`` sections) and a seed.  Out: a :class:`fullsim.mission.tiles.Schedule`
whose tiles are the visits' orientations and whose observations are the dwells of the chop
sequence, in the tables of ``docs/schemas.md`` plus four narrow-angle columns (``visit_id``,
``orientation``, ``star_role``, ``t_visit_mid_s``, ``t_orient_mid_s``), so that both
simulators run it unchanged and the per-visit solution (:mod:`gridfit.narrow`) can group it.

Choices where the model leaves room (also in ``docs/model/17_narrow_angle.md``):

- Visit epochs evenly spaced over the mission (visit v starts at (v + ½)·T_mission/N_visits
  less half a visit); the field of visit v is the first of a seeded sequence of uniform
  directions (stream ``narrow.field``, visit v) whose Sun angle is at least
  ``schedule.sun_avoidance_deg`` over the whole visit.
- The target is the field centre; reference k sits at an angular distance uniform in
  [ref_min_deg, ref_max_deg] and position angle θ₀ + 2πk/N_ref (from north through east, θ₀
  uniform), at the catalog epoch; proper motions, parallaxes and a-priori errors are drawn as
  for grid stars (model §2).  Guide stars are a uniform all-sky catalog as in grid mode.
- Orientation 0 has a baseline position angle ψ₀ uniform in [0°, 180°); orientation 1 has
  ψ₀ + ``roll_deg`` (90°): a roll about the line of sight.  The boresight of both is the
  target's a-priori position of date at the orientation's start.
- Each orientation: guide acquisition (``schedule.guide_acquisition_s``), then dwells of
  ``dwell_s`` each preceded by a switch of ``switch_s``, in the order T R1 T R2 … T R_N T R1 …,
  the longest such sequence that fits in ``orientation_s`` and ends on T.  Orientation 1 starts
  ``roll_gap_s`` after the end of orientation 0's last dwell.  These are exactly the grid
  mode's tile timing (acquisition, then slots of slew + integration), so the random walks run
  from zero at each orientation's start through all its dwells (model §8).
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from fullsim.mission.config import Config
from fullsim.mission.rng import stream
from fullsim.mission.sky import (
    MAS_RAD,
    YEAR_S,
    catalog_params,
    draw_motions_and_apriori,
    east_north,
    position_of_date,
    sun_direction,
    unit_vector,
)
from fullsim.mission.tiles import (
    SCIENCE_BASELINE_M,
    Schedule,
    body_axes,
    choose_guides,
    with_positions,
)

__all__ = ["make_narrow_schedule", "summarize_narrow", "chop_roles", "visit_timing"]

_MAX_FIELD_DRAWS = 10_000


def chop_roles(n_dwells: int, n_ref: int) -> np.ndarray:
    """Star role of each dwell ``[n_dwells]``: 0 the target, k = 1..n_ref reference k.

    The sequence T R1 T R2 … T R_N T R1 …: even slots the target, odd slot 2j+1 reference
    (j mod N) + 1.
    """
    k = np.arange(n_dwells)
    return np.where(k % 2 == 0, 0, (k - 1) // 2 % n_ref + 1).astype(np.int64)


def visit_timing(cfg: Config) -> tuple[np.ndarray, float, float]:
    """Start of each visit ``[n_visits]`` (s), the length of one orientation and of a visit.

    An orientation lasts from its start (guide acquisition) to the end of its last dwell.
    """
    s, na = cfg.schedule, cfg.narrow_angle
    orient_s = s.guide_acquisition_s + s.max_targets * (s.slew_s + s.integration_s)
    visit_s = 2.0 * orient_s + na.roll_gap_s
    mission_s = s.mission_years * YEAR_S
    spacing = mission_s / na.n_visits
    if visit_s > spacing:
        raise ValueError(
            f"narrow_angle.n_visits = {na.n_visits}: visits of {visit_s:.0f} s do not fit in "
            f"schedule.mission_years = {s.mission_years}; allowed at most "
            f"{int(mission_s // visit_s)}"
        )
    t_visit = (np.arange(na.n_visits) + 0.5) * spacing - 0.5 * visit_s
    return t_visit, orient_s, visit_s


def _fields(cfg: Config, seed: int, t_visit: np.ndarray, visit_s: float) -> np.ndarray:
    """Target directions ``[n_visits, 3]`` at least the Sun-avoidance angle from the Sun."""
    cos_limit = np.cos(np.radians(cfg.schedule.sun_avoidance_deg))
    out = np.empty((len(t_visit), 3))
    for v, t in enumerate(t_visit):
        g = stream(seed, "narrow.field", v)
        sun = sun_direction(np.array([t, t + visit_s]))
        for _ in range(_MAX_FIELD_DRAWS):
            u = unit_vector(g.uniform(0.0, 2.0 * np.pi), np.arcsin(g.uniform(-1.0, 1.0)))
            if (sun @ u <= cos_limit).all():
                out[v] = u
                break
        else:
            raise ValueError(
                f"schedule.sun_avoidance_deg = {cfg.schedule.sun_avoidance_deg}: no field "
                f"direction allowed for visit {v}; lower it"
            )
    return out


def _field_stars(cfg: Config, seed: int, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lon, lat) ``[n_visits * (1 + n_ref)]`` at t_ref: each visit's target then references."""
    na = cfg.narrow_angle
    g = stream(seed, "narrow.references")
    n_v = len(centres)
    lon_t = np.arctan2(centres[:, 1], centres[:, 0])
    lat_t = np.arcsin(np.clip(centres[:, 2], -1.0, 1.0))
    p, q = east_north(lon_t, lat_t)
    rho = np.radians(g.uniform(na.ref_min_deg, na.ref_max_deg, (n_v, na.n_ref)))
    theta = g.uniform(0.0, 2.0 * np.pi, n_v)[:, None] + 2.0 * np.pi * np.arange(na.n_ref) / na.n_ref
    # Position angle from north through east.
    d = np.sin(theta)[..., None] * p[:, None] + np.cos(theta)[..., None] * q[:, None]
    u_ref = np.cos(rho)[..., None] * centres[:, None] + np.sin(rho)[..., None] * d
    u = np.concatenate([centres[:, None], u_ref], axis=1).reshape(-1, 3)
    return np.mod(np.arctan2(u[:, 1], u[:, 0]), 2.0 * np.pi), np.arcsin(np.clip(u[:, 2], -1, 1))


def _catalogs(cfg: Config, seed: int, centres: np.ndarray) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Truth and a-priori catalogs: field stars (ids first, visit-major), then guides."""
    sky, na = cfg.sky, cfg.narrow_angle
    lon_f, lat_f = _field_stars(cfg, seed, centres)
    n_f = len(lon_f)
    gs = stream(seed, "narrow.guides")
    lon = np.concatenate([lon_f, gs.uniform(0.0, 2.0 * np.pi, sky.n_guide)])
    lat = np.concatenate([lat_f, np.arcsin(gs.uniform(-1.0, 1.0, sky.n_guide))])
    n = len(lon)
    is_guide = np.arange(n) >= n_f
    role = np.arange(n_f) % (1 + na.n_ref)
    mag = np.concatenate([np.where(role == 0, na.target_mag, na.ref_mag),
                          np.full(sky.n_guide, sky.guide_mag)])  # fmt: skip
    return draw_motions_and_apriori(sky, stream(seed, "narrow.catalog.truth"),
                                    stream(seed, "narrow.catalog.apriori"), lon, lat, mag,
                                    is_guide)  # fmt: skip


def _dwell_table(cfg: Config, seed: int, t_visit: np.ndarray, orient_s: float) -> pd.DataFrame:
    """The timing and identity columns of every dwell (one row each, in time order)."""
    s, na = cfg.schedule, cfg.narrow_angle
    n_v, n_d = na.n_visits, s.max_targets
    roles = chop_roles(n_d, na.n_ref)
    visit = np.repeat(np.arange(n_v), 2 * n_d)
    orient = np.tile(np.repeat([0, 1], n_d), n_v)
    slot = np.tile(np.arange(n_d), 2 * n_v)
    t_tile = t_visit[visit] + orient * (orient_s + na.roll_gap_s)
    t_start = t_tile + s.guide_acquisition_s + slot * (s.slew_s + s.integration_s) + s.slew_s
    t_end = t_start + s.integration_s
    # Mid-times of the dwell spans: first dwell start to last dwell end.
    lead = s.guide_acquisition_s + s.slew_s
    t_om = t_tile + 0.5 * (lead + orient_s)
    t_vm = t_visit + 0.5 * (lead + 2.0 * orient_s + na.roll_gap_s)
    psi0 = stream(seed, "narrow.position_angle").uniform(0.0, np.pi, n_v)
    return pd.DataFrame({
        "obs_id": np.arange(len(visit), dtype=np.int64),
        "tile_id": (2 * visit + orient).astype(np.int64),
        "field_id": visit.astype(np.int64),
        "slot": slot.astype(np.int64),
        "star_id": (visit * (1 + na.n_ref) + roles[slot]).astype(np.int64),
        "t_tile_s": t_tile, "t_start_s": t_start, "t_mid_s": t_start + 0.5 * s.integration_s,
        "t_end_s": t_end,
        "psi_rad": np.mod(psi0[visit] + orient * np.radians(na.roll_deg), 2.0 * np.pi),
        "visit_id": visit.astype(np.int64), "orientation": orient.astype(np.int64),
        "star_role": roles[slot], "t_visit_mid_s": t_vm[visit], "t_orient_mid_s": t_om,
    })  # fmt: skip


def make_narrow_schedule(cfg: Config, seed: int | None = None):
    """Generate the narrow-angle catalogs and schedule (model §17).

    Parameters
    ----------
    cfg : Config
        Resolved configuration with ``schedule.mode = "narrow_angle"``.
    seed : int, optional
        Run seed; defaults to ``cfg.run.seed``.

    Returns
    -------
    fullsim.mission.tiles.Schedule
        ``fields`` holds the targets' directions ``[n_visits, 3]``.
    """
    t0 = time.perf_counter()
    seed = cfg.run.seed if seed is None else int(seed)
    if cfg.schedule.mode != "narrow_angle":
        raise ValueError("make_narrow_schedule needs schedule.mode = 'narrow_angle'")
    s, na = cfg.schedule, cfg.narrow_angle
    t_ref = 0.5 * s.mission_years * YEAR_S
    t_visit, orient_s, visit_s = visit_timing(cfg)
    centres = _fields(cfg, seed, t_visit, visit_s)
    truth, apriori = _catalogs(cfg, seed, centres)
    p_true, p_ap = catalog_params(truth), catalog_params(apriori)
    base = _dwell_table(cfg, seed, t_visit, orient_s)
    tiles = base.drop_duplicates("tile_id")
    t_tile = tiles["t_tile_s"].to_numpy()
    target_of_tile = tiles["visit_id"].to_numpy() * (1 + na.n_ref)
    bore = position_of_date(p_ap[target_of_tile], t_tile, t_ref)
    xb, yb = body_axes(bore, tiles["psi_rad"].to_numpy())
    ti = base["tile_id"].to_numpy()
    for name, v in (("boresight", bore), ("xbody", xb), ("ybody", yb)):
        for j, c in enumerate("xyz"):
            base[f"{name}_{c}"] = v[ti, j]
    for j, c in enumerate("xyz"):
        base[f"breg_{c}_m"] = SCIENCE_BASELINE_M * xb[ti, j]
    base.insert(5, "mag", truth["mag"].to_numpy()[base["star_id"].to_numpy()])
    is_guide = truth["is_guide"].to_numpy()
    guide_ids = np.flatnonzero(is_guide)
    u_ref = unit_vector(p_ap[:, 0], p_ap[:, 1])
    radius = np.radians(s.for_radius_deg)
    inner = radius - np.radians(s.edge_margin_arcsec / 3600.0)
    tile_of = np.arange(len(tiles))
    guide_a, guide_b = choose_guides(cfg, bore, tile_of, u_ref, p_ap, guide_ids, t_tile, bore, yb,
                               t_ref, radius + np.radians(0.05), inner)  # fmt: skip
    si = base["star_id"].to_numpy()
    pos = (si, guide_a[ti], guide_b[ti], base["t_mid_s"].to_numpy(), t_ref, xb[ti], yb[ti], radius)
    obs_true = with_positions(base, p_true, *pos)
    obs_ap = with_positions(base, p_ap, *pos)
    sched = Schedule(truth, apriori, obs_true, obs_ap, centres, t_ref)
    sched.summary = summarize_narrow(sched, cfg, time.perf_counter() - t0)
    return sched


def _sep_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def summarize_narrow(sched, cfg: Config, wall_s: float) -> dict:
    """The narrow-angle schedule's summary figures and checks (``summary.json``).

    Checks (each a figure and a boolean ``check_*``): references inside the annulus
    [ref_min_deg, ref_max_deg] of the target (true positions of date at every dwell); guides
    inside the FoR; the Sun angle over every dwell and acquisition; the target on the boresight;
    the 90° roll between the orientations; every reference observed in both orientations.
    """
    na, s = cfg.narrow_angle, cfg.schedule
    o = sched.obs_true
    vec = {k: o[[f"{k}_x", f"{k}_y", f"{k}_z"]].to_numpy() for k in
           ("star", "boresight", "guide_a", "guide_b", "xbody")}  # fmt: skip
    role = o["star_role"].to_numpy()
    visit = o["visit_id"].to_numpy()
    tgt = o[role == 0].groupby("tile_id")[["star_x", "star_y", "star_z"]].first()
    u_t = tgt.to_numpy()[np.searchsorted(tgt.index.to_numpy(), o["tile_id"].to_numpy())]
    sep = _sep_deg(vec["star"], u_t)[role > 0]
    bore_off = _sep_deg(vec["star"], vec["boresight"])[role == 0] * 3600.0
    g_off = np.concatenate([_sep_deg(vec["guide_a"], vec["boresight"]),
                            _sep_deg(vec["guide_b"], vec["boresight"])])  # fmt: skip
    times = np.concatenate([o["t_tile_s"].to_numpy(), o["t_start_s"].to_numpy(),
                            o["t_end_s"].to_numpy()])  # fmt: skip
    bores = np.concatenate([vec["boresight"]] * 3)
    sun = _sep_deg(bores, sun_direction(times)).min()
    x = o.groupby("tile_id")[["xbody_x", "xbody_y", "xbody_z"]].first().to_numpy()
    roll = _sep_deg(x[0::2], x[1::2])
    seen = o.groupby(["visit_id", "orientation"])["star_role"].nunique().to_numpy()
    per_or = o.groupby("tile_id").size()
    ap = sched.catalog_apriori.iloc[: len(sched.fields) * (1 + na.n_ref)]
    tr = sched.catalog_true.iloc[: len(ap)]
    d_pos = np.hypot((ap["lon_rad"] - tr["lon_rad"]) * np.cos(tr["lat_rad"]),
                     ap["lat_rad"] - tr["lat_rad"]) / MAS_RAD  # fmt: skip
    checks = {
        "check_references_in_annulus": bool(sep.min() >= na.ref_min_deg - 1e-4
                                            and sep.max() <= na.ref_max_deg + 1e-4),
        "check_guides_in_for": bool(g_off.max() <= s.for_radius_deg),
        "check_sun_angle": bool(sun >= s.sun_avoidance_deg),
        "check_target_on_boresight": bool(bore_off.max() <= 1.0),
        "check_roll": bool(np.allclose(roll, na.roll_deg, atol=1e-6)),
        "check_all_references_each_orientation": bool((seen == 1 + na.n_ref).all()),
    }  # fmt: skip
    return {
        "mode": "narrow_angle",
        "n_visits": int(na.n_visits), "n_tiles": int(2 * na.n_visits),
        "n_orientations": int(2 * na.n_visits), "n_observations": int(len(o)),
        "dwells_per_orientation": int(per_or.iloc[0]),
        "target_dwells_per_orientation": int((role[: per_or.iloc[0]] == 0).sum()),
        "n_ref": int(na.n_ref), "target_mag": float(na.target_mag), "ref_mag": float(na.ref_mag),
        "dwell_s": float(s.integration_s), "switch_s": float(s.slew_s),
        "orientation_span_s": float(s.guide_acquisition_s
                                    + s.max_targets * (s.slew_s + s.integration_s)),
        "reference_distance_deg": [float(sep.min()), float(sep.max())],
        "max_target_boresight_offset_arcsec": float(bore_off.max()),
        "max_guide_offset_deg": float(g_off.max()),
        "min_sun_angle_deg": float(sun),
        "roll_deg": [float(roll.min()), float(roll.max())],
        "apriori_position_error_mas_rms": float(np.sqrt(np.mean(d_pos**2))),
        "visits_span_s": [float(o["t_tile_s"].min()), float(o["t_end_s"].max())],
        "n_visits_observed": int(len(np.unique(visit))),
        **checks,
        "checks_passed": bool(all(checks.values())),
        "t_ref_s": float(sched.t_ref_s), "wall_s": float(wall_s),
    }  # fmt: skip
