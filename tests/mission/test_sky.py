"""Sky model (model §2) against independent references: exact geometry and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fullsim.mission.config import SkySection
from fullsim.mission.sky import (
    MAS_RAD,
    YEAR_S,
    east_north,
    make_catalogs,
    orbit_position_au,
    position_of_date,
    position_partials,
    unit_vector,
)

T_REF = 2.5 * YEAR_S


def exact_parallax_direction(u0, plx_rad, t_s):
    """Direction from the spacecraft to a star at distance 1 AU/ϖ along u0 (pure geometry)."""
    r = orbit_position_au(t_s)
    v = u0 / plx_rad - r
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def angle_between(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def test_parallax_circle_at_ecliptic_pole():
    plx = 2.0 * MAS_RAD
    t = np.linspace(0.0, YEAR_S, 73)
    params = np.array([0.3, np.pi / 2, 0.0, 0.0, plx])
    u = position_of_date(np.broadcast_to(params, (len(t), 5)), t, T_REF)
    u0 = unit_vector(np.float64(0.3), np.float64(np.pi / 2))
    # At the pole every orbital position is perpendicular to u0: a circle of radius ϖ ...
    np.testing.assert_allclose(angle_between(u, u0), plx, rtol=1e-9)
    # ... traced opposite to the spacecraft's position, and equal to the exact geometry to O(ϖ²).
    disp = u - u0
    np.testing.assert_allclose(disp[:, :2] / plx, -orbit_position_au(t)[:, :2], atol=1e-8)
    ref = exact_parallax_direction(u0, plx, t)
    assert np.max(angle_between(u, ref)) < 10 * plx**2


def test_parallax_segment_in_ecliptic_plane():
    plx = 1.5 * MAS_RAD
    lon0 = 1.1
    t = np.linspace(0.0, YEAR_S, 365)
    params = np.array([lon0, 0.0, 0.0, 0.0, plx])
    u = position_of_date(np.broadcast_to(params, (len(t), 5)), t, T_REF)
    u0 = unit_vector(np.float64(lon0), np.float64(0.0))
    p, q = east_north(np.float64(lon0), np.float64(0.0))
    d_lon = np.sum((u - u0) * p, axis=-1)
    d_lat = np.sum((u - u0) * q, axis=-1)
    # The ellipse degenerates into a segment along longitude, semi-axis ϖ, zero in latitude.
    assert np.max(np.abs(d_lat)) < 1e-15
    np.testing.assert_allclose(np.max(d_lon), plx, rtol=1e-4)
    np.testing.assert_allclose(np.min(d_lon), -plx, rtol=1e-4)
    # Analytic: Δλ = −ϖ sin(Ωt − λ0) for the orbit at longitude Ωt.
    phase = 2 * np.pi * t / YEAR_S
    np.testing.assert_allclose(d_lon, -plx * np.sin(phase - lon0), atol=1e-6 * plx)
    ref = exact_parallax_direction(u0, plx, t)
    assert np.max(angle_between(u, ref)) < 10 * plx**2


def test_proper_motion_displacement_over_mission():
    mu_l, mu_b = 7.0 * MAS_RAD, -4.0 * MAS_RAD
    lon0, lat0 = 2.0, -0.7
    params = np.array([lon0, lat0, mu_l, mu_b, 0.0])
    t = np.array([0.0, T_REF, 5.0 * YEAR_S])
    u = position_of_date(np.broadcast_to(params, (3, 5)), t, T_REF)
    u0 = unit_vector(np.float64(lon0), np.float64(lat0))
    p, q = east_north(np.float64(lon0), np.float64(lat0))
    mu = np.hypot(mu_l, mu_b)
    for k, dt_yr in ((0, -2.5), (2, 2.5)):
        # A tangent-plane displacement of μΔt along (μλ* p̂ + μβ q̂)/μ, exactly atan(μΔt) on the sky.
        np.testing.assert_allclose(
            angle_between(u[k], u0), np.arctan(mu * abs(dt_yr)), rtol=0, atol=1e-15
        )
        direction = (u[k] - u0) / np.linalg.norm(u[k] - u0)
        expected = np.sign(dt_yr) * (mu_l * p + mu_b * q) / mu
        np.testing.assert_allclose(direction, expected, atol=1e-7)
    np.testing.assert_allclose(u[1], u0, atol=1e-16)


@settings(max_examples=60, deadline=None)
@given(
    lon=st.floats(0.0, 2 * np.pi),
    sin_lat=st.floats(-0.98, 0.98),
    mu_l=st.floats(-50.0, 50.0),
    mu_b=st.floats(-50.0, 50.0),
    plx=st.floats(0.0, 5.0),
    t_yr=st.floats(0.0, 5.0),
)
def test_partials_match_finite_differences(lon, sin_lat, mu_l, mu_b, plx, t_yr):
    params = np.array([lon, np.arcsin(sin_lat), mu_l * MAS_RAD, mu_b * MAS_RAD, plx * MAS_RAD])
    t = np.float64(t_yr * YEAR_S)
    _, J = position_partials(params, t, T_REF)
    # Central differences; steps small enough that the O(h²) term is below 1e-10 of |J| and large
    # enough that rounding (~1e-16/h) stays below it too.
    steps = np.array([1e-5, 1e-5, 1e-5, 1e-5, 1e-5])
    for i, h in enumerate(steps):
        dp = np.zeros(5)
        dp[i] = h
        fd = (position_of_date(params + dp, t, T_REF) - position_of_date(params - dp, t, T_REF)) / (
            2 * h
        )
        np.testing.assert_allclose(J[:, i], fd, atol=2e-9, rtol=0)


def test_partials_vectorised_over_stars_and_times():
    rng = np.random.default_rng(3)
    n, m = 7, 5
    params = np.stack(
        [
            rng.uniform(0, 2 * np.pi, n),
            np.arcsin(rng.uniform(-1, 1, n)),
            rng.normal(0, 10 * MAS_RAD, n),
            rng.normal(0, 10 * MAS_RAD, n),
            rng.uniform(0.2, 2, n) * MAS_RAD,
        ],
        -1,
    )
    t = rng.uniform(0, 5 * YEAR_S, (n, m))
    u, J = position_partials(params[:, None, :], t, T_REF)
    assert u.shape == (n, m, 3) and J.shape == (n, m, 3, 5)
    for a in range(n):
        for b in range(m):
            u1, J1 = position_partials(params[a], t[a, b], T_REF)
            np.testing.assert_array_equal(u[a, b], u1)
            np.testing.assert_allclose(J[a, b], J1, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0, atol=1e-15)


def test_catalog_draws_follow_spec():
    sky = SkySection(n_grid=20000, n_guide=5000)
    truth, apriori = make_catalogs(sky, seed=11)
    grid = truth[~truth["is_guide"]]
    # Uniform on the sphere: sin β uniform in [−1, 1] (mean 0, variance 1/3).
    sb = np.sin(grid["lat_rad"].to_numpy())
    assert abs(sb.mean()) < 4 * np.sqrt(1 / 3 / len(sb))
    assert abs(sb.var() - 1 / 3) < 0.02
    pm = grid["pm_lon_mas_per_yr"].to_numpy()
    assert abs(pm.std() - 10.0) < 0.2
    plx = truth["plx_mas"].to_numpy()
    assert plx.min() >= 0.2 and plx.max() <= 2.0
    d_lat_arcsec = (apriori["lat_rad"] - truth["lat_rad"]).to_numpy()[:20000] / (MAS_RAD * 1e3)
    assert abs(d_lat_arcsec.std() - 0.1) < 0.003
    guides = truth["is_guide"].to_numpy()
    d_guide = (apriori["lat_rad"] - truth["lat_rad"]).to_numpy()[guides] / (MAS_RAD * 1e3)
    assert abs(d_guide.std() - 0.02) < 0.001
    assert (truth.loc[guides, "mag"] == 7.0).all()
    assert (truth.loc[~guides, "mag"] == 12.0).all()


@pytest.mark.parametrize("seed", [1, 2])
def test_catalogs_reproducible(seed):
    sky = SkySection(n_grid=50, n_guide=30)
    a1, b1 = make_catalogs(sky, seed)
    a2, b2 = make_catalogs(sky, seed)
    assert a1.equals(a2) and b1.equals(b2)
    a3, _ = make_catalogs(sky, seed + 10)
    assert not np.allclose(a1["lon_rad"], a3["lon_rad"])
