"""Tests of fullsim.structure (model §10 steps 1-3): structure, baselines and attitude."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fullsim.mission.spacecraft import SIM_CLASSIC, as_built_positions_m
from fullsim.structure import (
    AttitudeSolver,
    StructureSolver,
    attitude_matrix,
    baselines,
    expected_delay,
    guide_delay_model,
    solve_attitude,
)

ARCSEC = math.pi / 648000.0
G = SIM_CLASSIC
SIGMA_GAUGE = 1.3e-9
PAIRS = np.array(G.gauges)
FIXED = sorted(3 * f + a for f, a in G.frame_fixed)
FREE = [i for i in range(36) if i not in FIXED]


@pytest.fixture(scope="module")
def solver():
    return StructureSolver(G)


def distances(pos: np.ndarray) -> np.ndarray:
    """Gauge lengths straight from the fiducial pairs (numpy reference)."""
    return np.linalg.norm(pos[..., PAIRS[:, 1], :] - pos[..., PAIRS[:, 0], :], axis=-1)


def numeric_jacobian(pos: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """Central finite-difference ∂ℓ/∂x [38, 36] (ℓ is smooth: error ~h²/L² ~ 1e-9)."""
    x = pos.ravel()
    jac = np.empty((38, 36))
    for i in range(36):
        e = np.zeros(36)
        e[i] = h
        jac[:, i] = (distances((x + e).reshape(12, 3)) - distances((x - e).reshape(12, 3))) / (
            2 * h
        )
    return jac


def kite_frame(pos: np.ndarray) -> np.ndarray:
    """Move a structure rigidly so that K1 = design K1, K2 (y, z) and K3 z = design values.

    Explicit construction: rotate K2 − K1 onto +x̂ (Rodrigues), then turn about x̂ until K3's
    height above K1 is the design one (smaller of the two roots), then translate K1.
    """
    d = G.design_m
    k1, k2, k3 = (G.index(n) for n in ("K1", "K2", "K3"))
    e = pos[k2] - pos[k1]
    e /= np.linalg.norm(e)
    axis = np.cross(e, [1.0, 0.0, 0.0])
    angle = math.atan2(np.linalg.norm(axis), e[0])
    q1 = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle)
    v = q1.apply(pos[k3] - pos[k1])
    h = d[k3, 2] - d[k1, 2]
    rho, alpha = math.hypot(v[1], v[2]), math.atan2(v[1], v[2])
    roots = [alpha + math.acos(h / rho), alpha - math.acos(h / rho)]
    phi = min(roots, key=abs)
    q = Rotation.from_rotvec([phi, 0.0, 0.0]) * q1
    out = q.apply(pos - pos[k1]) + d[k1]
    rows, cols = [k1, k1, k1, k2, k2, k3], [0, 1, 2, 1, 2, 2]
    np.testing.assert_allclose(out[rows, cols], d[rows, cols], rtol=0, atol=1e-14)
    return out


# ----------------------------------------------------------------------------- structure


def test_jacobian_against_finite_differences(solver):
    pos = as_built_positions_m(G, 1, 3e-6)
    got = solver.jacobian(torch.tensor(pos)).numpy()
    np.testing.assert_allclose(got, numeric_jacobian(pos), rtol=0, atol=1e-8)


def test_frame_constraints_remove_exactly_the_rigid_motions():
    jac = numeric_jacobian(G.design_m)
    sv = np.linalg.svd(jac, compute_uv=False)
    assert (sv > 1e-6 * sv[0]).sum() == 30  # 36 coordinates, 6 rigid motions unseen
    rigid = []
    for k in range(3):
        t = np.zeros((12, 3))
        t[:, k] = 1.0
        rigid.append(t.ravel())
        rigid.append(np.cross(np.eye(3)[k], G.design_m).ravel())
    assert np.abs(jac @ np.array(rigid).T).max() < 1e-8
    reduced = jac[:, FREE]
    sv_r = np.linalg.svd(reduced, compute_uv=False)
    assert sv_r[-1] > 1e-3 * sv_r[0]  # well conditioned, no rank deficiency
    # fixing K2's x instead of K3's z leaves the roll about the K1-K2 line free
    bad = dataclasses.replace(G, frame_fixed=((7, 0), (7, 1), (7, 2), (8, 0), (8, 1), (8, 2)))
    with pytest.raises(ValueError, match="rank"):
        StructureSolver(bad)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_noise_free_recovery_from_design(solver, seed):
    truth = as_built_positions_m(G, seed, 3e-6)
    meas = torch.tensor(distances(truth))[None]
    ref = kite_frame(truth)
    state = solver.init(1)
    errors = []
    for _ in range(3):
        state, pos, closure = solver.step(state, meas, n_iter=1)
        errors.append(np.abs(pos[0].numpy() - ref).max())
    # first step from the design: the neglected second-order length terms, ~|δ|²/L ~ 1e-11 m
    # through the gain; then contraction by ~1e-6 per step down to the float64 floor
    assert errors[0] < 2e-10
    assert errors[1] < 1e-14 and errors[2] < 1e-14, errors
    assert closure.item() < 1e-14
    # the six frame coordinates stay at their design values
    assert np.array_equal(pos[0].numpy().ravel()[FIXED], G.design_m.ravel()[FIXED])


def test_tracks_vibrating_structure_one_step_per_ms(solver):
    rng = np.random.default_rng(4)
    truth0 = as_built_positions_m(G, 9, 3e-6)
    freq = rng.uniform(800.0, 1200.0, (12, 3))
    phase = rng.uniform(0, 2 * np.pi, (12, 3))
    state = solver.init(1)
    worst = 0.0
    for ms in range(30):
        truth = truth0 + 1e-9 * np.sin(2 * np.pi * freq * ms * 1e-3 + phase)
        meas = torch.tensor(distances(truth))[None]
        state, pos, _ = solver.step(state, meas, n_iter=3 if ms == 0 else 1)
        worst = max(worst, np.abs(pos[0].numpy() - kite_frame(truth)).max())
    assert worst < 1e-13  # requirement: < 1 pm with noise off


@pytest.fixture(scope="module")
def noisy_trials(solver):
    """4000 independent 1.3 nm gauge-noise realisations on one as-built structure."""
    n = 4000
    truth = as_built_positions_m(G, 5, 3e-6)
    noise = np.random.default_rng(6).normal(0.0, SIGMA_GAUGE, (n, 38))
    meas = torch.tensor(distances(truth) + noise)
    _, pos, closure = solver.step(solver.init(n), meas, n_iter=3)
    return truth, meas.numpy(), pos.numpy(), closure.numpy()


def test_closure_rms_matches_expected(noisy_trials):
    _, _, _, closure = noisy_trials
    # 38 closure² / σ² is χ² with 38 − 30 = 8 degrees of freedom: the mean over N = 4000
    # trials of closure² / (σ² 8/38) has standard deviation sqrt(2/8)/sqrt(N) = 0.8 %;
    # allow 4 standard deviations.
    ratio = np.mean(closure**2) / (SIGMA_GAUGE**2 * 8 / 38)
    assert abs(ratio - 1.0) < 4 * 0.5 / math.sqrt(closure.size)


def test_error_covariance_matches_formal(solver, noisy_trials):
    truth, _, pos, _ = noisy_trials
    n = pos.shape[0]
    err = (pos - kite_frame(truth)).reshape(n, 36)[:, FREE]
    jac = numeric_jacobian(G.design_m)[:, FREE]
    formal_ref = SIGMA_GAUGE**2 * np.linalg.inv(jac.T @ jac)
    formal = solver.formal_covariance(SIGMA_GAUGE).numpy()
    np.testing.assert_allclose(formal[np.ix_(FREE, FREE)], formal_ref, rtol=1e-6, atol=0)
    assert np.all(formal[FIXED] == 0)
    white = np.linalg.solve(np.linalg.cholesky(formal_ref), err.T).T
    cov = white.T @ white / n
    # whitened errors are N(0, I) if the formal covariance is right: sample variances have
    # std sqrt(2/N) = 0.022, covariances 1/sqrt(N) = 0.016, means 1/sqrt(N); bounds at
    # ~4.5 std (30 and 435 entries); chi² mean 30 with std sqrt(60/N) = 0.12.
    assert np.abs(np.diag(cov) - 1).max() < 0.1
    assert np.abs(cov - np.diag(np.diag(cov))).max() < 0.075
    assert np.abs(white.mean(0)).max() < 4.5 / math.sqrt(n)
    assert abs(np.mean(np.sum(white**2, axis=1)) - 30) < 0.5


def test_against_scipy_least_squares(solver, noisy_trials):
    truth, meas, pos, _ = noisy_trials
    state = solver.init(3)
    relin = solver.relinearize(state)
    for i in range(3):
        x0 = G.design_m.ravel().copy()

        def resid(p_um, i=i, x0=x0):
            x = x0.copy()
            x[FREE] += 1e-6 * p_um
            return (meas[i] - distances(x.reshape(12, 3))) / SIGMA_GAUGE

        # diff_step: scipy's default FD step (1e-8 of x) is below the float64 resolution of
        # 5 m lengths; 1e-3 of µm-sized offsets (nm) keeps its Jacobian accurate
        sol = least_squares(resid, np.zeros(30), method="trf", x_scale="jac", xtol=1e-15,
                            ftol=1e-15, gtol=1e-15, diff_step=1e-3)  # fmt: skip
        ref = x0.copy()
        ref[FREE] += 1e-6 * sol.x
        # frozen design gain: differs from the exact optimum by ~1e-6 of the nm-level noise
        # displacement (~1e-15 m); the float64 floor of ~5 m lengths (5e-16 m per gauge)
        # through the gain is ~1e-14 m on either solution
        assert np.abs(pos[i].ravel() - ref).max() < 5e-14
        # first-order optimality at our solution, with a finite-difference Jacobian: Jᵀr is
        # at the rounding floor (r is known to ~5e-16 m per gauge)
        r = meas[i] - distances(pos[i])
        assert np.abs(numeric_jacobian(pos[i])[:, FREE].T @ r).max() < 2e-14
        # relinearised at the solution: the fixed point is the exact least-squares optimum
        st = relin._replace(positions_m=torch.tensor(pos[:3]))
        st = solver.relinearize(st)
        _, pos2, _ = solver.step(st, torch.tensor(meas[:3]), n_iter=2)
        assert np.abs(pos2[i].numpy().ravel() - ref).max() < 5e-14


def test_baselines_from_positions():
    pos = as_built_positions_m(G, 2, 3e-6)
    got = baselines(torch.tensor(pos)[None])[0].numpy()
    idx = G.index
    ref = [pos[idx(e)] - pos[idx(s)] for s, e in (("S1", "S7"), ("S2", "S6"), ("S3", "S5"))]
    np.testing.assert_array_equal(got, np.array(ref))


# ----------------------------------------------------------------------------- attitude


def _rxyz(a, b, c):
    return Rotation.from_euler("XYZ", [a, b, c]).as_matrix()  # intrinsic: Rx(a) Ry(b) Rz(c)


def _attitude_case(n: int, n_guides: int, seed: int):
    """Scheduled attitudes, guide directions in the FoR and as-built guide baselines."""
    rng = np.random.default_rng(seed)
    R_sched = Rotation.random(n, random_state=seed).as_matrix()
    off = np.tan(np.deg2rad(rng.uniform(-5.0, 5.0, (n, n_guides, 2))))
    off[:, 0, 1] = -np.abs(off[:, 0, 1]) - 0.03  # guides well apart along ŷ
    off[:, 1, 1] = np.abs(off[:, 1, 1]) + 0.03
    s_body = np.concatenate([off, np.ones((n, n_guides, 1))], axis=-1)
    s_body /= np.linalg.norm(s_body, axis=-1, keepdims=True)
    S = np.einsum("bij,bgj->bgi", R_sched, s_body)
    pos = as_built_positions_m(G, seed, 3e-6)
    B_all = [pos[e] - pos[s] for s, e in G.baselines]
    B = np.stack([B_all[1 + g % 2] + 1e-6 * rng.normal(size=(n, 3)) for g in range(n_guides)],
                 axis=1)  # fmt: skip
    return R_sched, S, B, np.asarray(B_all[0])


def test_attitude_recovers_planted_rotation():
    n = 64
    R_sched, S, B, B_sci = _attitude_case(n, 2, seed=21)
    rotvec = np.random.default_rng(22).normal(0.0, 3.0 * ARCSEC, (n, 3))
    rel = Rotation.from_rotvec(rotvec)  # exact rotation, not the solver's parameterisation
    R_true = R_sched @ rel.as_matrix()
    euler = rel.as_euler("XYZ")
    d_meas = np.einsum("bgi,bij,bgj->bg", S, R_true, B)  # (R_true B)·S, exact
    s_body = np.einsum("bji,bgj->bgi", R_sched, S)
    args = (torch.tensor(s_body), torch.tensor(B), torch.tensor(d_meas),
            torch.tensor(euler[:, 0]), 5e-9, 0.04 * ARCSEC)  # fmt: skip
    for n_iter, tol in ((1, 1e-9), (2, 1e-12), (3, 1e-12)):
        sol = solve_attitude(*args, n_iter=n_iter)
        assert np.abs(sol.angles_rad.numpy() - euler).max() < tol, n_iter
    R_est = attitude_matrix(torch.tensor(R_sched), sol.angles_rad).numpy()
    assert np.abs(R_est - R_true).max() < 1e-12
    np.testing.assert_allclose(R_sched @ sol.rotation.numpy(), R_est, rtol=0, atol=1e-15)
    # from the previous millisecond's solution (0.1″ away), one iteration suffices
    start = torch.tensor(euler + 0.1 * ARCSEC)
    sol1 = solve_attitude(*args, angles0_rad=start, n_iter=1)
    assert np.abs(sol1.angles_rad.numpy() - euler).max() < 1e-12
    # the 1 kHz path: gain frozen at zero angles; each iteration contracts by ~θ ~ 1e-5
    att = AttitudeSolver(5e-9, 0.04 * ARCSEC)
    gain = att.gain(args[0], args[1])
    chord = att.solve(*args[:4], n_iter=3, gain=gain)
    assert np.abs(chord.angles_rad.numpy() - euler).max() < 1e-12
    chord = att.solve(*args[:4], angles0_rad=start, n_iter=2, gain=gain)
    assert np.abs(chord.angles_rad.numpy() - euler).max() < 1e-12
    R_chord = attitude_matrix(torch.tensor(R_sched), chord.angles_rad).numpy()
    assert np.abs(R_chord - R_true).max() < 1e-12
    # expected science delay: (R_est B_sci)·S for a star in the field
    star = S[:, 0] + np.array([0.0, 0.02, -0.01])
    star /= np.linalg.norm(star, axis=-1, keepdims=True)
    s_star = np.einsum("bji,bj->bi", R_sched, star)
    got = expected_delay(sol.rotation, torch.tensor(B_sci).expand(n, 3), torch.tensor(s_star))
    ref = np.einsum("bi,bij,j->b", star, R_true, B_sci)
    assert np.abs(got.numpy() - ref).max() < 2e-11  # 10 m × 1e-12 rad, plus rounding


def test_attitude_jacobian_finite_differences():
    n = 16
    R_sched, S, B, _ = _attitude_case(n, 2, seed=31)
    s_body = np.einsum("bji,bgj->bgi", R_sched, S)
    ang = np.random.default_rng(32).normal(0.0, 10.0 * ARCSEC, (n, 3))

    def model(a):
        R = np.stack([_rxyz(*ai) for ai in a])
        return np.einsum("bgi,bij,bgj->bg", s_body, R, B)

    d, jac = guide_delay_model(torch.tensor(ang), torch.tensor(s_body), torch.tensor(B))
    np.testing.assert_allclose(d.numpy(), model(ang), rtol=0, atol=1e-15)
    h = 1e-5
    fd = np.empty((n, 2, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd[:, :, k] = (model(ang + e) - model(ang - e)) / (2 * h)
    # central differences: truncation |B| h²/6 ~ 1e-10 m/rad, rounding 1e-16 m / h ~ 1e-11
    np.testing.assert_allclose(jac.numpy(), fd, rtol=0, atol=1e-9)


def test_attitude_weighted_lsq_against_scipy():
    n = 6
    R_sched, S, B, _ = _attitude_case(n, 3, seed=41)
    rng = np.random.default_rng(42)
    rel = Rotation.from_rotvec(rng.normal(0.0, 3.0 * ARCSEC, (n, 3)))
    R_true = R_sched @ rel.as_matrix()
    sig_g = np.array([2e-9, 5e-9, 1e-8])
    sig_r = 0.04 * ARCSEC
    d_meas = np.einsum("bgi,bij,bgj->bg", S, R_true, B) + rng.normal(size=(n, 3)) * sig_g
    roll = rel.as_euler("XYZ")[:, 0] + rng.normal(size=n) * sig_r
    s_body = np.einsum("bji,bgj->bgi", R_sched, S)
    sol = solve_attitude(torch.tensor(s_body), torch.tensor(B), torch.tensor(d_meas),
                         torch.tensor(roll), torch.tensor(sig_g), sig_r, n_iter=3)  # fmt: skip
    att = AttitudeSolver(sig_g, sig_r)
    chord = att.solve(torch.tensor(s_body), torch.tensor(B), torch.tensor(d_meas),
                      torch.tensor(roll), n_iter=4,
                      gain=att.gain(torch.tensor(s_body), torch.tensor(B)))  # fmt: skip
    for b in range(n):

        def resid(a_as, b=b):
            a = a_as * ARCSEC
            d = np.einsum("gi,ij,gj->g", s_body[b], _rxyz(*a), B[b])
            return np.concatenate([(d_meas[b] - d) / sig_g, [(roll[b] - a[0]) / sig_r]])

        # FD step 1e-2 of arcsec-sized angles (~5e-8 rad): truncation ~h²|B| is negligible
        # and rounding stays small.  The roll is weakly observed (its σ is 0.04″; the guides
        # see it only through µm-sized baseline components), and scipy's answers for it
        # scatter by ~1e-14 rad across its methods: that is the oracle's floor there.
        ref = least_squares(resid, np.zeros(3), method="trf", x_scale="jac", xtol=1e-15,
                            ftol=1e-15, gtol=1e-15, diff_step=1e-2).x * ARCSEC  # fmt: skip
        diff = np.abs(sol.angles_rad[b].numpy() - ref)
        assert diff[0] < 5e-14 and diff[1:].max() < 2e-15, diff
        # frozen gain at zero angles (the 1 kHz path): its fixed point differs from the
        # optimum by ~θ (1e-5) times the noise-driven offset (σ/|B| ~ 1e-9 rad)
        diff = np.abs(chord.angles_rad[b].numpy() - ref)
        assert diff.max() < 1e-13, diff
    # the weights matter: equal weights give a different answer
    eq = solve_attitude(torch.tensor(s_body), torch.tensor(B), torch.tensor(d_meas),
                        torch.tensor(roll), 5e-9, sig_r, n_iter=3)  # fmt: skip
    assert np.abs(eq.angles_rad.numpy() - sol.angles_rad.numpy()).max() > 1e-10


def test_attitude_covariance_matches_formal():
    n = 4000
    R_sched, S, B, _ = _attitude_case(1, 2, seed=51)
    R_sched, S, B = (np.repeat(a, n, axis=0) for a in (R_sched, S, B))
    rng = np.random.default_rng(52)
    euler = np.array([0.5, -1.0, 2.0]) * ARCSEC
    R_true = R_sched @ _rxyz(*euler)
    sig_g, sig_r = 3e-9, 0.04 * ARCSEC
    d_meas = np.einsum("bgi,bij,bgj->bg", S, R_true, B) + rng.normal(0.0, sig_g, (n, 2))
    roll = euler[0] + rng.normal(0.0, sig_r, n)
    s_body = np.einsum("bji,bgj->bgi", R_sched, S)
    att = AttitudeSolver(sig_g, sig_r)
    gain = att.gain(torch.tensor(s_body), torch.tensor(B))
    sol = att.solve(torch.tensor(s_body), torch.tensor(B), torch.tensor(d_meas),
                    torch.tensor(roll), n_iter=3, gain=gain)  # fmt: skip
    cov = np.linalg.inv(gain.information[0].numpy())
    white = np.linalg.solve(np.linalg.cholesky(cov), (sol.angles_rad.numpy() - euler).T).T
    sample = white.T @ white / n
    # N = 4000: variances ±0.022, covariances ±0.016 (1 std); bounds at ~4.5 std
    assert np.abs(np.diag(sample) - 1).max() < 0.1
    assert np.abs(sample - np.diag(np.diag(sample))).max() < 0.075
    assert np.abs(white.mean(0)).max() < 4.5 / math.sqrt(n)


def test_attitude_rejects_nonpositive_sigma():
    z = torch.zeros(1, 2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="sigma_roll_rad"):
        solve_attitude(z, z, torch.zeros(1, 2), torch.zeros(1), 1e-9, 0.0)
    with pytest.raises(ValueError, match="sigma_guide_m"):
        AttitudeSolver([1e-9, 0.0], 1e-7)
