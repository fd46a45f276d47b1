"""Grid-fit observation model (model §13): partials by finite differences, rotations by scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fullsim.mission.sky import MAS_RAD, position_of_date, position_partials, unit_vector
from gridfit.model import (
    apply_star_update,
    model_and_partials,
    model_delays,
    orthonormal_axes,
    rotate_axes,
    rotation_angles,
)

T_REF = 2.5 * 365.25 * 86400.0


def random_case(n, seed=0, rot_scale=1e-6):
    g = np.random.default_rng(seed)
    lon = g.uniform(0, 2 * np.pi, n)
    lat = np.arcsin(g.uniform(-0.95, 0.95, n))
    params = np.column_stack(
        [
            lon,
            lat,
            g.normal(0, 10, n) * MAS_RAD,
            g.normal(0, 10, n) * MAS_RAD,
            g.uniform(0.2, 2, n) * MAS_RAD,
        ]
    )
    t = g.uniform(0, 5 * 365.25 * 86400.0, n)
    u = unit_vector(lon, lat)
    # A baseline roughly perpendicular to the star (it is in the FoR), boresight near the star.
    bore = u + 0.1 * g.normal(size=(n, 3))
    x0, y0, z0 = orthonormal_axes(np.cross(bore, g.normal(size=(n, 3))), bore)
    rot = g.normal(0, rot_scale, (n, 2))
    L = 10.0 + g.normal(0, 1e-6, n)
    C = g.normal(0, 3e-6, n)
    return params, t, x0, y0, z0, rot, L, C


@pytest.mark.parametrize("rot_scale", [1e-6, 0.05])
def test_star_and_tile_partials_match_finite_differences(rot_scale):
    params, t, x0, y0, z0, rot, L, C = random_case(40, seed=1, rot_scale=rot_scale)
    x, y, z = rotate_axes(x0, y0, z0, rot[:, 0], rot[:, 1])
    d, A, T = model_and_partials(params, t, T_REF, x, y, z, L, C)
    np.testing.assert_allclose(d, model_delays(params, t, T_REF, x, L, C), rtol=0, atol=1e-14)
    # Central differences with h = 1e-6 (rad, rad/yr): truncation ~ L (h Δt)² ~ 1e-10 m/rad
    # (the normalisation makes u curve on the scale of Δt ≤ 2.5 yr), rounding ~ 2e-15 m / h
    # ~ 2e-9 m/rad; both far below the 1e-8 m/rad asked.
    h = np.full(5, 1e-6)
    for k in range(5):
        step = np.zeros(5)
        step[k] = h[k]
        plus = apply_star_update(params, np.tile(step, (len(params), 1)))
        minus = apply_star_update(params, np.tile(-step, (len(params), 1)))
        fd = (model_delays(plus, t, T_REF, x, L, C) - model_delays(minus, t, T_REF, x, L, C)) / (
            2 * h[k]
        )
        np.testing.assert_allclose(A[:, k], fd, rtol=0, atol=1e-8 * (1 + np.abs(fd).max()))
    hr = 1e-6
    for k in range(2):
        e = np.zeros((len(params), 2))
        e[:, k] = hr
        xp = rotate_axes(x, y, z, e[:, 0], e[:, 1])[0]
        xm = rotate_axes(x, y, z, -e[:, 0], -e[:, 1])[0]
        fd = model_delays(params, t, T_REF, xp, L, C) - model_delays(params, t, T_REF, xm, L, C)
        np.testing.assert_allclose(T[:, k], fd / (2 * hr), rtol=0, atol=1e-7)
    fd_c = (
        model_delays(params, t, T_REF, x, L, C + 1e-6)
        - model_delays(params, t, T_REF, x, L, C - 1e-6)
    ) / 2e-6
    np.testing.assert_allclose(T[:, 2], fd_c, atol=1e-8)
    fd_l = (
        model_delays(params, t, T_REF, x, L + 1e-3, C)
        - model_delays(params, t, T_REF, x, L - 1e-3, C)
    ) / 2e-3
    np.testing.assert_allclose(T[:, 3], fd_l, atol=1e-10)


def test_star_partials_equal_the_baseline_times_the_position_jacobian():
    """The contracted star partials against L x̂ᵀ J from fullsim's 3×5 position Jacobian,
    including stars near the poles and parallaxes and proper motions far above the nominal."""
    params, t, x0, y0, z0, rot, L, C = random_case(2000, seed=3, rot_scale=0.05)
    params[:10, 1] = np.linspace(-1.0, 1.0, 10) * (0.5 * np.pi - 1e-3)
    params[10:20, 2:4] *= 1e4  # 100″/yr
    params[20:30, 4] = 0.5 * np.pi / 180.0  # 0.5°
    x, y, z = rotate_axes(x0, y0, z0, rot[:, 0], rot[:, 1])
    d, A, T = model_and_partials(params, t, T_REF, x, y, z, L, C)
    u, J = position_partials(params, t, T_REF)
    ref = L[:, None] * np.einsum("ni,nik->nk", x, J)
    ref[:, 0] /= np.cos(params[:, 1])
    np.testing.assert_allclose(A, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    np.testing.assert_allclose(d, L * np.sum(x * u, axis=1) + C, rtol=0, atol=1e-14)


def test_model_delays_equal_the_baseline_times_the_position_of_date():
    """The grid fit's own position computation against fullsim's position_of_date."""
    params, t, x0, y0, z0, rot, L, C = random_case(2000, seed=4, rot_scale=0.05)
    params[:10, 1] = np.linspace(-1.0, 1.0, 10) * (0.5 * np.pi - 1e-3)
    params[10:20, 4] = 0.5 * np.pi / 180.0
    x = rotate_axes(x0, y0, z0, rot[:, 0], rot[:, 1])[0]
    want = L * np.sum(x * position_of_date(params, t, T_REF), axis=1) + C
    np.testing.assert_allclose(model_delays(params, t, T_REF, x, L, C), want, rtol=0, atol=1e-14)


def test_rotate_axes_matches_scipy_rotation_and_angles_invert_it():
    params, t, x0, y0, z0, rot, L, C = random_case(25, seed=2, rot_scale=0.3)
    x, y, z = rotate_axes(x0, y0, z0, rot[:, 0], rot[:, 1])
    rotvec = rot[:, :1] * y0 + rot[:, 1:] * z0
    R = Rotation.from_rotvec(rotvec)
    np.testing.assert_allclose(x, R.apply(x0), atol=1e-15)
    np.testing.assert_allclose(y, R.apply(y0), atol=1e-15)
    np.testing.assert_allclose(z, R.apply(z0), atol=1e-15)
    a, b = rotation_angles(x, x0, y0, z0)
    np.testing.assert_allclose(a, rot[:, 0], rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(b, rot[:, 1], rtol=1e-12, atol=1e-16)
    # Tiny angles (the tiles' 0.1"): the round trip is exact to the rounding of unit-vector
    # components, ~1e-16 rad absolute (2e-5 µas).
    small = rot * 1e-6
    xs = rotate_axes(x0, y0, z0, small[:, 0], small[:, 1])[0]
    a, b = rotation_angles(xs, x0, y0, z0)
    np.testing.assert_allclose(np.column_stack([a, b]), small, rtol=0, atol=5e-16)


def test_star_update_moves_the_position_by_the_requested_sky_angle():
    params = random_case(30, seed=3)[0]
    g = np.random.default_rng(4)
    delta = np.zeros_like(params)
    delta[:, :2] = g.normal(0, 1e-6, (len(params), 2))
    new = apply_star_update(params, delta)
    u0 = unit_vector(params[:, 0], params[:, 1])
    u1 = unit_vector(new[:, 0], new[:, 1])
    # Chord = 2 sin(θ/2) ≈ θ for θ ~ 1e-6 rad; the separation equals |(δλ cos β, δβ)| up to
    # second order (~ tan β |δ| ~ 1e-6 relative).
    sep = np.linalg.norm(u1 - u0, axis=1)
    np.testing.assert_allclose(sep, np.hypot(delta[:, 0], delta[:, 1]), rtol=2e-5)
    # Proper motion and parallax updates add directly.
    np.testing.assert_allclose(new[:, 2:], params[:, 2:] + delta[:, 2:])
