"""Grid solution (model §13), the observation model and its Jacobian.

In: star parameters (λ, β, μ_λ*, μ_β, ϖ at t_ref, as in :mod:`fullsim.mission.sky`), observation
times, and per-tile baseline state (scheduled body axes, two rotation angles, offset, length).
Out: model delays ``d = B_tile · u_star(t) + C_tile`` in metres and their partial derivatives
with respect to the star and tile updates used by the Gauss–Newton solver.

Parameterisation (choices where model §13 leaves room):

- Star updates are ``(δλ*, δβ, δμ_λ*, δμ_β, δϖ)`` with ``δλ* = δλ cos β``, so that every
  position unknown is an angle on the sky in radians; proper motions in rad/yr, parallax in
  rad.
- The tile baseline is ``B = L x̂`` with ``x̂ = R(θ_y ŷ₀ + θ_z ẑ₀) x̂₀``: the scheduled baseline
  direction ``x̂₀`` turned by the rotation whose rotation vector is ``θ_y ŷ₀ + θ_z ẑ₀``, with
  ``ŷ₀, ẑ₀`` the scheduled body ŷ and boresight.  ``(θ_y, θ_z)`` are the tile's two rotation
  angles ("about ŷ" and "about ẑ"); a rotation about x̂ itself leaves B unchanged and is not a
  parameter.  The Jacobian is taken with respect to a further small rotation about the
  *current* axes ``ŷ, ẑ`` (the scheduled axes carried by the same rotation); after each update
  the new direction is re-expressed as ``(θ_y, θ_z)``, so the parameterisation stays exact
  however many iterations are taken.
- ``L`` is the design length ``|B_reg|`` (known exactly); it is a parameter only in the
  ``global`` and ``per_tile`` options.  ``C`` is a constant delay offset per tile.
"""

from __future__ import annotations

import numpy as np

from fullsim.mission.sky import YEAR_S

__all__ = [
    "orthonormal_axes",
    "rotate_axes",
    "rotation_angles",
    "apply_star_update",
    "model_delays",
    "model_and_partials",
    "observation_trig",
    "orbit_trig",
    "TILE_COLUMNS",
]

# Order of the tile-update columns returned by :func:`model_and_partials`.
TILE_COLUMNS = ("rot_y", "rot_z", "offset", "length")


def _sinc(x: np.ndarray) -> np.ndarray:
    """sin(x)/x, exact at 0 (numpy's sinc is the normalised one)."""
    return np.sinc(x / np.pi)


