"""Narrow-angle solution (model §17 of docs/model.md): one weighted least-squares fit per visit.

In: a delay table (``delays.parquet``, docs/schemas.md: one row per dwell) and a narrow-angle
schedule as :func:`fullsim.mission.schedule.read_schedule` returns it (truth and a-priori
catalogs; the a-priori observation table with the narrow-angle columns ``visit_id``,
``orientation``, ``star_role``, ``t_visit_mid_s``, ``t_orient_mid_s``; ``meta["t_ref_s"]``).
Out: a :class:`NarrowSolution` — one row per visit (the target's offset relative to the
reference frame, its formal error and its actual error against the truth, χ², status), one row
per (visit, star), and a summary (RMS errors, actual/formal with their uncertainties);
:func:`run_narrow_fit` writes them as ``visits.parquet``, ``stars.parquet`` and
``summary.json``.

Model (per visit, solved on its own).  Unknowns: the tangent-plane offsets (ξ_s, η_s), rad, of
every star of the field from its a-priori position of date at the visit's mid-time t_vm, along
the local ecliptic east p̂_s and north q̂_s there; for each orientation o a polynomial
c_o(t) = Σ_j a_{o,j} x^j, metres.  A dwell k measures
``d_k = B_k · normalise(u_ap,k + ξ_s p̂_s + η_s q̂_s) + c_o(t_k)`` with u_ap,k the a-priori
direction of date at t_k, B_k the scheduled regularised baseline and t_k the delay table's
``t_mid_s``; weights 1/σ_k².  Solved by Gauss–Newton from zero offsets and polynomials, at most
:data:`MAX_ITERATIONS` steps, stopping when the largest offset update is below
:data:`UPDATE_TOL_UAS` (typically after 3 steps: the model is nearly linear).

Choices where the model leaves room:

- Gauge (Σ_refs ξ = Σ_refs η = 0): eliminated with an orthonormal null-space basis Z of the two
  constraints — identity on the target's offsets and on the polynomials, a Helmert basis of
  zero-sum vectors on the references' ξ and on their η.  Each step solves the whitened reduced
  system (A W^½ Z) z = W^½ r by a QR factorisation with equilibrated columns; the parameter
  update is Z z and its covariance Z (ZᵀAᵀWAZ)⁻¹ Zᵀ, which obeys the gauge exactly.  The
  system is refused as singular when a diagonal element of R falls below
  :data:`RANK_TOL` of the largest (columns scaled to unit norm).
- Polynomial time scaling: x = (t − t_om)/h_o with t_om the schedule's ``t_orient_mid_s`` and
  h_o = max(max_k |t_k − t_om|, 1 s) over the orientation's *used* dwells, so that |x| ≤ 1;
  the coefficients are metres of delay at x = 1.  Orientations are numbered by their schedule
  value in increasing order.
- Exclusions: a delay row is left out, and counted in ``n_excluded``, when its ``flags`` carry
  bit 0 (lock loss, :data:`EXCLUDE_FLAGS`), or ``delay_m``, ``t_mid_s`` or ``breg_*`` (and
  with rotations the schedule's ``boresight_*``) is not finite, or ``sigma_m`` is not finite
  and positive.  Scheduled dwells with no delay row are
  simply absent.  A visit is not solved (NaN results, ``status`` not ``"ok"``) when it has no
  target (``"no_target"``) or no reference (``"no_references"``), when some star has no used
  dwell in some orientation (``"missing_star"``), when it has fewer used observations than
  parameters (``"too_few_obs"``), or when its system is singular (``"singular"``); the
  ``message`` column says which.
- Actual error.  The delays fix the offsets only up to the gauge: per orientation, a change of
  the constant c_o(0) is the same as a change of every star's B_o·u, which for star s is the
  shift M_s⁻¹(Δc₀, Δc₁) with M_s the 2×2 matrix (B_o·p̂_s, B_o·q̂_s) — a shift equal for all
  stars only to first order in their separations (the local east of a star 1° away is turned
  by ~1°·tan β against the target's).  The truth is therefore expressed in the solution's own
  gauge: the noiseless delays that the a-priori model gives for the true offsets
  ξ_s,true = p̂_s·(u_true,s − u_ap,s)(t_vm) (same η with q̂_s), no polynomial, are fitted with
  the same design, and ``err = estimate − that fit`` (columns ``true_*`` of the visit table,
  ``true_rel_*`` of the star table).  Noiseless delays are then recovered to rounding; what
  remains is the noise and what the model cannot represent (the drift of u_true − u_ap over
  the visit from a-priori proper-motion and parallax errors, delay errors that are not a
  polynomial per orientation).  With the house a-priori errors (2 mas/yr, 1 mas) that drift
  alone leaves noiseless errors of ~0.13 µas RMS (up to 0.5 µas) per visit.  The first-order
  formula ξ_T,true − mean_refs ξ_s,true (``true_meanref_*``) differs from the truth in the
  gauge by that design-dependent term: RMS 38 µas, up to ~190 µas, over random fields with
  0.1″ a-priori errors, growing with |β|.

Option ``rotation=True`` (default False: the model above, unchanged).  A constant attitude error
of an orientation — a rotation θ_o of its baseline about the boresight ĉ_o (body ẑ; yaw) — adds
(ĉ_o × B_o)·u_k θ_o = |B| θ_o (ŷ_o·u_k) to every delay, ŷ_o = ĉ_o × x̂_o the body ŷ axis and
ŷ_o·u_k the star's field offset across the baseline: the offsets absorb it exactly (a shift
along the baseline proportional to the offset across it), and the target's offset relative to
the references is wrong by θ_o × its separation from their centroid, with an unchanged χ².
With the option, each orientation gets one more unknown θ_o (rad), the model is
``d_k = (R(ĉ_k, θ_o) B_k)·u_k + c_o(x_k)`` with R the exact (Rodrigues) right-handed rotation
about the dwell's scheduled boresight ĉ_k (``boresight_x/y/z`` of the schedule, then
required) and ∂d_k/∂θ_o = (ĉ_k × R B_k)·u_k; the Gauss–Newton steps start from θ = 0.  A
rotation about ŷ_o (pitch) changes the delays by |B| θ (ĉ·u) ≈ |B| θ (1 − |f|²/2), f the field
offset: a constant to 1.5e-4 (1°), degenerate with the polynomial's constant term, so it is no
parameter (and a rotation about x̂_o leaves B unchanged).  Its remainder |B| θ |f|²/2 is not
modelled: it moves the target against references 0.5–1° away by ~θ × 1e-4, ~12 µas for the
θ ≈ −0.6 µrad that 3 µm guide delay-line zero points gave in one simulation.

The rotations are pure gauge: per star the two orientations give two numbers that its two
offsets absorb exactly, so θ_0 and θ_1 trade against a two-parameter family of offset patterns,
for orientation o the shift along x̂_o proportional to ŷ_o·f (together: a rotation of the frame
and a shear, i.e. the angle between the two baselines).  The delays fix them only through the
drift of the stars' directions during the visit (µas: nothing).  Two more constraints on the
*references* (they define the frame's origin and orientation), :data:`GAUGE_ROTATION`: for each
orientation o, Σ_refs (y_s − ȳ) (x̂_o·(ξ_s p̂_s + η_s q̂_s)) = 0, with x̂_o the direction of the
mean baseline of the orientation's used dwells, ĉ_o their mean boresight, ŷ_o = ĉ_o × x̂_o
(normalised), y_s = ŷ_o·u_ap,s(t_vm) and ȳ its mean over the references: the references'
along-baseline offsets have no least-squares slope against their across-baseline positions.
The gauge basis Z is then the identity on the target's offsets, the polynomials and the
rotations and an orthonormal basis (:func:`scipy.linalg.null_space`) of the references'
offsets obeying the four constraints; the visit is ``"singular"`` when the four are not
independent (fewer than two references, or all at one offset across a baseline).  The
parameters and the constraints both grow by two: dof = n_obs − n_par + n_gauge is that of the
model without rotations, and so is the χ² (to the drift above and to second order in θ: 3e-6
of it for θ ~ 2 µrad).  The truth is expressed in the same gauge (its noiseless delays, B
unrotated, fitted with the rotations), so a planted solution is recovered to first order and
the fitted θ_o minus the truth fit's θ_o is the planted yaw.  Not exactly: per-orientation
rotations are no group (two shears compose into a shear and a scale along the baselines, which
no parameter absorbs), so a yaw θ leaves an error of order θ × the a-priori position errors —
0.03 µas on the target (≤ 0.2 µas on any star) for θ = 2 µrad and 0.1″, linear in both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.linalg

from fullsim.mission.delayfile import FLAG_LOCK_LOSS, validate_against_schedule
from fullsim.mission.sky import UAS_RAD, catalog_params, east_north, position_of_date
from gridfit._threads import blas_threads

__all__ = [
    "ORDER_DEFAULT",
    "ORDER_MAX",
    "MAX_ITERATIONS",
    "UPDATE_TOL_UAS",
    "EXCLUDE_FLAGS",
    "GAUGE",
    "GAUGE_ROTATION",
    "NarrowFitError",
    "VisitFit",
    "NarrowSolution",
    "design_matrix",
    "gauge_basis",
    "solve_visit",
    "model_offsets",
    "rotate_baseline",
    "summarize_visits",
    "fit_narrow_angle",
    "run_narrow_fit",
]

#: Default order p of each orientation's delay polynomial (model §17.4).
ORDER_DEFAULT = 2
#: Largest polynomial order accepted (the configuration's ``narrow_angle.order`` range).
ORDER_MAX = 6
#: Gauss–Newton: at most this many steps ...
MAX_ITERATIONS = 5
#: ... stopping early when the largest offset update is below this, µas.
UPDATE_TOL_UAS = 1e-9
#: Flag bits of the delay rows left out of the fit (bit 0: lock loss).
EXCLUDE_FLAGS = FLAG_LOCK_LOSS
#: A diagonal element of the (column-equilibrated) R below this times the largest: singular.
RANK_TOL = 1e-10
#: The gauge, as written into the outputs.
GAUGE = "mean offset of the reference stars zero in each axis (sum over refs of xi, eta = 0)"
#: The gauge with ``rotation=True``, as written into the outputs.
GAUGE_ROTATION = (
    GAUGE + "; and per orientation o, sum over refs of (y_s - mean y) * (x_o . offset_s) = 0, "
    "x_o the mean baseline direction, y_s = (boresight x x_o) . u_ap,s(t_vm): the references "
    "define the frame's orientation (yaw theta_o per orientation fitted)"
)
#: Relative singular value below which the rotation gauge's constraints are degenerate.
GAUGE_RANK_TOL = 1e-8

_SCHEDULE_COLUMNS = (
    "obs_id",
    "tile_id",
    "star_id",
    "t_mid_s",
    "visit_id",
    "orientation",
    "star_role",
    "t_visit_mid_s",
    "t_orient_mid_s",
)
_DELAY_COLUMNS = (
    "obs_id",
    "tile_id",
    "star_id",
    "t_mid_s",
    "delay_m",
    "sigma_m",
    "flags",
    "breg_x_m",
    "breg_y_m",
    "breg_z_m",
)
_BREG = ["breg_x_m", "breg_y_m", "breg_z_m"]
_BORESIGHT = ["boresight_x", "boresight_y", "boresight_z"]


class NarrowFitError(ValueError):
    """A visit's system cannot be solved (singular); the visit gets status ``"singular"``."""


