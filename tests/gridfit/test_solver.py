"""Grid solution (model §13) against independent references: planted truth, a dense solve of the
full normal equations, the analytic gauge modes and Monte Carlo against the formal errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fullsim.mission.schedule import make_schedule
from fullsim.mission.sky import (
    UAS_RAD,
    YEAR_S,
    catalog_params,
    east_north,
    position_partials,
    unit_vector,
)
from gridfit._threads import blas_threads
from gridfit.model import rotate_axes, rotation_angles
from gridfit.score import (
    apply_frame_rotation,
    fit_rotation_spin,
    rotation_matrix,
    score,
    star_errors,
)
from gridfit.solver import GridFitError, solve
from gridfit.synthetic import synthetic_delays
from tests.helpers import CONFIGS

SIGMA_M = 0.35e-9


def params_by_id(cat: pd.DataFrame, ids: np.ndarray) -> np.ndarray:
    return catalog_params(cat.set_index("star_id").loc[ids].reset_index())


def truth_in_apriori_gauge(sched, ids):
    """The truth turned so that it meets the no-net-rotation/spin conditions of the a-priori
    catalog (uniform weights): the mean the constrained estimator is unbiased about."""
    truth = params_by_id(sched.catalog_true, ids)
    ap = params_by_id(sched.catalog_apriori, ids)
    eps, omega = fit_rotation_spin(star_errors(ap, truth), truth)
    return apply_frame_rotation(truth, eps, omega)


# --- an independent dense reference -------------------------------------------------------


def dense_system(delays, sched, option="fixed"):
    """Whitened Jacobian of all star and tile parameters at the a-priori point, the residuals
    and the gauge constraint matrix, built directly from the model §13 model."""
    ids = np.unique(delays["star_id"])
    tiles = np.unique(delays["tile_id"])
    n_s, n_t = len(ids), len(tiles)
    s_idx = np.searchsorted(ids, delays["star_id"].to_numpy())
    t_idx = np.searchsorted(tiles, delays["tile_id"].to_numpy())
    p = params_by_id(sched.catalog_apriori, ids)
    u, J = position_partials(p[s_idx], delays["t_mid_s"].to_numpy(), sched.t_ref_s)
    B = delays[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy()
    L = np.linalg.norm(B, axis=1)
    xh = B / L[:, None]
    srow = sched.obs_apriori.set_index("obs_id").loc[delays["obs_id"].to_numpy()]
    zh = srow[["boresight_x", "boresight_y", "boresight_z"]].to_numpy()
    yh = np.cross(zh, xh)
    n_tp = 4 if option == "per_tile" else 3
    n_col = 5 * n_s + n_tp * n_t + (1 if option == "global" else 0)
    A = np.zeros((len(delays), n_col))
    rows = np.arange(len(delays))
    star_part = np.einsum("ni,nik->nk", B, J)
    star_part[:, 0] /= np.cos(p[s_idx, 1])
    for k in range(5):
        A[rows, 5 * s_idx + k] = star_part[:, k]
    base = 5 * n_s + n_tp * t_idx
    # d(B·u) for a small rotation ω of B is (ω × B)·u.
    A[rows, base + 0] = np.sum(np.cross(yh, B) * u, axis=1)
    A[rows, base + 1] = np.sum(np.cross(zh, B) * u, axis=1)
    A[rows, base + 2] = 1.0
    if option == "per_tile":
        A[rows, base + 3] = np.sum(xh * u, axis=1)
    if option == "global":
        A[rows, -1] = np.sum(xh * u, axis=1)
    r = delays["delay_m"].to_numpy() - np.sum(B * u, axis=1)
    w = 1.0 / delays["sigma_m"].to_numpy()
    # Gauge: a rotation ε moves u₀ by ε × u₀; its (east, north) components on positions, and
    # the same on proper motions for a spin.
    u0 = unit_vector(p[:, 0], p[:, 1])
    e, nrt = east_north(p[:, 0], p[:, 1])
    H = np.zeros((n_col, 6))
    for c in range(3):
        eps = np.zeros(3)
        eps[c] = 1.0
        du = np.cross(eps, u0)
        for off, col in ((0, c), (2, 3 + c)):
            H[5 * np.arange(n_s) + off, col] = np.sum(du * e, axis=1)
            H[5 * np.arange(n_s) + off + 1, col] = np.sum(du * nrt, axis=1)
    return A * w[:, None], r * w, H, ids, tiles, n_tp


def dense_kkt(Aw, rw, H):
    """Constrained least squares min |Aw x − rw| subject to Hᵀx = 0, by the null-space method
    and an SVD (backward stable, no normal equations); returns x and its covariance."""
    with blas_threads(1):  # dense LAPACK on a shared 2-core machine
        Q, _ = np.linalg.qr(H, mode="complete")
        Q2 = Q[:, H.shape[1] :]
        U, sv, Vt = np.linalg.svd(Aw @ Q2, full_matrices=False)
        y = Vt.T @ ((U.T @ rw) / sv)
        W = Q2 @ (Vt.T / sv)
        return Q2 @ y, W @ W.T


def usable(delays, n_tp):
    """Tiles with no more observations than parameters carry no star information; the solver
    leaves them out, and so does the reference."""
    counts = delays.groupby("tile_id")["obs_id"].transform("size")
    return delays[counts > n_tp].reset_index(drop=True)


@pytest.fixture(scope="module")
def dense(small):
    """Dense reference per baseline-length option (seed-11 delays), computed once."""
    cache = {}

    def get(option):
        if option not in cache:
            n_tp = 4 if option == "per_tile" else 3
            delays, _ = synthetic_delays(
                small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 11
            )
            delays = usable(delays, n_tp)
            Aw, rw, H, ids, tiles, n_tp = dense_system(delays, small, option)
            x, C = dense_kkt(Aw, rw, H)
            cache[option] = (delays, x, C, ids, tiles, n_tp)
        return cache[option]

    return get


@pytest.mark.parametrize("dissected", [False, True])
@pytest.mark.parametrize("option", ["fixed", "global", "per_tile"])
def test_reduced_solve_matches_dense_full_normal_equations(small, dense, option, dissected,
                                                           monkeypatch):  # fmt: skip
    """One step and its formal errors against the dense KKT system.  This network is too
    tightly linked (30° fields over 150 stars) for the default nested dissection to split it;
    ``dissected`` makes it (leaves of 10 stars, separators from a tenth of the way in), so
    the supernodal factor, its extend-adds and the selected inverse across supernodes are the
    ones compared."""
    import gridfit.solver as solver

    if dissected:
        monkeypatch.setattr(solver, "LEAF_STARS", 10)
        monkeypatch.setattr(solver, "SEPARATOR_BALANCE", 0.1)
    delays, x, C, ids, tiles, n_tp = dense(option)
    sol = solve(
        delays,
        small.catalog_apriori,
        small.t_ref_s,
        small.obs_apriori,
        baseline_length=option,
        max_iterations=1,
        min_obs_per_star=1,
    )
    assert len(sol.excluded_tiles) == 0
    assert (sol.condition["n_supernodes"] >= 8) == dissected
    n_s = len(ids)
    # One Gauss–Newton step from the a-priori point, in the solver's update variables.
    order = np.searchsorted(ids, sol.star_id)
    ap = params_by_id(small.catalog_apriori, sol.star_id)
    got = star_errors(sol.params, ap)
    got[:, 0] = (np.mod(sol.params[:, 0] - ap[:, 0] + np.pi, 2 * np.pi) - np.pi) * np.cos(ap[:, 1])
    want = x[: 5 * n_s].reshape(n_s, 5)[order]
    if option == "fixed":
        assert np.abs(got - want).max() < 1e-9 * np.abs(want).max()
    n_tt = n_tp * len(tiles)
    t_order = np.searchsorted(tiles, sol.tile_id)
    tw = x[5 * n_s : 5 * n_s + n_tt].reshape(len(tiles), n_tp)[t_order]
    tgot = sol.tile_params[:, :n_tp].copy()
    if n_tp == 4:
        tgot[:, 3] -= 10.0
    # Formal errors: the diagonal of the inverse of the bordered (constrained) matrix.
    sd = np.sqrt(np.diag(C))
    np.testing.assert_allclose(sol.formal_errors, sd[: 5 * n_s].reshape(n_s, 5)[order], rtol=1e-8)
    st = sd[5 * n_s : 5 * n_s + n_tt].reshape(len(tiles), n_tp)[t_order]
    np.testing.assert_allclose(sol.tile_formal_errors[:, :n_tp], st, rtol=1e-8)
    # All parameters together, each in units of its formal error (scale-free): a poorly
    # determined tile (4 targets, σ ~ 300 µas) amplifies the 1e-16 rad rounding of its stars,
    # so a per-unit comparison would test conditioning, not the elimination.
    diff = np.concatenate([((got - want) / sol.formal_errors).ravel(), ((tgot - tw) / st).ravel()])
    size = np.concatenate([(want / sol.formal_errors).ravel(), (tw / st).ravel()])
    assert np.abs(diff).max() < 1e-9 * np.abs(size).max()
    if option == "global":
        assert sol.global_length_m - 10.0 == pytest.approx(x[-1], rel=1e-8)
        assert sol.global_length_sigma_m == pytest.approx(sd[-1], rel=1e-8)


def test_a_star_observed_twice_in_a_tile_matches_the_dense_formal_errors(small):
    """Two dwells on one star in five tiles (a second row, 60 s later, new obs_id): the tile
    formal errors sum the covariance over the tile's slot pairs, which then include two slots
    of one star.  Against the dense KKT solution (an independent review found them counted
    twice there, up to 17 % off)."""
    import dataclasses

    ob_t = small.obs_true
    pick = ob_t.groupby("tile_id").head(1).iloc[[3, 50, 100, 150, 200]]["obs_id"].to_numpy()
    new_id = {int(o): int(ob_t["obs_id"].max()) + 1 + i for i, o in enumerate(np.sort(pick))}

    def twice(tab):
        extra = tab[tab["obs_id"].isin(pick)].copy()
        extra["obs_id"] = extra["obs_id"].map(new_id)
        extra["t_mid_s"] += 60.0
        return pd.concat([tab, extra]).sort_values(["tile_id", "obs_id"]).reset_index(drop=True)

    sched = dataclasses.replace(small, obs_true=twice(small.obs_true),
                                obs_apriori=twice(small.obs_apriori))  # fmt: skip
    delays, _ = synthetic_delays(sched.obs_true, sched.catalog_true, sched.t_ref_s, SIGMA_M, 11)
    delays = usable(delays, 3)
    assert int((delays.groupby(["tile_id", "star_id"]).size() > 1).sum()) == 5
    Aw, rw, H, ids, tiles, n_tp = dense_system(delays, sched)
    _, C = dense_kkt(Aw, rw, H)
    sol = solve(delays, sched.catalog_apriori, sched.t_ref_s, sched.obs_apriori,
                max_iterations=1, min_obs_per_star=1)  # fmt: skip
    n_s = len(ids)
    sd = np.sqrt(np.diag(C))
    order = np.searchsorted(ids, sol.star_id)
    np.testing.assert_allclose(sol.formal_errors, sd[: 5 * n_s].reshape(n_s, 5)[order], rtol=1e-8)
    t_order = np.searchsorted(tiles, sol.tile_id)
    st = sd[5 * n_s : 5 * n_s + n_tp * len(tiles)].reshape(len(tiles), n_tp)[t_order]
    np.testing.assert_allclose(sol.tile_formal_errors[:, :n_tp], st, rtol=1e-8)


def test_reduced_star_matrix_is_the_dense_schur_complement_of_the_tiles(small, dense):
    """The pair blocks the solver assembles (and the diagnostics' sparse N built from them)
    against the dense normal matrix with the tile parameters eliminated by a dense solve."""
    import gridfit.solver as solver

    delays, _, _, ids, tiles, n_tp = dense("fixed")
    Aw, _, _, _, _, _ = dense_system(delays, small, "fixed")
    n_x = 5 * len(ids)
    full = Aw.T @ Aw
    nst = full[:n_x, n_x:]
    schur = full[:n_x, :n_x] - nst @ np.linalg.solve(full[n_x:, n_x:], nst.T)
    pb = solver._prepare(
        delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori,
        baseline_length="fixed", min_obs_per_star=1, exclude_flags=0b011, progress=False,
        chunk_pairs=1000,
    )  # fmt: skip
    st = solver._State(pb.p_ap.copy(), np.zeros((pb.n_t, 2)), np.zeros(pb.n_t), pb.length0.copy())
    lin = solver._linearise(pb, st)
    got = solver._sparse_normal(solver._pair_blocks(pb, lin), pb.net).toarray()
    cols = (5 * np.searchsorted(ids, pb.star_ids)[:, None] + np.arange(5)).reshape(-1)
    want = schur[np.ix_(cols, cols)]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())


def test_rank_deficiency_is_exactly_six_and_spans_rotation_and_spin(small):
    delays, _ = synthetic_delays(small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 12)
    Aw, _, H, ids, tiles, _ = dense_system(delays, small)
    N = Aw.T @ Aw
    d = 1.0 / np.sqrt(np.diag(N))
    with blas_threads(1):
        lam, vec = np.linalg.eigh(d[:, None] * N * d[None, :])
    lam = lam / lam[-1]
    # Six gauge modes: a rigid rotation is exactly free; a spin would be too if each tile were
    # observed at one instant — the ~500 s spread of a tile's observations over a ~2.5 yr lever
    # arm leaves it (Δt/T)² ~ 1e-11 of an eigenvalue (and rounding ~1e-16).
    bound = (600.0 / (2.5 * 365.25 * 86400.0)) ** 2
    assert lam[5] < 10 * bound
    # The seventh is a determined direction, many orders above (weak tile combinations
    # make it ~1e-6 here).
    assert lam[6] > 1e3 * 10 * bound
    # The six near-null eigenvectors are the analytic rotation and spin of stars *and* tiles.
    n_s = len(ids)
    null = vec[:, :6] * d[:, None]  # eigenvectors of D N D are D⁻¹ × those of N
    star_gauge = H[: 5 * n_s]
    resid = (
        null[: 5 * n_s] - star_gauge @ np.linalg.lstsq(star_gauge, null[: 5 * n_s], rcond=None)[0]
    )
    # (The spin directions are only near-null, so they mix with the rest at a small angle.)
    assert np.linalg.norm(resid) < 1e-4 * np.linalg.norm(null[: 5 * n_s])


def test_noise_free_delays_recover_the_truth(small):
    delays, tiles_true = synthetic_delays(
        small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 13, add_noise=False
    )
    sol = solve(delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori)
    assert sol.success and sol.status == 0, sol.message
    assert sol.max_last_update_uas < 1e-3
    truth = params_by_id(small.catalog_true, sol.star_id)
    sc = score(sol.params, truth)
    for key in (
        "err_lon_uas",
        "err_lat_uas",
        "err_pm_lon_uas_per_yr",
        "err_pm_lat_uas_per_yr",
        "err_plx_uas",
    ):
        assert sc[key] < 1e-3, key
    # Exact data: χ² is rounding only.
    assert sol.chi2_reduced < 1e-6
    # The no-net-rotation/spin conditions hold relative to the a-priori catalog.
    ap = params_by_id(small.catalog_apriori, sol.star_id)
    eps, omega = fit_rotation_spin(star_errors(sol.params, ap), ap)
    assert np.abs(eps).max() / UAS_RAD < 1e-4 and np.abs(omega).max() / UAS_RAD < 1e-4
    # Tiles: offsets are gauge-free; the baselines turn with the frame, so the planted ones
    # are turned by the rotation (and the spin at the tile's epoch) the score removed.  A
    # poorly determined tile amplifies its stars' 1e-4 µas rounding floor by its σ/σ_obs
    # (up to ~100 here), hence a comparison in units of the formal errors.
    planted = tiles_true.set_index("tile_id").loc[sol.tile_id]
    z_off = (sol.tile_params[:, 2] - planted["offset_m"].to_numpy()) / sol.tile_formal_errors[:, 2]
    assert np.sqrt(np.mean(z_off**2)) < 1e-3 and np.abs(z_off).max() < 5e-3
    # The estimate is the truth turned by (ε, ω): est ≈ R(ε + ω Δt) truth.
    eps = np.array(sc["rotation_removed_vector_uas"]) * UAS_RAD
    omega = np.array(sc["spin_removed_vector_uas_per_yr"]) * UAS_RAD
    first = small.obs_apriori.drop_duplicates("tile_id").set_index("tile_id").loc[sol.tile_id]
    x0 = first[["xbody_x", "xbody_y", "xbody_z"]].to_numpy()
    y0 = first[["ybody_x", "ybody_y", "ybody_z"]].to_numpy()
    z0 = first[["boresight_x", "boresight_y", "boresight_z"]].to_numpy()
    t_mid = delays.groupby("tile_id")["t_mid_s"].mean().loc[sol.tile_id].to_numpy()
    x_true = rotate_axes(
        x0, y0, z0, planted["rot_y_rad"].to_numpy(), planted["rot_z_rad"].to_numpy()
    )[0]
    turned = np.array(
        [
            rotation_matrix(eps + omega * (t - small.t_ref_s) / YEAR_S) @ v
            for v, t in zip(x_true, t_mid, strict=True)
        ]
    )
    a, b = rotation_angles(turned, x0, y0, z0)
    z_rot = (sol.tile_params[:, :2] - np.column_stack([a, b])) / sol.tile_formal_errors[:, :2]
    assert np.sqrt(np.mean(z_rot**2)) < 1e-3


def test_actual_errors_match_formal_errors_over_seeds(small, dense):
    seeds = [21, 22, 23, 24]
    z2, n = [], None
    for seed in seeds:
        delays, _ = synthetic_delays(
            small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, seed
        )
        sol = solve(delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori)
        ref = truth_in_apriori_gauge(small, sol.star_id)
        z = star_errors(sol.params, ref) / sol.formal_errors
        z2.append(z.reshape(-1) ** 2)
        n = z.size
        chi_band = 4 * np.sqrt(2.0 / sol.dof)
        assert abs(sol.chi2_reduced - 1.0) < chi_band
    # E[z²] = 1 for each parameter; the variance of the mean of z² over one solution is
    # 2 Σ R_ij² / n² with R the correlation matrix of the estimates (from the dense inverse).
    _, _, C, ids, _, _ = dense("fixed")
    assert np.array_equal(ids, np.sort(sol.star_id))
    Cs = C[: 5 * len(ids), : 5 * len(ids)]
    sd = np.sqrt(np.diag(Cs))
    R = Cs / np.outer(sd, sd)
    sigma_mean = np.sqrt(2.0 * np.sum(R**2) / n**2 / len(seeds))
    mean_z2 = float(np.mean(np.concatenate(z2)))
    assert abs(mean_z2 - 1.0) < 4 * sigma_mean, (mean_z2, sigma_mean)


def test_per_tile_length_diagnostic_reports_much_larger_formal_errors(small):
    delays, _ = synthetic_delays(small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 31)
    fixed = solve(delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori)
    free = solve(
        delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori, baseline_length="per_tile"
    )
    assert free.success and free.baseline_length == "per_tile"
    ratio = np.median(free.formal_errors[:, :2] / fixed.formal_errors[:, :2])
    # Extra nuisance parameters can only raise formal errors; a free scale per tile raises
    # them several-fold even in this wide (30°) field.
    assert ratio > 2.0, ratio
    assert np.all(np.isfinite(free.tile_formal_errors))


def test_global_length_option_recovers_a_planted_scale(small):
    delays, _ = synthetic_delays(
        small.obs_true,
        small.catalog_true,
        small.t_ref_s,
        SIGMA_M,
        32,
        add_noise=False,
        global_length_offset_m=50e-9,
    )
    sol = solve(
        delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori, baseline_length="global"
    )
    assert sol.success
    assert sol.global_length_m - 10.0 == pytest.approx(50e-9, abs=1e-15)
    sc = score(sol.params, params_by_id(small.catalog_true, sol.star_id))
    assert sc["err_pos_uas"] < 1e-3


def test_disconnected_network_is_an_error(small):
    delays, _ = synthetic_delays(small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 41)
    # Two far-apart copies of the sky: shift one half's ids so the halves share no star.
    half = delays["tile_id"] >= 150
    d2 = delays.copy()
    d2.loc[half, "star_id"] += 10_000
    cat = small.catalog_apriori
    cat2 = pd.concat([cat, cat.assign(star_id=cat["star_id"] + 10_000)], ignore_index=True)
    with pytest.raises(GridFitError, match="not connected: 2 separate parts"):
        solve(d2, cat2, small.t_ref_s, small.obs_apriori, min_obs_per_star=1)


def test_poorly_observed_star_is_an_error(small):
    delays, _ = synthetic_delays(small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 42)
    star = int(delays["star_id"].iloc[0])
    keep = (delays["star_id"] != star) | (delays.groupby("star_id").cumcount() < 3)
    with pytest.raises(GridFitError, match=f"star_id {star}"):
        solve(delays[keep], small.catalog_apriori, small.t_ref_s, small.obs_apriori)


def test_a_flagged_observation_without_a_measurement_is_left_out(small):
    """An observation with fewer than two good readouts has NaN delay and σ and is flagged; it
    must be left out like any flagged one, not block the fit (an unflagged NaN is refused)."""
    from fullsim.mission.delayfile import FLAG_LOCK_LOSS

    delays, _ = synthetic_delays(small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 43)
    d = delays.copy()
    d["flags"] = np.int64(0)
    d.loc[7, ["delay_m", "sigma_m"]] = np.nan
    with pytest.raises(ValueError, match="'delay_m' has 1 NaN"):
        solve(d, small.catalog_apriori, small.t_ref_s, small.obs_apriori, formal_errors=False,
              diagnostics=False)  # fmt: skip
    d.loc[7, "flags"] = FLAG_LOCK_LOSS
    sol = solve(d, small.catalog_apriori, small.t_ref_s, small.obs_apriori, formal_errors=False,
                diagnostics=False)  # fmt: skip
    kept = delays.drop(index=7).reset_index(drop=True)
    ref = solve(kept, small.catalog_apriori, small.t_ref_s, small.obs_apriori,
                formal_errors=False, diagnostics=False)  # fmt: skip
    assert sol.n_obs_flagged == 1 and sol.n_observations == ref.n_observations
    np.testing.assert_array_equal(sol.params, ref.params)


@pytest.mark.slow
def test_nominal_scale_noise_free_recovery():
    """The full 27 000-tile mission (configs/nominal.toml): exact delays give the truth back
    to < 1e-3 µas after the frame alignment, within the issue's 2-minute budget."""
    import time

    from fullsim.mission.config import load_config

    cfg = load_config(CONFIGS / "nominal.toml")
    sched = make_schedule(cfg)
    delays, _ = synthetic_delays(
        sched.obs_true, sched.catalog_true, sched.t_ref_s, SIGMA_M, 1, add_noise=False
    )
    t0 = time.perf_counter()
    sol = solve(delays, sched.catalog_apriori, sched.t_ref_s, sched.obs_apriori)
    assert time.perf_counter() - t0 < 120
    assert sol.success and sol.n_stars == cfg.sky.n_grid
    sc = score(sol.params, params_by_id(sched.catalog_true, sol.star_id))
    for key in ("err_lon_uas", "err_lat_uas", "err_pm_lon_uas_per_yr", "err_pm_lat_uas_per_yr",
                "err_plx_uas"):  # fmt: skip
        assert sc[key] < 1e-3, key
