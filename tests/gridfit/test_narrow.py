"""Narrow-angle per-visit solution (model §17): planted solutions, an independent oracle, formal
errors against Monte Carlo, the gauge, exclusions and the file driver."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from fullsim.mission.config import Config
from fullsim.mission.io import provenance, read_parquet, read_provenance, write_parquet
from fullsim.mission.schedule import SCHEDULE_FILES
from fullsim.mission.sky import (
    ARCSEC_RAD,
    MAS_RAD,
    UAS_RAD,
    YEAR_S,
    catalog_params,
    east_north,
    position_of_date,
    unit_vector,
)
from gridfit.narrow import (
    GAUGE,
    GAUGE_ROTATION,
    ORDER_DEFAULT,
    fit_narrow_angle,
    model_offsets,
    rotate_baseline,
    run_narrow_fit,
    solve_visit,
)

T_REF_S = 2.5 * YEAR_S
POLY_M = np.array([[30e-9, -20e-9, 10e-9], [-15e-9, 25e-9, -8e-9]])  # planted c_o, metres


# ----------------------------------------------------------------------------- builders
def _lonlat(u):
    return np.arctan2(u[..., 1], u[..., 0]) % (2 * np.pi), np.arcsin(u[..., 2])


def field_catalogs(g, lon0, lat0, n_ref=4, ap_pos_arcsec=0.1, ap_pm=2.0, ap_plx=1.0, id0=0):
    """Truth and a-priori catalogs of one field: a target and ``n_ref`` references at
    0.5–1.0° and position angles evenly spaced from a random start (model §17.2)."""
    u0 = unit_vector(np.array(lon0), np.array(lat0))
    p0, q0 = east_north(np.array(lon0), np.array(lat0))
    rho = np.radians(np.sort(g.uniform(0.5, 1.0, n_ref)))
    pa = g.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n_ref) / n_ref
    dirs = np.sin(pa)[:, None] * p0 + np.cos(pa)[:, None] * q0
    u = np.vstack([u0, np.cos(rho)[:, None] * u0 + np.sin(rho)[:, None] * dirs])
    lon, lat = _lonlat(u)
    n = n_ref + 1
    truth = pd.DataFrame(
        {
            "star_id": id0 + np.arange(n, dtype=np.int64),
            "is_guide": np.zeros(n, dtype=bool),
            "mag": np.r_[7.0, np.full(n_ref, 10.0)],
            "lon_rad": lon,
            "lat_rad": lat,
            "pm_lon_mas_per_yr": g.normal(0, 10, n),
            "pm_lat_mas_per_yr": g.normal(0, 10, n),
            "plx_mas": g.uniform(0.2, 2.0, n),
        }
    )
    ap = truth.copy()
    d_lon, d_lat = g.normal(0, ap_pos_arcsec * ARCSEC_RAD, (2, n))
    ap["lon_rad"] = truth["lon_rad"] + d_lon / np.cos(lat)
    ap["lat_rad"] = truth["lat_rad"] + d_lat
    ap["pm_lon_mas_per_yr"] += g.normal(0, ap_pm, n)
    ap["pm_lat_mas_per_yr"] += g.normal(0, ap_pm, n)
    ap["plx_mas"] += g.normal(0, ap_plx, n)
    return truth, ap


def visit_schedule(cat_ap, t0_s, psi0, visit_id=0, n_dwells=35, step_s=32.0, obs_id0=0):
    """The a-priori schedule rows of one visit: two orientations (ψ, ψ + 90°) of ``n_dwells``
    dwells ``step_s`` apart, chop T R1 T R2 … T, the second 300 s after the first; the
    boresight is the target's a-priori direction at the orientation's start, B ⊥ it."""
    star_ids = cat_ap["star_id"].to_numpy()
    n_ref = len(star_ids) - 1
    k = np.arange(n_dwells)
    roles = np.where(k % 2 == 0, 0, (k - 1) // 2 % n_ref + 1)
    params = catalog_params(cat_ap)
    out = []
    t_start = t0_s
    for o, psi in enumerate((psi0, psi0 + np.pi / 2)):
        t_mid = t_start + 60.0 + step_s * k + 15.0
        u_b = position_of_date(params[0], t_start, T_REF_S)
        e, n = east_north(*_lonlat(u_b))
        B = 10.0 * (np.cos(psi) * e + np.sin(psi) * n)
        out.append(
            pd.DataFrame(
                {
                    "orientation": np.full(n_dwells, o, dtype=np.int64),
                    "star_role": roles.astype(np.int64),
                    "t_mid_s": t_mid,
                    "breg_x_m": B[0],
                    "breg_y_m": B[1],
                    "breg_z_m": B[2],
                    "boresight_x": u_b[0],
                    "boresight_y": u_b[1],
                    "boresight_z": u_b[2],
                    "t_orient_mid_s": 0.5 * (t_mid[0] + t_mid[-1]),
                }
            )
        )
        t_start = t_mid[-1] + 15.0 + 300.0
    df = pd.concat(out, ignore_index=True)
    df.insert(0, "obs_id", obs_id0 + np.arange(len(df), dtype=np.int64))
    df.insert(1, "tile_id", 2 * visit_id + df["orientation"])
    df.insert(2, "star_id", star_ids[df["star_role"]])
    df["t_start_s"] = df["t_mid_s"] - 15.0
    df["t_end_s"] = df["t_mid_s"] + 15.0
    df["visit_id"] = np.int64(visit_id)
    df["t_visit_mid_s"] = 0.5 * (df["t_orient_mid_s"].iloc[0] + df["t_orient_mid_s"].iloc[-1])
    return df


def make_delays(obs, cat_true, poly_m=POLY_M, sigma_m=None, noise=None, yaw_rad=None):
    """Delays ``d = B·u_true(t) + c_o(x)`` (+ ``noise``) of a schedule table, delay schema;
    the ``true_*`` column is NaN so that a fit reading it would fail.  ``yaw_rad`` (one per
    orientation): B rotated exactly by it about the boresight (scipy's rotation vectors) in
    the delays, while the table's ``breg_*`` stay the scheduled B."""
    params = catalog_params(cat_true.set_index("star_id").loc[obs["star_id"]].reset_index())
    t = obs["t_mid_s"].to_numpy()
    B = obs[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy()
    B_true = B
    if yaw_rad is not None:
        axis = obs[["boresight_x", "boresight_y", "boresight_z"]].to_numpy()
        rotvec = axis * np.asarray(yaw_rad)[obs["orientation"].to_numpy()][:, None]
        B_true = Rotation.from_rotvec(rotvec).apply(np.array(B))
    d = np.sum(B_true * position_of_date(params, t, T_REF_S), axis=1)
    key = ["visit_id", "orientation"]
    dt = t - obs["t_orient_mid_s"].to_numpy()
    h = np.maximum(pd.Series(np.abs(dt)).groupby([obs[c] for c in key]).transform("max"), 1.0)
    x = dt / h.to_numpy()
    coef = np.asarray(poly_m)[obs["orientation"].to_numpy()]
    d = d + np.sum(coef * x[:, None] ** np.arange(coef.shape[1]), axis=1)
    sigma = np.full(len(obs), 10e-12) if sigma_m is None else np.asarray(sigma_m, float)
    if noise is not None:
        d = d + noise
    return pd.DataFrame(
        {
            "obs_id": obs["obs_id"].to_numpy(),
            "tile_id": obs["tile_id"].to_numpy(),
            "star_id": obs["star_id"].to_numpy(),
            "t_mid_s": t,
            "delay_m": d,
            "sigma_m": sigma,
            "mag": np.full(len(obs), 10.0),
            "n_readouts": np.full(len(obs), 30, dtype=np.int64),
            "flags": np.zeros(len(obs), dtype=np.int64),
            "breg_x_m": B[:, 0],
            "breg_y_m": B[:, 1],
            "breg_z_m": B[:, 2],
            "true_delay_m": np.full(len(obs), np.nan),
        }
    )


def make_case(seed=1, n_visits=1, lat0=0.5, **kw):
    """Catalogs, schedule dict and noiseless delays of ``n_visits`` visits of separate fields."""
    g = np.random.default_rng(seed)
    cats_t, cats_a, obs = [], [], []
    for v in range(n_visits):
        lat = lat0 if v == 0 else np.arcsin(g.uniform(-0.9, 0.9))
        ct, ca = field_catalogs(g, g.uniform(0, 2 * np.pi), lat, id0=5 * v, **kw)
        t0 = (0.3 + 0.4 * v / max(n_visits, 1)) * 5 * YEAR_S
        o0 = sum(len(o) for o in obs)
        obs.append(visit_schedule(ca, t0, g.uniform(0, np.pi), visit_id=v, obs_id0=o0))
        cats_t.append(ct)
        cats_a.append(ca)
    sched = {
        "catalog_true": pd.concat(cats_t, ignore_index=True),
        "catalog_apriori": pd.concat(cats_a, ignore_index=True),
        "obs_apriori": pd.concat(obs, ignore_index=True),
        "meta": {"t_ref_s": T_REF_S},
    }
    sched["obs_true"] = sched["obs_apriori"].copy()
    return sched, make_delays(sched["obs_apriori"], sched["catalog_true"])


def visit_arrays(sched, delays, visit_id=0):
    """The used dwells of one visit as arrays, rebuilt here from the tables (independently of
    the module): star and orientation index, scaled time, B, boresight, u_ap(t), p̂/q̂ and
    u_ap(t_vm) per star, truth."""
    obs = sched["obs_apriori"]
    obs = obs[obs["visit_id"] == visit_id].sort_values(["orientation", "obs_id"])
    d = delays.set_index("obs_id").loc[obs["obs_id"]]
    t_vm = float(obs["t_visit_mid_s"].iloc[0])
    ids = obs.drop_duplicates("star_role").sort_values("star_role")["star_id"].to_numpy()
    pa = catalog_params(sched["catalog_apriori"].set_index("star_id").loc[ids].reset_index())
    pt = catalog_params(sched["catalog_true"].set_index("star_id").loc[ids].reset_index())
    ua_vm = position_of_date(pa, np.full(len(ids), t_vm), T_REF_S)
    ut_vm = position_of_date(pt, np.full(len(ids), t_vm), T_REF_S)
    p, q = east_north(*_lonlat(ua_vm))
    star = obs["star_role"].to_numpy()
    orient = obs["orientation"].to_numpy()
    t = d["t_mid_s"].to_numpy()
    dt = t - obs["t_orient_mid_s"].to_numpy()
    h = np.array([max(np.abs(dt[orient == o]).max(), 1.0) for o in (0, 1)])
    return {
        "star": star,
        "orient": orient,
        "x": dt / h[orient],
        "B": d[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy(),
        "c": obs[["boresight_x", "boresight_y", "boresight_z"]].to_numpy(),
        "u_ap": position_of_date(pa[star], t, T_REF_S),
        "u_vm": ua_vm,
        "d": d["delay_m"].to_numpy(),
        "sigma": d["sigma_m"].to_numpy(),
        "p": p,
        "q": q,
        "truth": np.stack([np.sum(p * (ut_vm - ua_vm), 1), np.sum(q * (ut_vm - ua_vm), 1)], 1),
        "is_ref": np.arange(len(ids)) > 0,
    }


def write_inputs(tmp_path, sched, delays):
    """Write a schedule directory and a delay file with provenance (the real file formats)."""
    sdir = tmp_path / "sched"
    meta = provenance(Config(), 11, "schedule", t_ref_s=T_REF_S)
    tables = (sched["catalog_true"], sched["catalog_apriori"], sched["obs_true"],
              sched["obs_apriori"])  # fmt: skip
    for name, df in zip(SCHEDULE_FILES, tables, strict=True):
        write_parquet(df, sdir / name, {**meta, "table": name})
    dpath = tmp_path / "delays.parquet"
    write_parquet(delays, dpath, provenance(Config(), 11, "fullsim", t_ref_s=T_REF_S))
    return sdir, dpath


# ----------------------------------------------------------------------------- 1. planted
def test_planted_positions_only_recovers_offsets_and_polynomial():
    """A-priori catalog = truth except positions (0.1″): noiseless delays are recovered to
    float64 rounding.  Expected floor: unit vectors carry ~1.1e-16 rad (2.3e-5 µas) of rounding
    per component, i.e. ~1e-15 m per delay at B = 10 m; measured: offsets of all five stars
    within 2e-5 µas of the truth in the gauge, the planted polynomial within 4e-16 m, residual
    RMS 4e-16 m."""
    sched, delays = make_case(seed=1, ap_pm=0.0, ap_plx=0.0)
    sol = fit_narrow_angle(delays, sched)
    v = sol.visits.iloc[0]
    assert v["status"] == "ok" and v["n_obs"] == 70 and v["n_excluded"] == 0
    assert v["dof"] == 70 - 16 + 2 and v["order"] == ORDER_DEFAULT
    assert abs(v["err_xi_uas"]) < 1e-4 and abs(v["err_eta_uas"]) < 1e-4
    assert np.abs(sol.stars[["err_xi_uas", "err_eta_uas"]].to_numpy()).max() < 1e-4
    # The offsets are of the a-priori size (~0.1″ = 1e5 µas): the recovery is to 1e-9.
    assert np.abs(sol.stars["xi_uas"]).max() > 1e4
    fit, fit_truth = sol.fits[0], sol.truth_fits[0]
    # The truth's fit absorbs the gauge shift in the constants only: the planted polynomial
    # is the difference of the two fits.
    np.testing.assert_allclose(fit.poly_m - fit_truth.poly_m, POLY_M, rtol=0, atol=1e-14)
    np.testing.assert_allclose(fit_truth.poly_m[:, 1:], 0.0, atol=1e-18)
    assert np.sqrt(np.mean(fit.resid_m**2)) < 1e-14
    assert v["chi2"] < 1e-4


@pytest.mark.parametrize(("scale", "limit_uas"), [(1.0, 0.1), (0.02, 1e-3)])
def test_planted_with_apriori_motion_errors_is_limited_by_their_drift(scale, limit_uas):
    """A-priori proper-motion and parallax errors (house defaults 2 mas/yr, 1 mas, × scale):
    u_true − u_ap then drifts over the 44 min visit — by up to 0.38 µas at scale 1 (proper
    motion: 2 mas/yr × 44 min ≈ 0.17 µas; parallax: 1 mas × the 5e-4 rad of orbital motion ≈
    0.5 µas at most) — which the model, one offset per star, cannot represent.  Measured target
    error at scale 1: (−0.010, +0.023) µas (proper motions alone (−0.010, +0.086), parallaxes
    alone (−0.001, −0.063)); it scales linearly with the a-priori errors (scale 0.02:
    (−2.0e-4, +4.4e-4) µas, below 1e-3 µas)."""
    sched, delays = make_case(seed=1, ap_pm=2.0 * scale, ap_plx=1.0 * scale)
    v = fit_narrow_angle(delays, sched).visits.iloc[0]
    err = np.array([v["err_xi_uas"], v["err_eta_uas"]])
    assert np.abs(err).max() < limit_uas
    sched1, delays1 = make_case(seed=1)  # the same draws at scale 1
    v1 = fit_narrow_angle(delays1, sched1).visits.iloc[0]
    err1 = np.array([v1["err_xi_uas"], v1["err_eta_uas"]])
    assert np.abs(err1).max() > 5e-3  # the drift floor is real at the house errors ...
    np.testing.assert_allclose(err, scale * err1, rtol=1e-3, atol=5e-5)  # ... and linear


# ----------------------------------------------------------------------------- 2. oracle
def _oracle_model(arr, theta, n_star):
    """The full nonlinear model, written out plainly: B·normalise(u_ap + ξp̂ + ηq̂) + c_o(x)."""
    off = theta[: 2 * n_star].reshape(n_star, 2)[arr["star"]]
    poly = theta[2 * n_star :].reshape(2, -1)[arr["orient"]]
    v = arr["u_ap"] + off[:, :1] * arr["p"][arr["star"]] + off[:, 1:] * arr["q"][arr["star"]]
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    return np.sum(arr["B"] * u, 1) + np.sum(poly * arr["x"][:, None] ** np.arange(3), 1)


def _oracle_fit(arr, n_star, n_iter=6):
    """Gauss–Newton with a finite-difference design (five-point central stencil, steps 1e-4 rad
    and 1e-2 m: truncation O(h⁴) and rounding 1e-15 m/h, both ≲ 1e-11 relative), the gauge by
    substitution (last reference = −Σ the others), numpy.linalg.lstsq on the whitened system;
    returns θ and its covariance."""
    n_par = 2 * n_star + 6
    refs = np.flatnonzero(arr["is_ref"])
    keep = [i for i in range(n_par) if i not in (2 * refs[-1], 2 * refs[-1] + 1)]
    S = np.zeros((n_par, n_par - 2))
    S[keep, np.arange(n_par - 2)] = 1.0
    for axis in (0, 1):
        S[2 * refs[-1] + axis, [keep.index(2 * r + axis) for r in refs[:-1]]] = -1.0
    theta = np.zeros(n_par)
    w = 1.0 / arr["sigma"]
    for _ in range(n_iter):
        A = np.empty((len(w), n_par))
        for i in range(n_par):
            e = np.zeros(n_par)
            e[i] = 1e-4 if i < 2 * n_star else 1e-2
            f = [_oracle_model(arr, theta + k * e, n_star) for k in (-2, -1, 1, 2)]
            A[:, i] = (8 * (f[2] - f[1]) - (f[3] - f[0])) / (12 * e[i])
        M = A @ S * w[:, None]
        r = (arr["d"] - _oracle_model(arr, theta, n_star)) * w
        phi = np.linalg.lstsq(M, r, rcond=None)[0]
        theta = theta + S @ phi
    cov = S @ np.linalg.inv(M.T @ M) @ S.T
    return theta, cov


def test_oracle_finite_difference_design_and_substituted_gauge():
    """A 19-dwell-per-orientation visit with heteroscedastic noise: the module (one linear
    step, and the whole fit through the tables) against an independent solution.  Measured:
    offsets agree to 6e-11 (linear step) and 1.6e-10 (converged) of the largest offset, i.e.
    ~2e-5 µas, the float64 rounding of the delays; polynomials to 6e-11; formal errors to
    1e-12 relative."""
    g = np.random.default_rng(7)
    ct, ca = field_catalogs(g, 4.0, -0.7)
    obs = visit_schedule(ca, 1.1 * YEAR_S, 0.4, n_dwells=19)
    sched = {"catalog_true": ct, "catalog_apriori": ca, "obs_apriori": obs,
             "obs_true": obs.copy(), "meta": {"t_ref_s": T_REF_S}}  # fmt: skip
    sigma = 20e-12 * g.uniform(0.5, 2.0, len(obs))
    delays = make_delays(obs, ct, sigma_m=sigma, noise=sigma * g.standard_normal(len(obs)))
    arr = visit_arrays(sched, delays)
    n_star = 5
    # One linear step from zero offsets: solve_visit with analytic partials vs the oracle.
    theta1, cov1 = _oracle_fit(arr, n_star, n_iter=1)
    zero = np.zeros((len(arr["d"]), 2))
    dd, a_xi, a_eta = model_offsets(arr["u_ap"], arr["B"], arr["p"][arr["star"]],
                                    arr["q"][arr["star"]], zero)  # fmt: skip
    y = arr["d"] - np.sum(arr["B"] * arr["u_ap"], 1) - dd
    step = solve_visit(y, arr["sigma"], a_xi, a_eta, arr["star"], arr["orient"], arr["x"],
                       n_star, 2, 2, arr["is_ref"])  # fmt: skip
    off1 = theta1[: 2 * n_star].reshape(n_star, 2)
    assert np.abs(step.offsets_rad - off1).max() < 1e-9 * np.abs(off1).max()
    np.testing.assert_allclose(step.poly_m, theta1[2 * n_star :].reshape(2, 3), rtol=1e-9,
                               atol=1e-9 * np.abs(theta1[2 * n_star :]).max())  # fmt: skip
    np.testing.assert_allclose(np.sqrt(np.diag(step.cov)), np.sqrt(np.diag(cov1)), rtol=1e-6)
    assert step.dof == len(y) - 16 + 2
    # The converged fit through the tables against the oracle's Gauss–Newton.
    theta, cov = _oracle_fit(arr, n_star)
    st = fit_narrow_angle(delays, sched).stars.sort_values("star_role")
    est = st[["xi_uas", "eta_uas"]].to_numpy() * UAS_RAD
    off = theta[: 2 * n_star].reshape(n_star, 2)
    assert np.abs(est - off).max() < 1e-9 * np.abs(off).max()
    sig = np.sqrt(np.diag(cov)[: 2 * n_star]).reshape(n_star, 2)
    np.testing.assert_allclose(st[["sigma_xi_uas", "sigma_eta_uas"]].to_numpy() * UAS_RAD, sig,
                               rtol=1e-6)  # fmt: skip


# ----------------------------------------------------------------------------- 3. Monte Carlo
def test_formal_covariance_matches_monte_carlo():
    """2000 realisations of heteroscedastic white noise (σ_k = 10 pm × U(0.5, 3), known) on one
    design.  The sample variance of n draws has a relative standard error √(2/(n−1)) = 3.2 %:
    each variance must match its formal value within 4 SE (12.6 %), the correlation within
    4 (1 − ρ²)/√(n−1); mean χ²/dof must be 1 within 4 √(2/dof)/√n.  Measured: sample/formal
    variance 0.940 (ξ) and 0.936 (η), i.e. −1.9 and −2.0 SE; correlation −0.154 against
    −0.170 (tolerance 0.087); mean χ²/dof 0.9990 (dof 56, SE 0.0042).  As the estimator is
    linear, its exact covariance G Σ Gᵀ (G from unit-vector solves) is checked against the
    formal one too: equal to 1e-12 (and 4e6 draws through G gave 0.9998 and 0.9991)."""
    g = np.random.default_rng(3)
    sched, delays = make_case(seed=3, ap_pm=0.0, ap_plx=0.0)
    delays["sigma_m"] = 10e-12 * g.uniform(0.5, 3.0, len(delays))
    arr = visit_arrays(sched, delays)
    _, a_xi, a_eta = model_offsets(arr["u_ap"], arr["B"], arr["p"][arr["star"]],
                                   arr["q"][arr["star"]], arr["truth"][arr["star"]])  # fmt: skip
    args = (a_xi, a_eta, arr["star"], arr["orient"], arr["x"], 5, 2, 2, arr["is_ref"])
    n = 2000
    est = np.empty((n, 2))
    chi2_red = np.empty(n)
    for i in range(n):
        f = solve_visit(arr["sigma"] * g.standard_normal(len(a_xi)), arr["sigma"], *args)
        est[i] = f.offsets_rad[0]
        chi2_red[i] = f.chi2 / f.dof
    formal = f.cov[:2, :2]
    G = np.stack([solve_visit(e, arr["sigma"], *args).offsets_rad[0] for e in np.eye(len(a_xi))])
    np.testing.assert_allclose(G.T @ (arr["sigma"][:, None] ** 2 * G), formal, rtol=1e-10)
    sample = np.cov(est.T)
    se = np.sqrt(2.0 / (n - 1))
    np.testing.assert_allclose(np.diag(sample) / np.diag(formal), 1.0, atol=4 * se)
    rho_f = formal[0, 1] / np.sqrt(formal[0, 0] * formal[1, 1])
    rho_s = sample[0, 1] / np.sqrt(sample[0, 0] * sample[1, 1])
    assert abs(rho_s - rho_f) < 4 * (1 - rho_f**2) / np.sqrt(n - 1)
    assert abs(chi2_red.mean() - 1.0) < 4 * np.sqrt(2.0 / f.dof) / np.sqrt(n)
    # The pipeline's formal errors (design at its own estimate) are this design's.
    v = fit_narrow_angle(delays, sched).visits.iloc[0]
    np.testing.assert_allclose([v["sigma_xi_uas"], v["sigma_eta_uas"]],
                               np.sqrt(np.diag(formal)) / UAS_RAD, rtol=1e-8)  # fmt: skip


def test_actual_errors_over_visits_match_formal_errors():
    """60 visits of different fields and epochs through the whole pipeline, noise 30 pm × U(0.5,
    2) and a-priori position errors only: RMS(err/σ) per axis and pooled is 1 within 4 SE
    (1/√(2n) of n values), mean χ²/dof within 4 √(2/dof)/√60.  Measured: actual/formal 0.923
    ± 0.084 (ξ), 0.924 ± 0.084 (η), 0.924 ± 0.060 pooled; mean χ²/dof 1.041 (SE 0.024); RMS
    error 0.208 µas for a mean formal error of 0.225 µas."""
    n_vis = 60
    g = np.random.default_rng(5)
    sched, delays = make_case(seed=5, n_visits=n_vis, ap_pm=0.0, ap_plx=0.0)
    sigma = 30e-12 * g.uniform(0.5, 2.0, len(delays))
    delays["sigma_m"] = sigma
    delays["delay_m"] += sigma * g.standard_normal(len(delays))
    sol = fit_narrow_angle(delays, sched)
    s, vis = sol.summary, sol.visits
    assert s["n_visits"] == s["n_visits_solved"] == n_vis and (vis["status"] == "ok").all()
    for key, n in (("xi", n_vis), ("eta", n_vis), ("pooled", 2 * n_vis)):
        value = s[f"actual_over_formal_{key}"]
        assert s[f"actual_over_formal_{key}_unc"] == pytest.approx(value / np.sqrt(2 * n))
        assert abs(value - 1.0) < 4 / np.sqrt(2 * n), key
    dof = vis["dof"].to_numpy()
    assert (dof == 70 - 16 + 2).all()
    assert abs(s["chi2_reduced_mean"] - 1.0) < 4 * np.sqrt(2.0 / dof[0]) / np.sqrt(n_vis)
    # The summary is the visit table's.
    err = vis[["err_xi_uas", "err_eta_uas"]].to_numpy()
    assert s["rms_err_xi_uas"] == pytest.approx(np.sqrt(np.mean(err[:, 0] ** 2)))
    assert s["rms_err_uas"] == pytest.approx(np.sqrt(np.mean(err**2)))
    assert s["rms_err_uas_unc"] == pytest.approx(s["rms_err_uas"] / np.sqrt(4 * n_vis))
    assert s["mean_sigma_eta_uas"] == pytest.approx(vis["sigma_eta_uas"].mean())
    assert s["n_obs"] == len(delays) and s["n_excluded"] == 0


# ----------------------------------------------------------------------------- 4. the gauge
def _noisy_case(seed=2, lat0=0.5):
    g = np.random.default_rng(seed)
    sched, delays = make_case(seed=seed, lat0=lat0, ap_pm=0.0, ap_plx=0.0)
    noise = 20e-12 * g.standard_normal(len(delays))
    delays["sigma_m"] = 20e-12
    delays["delay_m"] += noise
    return sched, delays, noise


def test_gauge_holds_for_estimates_truth_and_covariance():
    sched, delays, _ = _noisy_case()
    sol = fit_narrow_angle(delays, sched)
    st = sol.stars
    refs = st["star_role"] > 0
    for col in ("xi_uas", "eta_uas", "true_rel_xi_uas", "true_rel_eta_uas"):
        assert abs(st.loc[refs, col].sum()) < 1e-9, col  # the offsets are ~1e5 µas
        assert np.abs(st[col]).max() > 1e3
    cov = sol.fits[0].cov
    for axis in (0, 1):
        rows = 2 * np.flatnonzero(refs.to_numpy()) + axis
        assert np.abs(cov[rows].sum(axis=0)).max() < 1e-12 * np.abs(cov).max()


def test_truth_in_the_gauge_differs_from_the_raw_truth_by_delay_constants():
    """The truth in the solution's gauge (``true_rel``) and the raw truth p̂·(u_true − u_ap)
    predict delays that differ by one constant per orientation (the gauge's null space), so no
    measurement can tell them apart.  The first-order relative truth ξ_T − mean_refs ξ
    differs from it by (−68.1, −12.5) µas in this field (β = 0.5 rad; over 40 random fields
    with 0.1″ a-priori errors: RMS 38 µas, largest 186 µas), against formal errors of ~0.1
    µas: why the actual error is taken against ``true_rel``."""
    sched, delays, _ = _noisy_case()
    sol = fit_narrow_angle(delays, sched)
    st = sol.stars.sort_values("star_role")
    arr = visit_arrays(sched, delays)
    rel = st[["true_rel_xi_uas", "true_rel_eta_uas"]].to_numpy() * UAS_RAD
    np.testing.assert_allclose(arr["truth"], st[["true_xi_uas", "true_eta_uas"]] * UAS_RAD,
                               rtol=1e-12, atol=1e-22)  # fmt: skip
    p_k, q_k = arr["p"][arr["star"]], arr["q"][arr["star"]]
    d_rel = model_offsets(arr["u_ap"], arr["B"], p_k, q_k, rel[arr["star"]])[0]
    d_raw = model_offsets(arr["u_ap"], arr["B"], p_k, q_k, arr["truth"][arr["star"]])[0]
    for o in (0, 1):
        diff = (d_rel - d_raw)[arr["orient"] == o]
        assert abs(diff.mean()) > 1e-8  # micrometres: the references' mean a-priori error
        assert diff.std() < 1e-15
    v = sol.visits.iloc[0]
    gap = np.array([v["true_meanref_xi_uas"] - v["true_xi_uas"],
                    v["true_meanref_eta_uas"] - v["true_eta_uas"]])  # fmt: skip
    assert 1.0 < np.abs(gap).max() < 100.0


def _shift_catalog(cat, d_xi_rad, d_eta_rad):
    """Every star moved by the same (Δξ, Δη) along its own local east and north at t_ref."""
    params = catalog_params(cat)
    u = unit_vector(params[:, 0], params[:, 1])
    p, q = east_north(params[:, 0], params[:, 1])
    v = u + d_xi_rad * p + d_eta_rad * q
    lon, lat = _lonlat(v / np.linalg.norm(v, axis=1, keepdims=True))
    return cat.assign(lon_rad=lon, lat_rad=lat)


def test_common_shift_of_all_true_stars_leaves_the_error_unchanged():
    """All true stars moved by (50, −30) mas along their own east/north at t_ref.  The
    first-order relative truth ξ_T − mean_refs ξ does not change (measured 1.1e-3 µas: the
    local frames turn with the proper motions between t_ref and t_vm), and the actual error
    does not change (measured 7e-6 µas; it is ~0.1 µas).  The estimate itself moves, by
    (−19.1, −35.2) µas, 6e-4 of the shift — what the gauge's null space departs from a
    uniform shift — and so does the truth in the gauge, by the same amount."""
    sched, delays, noise = _noisy_case()
    shifted = dict(sched, catalog_true=_shift_catalog(sched["catalog_true"], 50 * MAS_RAD,
                                                      -30 * MAS_RAD))  # fmt: skip
    delays2 = make_delays(shifted["obs_apriori"], shifted["catalog_true"], noise=noise)
    delays2["sigma_m"] = 20e-12
    a = fit_narrow_angle(delays, sched).visits.iloc[0]
    b = fit_narrow_angle(delays2, shifted).visits.iloc[0]
    moved = []
    for ax in ("xi", "eta"):
        assert abs(b[f"true_meanref_{ax}_uas"] - a[f"true_meanref_{ax}_uas"]) < 1e-2
        assert abs(b[f"err_{ax}_uas"] - a[f"err_{ax}_uas"]) < 1e-4
        moved.append(b[f"{ax}_uas"] - a[f"{ax}_uas"])
        assert moved[-1] == pytest.approx(b[f"true_{ax}_uas"] - a[f"true_{ax}_uas"], abs=1e-4)
    assert 1.0 < np.abs(moved).max() < 1e-3 * 58e3  # the shift is 58 mas
    assert max(abs(a["err_xi_uas"]), abs(a["err_eta_uas"])) > 1e-2  # the noise is there


def test_a_constant_delay_per_orientation_changes_only_the_constants():
    sched, delays, _ = _noisy_case()
    obs = sched["obs_apriori"].set_index("obs_id").loc[delays["obs_id"]]
    c = np.array([1e-6, -2e-6])
    delays2 = delays.assign(delay_m=delays["delay_m"] + c[obs["orientation"].to_numpy()])
    a, b = fit_narrow_angle(delays, sched), fit_narrow_angle(delays2, sched)
    cols = ["xi_uas", "eta_uas", "sigma_xi_uas", "sigma_eta_uas"]
    np.testing.assert_allclose(b.stars[cols], a.stars[cols], rtol=0, atol=1e-6)
    dp = b.fits[0].poly_m - a.fits[0].poly_m
    np.testing.assert_allclose(dp[:, 0], c, rtol=0, atol=1e-15)
    np.testing.assert_allclose(dp[:, 1:], 0.0, atol=1e-15)


# ----------------------------------------------------------------------------- 5. exclusions
def test_excluded_rows_are_counted_and_left_out():
    """Lock loss (bit 0), NaN and zero σ, NaN delay: left out and counted, the fit equal to the
    fit without those rows; a closure flag (bit 1) alone is not an exclusion here."""
    sched, delays, _ = _noisy_case()
    bad = delays.copy()
    rows = [10, 20, 30, 40]  # interior dwells: the time scaling h_o does not change
    bad.loc[rows[0], ["flags", "delay_m"]] = [1, 1e3]
    bad.loc[rows[1], "sigma_m"] = np.nan
    bad.loc[rows[2], "sigma_m"] = 0.0
    bad.loc[rows[3], "delay_m"] = np.nan
    bad.loc[50, "flags"] = 2
    a = fit_narrow_angle(bad, sched)
    b = fit_narrow_angle(delays.drop(index=rows), sched)
    va, vb = a.visits.iloc[0], b.visits.iloc[0]
    assert va["status"] == "ok" and va["n_excluded"] == 4 and vb["n_excluded"] == 0
    assert va["n_obs"] == vb["n_obs"] == len(delays) - 4
    assert a.summary["n_excluded"] == 4 and a.summary["n_obs"] == len(delays) - 4
    cols = ["xi_uas", "eta_uas", "sigma_xi_uas", "sigma_eta_uas", "n_obs"]
    pd.testing.assert_frame_equal(a.stars[cols], b.stars[cols], rtol=1e-12)


def test_unsolvable_visits_get_a_status_and_nans():
    sched, delays = make_case(seed=4, n_visits=3)
    obs = sched["obs_apriori"]
    # Visit 1: every dwell of reference 2 in orientation 1 lost; visit 2: a single dwell of
    # each star per orientation (10 observations for 16 parameters).
    lost = (obs["visit_id"] == 1) & (obs["orientation"] == 1) & (obs["star_role"] == 2)
    delays.loc[lost.to_numpy(), "flags"] = 1
    keep = ~((obs["visit_id"] == 2) & obs.duplicated(["visit_id", "orientation", "star_role"]))
    delays = delays[keep.to_numpy()].reset_index(drop=True)
    sol = fit_narrow_angle(delays, sched)
    v = sol.visits.set_index("visit_id")
    assert list(v["status"]) == ["ok", "missing_star", "too_few_obs"]
    assert "star_role 2" in v.loc[1, "message"] and "orientation 1" in v.loc[1, "message"]
    assert v.loc[1, "n_excluded"] == lost.sum() and v.loc[2, "n_obs"] == 10
    for vid in (1, 2):
        for col in ("xi_uas", "sigma_eta_uas", "err_xi_uas", "chi2", "true_xi_uas"):
            assert np.isnan(v.loc[vid, col]), (vid, col)
        st = sol.stars[sol.stars["visit_id"] == vid]
        assert len(st) == 5 and st["xi_uas"].isna().all() and st["true_xi_uas"].notna().all()
        assert sol.fits[vid] is None
    s = sol.summary
    assert s["n_visits"] == 3 and s["n_visits_solved"] == 1
    assert s["status_counts"] == {"ok": 1, "missing_star": 1, "too_few_obs": 1}
    assert s["rms_err_xi_uas"] == pytest.approx(abs(v.loc[0, "err_xi_uas"]))


def test_bad_inputs_are_refused():
    sched, delays = make_case(seed=1)
    with pytest.raises(ValueError, match="order"):
        fit_narrow_angle(delays, sched, order=-1)
    with pytest.raises(ValueError, match="visit_id"):
        fit_narrow_angle(delays, dict(sched, obs_apriori=sched["obs_apriori"].drop(
            columns="visit_id")))  # fmt: skip
    with pytest.raises(ValueError, match="duplicate obs_id"):
        fit_narrow_angle(pd.concat([delays, delays.iloc[:1]]), sched)
    with pytest.raises(ValueError, match="not in the schedule"):
        fit_narrow_angle(delays.assign(obs_id=delays["obs_id"] + 1000), sched)
    with pytest.raises(ValueError, match="catalog_true lacks star id"):
        fit_narrow_angle(delays, dict(sched, catalog_true=sched["catalog_true"].iloc[1:]))


# ----------------------------------------------------------------------------- the driver
def test_run_narrow_fit_writes_tables_and_summary_with_provenance(tmp_path):
    sched, delays = make_case(seed=6, n_visits=2)
    delays.loc[3, "flags"] = 1
    sdir, dpath = write_inputs(tmp_path, sched, delays)
    out = tmp_path / "narrow"
    summary = run_narrow_fit(dpath, sdir, out)
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    assert summary["n_visits_solved"] == 2 and summary["n_excluded"] == 1
    assert summary["order"] == ORDER_DEFAULT and summary["schedule_sha256"]
    ref = fit_narrow_angle(delays, sched)
    pd.testing.assert_frame_equal(read_parquet(out / "visits.parquet"), ref.visits)
    pd.testing.assert_frame_equal(read_parquet(out / "stars.parquet"), ref.stars)
    for name in ("visits", "stars"):
        meta = read_provenance(out / f"{name}.parquet")
        assert meta["stage"] == "narrowfit" and meta["order"] == ORDER_DEFAULT
        assert meta["table"] == name and meta["t_ref_s"] == T_REF_S
        assert meta["delays_provenance"]["stage"] == "fullsim"
        assert meta["schedule_provenance"]["stage"] == "schedule"
    # An earlier result is not replaced unless asked.
    with pytest.raises(FileExistsError, match="summary.json"):
        run_narrow_fit(dpath, sdir, out, order=1)
    assert json.loads((out / "summary.json").read_text())["order"] == ORDER_DEFAULT
    assert run_narrow_fit(dpath, sdir, out, order=1, overwrite=True)["order"] == 1
    assert read_provenance(out / "visits.parquet")["order"] == 1


@pytest.mark.parametrize("order", [7, -1])
def test_run_narrow_fit_refuses_an_order_outside_0_to_6(tmp_path, order):
    with pytest.raises(ValueError, match=r"order = .*0\.\.6"):
        run_narrow_fit(tmp_path / "none.parquet", tmp_path / "none", tmp_path / "out", order=order)
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- 6. rotations
YAW_RAD = np.array([2e-6, -1.5e-6])  # planted yaw per orientation


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotation_constraints(arr, n_orient=2):
    """The rotation gauge written out here: for orientation o and reference s, the row
    (y_s − ȳ) (x̂_o·p̂_s, x̂_o·q̂_s) with x̂_o the mean baseline's direction, ŷ_o = ĉ_o × x̂_o,
    y_s = ŷ_o·u_ap,s(t_vm); returns ``[n_orient, n_star, 2]`` (zero for the target)."""
    n_star = len(arr["is_ref"])
    g = np.zeros((n_orient, n_star, 2))
    refs = arr["is_ref"]
    for o in range(n_orient):
        m = arr["orient"] == o
        xh = _unit(arr["B"][m].mean(0))
        yh = _unit(np.cross(_unit(arr["c"][m].mean(0)), xh))
        y = arr["u_vm"] @ yh
        dev = (y - y[refs].mean()) * refs
        g[o] = dev[:, None] * np.stack([arr["p"] @ xh, arr["q"] @ xh], 1)
    return g


def _yaw_case(seed=1, **kw):
    sched, _ = make_case(seed=seed, ap_pm=0.0, ap_plx=0.0, **kw)
    return sched, make_delays(sched["obs_apriori"], sched["catalog_true"], yaw_rad=YAW_RAD)


def test_rotation_partial_is_the_derivative_of_the_exact_rotated_model():
    """∂/∂θ [(R(ĉ, θ) B)·u] = (ĉ × R B)·u = |B| ŷ·u at θ = 0 (ŷ = ĉ × x̂: a positive yaw adds
    +|B| θ (ŷ·u)), at θ = 0 and 70 µrad, checked by a five-point difference (step 1e-4 rad) of
    scipy's rotation (measured: 4e-11 relative); the module's Rodrigues rotation equals
    scipy's to 2e-15 m."""
    g = np.random.default_rng(11)
    c = _unit(g.normal(size=(6, 3)))
    B = 10.0 * _unit(np.cross(c, g.normal(size=(6, 3))))
    u = _unit(c + 0.02 * g.normal(size=(6, 3)))
    for theta0 in (0.0, 7e-5):

        def d(th, theta0=theta0):
            return np.sum(Rotation.from_rotvec(c * (theta0 + th)).apply(B) * u, 1)

        fd = (8 * (d(1e-4) - d(-1e-4)) - (d(2e-4) - d(-2e-4))) / 12e-4
        B_rot, dB = rotate_baseline(B, c, np.full(6, theta0))
        np.testing.assert_allclose(B_rot, Rotation.from_rotvec(c * theta0).apply(B), atol=1e-15)
        np.testing.assert_allclose(dB, B_rot - B, atol=1e-15)
        np.testing.assert_allclose(np.sum(np.cross(c, B_rot) * u, 1), fd, rtol=1e-9)
    yh = np.cross(c, B / 10.0)
    np.testing.assert_allclose(np.sum(np.cross(c, B) * u, 1), 10.0 * np.sum(yh * u, 1))


def test_planted_yaw_is_recovered_with_rotations_and_biases_the_fit_without():
    """Noiseless delays of the exact model with a planted yaw (2, −1.5) µrad, applied as an
    exact rotation of B about the boresight, a planted polynomial and a-priori positions off by
    0.1″.  Without rotations the offsets absorb the yaw: the target is wrong by (−278, +834)
    µas, other stars by up to 5.6 mas, with χ² still 1e-7 (dof 56).  With them, the fitted
    θ_o minus the truth fit's θ_o (the gauge moves (73, 40) µrad, the references' a-priori
    frame, into the truth's θ) is the planted yaw within 3.1e-12 rad, the polynomials differ by
    the planted one within 5e-12 m, the residuals are 4e-16 m RMS.  What is left is second
    order, the yaw times the a-priori errors: the model's per-orientation rotations are no
    group (two shears compose into a shear and a scale along the baselines), so the truth in
    the gauge moves by θ × offset ≈ 2e-6 × 0.1″: measured target error (−0.0008, −0.027) µas,
    stars ≤ 0.18 µas, linear in the yaw (half the yaw: half the error, to 0.06 %) and in the
    a-priori errors (at 2 mas: target (−1.8e-5, −5.3e-4) µas, below 1e-3 µas)."""
    sched, delays = _yaw_case()
    bad = fit_narrow_angle(delays, sched).visits.iloc[0]
    assert min(abs(bad["err_xi_uas"]), abs(bad["err_eta_uas"])) > 100.0
    assert bad["chi2"] < 1e-4  # the data cannot tell: the offsets absorb the yaw exactly
    sol = fit_narrow_angle(delays, sched, rotation=True)
    v = sol.visits.iloc[0]
    assert v["status"] == "ok" and v["dof"] == 70 - 18 + 4 == bad["dof"]
    err = np.array([v["err_xi_uas"], v["err_eta_uas"]])
    assert np.abs(err).max() < 0.05
    assert np.abs(sol.stars[["err_xi_uas", "err_eta_uas"]].to_numpy()).max() < 0.3
    fit, fit_t = sol.fits[0], sol.truth_fits[0]
    assert np.abs(fit_t.rotation_rad).min() > 1e-5  # the gauge's rotation of the truth
    np.testing.assert_allclose(fit.rotation_rad - fit_t.rotation_rad, YAW_RAD, rtol=0, atol=1e-11)
    np.testing.assert_allclose(fit.poly_m - fit_t.poly_m, POLY_M, rtol=0, atol=2e-11)
    assert np.sqrt(np.mean(fit.resid_m**2)) < 1e-14
    # The remainder is bilinear in the yaw and the a-priori errors.
    half = make_delays(sched["obs_apriori"], sched["catalog_true"], yaw_rad=YAW_RAD / 2)
    v2 = fit_narrow_angle(half, sched, rotation=True).visits.iloc[0]
    np.testing.assert_allclose([v2["err_xi_uas"], v2["err_eta_uas"]], err / 2, rtol=0.005)
    sched_s, delays_s = _yaw_case(ap_pos_arcsec=0.002)
    vs = fit_narrow_angle(delays_s, sched_s, rotation=True).visits.iloc[0]
    assert max(abs(vs["err_xi_uas"]), abs(vs["err_eta_uas"])) < 1e-3


def _oracle_model_rot(arr, theta, n_star):
    """The full nonlinear model with rotations, plainly: (R(ĉ, θ_o) B)·normalise(u_ap + ξp̂ +
    ηq̂) + c_o(x), R from scipy's rotation vectors, parameters ordered as the module's."""
    off = theta[: 2 * n_star].reshape(n_star, 2)[arr["star"]]
    poly = theta[2 * n_star : 2 * n_star + 6].reshape(2, -1)[arr["orient"]]
    rot = theta[2 * n_star + 6 :][arr["orient"]]
    B = Rotation.from_rotvec(arr["c"] * rot[:, None]).apply(np.array(arr["B"]))
    v = arr["u_ap"] + off[:, :1] * arr["p"][arr["star"]] + off[:, 1:] * arr["q"][arr["star"]]
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    return np.sum(B * u, 1) + np.sum(poly * arr["x"][:, None] ** np.arange(3), 1)


def _oracle_fit_rot(arr, n_star, n_iter=6):
    """Gauss–Newton with a finite-difference design (five-point stencil; steps 1e-4 rad for
    offsets and rotations, 1e-2 m for polynomials), the four gauge constraints by substitution
    (the last two references' ξ, η solved from the others: δ_e = −C_e⁻¹ C_k δ_k), and
    numpy.linalg.lstsq; returns θ and its covariance."""
    n_par = 2 * n_star + 8
    refs = np.flatnonzero(arr["is_ref"])
    C = np.zeros((4, n_par))
    C[0, 2 * refs] = C[1, 2 * refs + 1] = 1.0
    C[2:, : 2 * n_star] = rotation_constraints(arr).reshape(2, -1)
    elim = [2 * refs[-2], 2 * refs[-2] + 1, 2 * refs[-1], 2 * refs[-1] + 1]
    keep = [i for i in range(n_par) if i not in elim]
    S = np.zeros((n_par, n_par - 4))
    S[keep, np.arange(n_par - 4)] = 1.0
    S[elim] = -np.linalg.solve(C[:, elim], C[:, keep])
    theta = np.zeros(n_par)
    w = 1.0 / arr["sigma"]
    for _ in range(n_iter):
        A = np.empty((len(w), n_par))
        for i in range(n_par):
            e = np.zeros(n_par)
            e[i] = 1e-2 if 2 * n_star <= i < 2 * n_star + 6 else 1e-4
            f = [_oracle_model_rot(arr, theta + k * e, n_star) for k in (-2, -1, 1, 2)]
            A[:, i] = (8 * (f[2] - f[1]) - (f[3] - f[0])) / (12 * e[i])
        M = A @ S * w[:, None]
        r = (arr["d"] - _oracle_model_rot(arr, theta, n_star)) * w
        theta = theta + S @ np.linalg.lstsq(M, r, rcond=None)[0]
    return theta, S @ np.linalg.inv(M.T @ M) @ S.T


def test_oracle_with_rotations():
    """The oracle of section 2 with the rotation columns and the four-constraint gauge: a
    19-dwell-per-orientation visit, heteroscedastic noise and a planted yaw.  Measured (module
    against oracle): offsets to 5e-11 of the largest (linear step) and 8e-11 (converged),
    rotations (−33, −21) µrad to 1e-10 relative, formal errors of all parameters to 3e-11."""
    g = np.random.default_rng(7)
    ct, ca = field_catalogs(g, 4.0, -0.7)
    obs = visit_schedule(ca, 1.1 * YEAR_S, 0.4, n_dwells=19)
    sched = {"catalog_true": ct, "catalog_apriori": ca, "obs_apriori": obs,
             "obs_true": obs.copy(), "meta": {"t_ref_s": T_REF_S}}  # fmt: skip
    sigma = 20e-12 * g.uniform(0.5, 2.0, len(obs))
    delays = make_delays(obs, ct, sigma_m=sigma, noise=sigma * g.standard_normal(len(obs)),
                         yaw_rad=YAW_RAD)  # fmt: skip
    arr = visit_arrays(sched, delays)
    n_star = 5
    theta1, cov1 = _oracle_fit_rot(arr, n_star, n_iter=1)
    zero = np.zeros((len(arr["d"]), 2))
    dd, a_xi, a_eta = model_offsets(arr["u_ap"], arr["B"], arr["p"][arr["star"]],
                                    arr["q"][arr["star"]], zero)  # fmt: skip
    a_rot = np.sum(np.cross(arr["c"], arr["B"]) * arr["u_ap"], 1)
    y = arr["d"] - np.sum(arr["B"] * arr["u_ap"], 1) - dd
    step = solve_visit(y, arr["sigma"], a_xi, a_eta, arr["star"], arr["orient"], arr["x"],
                       n_star, 2, 2, arr["is_ref"], a_rot_m=a_rot,
                       rot_gauge=rotation_constraints(arr))  # fmt: skip
    off1 = theta1[: 2 * n_star].reshape(n_star, 2)
    assert np.abs(step.offsets_rad - off1).max() < 1e-9 * np.abs(off1).max()
    np.testing.assert_allclose(step.rotation_rad, theta1[-2:], rtol=1e-9)
    np.testing.assert_allclose(np.sqrt(np.diag(step.cov)), np.sqrt(np.diag(cov1)), rtol=1e-6)
    assert step.dof == len(y) - 18 + 4
    theta, cov = _oracle_fit_rot(arr, n_star)
    sol = fit_narrow_angle(delays, sched, rotation=True)
    st = sol.stars.sort_values("star_role")
    est = st[["xi_uas", "eta_uas"]].to_numpy() * UAS_RAD
    off = theta[: 2 * n_star].reshape(n_star, 2)
    assert np.abs(est - off).max() < 1e-9 * np.abs(off).max()
    np.testing.assert_allclose(sol.fits[0].rotation_rad, theta[-2:], rtol=1e-9)
    sig = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(st[["sigma_xi_uas", "sigma_eta_uas"]].to_numpy().ravel()
                               * UAS_RAD, sig[: 2 * n_star], rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(np.sqrt(np.diag(sol.fits[0].cov)), sig, rtol=1e-6)


def test_formal_covariance_with_rotations_matches_monte_carlo():
    """Section 3's Monte Carlo with the rotation columns ((ĉ × B)·u_ap, written out here) and
    the four-constraint gauge: 2000 realisations of heteroscedastic white noise; variances
    within 4 SE (SE √(2/(n−1)) = 3.2 %), the correlation within 4 (1 − ρ²)/√(n−1), mean
    χ²/dof 1 within 4 √(2/dof)/√n with dof = 70 − 18 + 4 = 56 (that of the model without
    rotations).  Measured: sample/formal variance 0.933 (ξ) and 0.946 (η), i.e. −2.1 and −1.7
    SE (the noise draws of section 3, which gave 0.940 and 0.936 there), correlation −0.174
    against −0.200 (tolerance 0.086), mean χ²/dof 0.9990 (SE 0.0042); G Σ Gᵀ equals the
    formal covariance to 4e-16.  Formal errors (0.0960, 0.1252) µas against (0.0983, 0.1230)
    without rotations: the gauge differs, the precision hardly; the pipeline's, at its own
    estimate, agree to 1.5e-5."""
    g = np.random.default_rng(3)
    sched, delays = make_case(seed=3, ap_pm=0.0, ap_plx=0.0)
    delays["sigma_m"] = 10e-12 * g.uniform(0.5, 3.0, len(delays))
    arr = visit_arrays(sched, delays)
    _, a_xi, a_eta = model_offsets(arr["u_ap"], arr["B"], arr["p"][arr["star"]],
                                   arr["q"][arr["star"]], arr["truth"][arr["star"]])  # fmt: skip
    args = (a_xi, a_eta, arr["star"], arr["orient"], arr["x"], 5, 2, 2, arr["is_ref"])
    rot = {"a_rot_m": np.sum(np.cross(arr["c"], arr["B"]) * arr["u_ap"], 1),
           "rot_gauge": rotation_constraints(arr)}  # fmt: skip
    n = 2000
    est = np.empty((n, 2))
    chi2_red = np.empty(n)
    for i in range(n):
        f = solve_visit(arr["sigma"] * g.standard_normal(len(a_xi)), arr["sigma"], *args, **rot)
        est[i] = f.offsets_rad[0]
        chi2_red[i] = f.chi2 / f.dof
    assert f.dof == 70 - 18 + 4
    formal = f.cov[:2, :2]
    G = np.stack([solve_visit(e, arr["sigma"], *args, **rot).offsets_rad[0]
                  for e in np.eye(len(a_xi))])  # fmt: skip
    np.testing.assert_allclose(G.T @ (arr["sigma"][:, None] ** 2 * G), formal, rtol=1e-10)
    sample = np.cov(est.T)
    se = np.sqrt(2.0 / (n - 1))
    np.testing.assert_allclose(np.diag(sample) / np.diag(formal), 1.0, atol=4 * se)
    rho_f = formal[0, 1] / np.sqrt(formal[0, 0] * formal[1, 1])
    rho_s = sample[0, 1] / np.sqrt(sample[0, 0] * sample[1, 1])
    assert abs(rho_s - rho_f) < 4 * (1 - rho_f**2) / np.sqrt(n - 1)
    assert abs(chi2_red.mean() - 1.0) < 4 * np.sqrt(2.0 / f.dof) / np.sqrt(n)
    # The pipeline's formal errors: this design, up to its estimate's rotations (~50 µrad).
    v = fit_narrow_angle(delays, sched, rotation=True).visits.iloc[0]
    np.testing.assert_allclose([v["sigma_xi_uas"], v["sigma_eta_uas"]],
                               np.sqrt(np.diag(formal)) / UAS_RAD, rtol=1e-4)  # fmt: skip


def test_actual_errors_with_planted_yaws_match_formal_errors_only_with_rotations():
    """Section 3's 60 visits (noise 30 pm × U(0.5, 2)), each orientation with a yaw drawn
    N(0, 2 µrad) — a constant attitude error per orientation.  With rotations, RMS(err/σ)
    pooled is 1 within 4 SE and mean χ²/dof 1 within 4 SE; without, the same χ² (to 3e-6 of
    it: the yaw is invisible in the residuals) but errors of 0.4 mas.  Measured: actual/formal
    0.930 ± 0.060 pooled with rotations (RMS error 0.208 µas, mean formal 0.227 µas), 1778
    without (RMS error 392 µas); mean χ²/dof 1.019 both."""
    n_vis = 60
    g = np.random.default_rng(5)
    sched, _ = make_case(seed=5, n_visits=n_vis, ap_pm=0.0, ap_plx=0.0)
    obs = sched["obs_apriori"]
    yaw = g.normal(0.0, 2e-6, (n_vis, 2))
    parts = [make_delays(obs[obs["visit_id"] == k].reset_index(drop=True),
                         sched["catalog_true"], yaw_rad=yaw[k]) for k in range(n_vis)]  # fmt: skip
    delays = pd.concat(parts, ignore_index=True)
    sigma = 30e-12 * g.uniform(0.5, 2.0, len(delays))
    delays["sigma_m"] = sigma
    delays["delay_m"] += sigma * g.standard_normal(len(delays))
    with_rot = fit_narrow_angle(delays, sched, rotation=True)
    plain = fit_narrow_angle(delays, sched)
    s, s0 = with_rot.summary, plain.summary
    assert s["rotation"] is True and s0["rotation"] is False and s["n_visits_solved"] == n_vis
    assert abs(s["actual_over_formal_pooled"] - 1.0) < 4 / np.sqrt(2 * 2 * n_vis)
    dof = with_rot.visits["dof"].to_numpy()
    assert (dof == 70 - 18 + 4).all() and (plain.visits["dof"] == dof).all()
    assert abs(s["chi2_reduced_mean"] - 1.0) < 4 * np.sqrt(2.0 / dof[0]) / np.sqrt(n_vis)
    np.testing.assert_allclose(with_rot.visits["chi2"], plain.visits["chi2"], rtol=1e-5)
    assert s0["actual_over_formal_pooled"] > 100.0 and s0["rms_err_uas"] > 300.0


def test_rotation_option_needs_boresights_a_bool_and_two_spread_references():
    sched, delays = make_case(seed=1)
    bare = dict(sched, obs_apriori=sched["obs_apriori"].drop(columns="boresight_z"))
    assert fit_narrow_angle(delays, bare).visits["status"].eq("ok").all()  # not read
    with pytest.raises(ValueError, match="boresight_z.*rotation=True"):
        fit_narrow_angle(delays, bare, rotation=True)
    with pytest.raises(ValueError, match="rotation"):
        fit_narrow_angle(delays, sched, rotation=1)
    # One reference fixes the origin but not the orientation: singular with rotations only.
    g = np.random.default_rng(9)
    ct, ca = field_catalogs(g, 1.0, 0.3, n_ref=1)
    obs = visit_schedule(ca, 1.5 * YEAR_S, 0.2, n_dwells=21)
    one = {"catalog_true": ct, "catalog_apriori": ca, "obs_apriori": obs, "obs_true": obs,
           "meta": {"t_ref_s": T_REF_S}}  # fmt: skip
    d1 = make_delays(obs, ct)
    assert fit_narrow_angle(d1, one).visits.iloc[0]["status"] == "ok"
    v = fit_narrow_angle(d1, one, rotation=True).visits.iloc[0]
    assert v["status"] == "singular" and "rotation gauge" in v["message"]
    assert np.isnan(v["err_xi_uas"])


def test_rotation_gauge_holds_and_run_narrow_fit_records_it(tmp_path):
    sched, delays, _ = _noisy_case()
    sol = fit_narrow_angle(delays, sched, rotation=True)
    arr = visit_arrays(sched, delays)
    g = rotation_constraints(arr)
    st = sol.stars.sort_values("star_role")
    refs = st["star_role"].to_numpy() > 0
    for cols in (["xi_uas", "eta_uas"], ["true_rel_xi_uas", "true_rel_eta_uas"]):
        off = st[cols].to_numpy() * UAS_RAD
        assert np.abs(off[refs].sum(axis=0)).max() < 1e-9 * UAS_RAD
        for o in (0, 1):  # the references' along-baseline offsets have no slope across it
            assert abs(np.sum(g[o] * off)) < 1e-12 * np.abs(g[o]).sum() * np.abs(off).max()
    cov = sol.fits[0].cov
    assert cov.shape == (18, 18) and np.linalg.matrix_rank(cov, tol=1e-9 * cov.max()) == 14
    sdir, dpath = write_inputs(tmp_path, sched, delays)
    summary = run_narrow_fit(dpath, sdir, tmp_path / "rot", rotation=True)
    assert summary["rotation"] is True and summary["gauge"] == GAUGE_ROTATION
    for name in ("visits", "stars"):
        meta = read_provenance(tmp_path / "rot" / f"{name}.parquet")
        assert meta["rotation"] is True and meta["gauge"] == GAUGE_ROTATION
    pd.testing.assert_frame_equal(read_parquet(tmp_path / "rot" / "visits.parquet"), sol.visits)
    plain = run_narrow_fit(dpath, sdir, tmp_path / "plain")
    assert plain["rotation"] is False and plain["gauge"] == GAUGE
    assert read_provenance(tmp_path / "plain" / "visits.parquet")["rotation"] is False