@dataclass
class VisitFit:
    """The weighted least-squares solution of one visit (one linear step, or the converged fit).

    Attributes
    ----------
    offsets_rad : ndarray[n_star, 2]
        (ξ, η) of each star, rad, in the gauge Σ_refs ξ = Σ_refs η = 0 (and, with rotations,
        the rotation gauge).
    poly_m : ndarray[n_orient, order+1]
        Polynomial coefficients a_{o,j}, metres (x scaled to |x| ≤ 1).
    cov : ndarray[n_par, n_par]
        Parameter covariance, rad² / rad·m / m², ``n_par = 2 n_star + n_orient (order+1)``
        (+ n_orient with rotations); offsets first, star-major (ξ0, η0, ξ1, η1, ...), then the
        polynomials orientation-major, then the rotations θ_o.  Singular (rank
        ``n_par − n_gauge``): it obeys the gauge.
    chi2 : float
        Σ (resid/σ)².
    dof : int
        ``n_obs − n_par + n_gauge`` (n_gauge = 2, or 2 + n_orient with rotations).
    resid_m : ndarray[n_obs]
        Post-fit residuals, metres.
    iterations : int
        Gauss–Newton steps taken (1 for a single linear step).
    rotation_rad : ndarray[n_orient] or None
        The rotations θ_o of the baselines about the boresight, rad (None without them).
    """

    offsets_rad: np.ndarray
    poly_m: np.ndarray
    cov: np.ndarray
    chi2: float
    dof: int
    resid_m: np.ndarray
    iterations: int = 1
    rotation_rad: np.ndarray | None = None