def orthonormal_axes(x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A right-handed orthonormal triad (x̂, ŷ = ẑ × x̂, ẑ) from a direction and a second axis.

    Parameters
    ----------
    x : ndarray[..., 3]
        Baseline direction (any length, not zero).
    z : ndarray[..., 3]
        Boresight (or any vector not parallel to ``x``); its component along x̂ is removed.

    Returns
    -------
    x̂, ŷ, ẑ : ndarray[..., 3]
    """
    xh = x / np.linalg.norm(x, axis=-1, keepdims=True)
    zp = z - np.sum(z * xh, axis=-1, keepdims=True) * xh
    zh = zp / np.linalg.norm(zp, axis=-1, keepdims=True)
    yh = np.cross(zh, xh)
    return xh, yh, zh


def rotate_axes(
    x0: np.ndarray, y0: np.ndarray, z0: np.ndarray, rot_y: np.ndarray, rot_z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn a triad by the rotation vector ``rot_y ŷ₀ + rot_z ẑ₀`` (Rodrigues, exact).

    Parameters
    ----------
    x0, y0, z0 : ndarray[..., 3]
        Orthonormal right-handed triad (x̂₀ the scheduled baseline direction).
    rot_y, rot_z : ndarray[...]
        Rotation angles about ŷ₀ and ẑ₀, radians.

    Returns
    -------
    x, y, z : ndarray[..., 3]
        The rotated triad.

    Notes
    -----
    With ω = (rot_y ŷ₀ + rot_z ẑ₀), θ = |ω|: R v = v cos θ + (ω × v) sinc θ + ω (ω·v)(1 − cos θ)/θ²,
    and (1 − cos θ)/θ² = ½ sinc²(θ/2), which stays accurate at the 1e-7 rad scale of the tiles.
    """
    a = np.asarray(rot_y, dtype=np.float64)[..., None]
    b = np.asarray(rot_z, dtype=np.float64)[..., None]
    theta = np.sqrt(a * a + b * b)
    c = np.cos(theta)
    s = _sinc(theta)
    h = 0.5 * _sinc(0.5 * theta) ** 2
    # ω × x̂₀ = −a ẑ₀ + b ŷ₀; ω × ŷ₀ = −b x̂₀; ω × ẑ₀ = a x̂₀; ω·x̂₀ = 0, ω·ŷ₀ = a, ω·ẑ₀ = b.
    omega = a * y0 + b * z0
    x = c * x0 + s * (b * y0 - a * z0)
    y = c * y0 - s * b * x0 + h * a * omega
    z = c * z0 + s * a * x0 + h * b * omega
    return x, y, z


def rotation_angles(
    x: np.ndarray, x0: np.ndarray, y0: np.ndarray, z0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The angles ``(rot_y, rot_z)`` of the minimal rotation taking x̂₀ to x̂.

    Inverse of :func:`rotate_axes` for the baseline direction: x̂ = cos θ x̂₀ + sinc θ (b ŷ₀ − a ẑ₀).

    Parameters
    ----------
    x : ndarray[..., 3]
        Unit baseline direction.
    x0, y0, z0 : ndarray[..., 3]
        Scheduled triad.

    Returns
    -------
    rot_y, rot_z : ndarray[...]
        Radians.
    """
    sy = np.sum(x * y0, axis=-1)
    sz = np.sum(x * z0, axis=-1)
    cx = np.sum(x * x0, axis=-1)
    theta = np.arctan2(np.hypot(sy, sz), cx)
    inv_sinc = 1.0 / _sinc(theta)
    return -sz * inv_sinc, sy * inv_sinc


def apply_star_update(params: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Add an update ``(δλ*, δβ, δμ_λ*, δμ_β, δϖ)`` to star parameters.

    Parameters
    ----------
    params : ndarray[N, 5]
        (λ rad, β rad, μ_λ* rad/yr, μ_β rad/yr, ϖ rad).
    delta : ndarray[N, 5]
        Update with δλ* = δλ cos β (radians on the sky) at the current β.

    Returns
    -------
    ndarray[N, 5]
        Updated parameters, λ wrapped to [0, 2π).
    """
    out = params + delta
    out[:, 0] = np.mod(params[:, 0] + delta[:, 0] / np.cos(params[:, 1]), 2.0 * np.pi)
    return out


def model_delays(
    params_obs: np.ndarray,
    t_s: np.ndarray,
    t_ref_s: float,
    x: np.ndarray,
    length_m: np.ndarray,
    offset_m: np.ndarray,
    trig: dict | None = None,
) -> np.ndarray:
    """Model delays ``L x̂·u(t) + C`` (metres), one per observation.

    Parameters
    ----------
    params_obs : ndarray[n, 5]
        Parameters of each observation's star.
    t_s : ndarray[n]
        Observation mid-times, seconds from mission start.
    t_ref_s : float
        Catalog reference epoch.
    x : ndarray[n, 3]
        Unit baseline direction of each observation's tile.
    length_m, offset_m : ndarray[n]
        Baseline length and delay offset of each observation's tile.
    trig : dict, optional
        Precomputed cosines and sines (:func:`observation_trig`).
    """
    u, _ = _star_partials_along(params_obs, t_s, t_ref_s, None, trig)
    return length_m * np.einsum("ni,ni->n", x, u) + offset_m


def model_and_partials(
    params_obs: np.ndarray,
    t_s: np.ndarray,
    t_ref_s: float,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    length_m: np.ndarray,
    offset_m: np.ndarray,
    trig: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model delays and their partials with respect to the star and tile updates.

    Parameters
    ----------
    params_obs, t_s, t_ref_s, length_m, offset_m
        As in :func:`model_delays`.
    x, y, z : ndarray[n, 3]
        Current triad of each observation's tile (x̂ the baseline direction).
    trig : dict, optional
        The cosines and sines already computed (:func:`observation_trig`): the same numbers,
        without the per-observation transcendental calls.

    Returns
    -------
    d : ndarray[n]
        Model delays, metres.
    A : ndarray[n, 5]
        ∂d/∂(δλ*, δβ, δμ_λ*, δμ_β, δϖ), metres per rad (per rad/yr for proper motions).
    T : ndarray[n, 4]
        ∂d/∂(rot_y, rot_z, C, L) for a further rotation about the current ŷ, ẑ:
        (−L ẑ·u, L ŷ·u, 1, x̂·u) (metres per rad, 1, metres per metre).

    Notes
    -----
    A small rotation ω turns B into B + ω × B; for ω = α ŷ + γ ẑ, ω × x̂ = −α ẑ + γ ŷ, which
    gives the two angle columns.  The star columns are L x̂ᵀ ∂u/∂p from
    :func:`fullsim.mission.sky.position_partials`, the λ column divided by cos β for δλ*.
    """
    u, A = _star_partials_along(params_obs, t_s, t_ref_s, x, trig)
    xu = np.einsum("ni,ni->n", x, u)
    d = length_m * xu + offset_m
    A *= length_m[:, None]
    T = np.empty((len(d), 4), dtype=np.float64)
    T[:, 0] = -length_m * np.einsum("ni,ni->n", z, u)
    T[:, 1] = length_m * np.einsum("ni,ni->n", y, u)
    T[:, 2] = 1.0
    T[:, 3] = xu
    return d, A, T


def observation_trig(
    params: np.ndarray, star_obs: np.ndarray, t_s: np.ndarray, orbit: dict | None = None
) -> dict:
    """The cosines and sines :func:`model_and_partials` needs, per observation.

    The star's (cos λ, sin λ, cos β, sin β) are computed once per star and gathered (a star is
    observed ~100 times), the orbit's (cos φ, sin φ) once per observation time and reused
    from ``orbit`` (they never change between iterations).  Elementwise the same numbers as
    computing them per observation.

    Parameters
    ----------
    params : ndarray[n_s, 5]
        Star parameters (rad, rad, rad/yr, rad/yr, rad).
    star_obs : ndarray[n]
        Star of each observation.
    t_s : ndarray[n]
        Observation times, seconds from mission start.
    orbit : dict, optional
        :func:`orbit_trig` of the same ``t_s`` (or a previous result): reused.

    Returns
    -------
    dict
        ``cl, sl, cb, sb, r0, r1``, each ndarray[n].
    """
    lon, lat = params[:, 0], params[:, 1]
    out = {
        "cl": np.cos(lon)[star_obs],
        "sl": np.sin(lon)[star_obs],
        "cb": np.cos(lat)[star_obs],
        "sb": np.sin(lat)[star_obs],
    }
    out.update(orbit_trig(t_s) if orbit is None else {"r0": orbit["r0"], "r1": orbit["r1"]})
    return out


def orbit_trig(t_s: np.ndarray) -> dict:
    """(cos φ, sin φ) of the orbit phase at each time (``r0``, ``r1``; ndarray[n] each), as
    :func:`observation_trig` and the model compute them."""
    phase = (2.0 * np.pi / YEAR_S) * np.asarray(t_s, dtype=np.float64)
    return {"r0": np.cos(phase), "r1": np.sin(phase)}


def _star_partials_along(
    params: np.ndarray,
    t_s: np.ndarray,
    t_ref_s: float,
    x: np.ndarray | None,
    trig: dict | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The position of date and x̂ᵀ ∂u/∂(δλ*, δβ, δμ_λ*, δμ_β, δϖ), one row per observation.

    The same model and derivatives as :func:`fullsim.mission.sky.position_partials` (see its
    notes), contracted with x̂ at once: x̂ᵀ(I − u uᵀ) ∂v/|v| = x̂_⊥ · ∂v/|v| with
    x̂_⊥ = x̂ − (x̂·u) u, so each column is a few scalar products per observation instead of a
    3×5 Jacobian and a 3×3 projector (the linearisation's largest cost).

    Parameters
    ----------
    params : ndarray[n, 5]
        Star parameters of each observation (rad, rad, rad/yr, rad/yr, rad).
    t_s : ndarray[n]
        Observation times, seconds from mission start.
    t_ref_s : float
        Catalog reference epoch, seconds.
    x : ndarray[n, 3] or None
        Unit vector to project on (the tile's baseline direction); None: positions only.
    trig : dict, optional
        Precomputed cosines and sines (:func:`observation_trig`).

    Returns
    -------
    u : ndarray[n, 3]
        Unit vectors of date.
    a : ndarray[n, 5] or None
        x̂ᵀ ∂u/∂p per rad (per rad/yr for the proper motions), the first column per radian of
        δλ* = δλ cos β; None without ``x``.
    """
    lon, lat, pml, pmb, plx = (np.ascontiguousarray(params[:, i]) for i in range(5))
    if trig is None:
        cl, sl, cb, sb = np.cos(lon), np.sin(lon), np.cos(lat), np.sin(lat)
        phase = (2.0 * np.pi / YEAR_S) * np.asarray(t_s, dtype=np.float64)
        r0, r1 = np.cos(phase), np.sin(phase)  # orbit_position_au: (cos φ, sin φ, 0)
    else:
        cl, sl, cb, sb = trig["cl"], trig["sl"], trig["cb"], trig["sb"]
        r0, r1 = trig["r0"], trig["r1"]
    dt = (t_s - t_ref_s) / YEAR_S
    u0 = (cb * cl, cb * sl, sb)
    p = (-sl, cl)  # p̂ = (−sin λ, cos λ, 0)
    q = (-sb * cl, -sb * sl, cb)
    ru = r0 * u0[0] + r1 * u0[1]
    a_p, a_q = dt * pml, dt * pmb
    v = [u0[i] + a_q * q[i] + plx * ru * u0[i] for i in range(3)]
    v[0] += a_p * p[0] - plx * r0
    v[1] += a_p * p[1] - plx * r1
    inv_norm = 1.0 / np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    u = np.empty((len(lon), 3))
    for i in range(3):
        u[:, i] = v[i] * inv_norm
    if x is None:
        return u, None
    xs = [np.ascontiguousarray(x[:, i]) for i in range(3)]
    xu = xs[0] * u[:, 0] + xs[1] * u[:, 1] + xs[2] * u[:, 2]
    xp = [xs[i] - xu * u[:, i] for i in range(3)]  # x̂_⊥
    xpp = xp[1] * p[1] + xp[0] * p[0]
    xpq = xp[0] * q[0] + xp[1] * q[1] + xp[2] * q[2]
    xpu0 = xp[0] * u0[0] + xp[1] * u0[1] + xp[2] * u0[2]
    xpr = xp[0] * r0 + xp[1] * r1
    xpdp = -(xp[0] * cl + xp[1] * sl)  # x̂_⊥ · ∂p̂/∂λ
    rp, rq = r0 * p[0] + r1 * p[1], r0 * q[0] + r1 * q[1]
    a = np.empty((len(lon), 5))
    # ∂v/∂λ = cos β p̂ + Δt μ_λ* ∂p̂/∂λ − Δt μ_β sin β p̂ − ϖ ∂r_⊥/∂λ, with
    # ∂r_⊥ = −(r·∂u₀) u₀ − (r·u₀) ∂u₀ and ∂u₀/∂λ = cos β p̂; divided by cos β for δλ*.
    a[:, 0] = (cb * xpp + a_p * xpdp - a_q * sb * xpp + plx * cb * (rp * xpu0 + ru * xpp)) * (
        inv_norm / cb
    )
    # ∂v/∂β = q̂ − Δt μ_β u₀ − ϖ ∂r_⊥/∂β with ∂u₀/∂β = q̂, ∂q̂/∂β = −u₀.
    a[:, 1] = (xpq - a_q * xpu0 + plx * (rq * xpu0 + ru * xpq)) * inv_norm
    a[:, 2] = dt * xpp * inv_norm
    a[:, 3] = dt * xpq * inv_norm
    a[:, 4] = (ru * xpu0 - xpr) * inv_norm  # ∂v/∂ϖ = −r_⊥
    return u, a
