"""Tests of WHITE (fringe model, photon/readout noise) and FRING (fringe estimation).

Independent references only: the model's numbers, numerical integration of the fringe over the
cell travel (scipy.integrate.quad), the exact Poisson quantile of scipy.stats, a direct
nonlinear fit by scipy.optimize.least_squares, planted noiseless delays, and Monte Carlo with
the statistical tolerance stated at each check.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, special, stats

import fullsim.compiled as compiled
from fullsim.fring import estimate_fringes, fit_matrices, reference_fit_scipy
from fullsim.white import (
    bin_wavelengths_m,
    coadd_count,
    counts_per_cell,
    expected_counts,
    noisy_counts,
    poisson_from_normal,
    pzt_cells_m,
)

SIGMA_R = 3.0  # model §8 readout noise, counts per cell per read
LAM = bin_wavelengths_m(450e-9, 950e-9, 4)
XBAR, DX = pzt_cells_m(820e-9, 8)
MATS = fit_matrices(LAM, XBAR, DX)
K = 2.0 * np.pi / LAM


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def _readout(
    rng: np.random.Generator,
    delta_m: np.ndarray,
    F0_per_ms: float,
    n_ramps: int,
    visibility: np.ndarray | None = None,
    n_reads: float = 1.0,
) -> torch.Tensor:
    """Noisy counts of one readout per row: ``n_ramps`` ramps co-added at a fixed offset."""
    B = len(delta_m)
    vis = np.ones(4) if visibility is None else visibility
    d = _t(np.repeat(delta_m[:, None], 8, axis=1))
    ramp = expected_counts(d, torch.full((B,), F0_per_ms, dtype=torch.float64), vis, LAM, XBAR, DX)
    mu = ramp * float(n_ramps)  # at a fixed δ the co-added mean is N_co times one ramp's
    return noisy_counts(
        mu,
        _t(rng.standard_normal(mu.shape)),
        _t(rng.standard_normal(mu.shape)),
        SIGMA_R,
        n_reads,
    )


# ------------------------------------------------------------------------------------------------
# WHITE: geometry, photometry, the fringe model


def test_bins_and_cells_follow_spec7():
    np.testing.assert_allclose(LAM, [512.5e-9, 637.5e-9, 762.5e-9, 887.5e-9], rtol=0, atol=1e-21)
    assert DX == pytest.approx(102.5e-9, rel=1e-15)
    edges = -410e-9 + 102.5e-9 * np.arange(9)
    np.testing.assert_allclose(XBAR, 0.5 * (edges[:-1] + edges[1:]), rtol=0, atol=1e-22)


def test_photometry_and_coadd_follow_spec8():
    assert counts_per_cell(7.0) == pytest.approx(30.0, rel=1e-15)
    # 960 counts per ms over the 32 cells at 7th magnitude (model §7)
    assert 32 * counts_per_cell(7.0) == pytest.approx(960.0, rel=1e-15)
    assert counts_per_cell(12.0) == pytest.approx(0.3, rel=1e-12)
    assert coadd_count(counts_per_cell(12.0)) == 100
    assert coadd_count(counts_per_cell(7.0)) == 1
    assert coadd_count(counts_per_cell(5.0)) == 1
    # m = 8: 30 / 11.94 = 2.51 -> 3 ramps
    assert coadd_count(counts_per_cell(8.0)) == 3
    mags = np.array([7.0, 9.0, 12.0, 12.5])
    expected = np.ceil(30.0 / (30.0 * 10 ** (-0.4 * (mags - 7.0))) - 1e-9)
    np.testing.assert_array_equal(coadd_count(counts_per_cell(mags)), expected)
    np.testing.assert_array_equal(coadd_count(counts_per_cell(_t(mags))).numpy(), expected)


def test_expected_counts_equal_the_integral_over_the_cell_travel():
    rng = np.random.default_rng(7)
    B = 3
    delta = rng.uniform(-150e-9, 150e-9, (B, 8))  # a different δ in every sub-step
    F0 = rng.uniform(0.5, 40.0, B)
    vis = rng.uniform(0.3, 1.0, 4)
    got = expected_counts(_t(delta), _t(F0), vis, LAM, XBAR, DX).numpy()
    for r in range(B):
        for i in range(4):
            for j in range(8):

                def f(x, r=r, i=i, j=j):
                    return 1.0 + vis[i] * np.cos(2 * np.pi * (x + delta[r, j]) / LAM[i])

                lo, hi = XBAR[j] - DX / 2, XBAR[j] + DX / 2
                val, _ = integrate.quad(f, lo, hi, epsabs=0, epsrel=1e-13)
                assert got[r, i, j] == pytest.approx(F0[r] * val / DX, rel=1e-12)


# ------------------------------------------------------------------------------------------------
# WHITE: photon and readout noise


def _poisson_quantile_by_search(mu: float, z: float) -> int:
    """min{k : P(X <= k) >= Φ(z)} by a direct scan with scipy's pdtr / pdtrc (cephes)."""
    ks = np.arange(0, int(mu + 15.0 * math.sqrt(mu) + 200))
    if z <= 0:
        ok = special.pdtr(ks, mu) >= special.ndtr(z)
    else:
        ok = special.pdtrc(ks, mu) <= special.ndtr(-z)
    return int(ks[np.argmax(ok)])


