"""Narrow-angle schedules (model §17): configuration, geometry and timing by independent
computation, and the random walk's continuity within an orientation and restart at the next."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fullsim.mission.config import ConfigError, config_from_dict, load_config
from fullsim.mission.narrow import chop_roles
from fullsim.mission.schedule import make_schedule
from fullsim.mission.sky import catalog_params, position_of_date, sun_direction, unit_vector
from fullsim.whpert import N_WALK, walk_anchors
from tests.helpers import CONFIGS


@pytest.fixture(scope="module")
def nominal():
    cfg = load_config(CONFIGS / "narrow_angle.toml")
    return cfg, make_schedule(cfg)


def vec(df, prefix):
    return df[[f"{prefix}_x", f"{prefix}_y", f"{prefix}_z"]].to_numpy()


def test_derived_timing_and_conflicts(tmp_path):
    cfg = config_from_dict({"schedule": {"mode": "narrow_angle"}})
    s = cfg.schedule
    # (1200 - 60) / (30 + 2) = 35.6 slots -> 35 dwells, odd, so the sequence ends on T.
    assert (s.n_tiles, s.max_targets, s.slew_s, s.integration_s) == (60, 35, 2.0, 30.0)
    # 60 s dwells: 1140 / 62 = 18.4 -> 18 -> 17 (odd).
    assert cfg.with_overrides(narrow_angle={"dwell_s": 60.0}).schedule.max_targets == 17
    p = tmp_path / "c.toml"
    p.write_text('[schedule]\nmode = "narrow_angle"\nintegration_s = 20.0\n')
    with pytest.raises(ConfigError, match=r"schedule.integration_s = 20.0 \(derived: 30.0\)"):
        load_config(p)
    with pytest.raises(ConfigError, match="narrow_angle.orientation_s = 300.0"):
        config_from_dict({"schedule": {"mode": "narrow_angle"},
                          "narrow_angle": {"dwell_s": 60.0, "orientation_s": 300.0}})  # fmt: skip
    with pytest.raises(ConfigError, match="narrow_angle.dwell_s"):
        config_from_dict({"schedule": {"mode": "narrow_angle"}, "narrow_angle": {"dwell_s": 2}})
    with pytest.raises(ConfigError, match="ref_max_deg"):
        config_from_dict({"narrow_angle": {"ref_min_deg": 1.0, "ref_max_deg": 0.5}})


def test_chop_sequence():
    assert chop_roles(11, 4).tolist() == [0, 1, 0, 2, 0, 3, 0, 4, 0, 1, 0]


def test_summary_checks(nominal):
    _, sched = nominal
    s = sched.summary
    assert s["checks_passed"], s
    assert s["n_observations"] == 30 * 2 * 35 and s["dwells_per_orientation"] == 35
    assert 0.5 <= s["reference_distance_deg"][0] and s["reference_distance_deg"][1] <= 1.0


def test_geometry_independently(nominal):
    cfg, sched = nominal
    na = cfg.narrow_angle
    cat = sched.catalog_true
    n_f = na.n_visits * (1 + na.n_ref)
    assert not cat["is_guide"].iloc[:n_f].any() and cat["is_guide"].iloc[n_f:].all()
    u = unit_vector(cat["lon_rad"].to_numpy(), cat["lat_rad"].to_numpy())[:n_f]
    u = u.reshape(na.n_visits, 1 + na.n_ref, 3)
    tgt, refs = u[:, 0], u[:, 1:]
    sep = np.degrees(np.arccos(np.clip(np.einsum("vk,vrk->vr", tgt, refs), -1, 1)))
    assert sep.min() >= na.ref_min_deg - 1e-9 and sep.max() <= na.ref_max_deg + 1e-9
    # Position angles (north through east) evenly spaced: consecutive differences 2π/N.
    north = np.array([0.0, 0.0, 1.0])
    e = np.cross(north, tgt)
    e /= np.linalg.norm(e, axis=1)[:, None]
    n = np.cross(tgt, e)
    pa = np.arctan2(np.einsum("vrk,vk->vr", refs, e), np.einsum("vrk,vk->vr", refs, n))
    d = np.mod(np.diff(pa, axis=1), 2 * np.pi)
    np.testing.assert_allclose(d, 2 * np.pi / na.n_ref, atol=1e-9)
    assert (cat["mag"].iloc[: n_f : 1 + na.n_ref] == na.target_mag).all()
    o = sched.obs_true
    # The target's rows point at the boresight; the two orientations are 90° apart in roll.
    t = o[o["star_role"] == 0]
    cosb = np.sum(vec(t, "star") * vec(t, "boresight"), axis=1)
    assert np.degrees(np.arccos(cosb.min())) * 3600 < 1.0
    x = o.groupby("tile_id")[["xbody_x", "xbody_y", "xbody_z"]].first().to_numpy()
    # Orthogonal to 1e-10: the boresight follows the target's proper motion between the two.
    np.testing.assert_allclose(np.sum(x[0::2] * x[1::2], axis=1), 0.0, atol=1e-10)
    b = o.groupby("tile_id")[["boresight_x", "boresight_y", "boresight_z"]].first().to_numpy()
    ts = o.groupby("tile_id")["t_tile_s"].first().to_numpy()
    cos_sun = np.sum(b * sun_direction(ts), axis=1)
    assert np.degrees(np.arccos(cos_sun.max())) >= cfg.schedule.sun_avoidance_deg
    for g in ("guide_a", "guide_b"):
        cosg = np.sum(vec(o, g) * vec(o, "boresight"), axis=1)
        assert np.degrees(np.arccos(cosg.min())) <= cfg.schedule.for_radius_deg
    # A-priori positions of date in the a-priori table are those of the a-priori catalog.
    pa_ = catalog_params(sched.catalog_apriori)
    ua = position_of_date(pa_[o["star_id"].to_numpy()], o["t_mid_s"].to_numpy(), sched.t_ref_s)
    np.testing.assert_allclose(vec(sched.obs_apriori, "star"), ua, atol=1e-15)


def test_timing(nominal):
    cfg, sched = nominal
    s, na = cfg.schedule, cfg.narrow_angle
    o = sched.obs_true
    for _, g in o.groupby("tile_id"):
        dt = np.diff(g["t_start_s"].to_numpy())
        np.testing.assert_allclose(dt, na.dwell_s + na.switch_s)
        first = g["t_start_s"].iloc[0] - g["t_tile_s"].iloc[0]
        assert first == pytest.approx(s.guide_acquisition_s + na.switch_s)
        assert g["t_orient_mid_s"].iloc[0] == pytest.approx(
            0.5 * (g["t_start_s"].iloc[0] + g["t_end_s"].iloc[-1])
        )
    ends = o.groupby("tile_id")["t_end_s"].max().to_numpy()
    starts = o.groupby("tile_id")["t_tile_s"].first().to_numpy()
    np.testing.assert_allclose(starts[1::2] - ends[0::2], na.roll_gap_s)
    assert (starts[2::2] > ends[1:-1:2]).all()
    roles = o["star_role"].to_numpy().reshape(-1, s.max_targets)
    assert (roles == chop_roles(s.max_targets, na.n_ref)).all()
    assert (o["tile_id"].to_numpy() // 2 == o["visit_id"].to_numpy()).all()


def test_walk_continuous_within_orientation_restarts_at_next(nominal):
    """Walk anchors (start and end of every dwell's simulated span) over all orientations.

    Within an orientation they are one Brownian path: every increment over Δt, divided by
    σ_w √(Δt / T_w), is N(0, 1), so the variance of the ~100 000 normalised increments is 1
    within 4 × √(2/n) ≈ 0.02.  At each orientation's start the walk restarts from zero: the
    first anchor's variance is σ_w² t₀ / T_w (t₀ from the orientation's start to the first
    span), and its correlation with the previous orientation's last anchor is 0 within
    4/√n.  A walk continued across orientations would give a correlation near 1.
    """
    cfg, sched = nominal
    s, e, lead = cfg.schedule, cfg.errors, cfg.instrument.lead_in_ms * 1e-3
    o = sched.obs_true
    start, end = walk_anchors(17, o["tile_id"].to_numpy(), o["slot"].to_numpy(),
                              o["t_tile_s"].to_numpy(), cfg)  # fmt: skip
    sig = np.concatenate([np.full(38, e.gauge_walk_m), np.full(3, e.delay_line_walk_m)])
    sig = sig / math.sqrt(e.walk_reference_s)
    n_d = s.max_targets
    w = np.stack([start, end], axis=1).reshape(-1, 2 * n_d, N_WALK)  # [tiles, anchors, chan]
    span = lead + s.integration_s
    t_start = s.guide_acquisition_s + np.arange(n_d) * (s.slew_s + s.integration_s) + s.slew_s
    t = np.stack([t_start - lead, t_start - lead + span], axis=1).reshape(-1)
    z = np.diff(w, axis=1) / (np.sqrt(np.diff(t))[None, :, None] * sig[None, None, :])
    n = z.size
    assert abs(z.var() - 1.0) < 4 * math.sqrt(2 / n), z.var()
    z0 = w[:, 0, :] / (sig * math.sqrt(t[0]))
    assert abs(z0.var() - 1.0) < 4 * math.sqrt(2 / z0.size), z0.var()
    last, first = w[0::2, -1, :].ravel(), w[1::2, 0, :].ravel()
    r = np.corrcoef(last, first)[0, 1]
    assert abs(r) < 4 / math.sqrt(last.size), r
