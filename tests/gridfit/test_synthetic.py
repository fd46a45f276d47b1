"""Synthetic delays for the grid fit: exact geometry, planted tiles, noise statistics, keyed
reproducibility."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fullsim.mission.delayfile import DELAY_COLUMNS
from fullsim.mission.sky import ARCSEC_RAD, catalog_params, position_of_date
from gridfit.synthetic import SYNTHETIC_FLAG, plant_tiles, synthetic_delays

SIGMA = 0.35e-9


@pytest.fixture(scope="module")
def sched(schedule_test_scale):
    return schedule_test_scale


def vec(df, prefix):
    return df[[f"{prefix}_x", f"{prefix}_y", f"{prefix}_z"]].to_numpy()


def test_zero_tiles_and_no_noise_give_breg_dot_true_direction(sched):
    o = sched.obs_true
    tiles = plant_tiles(o, 1, rot_sigma_arcsec=0.0, offset_sigma_m=0.0)
    d, _ = synthetic_delays(
        o, sched.catalog_true, sched.t_ref_s, SIGMA, 1, tiles=tiles, add_noise=False
    )
    p = catalog_params(sched.catalog_true.set_index("star_id").loc[o["star_id"]].reset_index())
    u = position_of_date(p, o["t_mid_s"].to_numpy(), sched.t_ref_s)
    want = np.sum(o[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy() * u, axis=1)
    np.testing.assert_allclose(d["delay_m"], want, rtol=0, atol=1e-14)
    np.testing.assert_allclose(d["true_catalog_delay_m"], want, rtol=0, atol=1e-14)
    for col in DELAY_COLUMNS:
        assert col in d.columns
    assert (d["flags"] & SYNTHETIC_FLAG).all()
    np.testing.assert_array_equal(d["obs_id"], o["obs_id"])


def test_planted_tiles_rotate_the_baseline_about_body_y_and_z(sched):
    o = sched.obs_true
    d, tiles = synthetic_delays(o, sched.catalog_true, sched.t_ref_s, SIGMA, 2, add_noise=False)
    t = tiles.set_index("tile_id").loc[o["tile_id"]]
    rv = t["rot_y_rad"].to_numpy()[:, None] * vec(o, "ybody") + t["rot_z_rad"].to_numpy()[
        :, None
    ] * vec(o, "boresight")
    B = Rotation.from_rotvec(rv).apply(np.array(o[["breg_x_m", "breg_y_m", "breg_z_m"]]))
    p = catalog_params(sched.catalog_true.set_index("star_id").loc[o["star_id"]].reset_index())
    u = position_of_date(p, o["t_mid_s"].to_numpy(), sched.t_ref_s)
    want = np.sum(B * u, axis=1) + t["offset_m"].to_numpy()
    np.testing.assert_allclose(d["delay_m"], want, rtol=0, atol=1e-14)
    np.testing.assert_allclose(d["true_delay_m"], d["delay_m"])
    # Planted spreads: N(0, 0.1") angles and N(0, 3 µm) offsets over the tiles; the sample
    # standard deviation of n normals is within 4/√(2n) of σ.
    n = len(tiles)
    for col, sd in (
        ("rot_y_rad", 0.1 * ARCSEC_RAD),
        ("rot_z_rad", 0.1 * ARCSEC_RAD),
        ("offset_m", 3e-6),
    ):
        assert abs(tiles[col].std() / sd - 1) < 4 / np.sqrt(2 * n), col
        assert abs(tiles[col].mean()) < 4 * sd / np.sqrt(n), col
    np.testing.assert_allclose(tiles["length_m"], 10.0)


def test_noise_is_gaussian_with_the_requested_sigma(sched):
    d, _ = synthetic_delays(sched.obs_true, sched.catalog_true, sched.t_ref_s, SIGMA, 3)
    z = (d["delay_m"] - d["true_delay_m"]).to_numpy() / SIGMA
    n = len(z)
    assert abs(z.mean()) < 4 / np.sqrt(n)
    assert abs(z.std() - 1) < 4 / np.sqrt(2 * n)
    # Fourth moment of a normal is 3 (sd of the sample kurtosis ~ √(24/n)).
    assert abs(np.mean(z**4) / np.mean(z**2) ** 2 - 3) < 4 * np.sqrt(24 / n)
    np.testing.assert_allclose(d["sigma_m"], SIGMA)


def test_keyed_streams_give_the_same_numbers_for_any_subset_of_tiles(sched):
    o = sched.obs_true
    full, tiles = synthetic_delays(o, sched.catalog_true, sched.t_ref_s, SIGMA, 4)
    keep = o["tile_id"] % 7 == 3
    part, tiles_part = synthetic_delays(o[keep], sched.catalog_true, sched.t_ref_s, SIGMA, 4)
    np.testing.assert_array_equal(
        part["delay_m"].to_numpy(),
        full.set_index("obs_id").loc[part["obs_id"], "delay_m"].to_numpy(),
    )
    np.testing.assert_array_equal(
        tiles_part["offset_m"].to_numpy(),
        tiles.set_index("tile_id").loc[tiles_part["tile_id"], "offset_m"].to_numpy(),
    )
    again, _ = synthetic_delays(o, sched.catalog_true, sched.t_ref_s, SIGMA, 4)
    assert again.equals(full)
    other, _ = synthetic_delays(o, sched.catalog_true, sched.t_ref_s, SIGMA, 5)
    assert not np.allclose(other["delay_m"], full["delay_m"], rtol=0, atol=1e-12)
    # The tile parameters do not depend on the noise level.
    _, tiles_quiet = synthetic_delays(o, sched.catalog_true, sched.t_ref_s, 1e-12, 4)
    assert tiles_quiet.equals(tiles)


def test_non_positive_sigma_is_rejected(sched):
    with pytest.raises(ValueError, match="must be > 0"):
        synthetic_delays(sched.obs_true, sched.catalog_true, sched.t_ref_s, 0.0, 1)