@pytest.mark.parametrize("fused", ["0", "1"])
def test_poisson_inversion_equals_the_exact_quantile(fused, monkeypatch):
    """Against scipy's exact quantile, with the first guess eager and fused
    (fullsim.compiled)."""
    monkeypatch.setenv("SIMSIM_COMPILE", fused)
    rng = np.random.default_rng(3)
    n = 100_000
    mu = np.concatenate(
        [
            rng.uniform(0.0, 3.0, n // 4),
            rng.uniform(0.0, 80.0, n // 4),
            np.exp(rng.uniform(np.log(1e-3), np.log(2e4), n // 2)),
        ]
    )
    z = 1.5 * rng.standard_normal(n)
    mu[:10] = 0.0
    got = poisson_from_normal(_t(mu), _t(z)).numpy()
    # The exact quantile, in the tail that keeps precision.
    ref = np.where(
        z <= 0,
        stats.poisson.ppf(special.ndtr(z), mu),
        stats.poisson.isf(special.ndtr(-z), mu),
    )
    np.testing.assert_array_equal(got, ref)
    # Far tails (scipy's isf gives NaN there): a direct CDF scan.
    mu_x = np.array([0.0, 1e-3, 0.3, 3.0, 30.0, 2e4])
    z_x = np.array([-9.5, -8.7, -6.0, 6.0, 8.7, 9.5])
    mm, zz = (a.ravel() for a in np.meshgrid(mu_x, z_x))
    got = poisson_from_normal(_t(mm), _t(zz)).numpy()
    ref = [_poisson_quantile_by_search(m, v) for m, v in zip(mm, zz, strict=True)]
    np.testing.assert_array_equal(got, ref)
    assert not compiled._failed


def test_poisson_counts_have_poisson_moments():
    rng = np.random.default_rng(4)
    n = 400_000
    for mean in (0.7, 2.5, 30.0, 400.0):
        k = poisson_from_normal(
            torch.full((n,), mean, dtype=torch.float64), _t(rng.standard_normal(n))
        )
        k = k.numpy()
        assert np.all(k == np.round(k)) and k.min() >= 0
        # mean: SE = sqrt(mean/n); variance: SE ≈ mean sqrt(2/n) (+ the excess-kurtosis term
        # 1/mean); 5 standard errors.
        assert abs(k.mean() - mean) < 5 * math.sqrt(mean / n)
        assert abs(k.var() - mean) < 5 * mean * math.sqrt((2.0 + 1.0 / mean) / n)


def test_noise_is_bit_identical_whatever_the_batch():
    rng = np.random.default_rng(5)
    mu = _t(rng.uniform(0.0, 70.0, (64, 4, 8)))
    zp, zr = _t(rng.standard_normal(mu.shape)), _t(rng.standard_normal(mu.shape))
    full = noisy_counts(mu, zp, zr, SIGMA_R, 1.0)
    perm = torch.as_tensor(rng.permutation(64))
    part = noisy_counts(mu[perm[:13]], zp[perm[:13]], zr[perm[:13]], SIGMA_R, 1.0)
    assert torch.equal(part, full[perm[:13]])
    for r in (0, 17, 63):
        one = noisy_counts(mu[r : r + 1], zp[r : r + 1], zr[r : r + 1], SIGMA_R, 1.0)
        assert torch.equal(one[0], full[r])


def test_noise_switches_and_readout_variance():
    rng = np.random.default_rng(6)
    mu = _t(rng.uniform(5.0, 50.0, (50_000, 4, 8)))
    zp, zr = _t(rng.standard_normal(mu.shape)), _t(rng.standard_normal(mu.shape))
    assert torch.equal(noisy_counts(mu, None, None, SIGMA_R, photon=False, readout=False), mu)
    photons = noisy_counts(mu, zp, None, SIGMA_R, readout=False)
    assert torch.equal(photons, torch.round(photons))
    n_reads = _t(np.where(np.arange(50_000) % 2 == 0, 1.0, 100.0))
    ro = (noisy_counts(mu, None, zr, SIGMA_R, n_reads, photon=False) - mu).numpy()
    # Variance n_reads σ_r²; relative SE of a variance of 800 000 normals is sqrt(2/800000).
    for sel, nr in ((slice(0, None, 2), 1.0), (slice(1, None, 2), 100.0)):
        ratio = ro[sel].var() / (nr * SIGMA_R**2)
        assert abs(ratio - 1.0) < 5 * math.sqrt(2.0 / ro[sel].size)


# ------------------------------------------------------------------------------------------------
# FRING: the estimator


def test_linear_fit_equals_the_nonlinear_scipy_fit():
    rng = np.random.default_rng(8)
    B = 12
    delta = rng.uniform(-120e-9, 120e-9, B)
    counts = _readout(rng, delta, 30.0, 1, visibility=rng.uniform(0.5, 1.0, 4))
    est = estimate_fringes(counts, MATS, SIGMA_R, bias_correction=False)
    F0, V, phi = reference_fit_scipy(counts.numpy(), LAM, XBAR, DX)
    # Both minimise the same unweighted sum of squares; the linear form is a
    # reparametrisation (a = F0, b = F0 V s cos φ, c = −F0 V s sin φ).
    np.testing.assert_allclose(est.a.numpy(), F0, rtol=1e-8)
    np.testing.assert_allclose(est.visibility.numpy(), V, rtol=1e-6)
    dphi = np.angle(np.exp(1j * (est.phase_rad.numpy() - phi)))
    np.testing.assert_allclose(dphi, 0.0, atol=1e-7)


@pytest.mark.parametrize("bias_correction", [False, True])
def test_phase_delay_recovers_a_planted_delay_without_noise(bias_correction):
    B = 201
    lam_min = LAM.min()
    delta = np.linspace(-0.249 * lam_min, 0.249 * lam_min, B)
    vis = np.array([1.0, 0.8, 0.6, 1.0])
    d = _t(np.repeat(delta[:, None], 8, axis=1))
    mu = expected_counts(d, torch.full((B,), 30.0, dtype=torch.float64), vis, LAM, XBAR, DX)
    est = estimate_fringes(mu, MATS, 0.0, photon_noise=False, bias_correction=bias_correction)
    assert np.abs(est.delay_m.numpy() - delta).max() < 1e-12
    np.testing.assert_allclose(est.phase_rad.numpy(), K[None, :] * delta[:, None], atol=1e-12)
    np.testing.assert_allclose(est.visibility.numpy(), np.broadcast_to(vis, (B, 4)), atol=1e-12)
    assert not est.lock_lost.any()


def _bias_run(rng, delta_m, F0_per_ms, n_ramps, n_trials, chunk=50_000):
    """Per-bin phase, visibility and delay errors of both estimators over n_trials readouts."""
    out = {False: [], True: []}
    for start in range(0, n_trials, chunk):
        n = min(chunk, n_trials - start)
        counts = _readout(rng, np.full(n, delta_m), F0_per_ms, n_ramps)
        for bc in (False, True):
            e = estimate_fringes(counts, MATS, SIGMA_R, bias_correction=bc)
            out[bc].append(
                np.concatenate(
                    [
                        e.phase_rad.numpy() - K * delta_m,
                        e.visibility.numpy() - 1.0,
                        (e.delay_m.numpy() - delta_m)[:, None],
                    ],
                    axis=1,
                )
            )
    res = {}
    for bc, parts in out.items():
        x = np.concatenate(parts)
        res[bc] = (x.mean(0), x.std(0, ddof=1) / math.sqrt(len(x)))
    return res


@pytest.mark.parametrize(
    "mag,seed",
    [(7.0, 101), (12.0, 102)],
    ids=["7th mag, 1 ms readout", "12th mag, 100 co-added ramps"],
)
def test_bias_corrections_remove_the_low_light_bias(mag, seed):
    F0 = counts_per_cell(mag)
    n_ramps = coadd_count(F0)
    assert n_ramps == (1 if mag == 7.0 else 100)
    # δ = 65 nm: the phase bias of the 512.5 nm bin peaks near |δ| ≈ 65 nm (docs/fringe_bias.md,
    # about 2.4 mrad at 30 counts per cell); it vanishes at δ = 0 by the symmetry of the cells.
    # With σ_φ ≈ 0.11 rad, 200 000 readouts give an SE of 0.25 mrad: the bias is expected at
    # about 10 standard errors.  The visibility bias (≈ 0.007, SE 0.0002) at about 35.
    res = _bias_run(np.random.default_rng(seed), 65e-9, F0, n_ramps, 200_000)
    raw_mean, raw_se = res[False]
    cor_mean, cor_se = res[True]
    phase, vis = slice(0, 4), slice(4, 8)
    assert raw_mean[0] / raw_se[0] > 5.0
    assert np.all(raw_mean[vis] / raw_se[vis] > 5.0)
    # Corrected: consistent with zero within 3 standard errors, every bin and the delay (the
    # residual bias is of relative order 1/SNR^4, below 1e-4 here, far under the SE).
    assert np.all(np.abs(cor_mean[phase]) < 3.0 * cor_se[phase]), cor_mean[phase] / cor_se[phase]
    assert np.all(np.abs(cor_mean[vis]) < 3.0 * cor_se[vis]), cor_mean[vis] / cor_se[vis]
    assert abs(cor_mean[8]) < 3.0 * cor_se[8]


def test_formal_delay_error_matches_the_scatter():
    rng = np.random.default_rng(9)
    n = 100_000
    delta = rng.uniform(-50e-9, 50e-9, n)
    est = estimate_fringes(_readout(rng, delta, 30.0, 1), MATS, SIGMA_R)
    scatter = np.std(est.delay_m.numpy() - delta)
    formal = np.sqrt(np.mean(est.delay_sigma_m.numpy() ** 2))
    # SE of a std from 1e5 samples is 0.22 %; the formal error is a first-order propagation
    # evaluated at the estimates, good to O(1/SNR²) ≈ 2 %.
    assert abs(scatter / formal - 1.0) < 0.02


# ------------------------------------------------------------------------------------------------
# FRING: lock loss (model §6)


def test_lock_loss_is_flagged_exactly_when_a_bin_wraps_without_noise():
    lam_min = LAM.min()
    inside = np.linspace(-0.499 * lam_min, 0.499 * lam_min, 2001)
    outside = np.concatenate(
        [np.linspace(0.501 * lam_min, 4e-6, 20_000), -np.linspace(0.501 * lam_min, 4e-6, 20_000)]
    )
    for delta, flagged in ((inside, False), (outside, True)):
        d = _t(np.repeat(delta[:, None], 8, axis=1))
        mu = expected_counts(
            d, torch.full((len(delta),), 30.0, dtype=torch.float64), np.ones(4), LAM, XBAR, DX
        )
        est = estimate_fringes(mu, MATS, SIGMA_R)
        assert bool(est.lock_lost.all()) if flagged else not est.lock_lost.any()


@pytest.mark.parametrize("mag,seed", [(7.0, 201), (12.0, 202)], ids=["7th mag", "12th mag"])
def test_lock_loss_flags_every_wrapped_readout_with_noise(mag, seed):
    rng = np.random.default_rng(seed)
    F0 = counts_per_cell(mag)
    n = 50_000
    lam_min = LAM.min()
    # Beyond half the shortest wavelength, and just inside it where noise wraps some readouts.
    delta = np.concatenate(
        [
            rng.choice([-1.0, 1.0], n) * rng.uniform(0.5 * lam_min, 2e-6, n),
            np.full(n, 0.48 * lam_min),
        ]
    )
    est = estimate_fringes(_readout(rng, delta, F0, coadd_count(F0)), MATS, SIGMA_R)
    wrong = np.abs(est.delay_m.numpy() - delta) > 0.1 * lam_min
    flag = est.lock_lost.numpy()
    assert wrong[:n].mean() > 0.99
    assert 0 < wrong[n:].sum() < n  # the near-edge case does wrap sometimes
    assert np.all(flag[wrong])


@pytest.mark.parametrize("mag,seed", [(7.0, 301), (12.0, 302)], ids=["7th mag", "12th mag"])
def test_lock_loss_false_alarm_rate_in_lock(mag, seed):
    rng = np.random.default_rng(seed)
    F0 = counts_per_cell(mag)
    n = 200_000
    delta = rng.uniform(-50e-9, 50e-9, n)
    est = estimate_fringes(_readout(rng, delta, F0, coadd_count(F0)), MATS, SIGMA_R)
    # Zero false alarms in 2e5 readouts: rate < 1.5e-5 per readout at 95 % confidence (rule of
    # three).  The statistic follows χ² with 3 degrees of freedom: its median is 2.366, and the
    # sample median of 2e5 values has an SE of about 0.5 %; 5 % allows the O(1/SNR²) departure
    # of the estimated phase variances.
    assert not est.lock_lost.any()
    median = np.median(est.chi2.numpy())
    assert abs(median / stats.chi2.median(3) - 1.0) < 0.05