@dataclass
class NarrowSolution:
    """Per-visit and per-star results of :func:`fit_narrow_angle` and their summary.

    Attributes
    ----------
    visits : DataFrame
        One row per visit: ``visit_id, status, message, n_obs, n_excluded, order,
        t_visit_mid_s, target_star_id, n_ref, xi_uas, eta_uas`` (the target's offset relative
        to the reference frame), ``sigma_xi_uas, sigma_eta_uas, corr_xi_eta, true_xi_uas,
        true_eta_uas`` (its truth in the solution's gauge), ``err_xi_uas, err_eta_uas``,
        ``true_meanref_xi_uas, true_meanref_eta_uas`` (the first-order truth
        ξ_T − mean_refs ξ), ``chi2, dof, chi2_reduced, iterations``.
    stars : DataFrame
        One row per (visit, star): ``visit_id, star_id, star_role, n_obs, xi_uas, eta_uas,
        sigma_xi_uas, sigma_eta_uas, true_xi_uas, true_eta_uas`` (p̂·(u_true − u_ap) at t_vm,
        not relative to the frame), ``true_rel_xi_uas, true_rel_eta_uas`` (the truth in the
        solution's gauge), ``err_xi_uas, err_eta_uas``.
    summary : dict
        See :func:`summarize_visits`.
    fits : dict
        ``visit_id`` → the converged :class:`VisitFit` of the data (None if not solved):
        polynomials, covariance, residuals (in the order of the visit's used dwells sorted by
        orientation then ``obs_id``).
    truth_fits : dict
        ``visit_id`` → the fit of the truth's noiseless delays (the truth in the gauge).
    """

    visits: pd.DataFrame
    stars: pd.DataFrame
    summary: dict = field(default_factory=dict)
    fits: dict = field(default_factory=dict)
    truth_fits: dict = field(default_factory=dict)


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer):
        raise ValueError(f"order = {order!r}: must be an integer in 0..{ORDER_MAX}")
    if not 0 <= int(order) <= ORDER_MAX:
        raise ValueError(f"order = {order}: allowed range 0..{ORDER_MAX}")
    return int(order)


def design_matrix(
    a_xi_m: np.ndarray,
    a_eta_m: np.ndarray,
    star: np.ndarray,
    orientation: np.ndarray,
    x: np.ndarray,
    n_star: int,
    n_orient: int,
    order: int,
    a_rot_m: np.ndarray | None = None,
) -> np.ndarray:
    """The linearised design matrix of one visit.

    Parameters
    ----------
    a_xi_m, a_eta_m : ndarray[n_obs]
        ∂d/∂ξ and ∂d/∂η of each dwell, metres per radian.
    star, orientation : ndarray[n_obs] of int
        Star index (0..n_star−1) and orientation index (0..n_orient−1) of each dwell.
    x : ndarray[n_obs]
        Scaled time of each dwell in its orientation (dimensionless).
    n_star, n_orient, order : int
        Stars, orientations and polynomial order.
    a_rot_m : ndarray[n_obs], optional
        ∂d/∂θ_o of each dwell, metres per radian (``rotation=True``): adds one column per
        orientation, the rotation θ_o of its baseline about the boresight.

    Returns
    -------
    A : ndarray[n_obs, 2 n_star + n_orient (order+1) (+ n_orient)]
        Columns ordered as :attr:`VisitFit.cov`.
    """
    n_obs = len(a_xi_m)
    npol = order + 1
    n_rot = 0 if a_rot_m is None else n_orient
    A = np.zeros((n_obs, 2 * n_star + n_orient * npol + n_rot), dtype=np.float64)
    rows = np.arange(n_obs)
    A[rows, 2 * star] = a_xi_m
    A[rows, 2 * star + 1] = a_eta_m
    powers = np.asarray(x, dtype=np.float64)[:, None] ** np.arange(npol)
    cols = 2 * n_star + orientation[:, None] * npol + np.arange(npol)
    A[rows[:, None], cols] = powers
    if a_rot_m is not None:
        A[rows, 2 * n_star + n_orient * npol + orientation] = a_rot_m
    return A


def gauge_basis(
    n_star: int,
    n_orient: int,
    order: int,
    is_ref: np.ndarray,
    rot_gauge: np.ndarray | None = None,
) -> np.ndarray:
    """Orthonormal basis of the parameters obeying Σ_refs ξ = Σ_refs η = 0 (and, with
    rotations, the rotation gauge).

    Parameters
    ----------
    n_star, n_orient, order : int
        As in :func:`design_matrix`.
    is_ref : ndarray[n_star] of bool
        Which stars are references (at least one).
    rot_gauge : ndarray[n_orient, n_star, 2], optional
        With rotations (``rotation=True``): the parameters include the n_orient rotations and
        obey n_orient more constraints Σ_refs g[o, s, 0] ξ_s + g[o, s, 1] η_s = 0 (the entries
        of non-reference stars are not read).  See the module docstring for the g used.

    Returns
    -------
    Z : ndarray[n_par, n_par − n_gauge]
        Orthonormal columns spanning the gauge's null space: unit vectors for the non-reference
        offsets and the polynomials (and the rotations), and on the references' offsets a
        Helmert basis of zero-sum vectors (orthonormal, from :func:`scipy.linalg.null_space`
        of a row of ones) on their ξ and on their η — with rotations, the orthonormal null
        space of all 2 + n_orient constraints on their (ξ, η).

    Raises
    ------
    NarrowFitError
        No reference star, or rotation constraints that are not independent of each other and
        of the two translations (relative singular value below :data:`GAUGE_RANK_TOL`).
    """
    is_ref = np.asarray(is_ref, dtype=bool)
    refs = np.flatnonzero(is_ref)
    if len(refs) == 0:
        raise NarrowFitError("the gauge needs at least one reference star")
    if rot_gauge is not None:
        return _rotation_gauge_basis(n_star, n_orient, order, refs, rot_gauge)
    n_par = 2 * n_star + n_orient * (order + 1)
    helmert = scipy.linalg.null_space(np.ones((1, len(refs))))  # [n_ref, n_ref − 1]
    free = [2 * s + a for s in np.flatnonzero(~is_ref) for a in (0, 1)]
    free += list(range(2 * n_star, n_par))
    Z = np.zeros((n_par, n_par - 2), dtype=np.float64)
    Z[free, np.arange(len(free))] = 1.0
    k = len(free)
    for axis in (0, 1):
        Z[np.ix_(2 * refs + axis, np.arange(k, k + len(refs) - 1))] = helmert
        k += len(refs) - 1
    return Z


def _rotation_gauge_basis(n_star, n_orient, order, refs, rot_gauge) -> np.ndarray:
    """:func:`gauge_basis` with rotations: the null space of the references' 2 + n_orient
    constraints (rows scaled to unit norm), unit vectors for every other parameter."""
    g = np.asarray(rot_gauge, dtype=np.float64)
    if g.shape != (n_orient, n_star, 2):
        raise ValueError(f"rot_gauge has shape {g.shape}; expected ({n_orient}, {n_star}, 2)")
    n_ref = len(refs)
    C = np.zeros((2 + n_orient, 2 * n_ref), dtype=np.float64)
    C[0, 0::2] = 1.0
    C[1, 1::2] = 1.0
    C[2:] = g[:, refs, :].reshape(n_orient, 2 * n_ref)
    norm = np.linalg.norm(C, axis=1)
    sv = np.linalg.svd(C / np.where(norm > 0, norm, 1.0)[:, None], compute_uv=False)
    if len(sv) < len(C) or sv.min() < GAUGE_RANK_TOL * sv.max():
        raise NarrowFitError(
            f"rotation gauge degenerate: {n_ref} reference(s) do not fix the frame's "
            f"orientation (smallest relative singular value {sv.min() / sv.max():.2g})"
        )
    ref_null = scipy.linalg.null_space(C)  # [2 n_ref, 2 n_ref − 2 − n_orient]
    n_par = 2 * n_star + n_orient * (order + 2)
    is_ref = np.zeros(n_star, dtype=bool)
    is_ref[refs] = True
    free = [2 * s + a for s in np.flatnonzero(~is_ref) for a in (0, 1)]
    free += list(range(2 * n_star, n_par))
    Z = np.zeros((n_par, len(free) + ref_null.shape[1]), dtype=np.float64)
    Z[free, np.arange(len(free))] = 1.0
    ref_cols = np.stack([2 * refs, 2 * refs + 1], axis=1).ravel()
    Z[np.ix_(ref_cols, np.arange(len(free), Z.shape[1]))] = ref_null
    return Z


