"""Scoring against the truth (model §13): frame rotations, gauge invariance of the score."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fullsim.mission.config import Config
from fullsim.mission.schedule import make_schedule
from fullsim.mission.sky import MAS_RAD, UAS_RAD, YEAR_S, catalog_params, east_north, unit_vector
from gridfit.model import orthonormal_axes, rotate_axes, rotation_angles
from gridfit.score import apply_frame_rotation, rotation_matrix, score, star_errors
from gridfit.solver import solve
from gridfit.synthetic import plant_tiles, synthetic_delays


def random_catalog(n, seed):
    g = np.random.default_rng(seed)
    return np.column_stack(
        [
            g.uniform(0, 2 * np.pi, n),
            np.arcsin(g.uniform(-0.98, 0.98, n)),
            g.normal(0, 10, n) * MAS_RAD,
            g.normal(0, 10, n) * MAS_RAD,
            g.uniform(0.2, 2, n) * MAS_RAD,
        ]
    )


def test_frame_rotation_matches_scipy_and_spin_adds_omega_cross_u():
    p = random_catalog(50, 1)
    eps = np.array([3e-3, -2e-3, 1e-3])  # large enough to test the exact rotation
    omega = np.array([1e-8, 2e-8, -3e-8])
    q = apply_frame_rotation(p, eps, omega)
    u = unit_vector(p[:, 0], p[:, 1])
    np.testing.assert_allclose(
        unit_vector(q[:, 0], q[:, 1]), Rotation.from_rotvec(eps).apply(u), atol=1e-15
    )
    e, n = east_north(p[:, 0], p[:, 1])
    e2, n2 = east_north(q[:, 0], q[:, 1])
    v = Rotation.from_rotvec(eps).apply(p[:, 2:3] * e + p[:, 3:4] * n)
    v += np.cross(omega, unit_vector(q[:, 0], q[:, 1]))
    np.testing.assert_allclose(q[:, 2], np.sum(v * e2, 1), atol=1e-20)
    np.testing.assert_allclose(q[:, 3], np.sum(v * n2, 1), atol=1e-20)
    np.testing.assert_array_equal(q[:, 4], p[:, 4])
    np.testing.assert_allclose(
        rotation_matrix(eps), Rotation.from_rotvec(eps).as_matrix(), atol=1e-16
    )


def test_planted_rotation_and_spin_are_recovered_and_removed():
    truth = random_catalog(400, 2)
    eps = np.array([1.0, -2.0, 0.5]) * MAS_RAD
    omega = np.array([-0.3, 0.2, 0.7]) * MAS_RAD
    sc = score(apply_frame_rotation(truth, eps, omega), truth)
    np.testing.assert_allclose(
        np.array(sc["rotation_removed_vector_uas"]) * UAS_RAD, eps, rtol=1e-7
    )
    np.testing.assert_allclose(
        np.array(sc["spin_removed_vector_uas_per_yr"]) * UAS_RAD, omega, rtol=1e-7
    )
    # What is left: positions second order in 2 mas (~1e-8 rad); proper motions first order
    # in ε·μ·tan β (the local east/north frame of the turned star is itself turned about u by
    # ~ε tan β), ~1e-8 × 10 mas/yr ~ 1e-4 µas/yr.
    assert sc["err_pos_uas"] < 1e-4 and sc["err_pm_lon_uas_per_yr"] < 1e-3
    assert sc["err_plx_uas"] == 0.0


def test_score_of_planted_errors_without_net_rotation():
    truth = random_catalog(500, 3)
    g = np.random.default_rng(4)
    err = g.normal(0, 1, (500, 5)) * np.array([2, 3, 1.5, 1, 4]) * UAS_RAD
    # Remove from the planted errors their own rotation/spin content (independent lstsq), so
    # the score must report them unchanged.
    e, n = east_north(truth[:, 0], truth[:, 1])
    M = np.stack([n, -e], axis=1).reshape(-1, 3)
    for a in (0, 2):
        flat = err[:, a : a + 2].reshape(-1)
        flat -= M @ np.linalg.lstsq(M, flat, rcond=None)[0]
        err[:, a : a + 2] = flat.reshape(-1, 2)
    est = truth.copy()
    est[:, 0] += err[:, 0] / np.cos(truth[:, 1])
    est[:, 1:] += err[:, 1:]
    formal = np.tile(np.array([2, 3, 1.5, 1, 4]) * UAS_RAD, (500, 1))
    sc = score(est, truth, formal)
    rms = np.sqrt(np.mean(err**2, axis=0)) / UAS_RAD
    assert sc["err_lon_uas"] == pytest.approx(rms[0], rel=1e-6)
    assert sc["err_lat_uas"] == pytest.approx(rms[1], rel=1e-6)
    assert sc["err_pos_uas"] == pytest.approx(np.sqrt((rms[0] ** 2 + rms[1] ** 2) / 2), rel=1e-6)
    assert sc["err_pm_lon_uas_per_yr"] == pytest.approx(rms[2], rel=1e-6)
    assert sc["err_plx_uas"] == pytest.approx(rms[4], rel=1e-12)
    # Rounding of λ ~ 2π (1e-16 rad ≈ 2e-5 µas per star) leaves a fitted rotation ~1e-6 µas.
    assert sc["rotation_removed_uas"] < 1e-5 and sc["spin_removed_uas_per_yr"] < 1e-5
    z = err / formal
    assert sc["actual_over_formal_pos"] == pytest.approx(np.sqrt(np.mean(z[:, :2] ** 2)), rel=1e-6)
    np.testing.assert_allclose(sc["errors"], err, rtol=0, atol=1e-15)


def test_score_is_unchanged_when_the_estimate_is_rotated_and_spun():
    truth = random_catalog(300, 5)
    g = np.random.default_rng(6)
    est = truth.copy()
    est[:, 1:] += g.normal(0, 3, (300, 4)) * UAS_RAD
    est[:, 0] += g.normal(0, 3, 300) * UAS_RAD / np.cos(truth[:, 1])
    a = score(est, truth)
    b = score(
        apply_frame_rotation(
            est, np.array([2.0, 1.0, -1.0]) * MAS_RAD, np.array([1.0, 0, 2.0]) * MAS_RAD
        ),
        truth,
    )
    for key in (
        "err_lon_uas",
        "err_lat_uas",
        "err_pm_lon_uas_per_yr",
        "err_pm_lat_uas_per_yr",
        "err_plx_uas",
    ):
        # Positions: second order in 2 mas; proper motions: the ε·μ·tan β frame term
        # (~1e-4 µas/yr) on 3 µas/yr errors.
        assert b[key] == pytest.approx(a[key], rel=1e-4), key


def test_rotating_truth_and_tiles_together_leaves_the_solution_score_unchanged():
    cfg = Config().with_overrides(
        sky=dict(n_grid=150, n_guide=300),
        schedule=dict(n_tiles=300, n_fields=30, for_radius_deg=30.0, max_targets=20),
    )
    sched = make_schedule(cfg, 3)
    sigma = 0.35e-9
    d1, tiles = synthetic_delays(sched.obs_true, sched.catalog_true, sched.t_ref_s, sigma, 9)
    # Turn the truth by ε and spin it by ω; turn every tile's baseline by the same rotation
    # at the tile's epoch (ε + ω Δt), so the delays are (to the spin's variation across a
    # tile) unchanged.
    eps = np.array([2.0, -1.0, 3.0]) * MAS_RAD
    omega = np.array([0.5, 1.0, -0.5]) * MAS_RAD
    truth = sched.catalog_true.copy()
    p = catalog_params(truth)
    q = apply_frame_rotation(p, eps, omega)
    truth["lon_rad"], truth["lat_rad"] = q[:, 0], q[:, 1]
    truth["pm_lon_mas_per_yr"], truth["pm_lat_mas_per_yr"] = q[:, 2] / MAS_RAD, q[:, 3] / MAS_RAD
    first = sched.obs_true.drop_duplicates("tile_id").set_index("tile_id").loc[tiles["tile_id"]]
    x0, y0, z0 = orthonormal_axes(
        first[["xbody_x", "xbody_y", "xbody_z"]].to_numpy(),
        first[["boresight_x", "boresight_y", "boresight_z"]].to_numpy(),
    )
    x = rotate_axes(x0, y0, z0, tiles["rot_y_rad"].to_numpy(), tiles["rot_z_rad"].to_numpy())[0]
    t_tile = sched.obs_true.groupby("tile_id")["t_mid_s"].mean().loc[tiles["tile_id"]].to_numpy()
    rv = eps + np.outer((t_tile - sched.t_ref_s) / YEAR_S, omega)
    x2 = Rotation.from_rotvec(rv).apply(x)
    a, b = rotation_angles(x2, x0, y0, z0)
    tiles2 = tiles.assign(rot_y_rad=a, rot_z_rad=b)
    d2, _ = synthetic_delays(sched.obs_true, truth, sched.t_ref_s, sigma, 9, tiles=tiles2)
    # Same noise (same keyed streams); the delays differ only by the spin's change across a
    # tile (|ω| × ~300 s × 10 m ≈ 0.5 pm, 1e-3 σ).
    dd = np.abs(d2["delay_m"] - d1["delay_m"]).max()
    assert dd < 1e-12
    s1 = solve(d1, sched.catalog_apriori, sched.t_ref_s, sched.obs_apriori)
    s2 = solve(d2, sched.catalog_apriori, sched.t_ref_s, sched.obs_apriori)
    t1 = catalog_params(sched.catalog_true.set_index("star_id").loc[s1.star_id].reset_index())
    t2 = catalog_params(truth.set_index("star_id").loc[s2.star_id].reset_index())
    c1, c2 = score(s1.params, t1, s1.formal_errors), score(s2.params, t2, s2.formal_errors)
    for key in (
        "err_lon_uas",
        "err_lat_uas",
        "err_pm_lon_uas_per_yr",
        "err_pm_lat_uas_per_yr",
        "err_plx_uas",
        "actual_over_formal_pos",
    ):
        assert c2[key] == pytest.approx(c1[key], rel=1e-4), key
    # The two solutions differ by that data difference propagated: at most ~(δd/σ) formal σ.
    bound = 3 * dd / sigma * s1.formal_errors.max()
    assert np.abs(star_errors(s2.params, s1.params)).max() < bound
    # The removed rotation differs by exactly what was applied.
    np.testing.assert_allclose(
        np.array(c1["rotation_removed_vector_uas"]) - np.array(c2["rotation_removed_vector_uas"]),
        eps / UAS_RAD,
        atol=1e-3,
    )
    assert plant_tiles(sched.obs_true, 9).equals(tiles)
