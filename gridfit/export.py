"""Grid solution edges: the estimated catalog exported with units and ICRS coordinates.

In: ecliptic catalog parameters (rad, mas/yr).  Out: ICRS right ascension, declination and
proper motions (for the ECSV export of ``simsim gridfit``).

Choice: the ecliptic of the catalog is taken as astropy's ``BarycentricMeanEcliptic`` of J2000:
the catalog is barycentric (parallax is a parameter) and the mean ecliptic and equinox of J2000
is the conventional astrometric ecliptic.  RA/Dec are ICRS; proper motions are rotated with the
positions (both frames are barycentric and non-rotating, so that is exact).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ecliptic_to_icrs"]


def ecliptic_to_icrs(
    lon_rad: np.ndarray,
    lat_rad: np.ndarray,
    pm_lon_mas_per_yr: np.ndarray,
    pm_lat_mas_per_yr: np.ndarray,
) -> dict[str, np.ndarray]:
    """ICRS RA/Dec (degrees) and proper motions (mas/yr) of ecliptic catalog entries.

    Parameters
    ----------
    lon_rad, lat_rad : ndarray[N]
        Ecliptic longitude and latitude (BarycentricMeanEcliptic, equinox J2000), radians.
    pm_lon_mas_per_yr, pm_lat_mas_per_yr : ndarray[N]
        μ_λ* (= μ_λ cos β) and μ_β, mas/yr.

    Returns
    -------
    dict
        ``ra_deg``, ``dec_deg``, ``pmra_mas_per_yr`` (μ_α*), ``pmdec_mas_per_yr``.
    """
    import astropy.units as u
    from astropy.coordinates import ICRS, BarycentricMeanEcliptic, SkyCoord

    c = SkyCoord(
        lon=np.asarray(lon_rad) * u.rad,
        lat=np.asarray(lat_rad) * u.rad,
        pm_lon_coslat=np.asarray(pm_lon_mas_per_yr) * u.mas / u.yr,
        pm_lat=np.asarray(pm_lat_mas_per_yr) * u.mas / u.yr,
        frame=BarycentricMeanEcliptic(equinox="J2000"),
    )
    e = c.transform_to(ICRS())
    return {
        "ra_deg": e.ra.to_value(u.deg),
        "dec_deg": e.dec.to_value(u.deg),
        "pmra_mas_per_yr": e.pm_ra_cosdec.to_value(u.mas / u.yr),
        "pmdec_mas_per_yr": e.pm_dec.to_value(u.mas / u.yr),
    }
