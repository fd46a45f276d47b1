"""Step 0, the sky model (model §2): catalogs, position of date and its partial derivatives.

In: the sky section of the configuration, a seed, times in seconds from mission start.
Out: truth and a-priori catalog tables (pandas, one row per star), unit vectors of date
(ecliptic frame) and their analytic partials with respect to the five astrometric parameters.
The same :func:`position_of_date` serves truth generation, the schedule and the grid fit.

Parameter vectors ``params[..., 5]`` are, in this order and these units:
``lon_rad`` (λ), ``lat_rad`` (β), ``pm_lon_rad_per_yr`` (μ_λ* = μ_λ cos β),
``pm_lat_rad_per_yr`` (μ_β), ``plx_rad`` (ϖ), all at the reference epoch ``t_ref``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from fullsim.mission.rng import stream

__all__ = [
    "YEAR_S",
    "ARCSEC_RAD",
    "MAS_RAD",
    "UAS_RAD",
    "unit_vector",
    "east_north",
    "orbit_position_au",
    "sun_direction",
    "position_of_date",
    "position_partials",
    "make_catalogs",
    "draw_motions_and_apriori",
    "catalog_params",
]

YEAR_S = 365.25 * 86400.0
ARCSEC_RAD = np.pi / (180.0 * 3600.0)
MAS_RAD = ARCSEC_RAD * 1e-3
UAS_RAD = ARCSEC_RAD * 1e-6
PARAM_NAMES = ("lon_rad", "lat_rad", "pm_lon_rad_per_yr", "pm_lat_rad_per_yr", "plx_rad")


def unit_vector(lon_rad: np.ndarray, lat_rad: np.ndarray) -> np.ndarray:
    """Unit vectors of ecliptic (λ, β), shape ``lon.shape + (3,)``."""
    cl, sl = np.cos(lon_rad), np.sin(lon_rad)
    cb, sb = np.cos(lat_rad), np.sin(lat_rad)
    return np.stack([cb * cl, cb * sl, sb], axis=-1)


def east_north(lon_rad: np.ndarray, lat_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local east p̂ and north q̂ unit vectors at (λ, β), each ``lon.shape + (3,)``."""
    cl, sl = np.cos(lon_rad), np.sin(lon_rad)
    cb, sb = np.cos(lat_rad), np.sin(lat_rad)
    p = np.stack([-sl, cl, np.zeros_like(cl)], axis=-1)
    q = np.stack([-sb * cl, -sb * sl, cb], axis=-1)
    return p, q


def orbit_position_au(t_s: np.ndarray) -> np.ndarray:
    """Barycentric spacecraft position in AU, ``t.shape + (3,)``.

    A circular 1 AU orbit in the ecliptic plane with a one-year period, at longitude 0 at
    mission start (``t = 0``); the drift of an Earth-trailing orbit is neglected (model §2).
    """
    phase = 2.0 * np.pi * np.asarray(t_s, dtype=np.float64) / YEAR_S
    return np.stack([np.cos(phase), np.sin(phase), np.zeros_like(phase)], axis=-1)


def sun_direction(t_s: np.ndarray) -> np.ndarray:
    """Unit vector from the spacecraft to the Sun, ``t.shape + (3,)``."""
    return -orbit_position_au(t_s)


def _split(params: np.ndarray):
    params = np.asarray(params, dtype=np.float64)
    return (params[..., i] for i in range(5))


def position_of_date(params: np.ndarray, t_s: np.ndarray, t_ref_s: float) -> np.ndarray:
    """Unit direction of date of stars in the ecliptic frame (model §2).

    Parameters
    ----------
    params : ndarray[..., 5]
        (λ rad, β rad, μ_λ* rad/yr, μ_β rad/yr, ϖ rad) at ``t_ref_s``.
    t_s : ndarray[...]
        Times, seconds from mission start; broadcasts against ``params[..., 0]``.
    t_ref_s : float
        Catalog reference epoch, seconds from mission start.

    Returns
    -------
    u : ndarray[..., 3]
        Unit vectors of date.

    Notes
    -----
    u(t) = u₀ + (t − t_ref)(μ_λ* p̂ + μ_β q̂) − ϖ [r(t) − (r(t)·u₀) u₀] / 1 AU, normalised.
    """
    return position_partials(params, t_s, t_ref_s, partials=False)[0]


