"""Schedule (model §3) at test scale: invariants by brute force, reproducibility by bytes."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from fullsim.mission.schedule import SCHEDULE_FILES, fibonacci_sphere, make_schedule, write_schedule
from fullsim.mission.sky import catalog_params, position_of_date, sun_direction


def vec(df, prefix):
    return df[[f"{prefix}_x", f"{prefix}_y", f"{prefix}_z"]].to_numpy()


def test_fibonacci_fields_near_uniform():
    f = fibonacci_sphere(768)
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-15)
    # Nearest-neighbour spacing close to the 7.3° of the model for 768 fields.
    d = np.degrees(np.arccos(np.clip(f @ f.T, -1, 1)))
    np.fill_diagonal(d, 180.0)
    nn = d.min(axis=1)
    assert 6.0 < nn.mean() < 8.0 and nn.min() > 5.0


def test_geometry_invariants(schedule_test_scale, config_test_scale):
    s = config_test_scale.schedule
    o = schedule_test_scale.obs_true
    bore = vec(o, "boresight")
    radius = np.radians(s.for_radius_deg)
    for prefix in ("star", "guide_a", "guide_b"):
        cosd = np.sum(bore * vec(o, prefix), axis=1)
        assert cosd.min() >= np.cos(radius), prefix
    # Body axes orthonormal, B_reg along x̂ with the design length.
    xb, yb = vec(o, "xbody"), vec(o, "ybody")
    np.testing.assert_allclose(np.sum(xb * bore, 1), 0, atol=1e-14)
    np.testing.assert_allclose(np.cross(bore, xb), yb, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(o[["breg_x_m", "breg_y_m", "breg_z_m"]], axis=1), 10)
    # Sun avoidance at the start and end of every integration.
    for col in ("t_start_s", "t_end_s"):
        ang = np.degrees(np.arccos(np.sum(bore * sun_direction(o[col].to_numpy()), 1)))
        assert ang.min() >= s.sun_avoidance_deg
    # Position angles in [0, π).
    assert o["psi_rad"].min() >= 0 and o["psi_rad"].max() < np.pi


def test_positions_of_date_match_catalogs(schedule_test_scale):
    sched = schedule_test_scale
    for cat, obs in (
        (sched.catalog_true, sched.obs_true),
        (sched.catalog_apriori, sched.obs_apriori),
    ):
        p = catalog_params(cat)
        u = position_of_date(p[obs["star_id"]], obs["t_mid_s"].to_numpy(), sched.t_ref_s)
        np.testing.assert_array_equal(u, vec(obs, "star"))
    # True and a-priori tables differ only by the 0.1" catalog errors.
    sep = np.arccos(
        np.clip(np.sum(vec(sched.obs_true, "star") * vec(sched.obs_apriori, "star"), 1), -1, 1)
    )
    assert 0.05 < np.degrees(np.sqrt(np.mean(sep**2))) * 3600 < 0.3
    same = [
        c
        for c in sched.obs_true.columns
        if not c.startswith(("star_", "guide_a_", "guide_b_", "offset"))
    ]
    assert sched.obs_true[same].equals(sched.obs_apriori[same])


def test_targets_and_guides_by_brute_force(schedule_test_scale, config_test_scale):
    """For sampled tiles, recompute the selection directly from the a-priori catalog."""
    sched = schedule_test_scale
    s = config_test_scale.schedule
    o = sched.obs_apriori
    cat = sched.catalog_apriori
    p = catalog_params(cat)
    inner = np.radians(s.for_radius_deg) - np.radians(s.edge_margin_arcsec / 3600)
    rng = np.random.default_rng(0)
    for tile in rng.choice(o["tile_id"].unique(), 25, replace=False):
        rows = o[o["tile_id"] == tile]
        t0 = rows["t_tile_s"].iloc[0]
        c = vec(rows, "boresight")[0]
        yb = vec(rows, "ybody")[0]
        u = position_of_date(p, np.full(len(cat), t0), sched.t_ref_s)
        inside = (u @ c) >= np.cos(inner)
        grid_in = np.flatnonzero(inside & ~cat["is_guide"].to_numpy())
        grid_in = grid_in[np.argsort(-(u[grid_in] @ c), kind="stable")][: s.max_targets]
        assert list(rows["star_id"]) == list(grid_in)
        guides_in = np.flatnonzero(inside & cat["is_guide"].to_numpy())
        y = u[guides_in] @ yb
        assert rows["guide_a_id"].iloc[0] == guides_in[np.argmin(y)]
        assert rows["guide_b_id"].iloc[0] == guides_in[np.argmax(y)]
        # Timing: guide acquisition, then slew + integration per target.
        per = s.slew_s + s.integration_s
        exp = t0 + s.guide_acquisition_s + np.arange(len(rows)) * per + s.slew_s
        np.testing.assert_allclose(rows["t_start_s"], exp)
        np.testing.assert_allclose(rows["t_end_s"] - rows["t_start_s"], s.integration_s)


def test_fields_visited_in_turn_with_spread_position_angles(schedule_test_scale, config_test_scale):
    o = schedule_test_scale.obs_true.drop_duplicates("tile_id")
    visits = np.bincount(o["field_id"], minlength=config_test_scale.schedule.n_fields)
    assert visits.max() - visits.min() <= 1
    # Every grid star is observed, at many epochs.
    counts = np.bincount(
        schedule_test_scale.obs_true["star_id"], minlength=config_test_scale.sky.n_grid
    )
    assert counts.min() >= 20
    assert schedule_test_scale.summary["n_grid_stars_unobserved"] == 0


def _hashes(d):
    return {n: hashlib.sha256((d / n).read_bytes()).hexdigest() for n in SCHEDULE_FILES}


def test_same_seed_byte_identical_other_seed_differs(tmp_path, config_test_scale):
    cfg = config_test_scale.with_overrides(schedule={"n_tiles": 300}, sky={"n_grid": 300})
    hashes = []
    for k, seed in enumerate((5, 5, 6)):
        d = tmp_path / f"s{k}"
        write_schedule(make_schedule(cfg, seed), cfg, d, seed)
        hashes.append(_hashes(d))
    assert hashes[0] == hashes[1]
    for name in SCHEDULE_FILES:
        assert hashes[0][name] != hashes[2][name]


def test_too_few_guides_is_a_clear_error(config_test_scale):
    cfg = config_test_scale.with_overrides(sky={"n_guide": 2})
    with pytest.raises(ValueError, match="guide star"):
        make_schedule(cfg)
