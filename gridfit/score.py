"""Grid solution (model §13), scoring against the truth.

In: estimated and true star parameters at t_ref (``[N, 5]``, units of
:func:`fullsim.mission.sky.catalog_params`) and optionally the formal errors.  Out: the catalog
error —
RMS over the stars of the errors in λ cos β and β (µas), in each proper-motion component
(µas/yr) and in parallax (µas) — after removing the best-fit rigid rotation (three angles) and
spin (three rates) between estimate and truth, what was removed, and actual-to-formal ratios.

Choices: errors are taken in the local frame of the true position (δλ* = Δλ cos β_true, δβ);
the rotation and the spin are fitted by unweighted least squares over the scored stars (each
star counts the same, as in the catalog RMS), the rotation on the two position errors and the
spin on the two proper-motion errors; parallax takes no frame correction.  The actual/formal
ratio is the RMS of error/formal error over the stars (1 when the formal errors are right;
removing 3 of 2N degrees of freedom lowers its expectation by a negligible 3/(4N)).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from fullsim.mission.sky import UAS_RAD, catalog_params, east_north, unit_vector

__all__ = [
    "star_errors",
    "fit_rotation_spin",
    "score",
    "catalog_table",
    "apply_frame_rotation",
    "rotation_matrix",
]

#: Per-star error columns of :func:`catalog_table`, in the order of :func:`star_errors`.
ERROR_COLUMNS = (
    "err_lon_uas",
    "err_lat_uas",
    "err_pm_lon_uas_per_yr",
    "err_pm_lat_uas_per_yr",
    "err_plx_uas",
)


def star_errors(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Errors ``(δλ*, δβ, δμ_λ*, δμ_β, δϖ)`` of estimated parameters, rad and rad/yr, ``[N, 5]``."""
    est = np.asarray(est, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    err = est - truth
    dl = np.mod(err[:, 0] + np.pi, 2.0 * np.pi) - np.pi
    err[:, 0] = dl * np.cos(truth[:, 1])
    return err


def _rotation_design(truth: np.ndarray) -> np.ndarray:
    """Map ``[N, 2, 3]`` from a rotation vector to (δλ*, δβ): (ε·q̂, −ε·p̂)."""
    p, q = east_north(truth[:, 0], truth[:, 1])
    return np.stack([q, -p], axis=1)


def fit_rotation_spin(err: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation ε (rad) and spin ω (rad/yr) explaining the errors.

    Parameters
    ----------
    err : ndarray[N, 5]
        From :func:`star_errors`.
    truth : ndarray[N, 5]
        True parameters (their positions define the local frames).

    Returns
    -------
    eps, omega : ndarray[3]
        Rotation vector (rad) and spin vector (rad/yr) in the ecliptic frame.
    """
    Mi = _rotation_design(truth)
    MtM = np.einsum("nai,naj->ij", Mi, Mi)
    eps = np.linalg.solve(MtM, np.einsum("nai,na->i", Mi, err[:, 0:2]))
    omega = np.linalg.solve(MtM, np.einsum("nai,na->i", Mi, err[:, 2:4]))
    return eps, omega


def score(est: np.ndarray, truth: np.ndarray, formal: np.ndarray | None = None) -> dict:
    """The catalog error of model §13 and what was removed.

    Parameters
    ----------
    est, truth : ndarray[N, 5]
        Estimated and true parameters at t_ref (rad, rad, rad/yr, rad/yr, rad).
    formal : ndarray[N, 5], optional
        Formal errors of (λ*, β, μ_λ*, μ_β, ϖ), same units.

    Returns
    -------
    dict
        ``err_lon_uas, err_lat_uas, err_pos_uas`` (RMS of the two), ``err_pm_lon_uas_per_yr,
        err_pm_lat_uas_per_yr, err_plx_uas``, ``rotation_removed_uas`` (|ε|),
        ``rotation_removed_vector_uas``, ``spin_removed_uas_per_yr`` (|ω|),
        ``spin_removed_vector_uas_per_yr``, with formal errors ``actual_over_formal_pos``,
        ``_pm``, ``_plx`` and the median formal errors; and ``errors``: the per-star errors
        after the removal, ``[N, 5]`` in rad (rad/yr).
    """
    err = star_errors(est, truth)
    eps, omega = fit_rotation_spin(err, truth)
    Mi = _rotation_design(truth)
    err[:, 0:2] -= np.einsum("nai,i->na", Mi, eps)
    err[:, 2:4] -= np.einsum("nai,i->na", Mi, omega)

    def rms(v):
        return float(np.sqrt(np.mean(v**2)) / UAS_RAD)

    out = {
        "n_scored": int(len(err)),
        "err_lon_uas": rms(err[:, 0]),
        "err_lat_uas": rms(err[:, 1]),
        "err_pos_uas": rms(err[:, 0:2]),
        "err_pm_lon_uas_per_yr": rms(err[:, 2]),
        "err_pm_lat_uas_per_yr": rms(err[:, 3]),
        "err_plx_uas": rms(err[:, 4]),
        "rotation_removed_uas": float(np.linalg.norm(eps) / UAS_RAD),
        "rotation_removed_vector_uas": (eps / UAS_RAD).tolist(),
        "spin_removed_uas_per_yr": float(np.linalg.norm(omega) / UAS_RAD),
        "spin_removed_vector_uas_per_yr": (omega / UAS_RAD).tolist(),
    }
    if formal is not None:
        z = err / formal

        def ratio(v):
            return float(np.sqrt(np.mean(v**2)))

        out.update(
            actual_over_formal_pos=ratio(z[:, 0:2]),
            actual_over_formal_pm=ratio(z[:, 2:4]),
            actual_over_formal_plx=ratio(z[:, 4]),
            formal_pos_median_uas=float(np.median(formal[:, 0:2]) / UAS_RAD),
            formal_pm_median_uas_per_yr=float(np.median(formal[:, 2:4]) / UAS_RAD),
            formal_plx_median_uas=float(np.median(formal[:, 4]) / UAS_RAD),
        )
    out["errors"] = err
    return out


def rotation_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues), ``[3, 3]``."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    theta = float(np.linalg.norm(rotvec))
    K = np.array(
        [[0.0, -rotvec[2], rotvec[1]], [rotvec[2], 0.0, -rotvec[0]], [-rotvec[1], rotvec[0], 0.0]]
    )
    s = np.sinc(theta / np.pi)
    h = 0.5 * np.sinc(theta / (2.0 * np.pi)) ** 2
    return np.eye(3) + s * K + h * (K @ K)


def apply_frame_rotation(
    params: np.ndarray, eps_rad: np.ndarray, omega_rad_per_yr: np.ndarray
) -> np.ndarray:
    """Turn a catalog by a rigid rotation and give it a uniform spin (exactly).

    Parameters
    ----------
    params : ndarray[N, 5]
        Star parameters at t_ref.
    eps_rad : ndarray[3]
        Rotation vector applied to the reference-epoch directions (and their proper motions).
    omega_rad_per_yr : ndarray[3]
        Spin added to every proper motion: Δμ = ω × u.

    Returns
    -------
    ndarray[N, 5]
        Parameters of the rotated catalog (parallaxes unchanged).
    """
    R = rotation_matrix(eps_rad)
    u = unit_vector(params[:, 0], params[:, 1])
    p, q = east_north(params[:, 0], params[:, 1])
    v = params[:, 2:3] * p + params[:, 3:4] * q
    u2 = u @ R.T
    v2 = v @ R.T + np.cross(np.asarray(omega_rad_per_yr, dtype=np.float64), u2)
    lon = np.mod(np.arctan2(u2[:, 1], u2[:, 0]), 2.0 * np.pi)
    lat = np.arcsin(np.clip(u2[:, 2], -1.0, 1.0))
    p2, q2 = east_north(lon, lat)
    out = np.array(params, dtype=np.float64, copy=True)
    out[:, 0], out[:, 1] = lon, lat
    out[:, 2] = np.sum(v2 * p2, axis=1)
    out[:, 3] = np.sum(v2 * q2, axis=1)
    return out


def catalog_table(sol, cat_true: pd.DataFrame, cat_ap: pd.DataFrame) -> tuple[pd.DataFrame, dict]:
    """The estimated catalog of a grid solution with its errors against the truth, and the score.

    Parameters
    ----------
    sol : gridfit.GridSolution
        The solution (its ``star_id``, ``params``, ``formal_errors`` and ``catalog_frame``).
    cat_true, cat_ap : DataFrame
        True and a-priori catalog tables (docs/schemas.md).

    Returns
    -------
    table : DataFrame
        :meth:`GridSolution.catalog_frame` plus the per-star errors :data:`ERROR_COLUMNS`
        (µas, µas/yr) after the frame rotation and spin are removed.
    score : dict
        :func:`score` without its ``errors`` array.
    """
    truth = catalog_params(cat_true.set_index("star_id").loc[sol.star_id].reset_index())
    sc = score(sol.params, truth, sol.formal_errors)
    df = sol.catalog_frame(cat_ap)
    err = sc.pop("errors") / UAS_RAD
    for k, col in enumerate(ERROR_COLUMNS):
        df[col] = err[:, k]
    return df, sc