def position_partials(
    params: np.ndarray, t_s: np.ndarray, t_ref_s: float, partials: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """Position of date and its analytic Jacobian with respect to the five parameters.

    Parameters
    ----------
    params : ndarray[..., 5]
        As in :func:`position_of_date`.
    t_s : ndarray[...]
        Times in seconds from mission start (broadcast with ``params[..., 0]``).
    t_ref_s : float
        Reference epoch, seconds.
    partials : bool
        Compute the Jacobian (else return ``None`` for it).

    Returns
    -------
    u : ndarray[..., 3]
        Unit vectors of date.
    J : ndarray[..., 3, 5] or None
        ∂u/∂(λ, β, μ_λ*, μ_β, ϖ) in the units of ``params`` (per rad, per rad/yr).

    Notes
    -----
    With v the unnormalised vector and u = v/|v|, ∂u = (I − u uᵀ) ∂v / |v|.  Using
    ∂u₀/∂λ = cos β p̂, ∂u₀/∂β = q̂, ∂p̂/∂λ = −(cos λ, sin λ, 0), ∂p̂/∂β = 0,
    ∂q̂/∂λ = −sin β p̂, ∂q̂/∂β = −u₀.
    """
    lon, lat, pml, pmb, plx = _split(params)
    t = np.asarray(t_s, dtype=np.float64)
    lon, lat, pml, pmb, plx, t = np.broadcast_arrays(lon, lat, pml, pmb, plx, t)
    dt_yr = (t - t_ref_s) / YEAR_S
    u0 = unit_vector(lon, lat)
    p, q = east_north(lon, lat)
    r = orbit_position_au(t)
    ru = np.sum(r * u0, axis=-1)
    r_perp = r - ru[..., None] * u0
    v = u0 + dt_yr[..., None] * (pml[..., None] * p + pmb[..., None] * q) - plx[..., None] * r_perp
    norm = np.linalg.norm(v, axis=-1)
    u = v / norm[..., None]
    if not partials:
        return u, None

    cb, sb = np.cos(lat)[..., None], np.sin(lat)[..., None]
    cl, sl = np.cos(lon), np.sin(lon)
    du0_dl = cb * p
    du0_db = q
    dp_dl = np.stack([-cl, -sl, np.zeros_like(cl)], axis=-1)
    dq_dl = -sb * p
    dq_db = -u0
    dtc = dt_yr[..., None]
    plc = plx[..., None]

    def d_rperp(du0: np.ndarray) -> np.ndarray:
        # ∂[r − (r·u₀)u₀] = −(r·∂u₀) u₀ − (r·u₀) ∂u₀
        return -np.sum(r * du0, axis=-1)[..., None] * u0 - ru[..., None] * du0

    dv = np.empty(u.shape + (5,), dtype=np.float64)
    dv[..., 0] = du0_dl + dtc * pml[..., None] * dp_dl + dtc * pmb[..., None] * dq_dl
    dv[..., 0] -= plc * d_rperp(du0_dl)
    dv[..., 1] = du0_db + dtc * pmb[..., None] * dq_db - plc * d_rperp(du0_db)
    dv[..., 2] = dtc * p
    dv[..., 3] = dtc * q
    dv[..., 4] = -r_perp
    proj = np.eye(3) - u[..., :, None] * u[..., None, :]
    J = np.einsum("...ij,...jk->...ik", proj, dv) / norm[..., None, None]
    return u, J


def catalog_params(cat: pd.DataFrame) -> np.ndarray:
    """Parameter vectors ``[N, 5]`` (rad, rad, rad/yr, rad/yr, rad) of a catalog table."""
    return np.stack(
        [
            cat["lon_rad"].to_numpy(np.float64),
            cat["lat_rad"].to_numpy(np.float64),
            cat["pm_lon_mas_per_yr"].to_numpy(np.float64) * MAS_RAD,
            cat["pm_lat_mas_per_yr"].to_numpy(np.float64) * MAS_RAD,
            cat["plx_mas"].to_numpy(np.float64) * MAS_RAD,
        ],
        axis=-1,
    )


def make_catalogs(sky, seed: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Draw the truth and a-priori catalogs of grid and guide stars (model §2).

    Parameters
    ----------
    sky : fullsim.mission.config.SkySection
        Star counts, magnitudes, truth distributions and a-priori errors.
    seed : int
        Run seed; the draws use the streams ``catalog.truth`` and ``catalog.apriori``.

    Returns
    -------
    truth, apriori : DataFrame
        One row per star (grid stars first, ids ``0..n_grid-1``, then guides), columns
        ``star_id, is_guide, mag, lon_rad, lat_rad, pm_lon_mas_per_yr, pm_lat_mas_per_yr,
        plx_mas``.  Longitudes are in [0, 2π).  Truth proper motions are N(0, σ) per
        component, parallaxes uniform in [plx_min, plx_max]; a-priori = truth + Gaussian
        errors (positions per coordinate in λ cos β and β).
    """
    n_grid, n_guide = sky.n_grid, sky.n_guide
    n = n_grid + n_guide
    is_guide = np.arange(n) >= n_grid
    g = stream(seed, "catalog.truth")
    lon = g.uniform(0.0, 2.0 * np.pi, n)
    lat = np.arcsin(g.uniform(-1.0, 1.0, n))
    mag = np.where(is_guide, sky.guide_mag, g.uniform(sky.grid_mag_min, sky.grid_mag_max, n))
    return draw_motions_and_apriori(sky, g, stream(seed, "catalog.apriori"), lon, lat, mag,
                                    is_guide)  # fmt: skip


def draw_motions_and_apriori(sky, g_truth, g_apriori, lon, lat, mag, is_guide):
    """Truth and a-priori catalogs of stars at given positions (model §2).

    Draws, in this order, the truth proper motions (N(0, σ) per component) and parallaxes
    (uniform) from ``g_truth``, then the a-priori errors (positions per coordinate in λ cos β
    and β, proper motions, parallax) from ``g_apriori``.  Grid mode (:func:`make_catalogs`) and
    narrow-angle mode (:mod:`fullsim.mission.narrow`) share it.

    Parameters
    ----------
    sky : fullsim.mission.config.SkySection
    g_truth, g_apriori : numpy.random.Generator
    lon, lat : ndarray[N]
        Truth positions at t_ref, rad.
    mag : ndarray[N]
        Magnitudes.
    is_guide : ndarray[N] of bool
        Guide stars (their a-priori position error is ``guide_pos_err_arcsec``).

    Returns
    -------
    truth, apriori : DataFrame
        The catalog tables of :func:`make_catalogs`.
    """
    n = len(lon)
    pm_l = g_truth.normal(0.0, sky.pm_sigma_mas_per_yr, n)
    pm_b = g_truth.normal(0.0, sky.pm_sigma_mas_per_yr, n)
    plx = g_truth.uniform(sky.plx_min_mas, sky.plx_max_mas, n)
    truth = pd.DataFrame(
        {
            "star_id": np.arange(n, dtype=np.int64),
            "is_guide": is_guide,
            "mag": mag,
            "lon_rad": lon,
            "lat_rad": lat,
            "pm_lon_mas_per_yr": pm_l,
            "pm_lat_mas_per_yr": pm_b,
            "plx_mas": plx,
        }
    )
    a = g_apriori
    pos_err_rad = np.where(is_guide, sky.guide_pos_err_arcsec, sky.grid_pos_err_arcsec) * ARCSEC_RAD
    d_lon_cos = a.normal(0.0, 1.0, n) * pos_err_rad
    d_lat = a.normal(0.0, 1.0, n) * pos_err_rad
    apriori = truth.copy()
    lat_ap = np.clip(lat + d_lat, -np.pi / 2, np.pi / 2)
    apriori["lon_rad"] = np.mod(lon + d_lon_cos / np.cos(lat), 2.0 * np.pi)
    apriori["lat_rad"] = lat_ap
    apriori["pm_lon_mas_per_yr"] = pm_l + a.normal(0.0, sky.pm_err_mas_per_yr, n)
    apriori["pm_lat_mas_per_yr"] = pm_b + a.normal(0.0, sky.pm_err_mas_per_yr, n)
    apriori["plx_mas"] = plx + a.normal(0.0, sky.plx_err_mas, n)
    return truth, apriori