def solve_visit(
    y_m: np.ndarray,
    sigma_m: np.ndarray,
    a_xi_m: np.ndarray,
    a_eta_m: np.ndarray,
    star: np.ndarray,
    orientation: np.ndarray,
    x: np.ndarray,
    n_star: int,
    n_orient: int,
    order: int,
    is_ref: np.ndarray,
    a_rot_m: np.ndarray | None = None,
    rot_gauge: np.ndarray | None = None,
) -> VisitFit:
    """One weighted linear least-squares step of a visit under the gauge.

    Solves ``y = a_xi ξ_star + a_eta η_star + Σ_j a_{orientation,j} x^j (+ a_rot θ_orientation)``
    with weights 1/σ² and the constraints Σ_refs ξ = Σ_refs η = 0 (and the rotation gauge)
    (null-space basis, :func:`gauge_basis`).

    Parameters
    ----------
    y_m, sigma_m : ndarray[n_obs]
        Data (metres) and their formal errors (metres, finite and > 0).
    a_xi_m, a_eta_m : ndarray[n_obs]
        Partials B_k·∂u_k/∂ξ, B_k·∂u_k/∂η (≈ B_k·p̂_s, B_k·q̂_s), metres per radian.
    star, orientation : ndarray[n_obs] of int
        Star and orientation index of each observation.
    x : ndarray[n_obs]
        Scaled time of each observation in its orientation.
    n_star, n_orient, order : int
        Stars, orientations and polynomial order.
    is_ref : ndarray[n_star] of bool
        Which stars are references.
    a_rot_m : ndarray[n_obs], optional
        With rotations: ∂d/∂θ_o = (ĉ × B)·u of each observation, metres per radian.
    rot_gauge : ndarray[n_orient, n_star, 2], optional
        With rotations: the rotation gauge's coefficients (:func:`gauge_basis`); given
        together with ``a_rot_m``.

    Returns
    -------
    VisitFit
        Offsets (rad), polynomials (m), rotations (rad, or None), covariance, χ², dof
        ``n_obs − (n_par − n_gauge)`` and residuals ``y − A θ``.

    Raises
    ------
    ValueError
        Bad shapes or formal errors, or only one of ``a_rot_m`` and ``rot_gauge``.
    NarrowFitError
        A singular system (rank below ``n_par − n_gauge`` at :data:`RANK_TOL`) or gauge.
    """
    y = np.asarray(y_m, dtype=np.float64)
    sig = np.asarray(sigma_m, dtype=np.float64)
    star = np.asarray(star, dtype=np.int64)
    orientation = np.asarray(orientation, dtype=np.int64)
    n_obs = len(y)
    if (a_rot_m is None) != (rot_gauge is None):
        raise ValueError("a_rot_m and rot_gauge go together (rotations): give both or neither")
    for name, v in (
        ("sigma_m", sig),
        ("a_xi_m", a_xi_m),
        ("a_eta_m", a_eta_m),
        ("star", star),
        ("orientation", orientation),
        ("x", x),
        *((("a_rot_m", a_rot_m),) if a_rot_m is not None else ()),
    ):
        if np.shape(v) != (n_obs,):
            raise ValueError(f"{name} has shape {np.shape(v)}; expected ({n_obs},) like y_m")
    if not (np.isfinite(sig).all() and (sig > 0).all()):
        raise ValueError("sigma_m must be finite and > 0")
    A = design_matrix(a_xi_m, a_eta_m, star, orientation, x, n_star, n_orient, order, a_rot_m)
    Z = gauge_basis(n_star, n_orient, order, is_ref, rot_gauge)
    w = 1.0 / sig
    Ar = (A * w[:, None]) @ Z
    scale = np.linalg.norm(Ar, axis=0)
    if n_obs < Ar.shape[1] or not (scale > 0).all():
        raise NarrowFitError(f"{n_obs} observations for {Ar.shape[1]} free parameters")
    Q, R = np.linalg.qr(Ar / scale)
    diag = np.abs(np.diag(R))
    if diag.min() < RANK_TOL * diag.max():
        raise NarrowFitError(
            f"singular system (smallest |R_ii|/largest {diag.min() / diag.max():.2g})"
        )
    Rinv, info = scipy.linalg.lapack.dtrtri(R, lower=0)  # R⁻¹ (R is small: ~14 × 14)
    if info != 0:
        raise NarrowFitError(f"singular system (dtrtri info {info})")
    Zs = Z / scale
    theta = Zs @ (Rinv @ (Q.T @ (y * w)))
    G = Zs @ Rinv
    cov = G @ G.T
    resid = y - A @ theta
    n_off, n_poly = 2 * n_star, n_orient * (order + 1)
    return VisitFit(
        offsets_rad=theta[:n_off].reshape(n_star, 2),
        poly_m=theta[n_off : n_off + n_poly].reshape(n_orient, order + 1),
        cov=cov,
        chi2=float(np.sum((resid * w) ** 2)),
        dof=int(n_obs - Z.shape[1]),
        resid_m=resid,
        rotation_rad=None if a_rot_m is None else theta[n_off + n_poly :].copy(),
    )


def model_offsets(
    u_ap: np.ndarray, B_m: np.ndarray, p: np.ndarray, q: np.ndarray, off_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The offset part of the model delays and its partials.

    Parameters
    ----------
    u_ap : ndarray[n, 3]
        A-priori unit vectors of date at the dwells' times.
    B_m : ndarray[n, 3]
        Baselines, metres.
    p, q : ndarray[n, 3]
        Local east and north of each dwell's star (at its a-priori position at t_vm).
    off_rad : ndarray[n, 2]
        (ξ, η) of each dwell's star, rad.

    Returns
    -------
    dd_m : ndarray[n]
        B·(u − u_ap) with u = normalise(u_ap + ξ p̂ + η q̂), metres (computed without
        cancellation).
    a_xi_m, a_eta_m : ndarray[n]
        B·∂u/∂ξ = B·(I − u uᵀ) p̂ / |v| and the same with q̂, metres per radian.
    """
    du, n = _direction_change(u_ap, p, q, off_rad)
    u = u_ap + du
    Bu = np.sum(B_m * u, axis=1)
    a_xi = (np.sum(B_m * p, axis=1) - np.sum(u * p, axis=1) * Bu) / n
    a_eta = (np.sum(B_m * q, axis=1) - np.sum(u * q, axis=1) * Bu) / n
    return np.sum(B_m * du, axis=1), a_xi, a_eta


def _direction_change(u_ap, p, q, off_rad):
    """u − u_ap with u = normalise(u_ap + ξ p̂ + η q̂) (without cancellation), and |v|."""
    w = off_rad[:, :1] * p + off_rad[:, 1:] * q
    s = 2.0 * np.sum(u_ap * w, axis=1) + np.sum(w * w, axis=1)  # |v|² − 1
    n = np.sqrt(1.0 + s)
    return (w - (s / (1.0 + n))[:, None] * u_ap) / n[:, None], n


def rotate_baseline(
    B_m: np.ndarray, axis: np.ndarray, theta_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Baselines rotated right-handedly by θ about unit axes (Rodrigues), and the change.

    Parameters
    ----------
    B_m : ndarray[n, 3]
        Baselines, metres.
    axis : ndarray[n, 3]
        Unit rotation axes (the boresights ĉ).
    theta_rad : ndarray[n]
        Rotation angles, rad.

    Returns
    -------
    B_rot_m, dB_m : ndarray[n, 3]
        R(ĉ, θ) B = B + sin θ (ĉ × B) + (1 − cos θ) ĉ × (ĉ × B), and R B − B (computed without
        cancellation, 1 − cos θ as 2 sin²(θ/2)).  d(R B)/dθ = ĉ × R B.
    """
    theta = np.asarray(theta_rad, dtype=np.float64)[:, None]
    cxb = np.cross(axis, B_m)
    dB = np.sin(theta) * cxb + 2.0 * np.sin(0.5 * theta) ** 2 * np.cross(axis, cxb)
    return B_m + dB, dB


@dataclass
class _Visit:
    """The used dwells of one visit and its geometry (internal)."""

    star: np.ndarray  # [n_obs] star index
    orient: np.ndarray  # [n_obs] orientation index
    x: np.ndarray  # [n_obs] scaled time
    B: np.ndarray  # [n_obs, 3] metres
    u_ap: np.ndarray  # [n_obs, 3]
    y: np.ndarray  # [n_obs] d − B·u_ap, metres
    sigma: np.ndarray  # [n_obs] metres
    p: np.ndarray  # [n_star, 3]
    q: np.ndarray  # [n_star, 3]
    is_ref: np.ndarray  # [n_star]
    n_orient: int
    c: np.ndarray | None = None  # [n_obs, 3] boresights (rotation=True)
    rot_gauge: np.ndarray | None = None  # [n_orient, n_star, 2] (rotation=True)


def _gauss_newton(v: _Visit, y: np.ndarray, order: int) -> VisitFit:
    """Fit ``y = B·(u(ξ, η) − u_ap) + c_o(x)`` by Gauss–Newton under the gauge; with
    rotations (``v.c`` given) ``y = R B·u(ξ, η) − B·u_ap + c_o(x)``, R about ĉ by θ_o."""
    n_star = len(v.is_ref)
    off = np.zeros((n_star, 2), dtype=np.float64)
    poly = np.zeros((v.n_orient, order + 1), dtype=np.float64)
    rot = None if v.c is None else np.zeros(v.n_orient, dtype=np.float64)
    powers = v.x[:, None] ** np.arange(order + 1)
    tol = UPDATE_TOL_UAS * UAS_RAD
    p_k, q_k = v.p[v.star], v.q[v.star]

    def residual_and_partials():
        if rot is None:
            dd, a_xi, a_eta = model_offsets(v.u_ap, v.B, p_k, q_k, off[v.star])
            return y - dd - np.sum(powers * poly[v.orient], axis=1), a_xi, a_eta, None
        B_rot, dB = rotate_baseline(v.B, v.c, rot[v.orient])
        dd, a_xi, a_eta = model_offsets(v.u_ap, B_rot, p_k, q_k, off[v.star])
        u = v.u_ap + _direction_change(v.u_ap, p_k, q_k, off[v.star])[0]
        a_rot = np.sum(np.cross(v.c, B_rot) * u, axis=1)
        model = np.sum(dB * v.u_ap, axis=1) + dd + np.sum(powers * poly[v.orient], axis=1)
        return y - model, a_xi, a_eta, a_rot

    it = 0
    while it < MAX_ITERATIONS:
        r, a_xi, a_eta, a_rot = residual_and_partials()
        step = solve_visit(
            r, v.sigma, a_xi, a_eta, v.star, v.orient, v.x, n_star, v.n_orient, order, v.is_ref,
            a_rot, v.rot_gauge,
        )  # fmt: skip
        off += step.offsets_rad
        poly += step.poly_m
        if rot is not None:
            rot += step.rotation_rad
        it += 1
        if np.max(np.abs(step.offsets_rad)) < tol:
            break
    resid = residual_and_partials()[0]
    chi2 = float(np.sum((resid / v.sigma) ** 2))
    return VisitFit(off, poly, step.cov, chi2, step.dof, resid, it, rot)


def _catalog(cat: pd.DataFrame, name: str) -> tuple[pd.Index, np.ndarray, str]:
    """A catalog's star ids (index), parameter rows ``[n, 5]`` and name, for :func:`_lookup`."""
    return pd.Index(cat["star_id"].to_numpy()), catalog_params(cat), name


def _lookup(cat: tuple[pd.Index, np.ndarray, str], ids: np.ndarray) -> np.ndarray:
    """Parameter rows ``[len(ids), 5]`` of the given star ids (ValueError naming unknown ids)."""
    index, params, name = cat
    pos = index.get_indexer(ids)
    if (pos < 0).any():
        raise ValueError(f"{name} lacks star id(s) {sorted(set(ids[pos < 0].tolist()))[:5]}")
    return params[pos]


def _join(delays: pd.DataFrame, schedule: dict, rotation: bool = False) -> pd.DataFrame:
    """Scheduled dwells with their delay rows (and boresights with rotations); ``has_delay``
    and ``used`` masks."""
    obs = schedule["obs_apriori"]
    sched_cols = (*_SCHEDULE_COLUMNS, *_BORESIGHT) if rotation else _SCHEDULE_COLUMNS
    for name, df, cols in (
        ("schedule obs_apriori", obs, sched_cols),
        ("delay table", delays, _DELAY_COLUMNS),
    ):
        missing = [c for c in cols if c not in df.columns]
        if name.startswith("schedule") and "visit_id" in missing:
            raise ValueError(
                "not a narrow-angle schedule (made with schedule.mode = 'narrow_angle'): its "
                f"observation table lacks {', '.join(missing)}"
            )
        if missing:
            why = " (the boresights are needed with rotation=True)" if rotation else ""
            raise ValueError(f"{name} lacks column(s) {', '.join(missing)}{why}")
    if delays["obs_id"].duplicated().any():
        dup = delays["obs_id"][delays["obs_id"].duplicated()].unique()[:5].tolist()
        raise ValueError(f"delay table has duplicate obs_id {dup}")
    validate_against_schedule(delays, obs)
    d = delays[[c for c in _DELAY_COLUMNS if c not in ("tile_id", "star_id")]]
    d = d.rename(columns={"t_mid_s": "t_k_s"})
    j = obs[list(sched_cols)].merge(d, on="obs_id", how="left", indicator=True)
    j["has_delay"] = (j.pop("_merge") == "both").to_numpy()
    num = j[["t_k_s", "delay_m", *_BREG, *(_BORESIGHT if rotation else ())]].to_numpy(np.float64)
    sigma = j["sigma_m"].to_numpy(np.float64)
    flags = j["flags"].fillna(0).to_numpy(np.int64)
    good = np.isfinite(num).all(axis=1) & np.isfinite(sigma) & (sigma > 0)
    j["used"] = j["has_delay"].to_numpy() & good & ((flags & EXCLUDE_FLAGS) == 0)
    return j.sort_values(["visit_id", "orientation", "obs_id"], kind="stable")


def _visit_stars(rows: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Star roles (sorted) and their star ids in one visit; ValueError if a role is ambiguous."""
    pairs = np.unique(rows[["star_role", "star_id"]].to_numpy(np.int64), axis=0)
    roles, first, counts = np.unique(pairs[:, 0], return_index=True, return_counts=True)
    if (counts > 1).any():
        v = int(rows["visit_id"].iloc[0])
        bad = roles[counts > 1].tolist()
        raise ValueError(f"visit {v}: star_role {bad} maps to several star ids in the schedule")
    return roles, pairs[first, 1]


def _visit_status(roles, orients, counts, n_obs, n_par) -> tuple[str, str]:
    """(status, message) of a visit before its fit; ``("ok", "")`` when it can be solved."""
    if not (roles == 0).any():
        return "no_target", "no target (star_role 0) in the schedule"
    if not (roles != 0).any():
        return "no_references", "no reference star in the schedule"
    miss = np.argwhere(counts == 0)
    if len(miss):
        r, o = miss[0]
        return "missing_star", (
            f"star_role {int(roles[r])} has no used dwell in orientation {int(orients[o])}"
            + (f" ({len(miss)} star/orientation pairs in all)" if len(miss) > 1 else "")
        )
    if n_obs < n_par:
        return "too_few_obs", f"{n_obs} used observations for {n_par} parameters"
    return "ok", ""


def _truth_offsets(pa: np.ndarray, pt: np.ndarray, t_vm: float, t_ref_s: float):
    """p̂, q̂ at the a-priori positions of date at t_vm, the true offsets ``[n_star, 2]`` and
    the a-priori positions of date at t_vm."""
    u_ap = position_of_date(pa, np.full(len(pa), t_vm), t_ref_s)
    u_true = position_of_date(pt, np.full(len(pt), t_vm), t_ref_s)
    lon = np.arctan2(u_ap[:, 1], u_ap[:, 0])
    lat = np.arcsin(np.clip(u_ap[:, 2], -1.0, 1.0))
    p, q = east_north(lon, lat)
    du = u_true - u_ap
    return p, q, np.stack([np.sum(p * du, axis=1), np.sum(q * du, axis=1)], axis=1), u_ap


def _visit_data(rows: pd.DataFrame, roles, orients, pa, p, q, t_ref_s, rotation=False) -> _Visit:
    """The used dwells of a visit as arrays (star/orientation indices, scaled time, y; the
    boresights with rotations)."""
    used = rows[rows["used"].to_numpy()]
    star = np.searchsorted(roles, used["star_role"].to_numpy(np.int64))
    orient = np.searchsorted(orients, used["orientation"].to_numpy(np.int64))
    t = used["t_k_s"].to_numpy(np.float64)
    dt = t - used["t_orient_mid_s"].to_numpy(np.float64)
    h = np.ones(len(orients), dtype=np.float64)
    np.maximum.at(h, orient, np.abs(dt))
    B = used[_BREG].to_numpy(np.float64)
    u_ap = position_of_date(pa[star], t, t_ref_s)
    y = used["delay_m"].to_numpy(np.float64) - np.sum(B * u_ap, axis=1)
    return _Visit(
        star=star,
        orient=orient,
        x=dt / h[orient],
        B=B,
        u_ap=u_ap,
        y=y,
        sigma=used["sigma_m"].to_numpy(np.float64),
        p=p,
        q=q,
        is_ref=roles != 0,
        n_orient=len(orients),
        c=used[_BORESIGHT].to_numpy(np.float64) if rotation else None,
    )


def _rotation_gauge(v: _Visit, u_vm: np.ndarray) -> np.ndarray:
    """The rotation gauge's coefficients ``[n_orient, n_star, 2]`` (module docstring): for
    orientation o and reference s, (y_s − ȳ) (x̂_o·p̂_s, x̂_o·q̂_s), y_s = ŷ_o·u_ap,s(t_vm)."""
    g = np.zeros((v.n_orient, len(v.is_ref), 2), dtype=np.float64)
    for o in range(v.n_orient):
        m = v.orient == o
        xh = v.B[m].mean(axis=0)
        xh /= np.linalg.norm(xh)
        ch = v.c[m].mean(axis=0)
        yh = np.cross(ch, xh)
        yh /= np.linalg.norm(yh)
        y = u_vm @ yh
        dev = np.where(v.is_ref, y - y[v.is_ref].mean(), 0.0)
        g[o, :, 0] = dev * (v.p @ xh)
        g[o, :, 1] = dev * (v.q @ xh)
    return g


def _fit_visit(rows: pd.DataFrame, cats: tuple, t_ref_s: float, order: int, rotation: bool = False):
    """Solve one visit: its visit-table row (dict), star-table rows (DataFrame), the fit of
    the data and the fit of the truth's noiseless delays (VisitFit, None if not solved).

    ``cats``: the a-priori and the true catalog as :func:`_catalog` gives them."""
    visit_id = int(rows["visit_id"].iloc[0])
    t_vm = float(rows["t_visit_mid_s"].iloc[0])
    roles, ids = _visit_stars(rows)
    orients = np.unique(rows["orientation"].to_numpy(np.int64))
    n_star, n_orient = len(roles), len(orients)
    pa, pt = _lookup(cats[0], ids), _lookup(cats[1], ids)
    p, q, truth, u_vm = _truth_offsets(pa, pt, t_vm, t_ref_s)
    used = rows["used"].to_numpy()
    counts = np.zeros((n_star, n_orient), dtype=np.int64)
    np.add.at(
        counts,
        (
            np.searchsorted(roles, rows["star_role"].to_numpy()[used]),
            np.searchsorted(orients, rows["orientation"].to_numpy()[used]),
        ),
        1,
    )
    n_obs = int(used.sum())
    n_par = 2 * n_star + n_orient * (order + 1) + (n_orient if rotation else 0)
    status, message = _visit_status(roles, orients, counts, n_obs, n_par)
    fit = fit_t = None
    if status == "ok":
        v = _visit_data(rows, roles, orients, pa, p, q, t_ref_s, rotation)
        if rotation:
            v.rot_gauge = _rotation_gauge(v, u_vm)
        y_truth = model_offsets(v.u_ap, v.B, p[v.star], q[v.star], truth[v.star])[0]
        try:
            fit = _gauss_newton(v, v.y, order)
            fit_t = _gauss_newton(v, y_truth, order)
        except NarrowFitError as exc:
            status, message = "singular", str(exc)
    nan2 = np.full((n_star, 2), np.nan)
    est = fit.offsets_rad if fit is not None else nan2
    rel = fit_t.offsets_rad if fit_t is not None else nan2
    sig = np.sqrt(np.diag(fit.cov)[: 2 * n_star]).reshape(n_star, 2) if fit else nan2
    is_ref = roles != 0
    it = int(np.flatnonzero(roles == 0)[0]) if (roles == 0).any() else None
    mean_ref = truth[is_ref].mean(axis=0) if is_ref.any() else np.full(2, np.nan)
    stars = pd.DataFrame(
        {
            "visit_id": np.full(n_star, visit_id, dtype=np.int64),
            "star_id": ids,
            "star_role": roles,
            "n_obs": counts.sum(axis=1).astype(np.int64),
            "xi_uas": est[:, 0] / UAS_RAD,
            "eta_uas": est[:, 1] / UAS_RAD,
            "sigma_xi_uas": sig[:, 0] / UAS_RAD,
            "sigma_eta_uas": sig[:, 1] / UAS_RAD,
            "true_xi_uas": truth[:, 0] / UAS_RAD,
            "true_eta_uas": truth[:, 1] / UAS_RAD,
            "true_rel_xi_uas": rel[:, 0] / UAS_RAD,
            "true_rel_eta_uas": rel[:, 1] / UAS_RAD,
            "err_xi_uas": (est - rel)[:, 0] / UAS_RAD,
            "err_eta_uas": (est - rel)[:, 1] / UAS_RAD,
        }
    )
    row = {
        "visit_id": visit_id,
        "status": status,
        "message": message,
        "n_obs": n_obs,
        "n_excluded": int((rows["has_delay"].to_numpy() & ~used).sum()),
        "order": order,
        "t_visit_mid_s": t_vm,
        "target_star_id": int(ids[it]) if it is not None else -1,
        "n_ref": int(is_ref.sum()),
    }
    row.update(_target_row(stars, it, fit, mean_ref, truth))
    return row, stars, fit, fit_t


def _target_row(stars: pd.DataFrame, it, fit: VisitFit | None, mean_ref, truth) -> dict:
    """The target's columns of a visit row (NaN where the visit was not solved)."""
    cols = ("xi_uas", "eta_uas", "sigma_xi_uas", "sigma_eta_uas")
    out = {c: np.nan for c in cols}
    out.update(
        corr_xi_eta=np.nan,
        true_xi_uas=np.nan,
        true_eta_uas=np.nan,
        err_xi_uas=np.nan,
        err_eta_uas=np.nan,
        true_meanref_xi_uas=np.nan,
        true_meanref_eta_uas=np.nan,
        chi2=np.nan,
        dof=-1,
        chi2_reduced=np.nan,
        iterations=0,
    )
    if it is None:
        return out
    s = stars.iloc[it]
    out.update({c: float(s[c]) for c in cols})
    out.update(
        true_xi_uas=float(s["true_rel_xi_uas"]),
        true_eta_uas=float(s["true_rel_eta_uas"]),
        err_xi_uas=float(s["err_xi_uas"]),
        err_eta_uas=float(s["err_eta_uas"]),
        true_meanref_xi_uas=float((truth[it, 0] - mean_ref[0]) / UAS_RAD),
        true_meanref_eta_uas=float((truth[it, 1] - mean_ref[1]) / UAS_RAD),
    )
    if fit is not None:
        c = fit.cov[2 * it : 2 * it + 2, 2 * it : 2 * it + 2]
        out.update(
            corr_xi_eta=float(c[0, 1] / np.sqrt(c[0, 0] * c[1, 1])),
            chi2=fit.chi2,
            dof=fit.dof,
            chi2_reduced=fit.chi2 / fit.dof if fit.dof > 0 else np.nan,
            iterations=fit.iterations,
        )
    return out


def _rms_with_error(values: np.ndarray) -> tuple[float, float]:
    """sqrt(mean(v²)) and its standard error rms/√(2n) (Gaussian v); NaN for no values."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    rms = float(np.sqrt(np.mean(values**2)))
    return rms, rms / math.sqrt(2.0 * n)


def summarize_visits(visits: pd.DataFrame, order: int, rotation: bool = False) -> dict:
    """The summary of a visit table: errors and actual/formal over the solved visits.

    Parameters
    ----------
    visits : DataFrame
        :attr:`NarrowSolution.visits`.
    order : int
        Polynomial order of the fit.
    rotation : bool
        Whether the fit had the rotations θ_o (recorded, and it picks the gauge's text).

    Returns
    -------
    dict
        ``n_visits, n_visits_solved, order, rotation, rms_err_xi_uas, rms_err_eta_uas,
        rms_err_uas``
        (both axes pooled) and ``actual_over_formal_xi/eta/pooled`` (sqrt(mean((err/σ)²))),
        each with ``*_unc`` = value/√(2n), n the number of values averaged (n_solved per
        axis, 2 n_solved pooled); ``mean_sigma_xi_uas, mean_sigma_eta_uas,
        chi2_reduced_mean, n_obs, n_excluded``, ``status_counts`` and the ``gauge``
        (:data:`GAUGE` or :data:`GAUGE_ROTATION`).  Values
        over no solved visit are None (JSON null).
    """
    ok = visits[visits["status"] == "ok"]
    ex, ey = ok["err_xi_uas"].to_numpy(), ok["err_eta_uas"].to_numpy()
    sx, sy = ok["sigma_xi_uas"].to_numpy(), ok["sigma_eta_uas"].to_numpy()
    out: dict = {
        "n_visits": int(len(visits)),
        "n_visits_solved": int(len(ok)),
        "order": order,
        "rotation": bool(rotation),
    }
    for name, vals in (
        ("rms_err_xi_uas", ex),
        ("rms_err_eta_uas", ey),
        ("rms_err_uas", np.concatenate([ex, ey])),
        ("actual_over_formal_xi", ex / sx),
        ("actual_over_formal_eta", ey / sy),
        ("actual_over_formal_pooled", np.concatenate([ex / sx, ey / sy])),
    ):
        out[name], out[name + "_unc"] = _rms_with_error(vals)
    mean = lambda a: float(np.mean(a)) if len(a) else math.nan  # noqa: E731
    out.update(
        mean_sigma_xi_uas=mean(sx),
        mean_sigma_eta_uas=mean(sy),
        chi2_reduced_mean=mean(ok["chi2_reduced"].to_numpy()),
        n_obs=int(visits["n_obs"].sum()),
        n_excluded=int(visits["n_excluded"].sum()),
        status_counts={str(k): int(v) for k, v in visits["status"].value_counts().items()},
        gauge=GAUGE_ROTATION if rotation else GAUGE,
    )
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()
    }


def _check_rotation(rotation) -> bool:
    if not isinstance(rotation, bool | np.bool_):
        raise ValueError(f"rotation = {rotation!r}: must be True or False")
    return bool(rotation)


def fit_narrow_angle(
    delays: pd.DataFrame, schedule: dict, order: int = ORDER_DEFAULT, rotation: bool = False
):
    """Solve every visit of a narrow-angle schedule from its delay table (model §17.3).

    Parameters
    ----------
    delays : DataFrame
        Delay table (docs/schemas.md ``delays.parquet``); ``true_*`` columns are never read.
        Every ``obs_id`` must be in the schedule, with the schedule's tile, star and mid-time.
    schedule : dict
        As :func:`fullsim.mission.schedule.read_schedule` returns it: ``catalog_true``,
        ``catalog_apriori``, ``obs_apriori`` (with the narrow-angle columns, and
        ``boresight_x/y/z`` with rotations) and ``meta`` (``t_ref_s``).
    order : int
        Polynomial order p per orientation, 0..:data:`ORDER_MAX`.
    rotation : bool
        Fit a rotation θ_o of each orientation's baseline about the boresight, with the
        gauge :data:`GAUGE_ROTATION` (module docstring); False: the model without them.

    Returns
    -------
    NarrowSolution
        Visit table (sorted by ``visit_id``), star table, summary.

    Raises
    ------
    ValueError
        A bad order or rotation, missing columns, duplicate or unscheduled observations,
        star ids absent
        from a catalog, or a star role with several star ids in a visit.  A visit that cannot
        be solved is not an error: it gets a status and NaN results.
    """
    order = _check_order(order)
    rotation = _check_rotation(rotation)
    t_ref_s = float(schedule["meta"]["t_ref_s"])
    joined = _join(delays, schedule, rotation)
    cats = tuple(_catalog(schedule[n], n) for n in ("catalog_apriori", "catalog_true"))
    rows, stars, fits, truth_fits = [], [], {}, {}
    with blas_threads(1):  # tiny systems: BLAS threads only spin (gridfit._threads)
        for visit_id, g in joined.groupby("visit_id", sort=True):
            row, st, fits[int(visit_id)], truth_fits[int(visit_id)] = _fit_visit(
                g, cats, t_ref_s, order, rotation
            )
            rows.append(row)
            stars.append(st)
    if not rows:
        raise ValueError("the schedule has no narrow-angle visit (obs_apriori is empty)")
    visits = pd.DataFrame(rows)
    star_df = pd.concat(stars, ignore_index=True)
    summary = summarize_visits(visits, order, rotation)
    return NarrowSolution(visits, star_df, summary, fits=fits, truth_fits=truth_fits)


def _read_inputs(delays_path, schedule_dir):
    """The delay table, its provenance (None without one), the schedule and its digest."""
    from fullsim.mission.schedule import read_schedule, schedule_digest
    from gridfit.app import read_delays

    delays, delays_meta = read_delays(Path(delays_path))
    sched = read_schedule(schedule_dir)
    return delays, delays_meta, sched, schedule_digest(schedule_dir)


def _config_and_seed(*metas):
    """The configuration and seed of the first provenance that records them (else defaults)."""
    import tomllib

    from fullsim.mission.config import Config, config_from_dict

    for meta in metas:
        if meta and "config_toml" in meta:
            return config_from_dict(tomllib.loads(meta["config_toml"])), int(meta.get("seed", 0))
    return Config(), 0


def run_narrow_fit(
    delays_path,
    schedule_dir,
    out_dir,
    order: int = ORDER_DEFAULT,
    overwrite: bool = False,
    rotation: bool = False,
) -> dict:
    """Fit a delay file against a narrow-angle schedule directory and write the results.

    Parameters
    ----------
    delays_path : str or Path
        Delay-measurement file (Parquet, docs/schemas.md).
    schedule_dir : str or Path
        Schedule directory (:func:`fullsim.mission.schedule.read_schedule`).
    out_dir : str or Path
        Output folder (created): ``visits.parquet``, ``stars.parquet`` (provenance: stage
        ``narrowfit``, ``order``, ``rotation``, the gauge, ``t_ref_s``, the delay file's path
        and provenance, the schedule's provenance and digest) and ``summary.json``, written
        last.
    order : int
        Polynomial order per orientation, 0..:data:`ORDER_MAX`.
    overwrite : bool
        Replace the results of an earlier fit in ``out_dir``.
    rotation : bool
        Fit the baselines' rotations about the boresight (:func:`fit_narrow_angle`).

    Returns
    -------
    dict
        The summary as written (:func:`summarize_visits`, plus ``outputs``, ``delays``,
        ``schedule_dir``, ``schedule_sha256``, ``t_ref_s``).

    Raises
    ------
    ValueError
        ``order`` outside 0..6, ``rotation`` not a bool, unreadable or inconsistent inputs (a
        delay file made from another schedule); nothing is written.
    FileExistsError
        ``out_dir/summary.json`` exists and not ``overwrite``.
    """
    from fullsim.mission.io import provenance, write_json_atomic, write_parquet

    order = _check_order(order)
    rotation = _check_rotation(rotation)
    out = Path(out_dir)
    summary_path = out / "summary.json"
    if summary_path.exists() and not overwrite:
        raise FileExistsError(f"{summary_path} exists; pass overwrite=True to replace it")
    delays, delays_meta, sched, digest = _read_inputs(delays_path, schedule_dir)
    validate_against_schedule(delays, sched["obs_apriori"], delays_meta, digest)
    sol = fit_narrow_angle(delays, sched, order, rotation)
    cfg, seed = _config_and_seed(delays_meta, sched["meta"])
    t_ref_s = float(sched["meta"]["t_ref_s"])
    source = {
        "delays": str(delays_path),
        "schedule_dir": str(schedule_dir),
        "schedule_sha256": digest,
        "t_ref_s": t_ref_s,
    }
    meta = provenance(
        cfg,
        seed,
        "narrowfit",
        order=order,
        rotation=rotation,
        gauge=sol.summary["gauge"],
        **source,
        delays_provenance=delays_meta,
        schedule_provenance=sched["meta"],
    )
    outputs = {n: out / n for n in ("visits.parquet", "stars.parquet", "summary.json")}
    write_parquet(sol.visits, outputs["visits.parquet"], {**meta, "table": "visits"})
    write_parquet(sol.stars, outputs["stars.parquet"], {**meta, "table": "stars"})
    summary = {**sol.summary, **source, "outputs": {n: str(p) for n, p in outputs.items()}}
    write_json_atomic(summary_path, summary)
    return summary
