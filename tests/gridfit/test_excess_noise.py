"""The grid fit's excess noise (docs/model/13_grid_solution.md): an oracle root-finder for the
estimator, a planted excess recovered from synthetic delays, and Monte Carlo of the formal errors
with and without it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from gridfit.score import star_errors
from gridfit.solver import excess_noise_m, solve
from gridfit.synthetic import synthetic_delays
from tests.gridfit.test_solver import truth_in_apriori_gauge

SIGMA_M = 0.35e-9  # formal error written in the delay file
EXCESS_M = 0.25e-9  # planted noise the formal errors do not carry


def test_estimator_matches_an_independent_root_finder():
    rng = np.random.default_rng(5)
    sigma = rng.uniform(0.1e-9, 1e-9, 5000)
    resid = rng.normal(0.0, np.hypot(sigma, 0.3e-9))
    dof = 4200
    eps = excess_noise_m(resid, sigma, dof)
    # brentq on the same equation in ε² (nm²): an independent solver of Σ r²/(σ² + ε²) = dof.
    r2, s2 = (resid * 1e9) ** 2, (sigma * 1e9) ** 2
    ref = np.sqrt(brentq(lambda e2: np.sum(r2 / (s2 + e2)) - dof, 0.0, 10.0, xtol=1e-14))
    assert eps * 1e9 == pytest.approx(ref, rel=1e-8)
    # χ² already at or below the degrees of freedom: no excess.
    assert excess_noise_m(0.5 * sigma, sigma, dof) == 0.0


def _delays(small, seed, extra_m):
    delays, _ = synthetic_delays(small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, seed)
    rng = np.random.default_rng(1000 + seed)
    delays["delay_m"] = delays["delay_m"] + rng.normal(0.0, extra_m, len(delays))
    return delays


def _varied_delays(small, seed, extra_m):
    """Exact synthetic delays plus noise of a formal error σᵢ drawn per observation
    (0.1–1 nm), plus ``extra_m`` the file does not carry: with σ varied, the weights
    1/(σᵢ² + ε²) are not a rescaling of 1/σᵢ², so the solution depends on ε."""
    delays, _ = synthetic_delays(
        small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, seed, add_noise=False
    )
    rng = np.random.default_rng(2000 + seed)
    sigma = rng.uniform(0.1e-9, 1e-9, len(delays))
    delays["sigma_m"] = sigma
    delays["delay_m"] = delays["delay_m"] + rng.normal(0.0, np.hypot(sigma, extra_m))
    return delays


def test_planted_excess_noise_is_recovered_and_makes_the_formal_errors_honest(small):
    seeds = [31, 32, 33, 34]
    z2_on, z2_off, eps = [], [], []
    for seed in seeds:
        delays = _delays(small, seed, EXCESS_M)
        ref = None
        for on, store in ((True, z2_on), (False, z2_off)):
            sol = solve(
                delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori, excess_noise=on
            )
            assert sol.success
            ref = truth_in_apriori_gauge(small, sol.star_id) if ref is None else ref
            store.append((star_errors(sol.params, ref) / sol.formal_errors).ravel() ** 2)
            if on:
                eps.append(sol.excess_noise_m)
                assert sol.chi2_reduced == pytest.approx(1.0, abs=1e-6)
                # The χ² with the file's errors is what the fit started from.
                assert sol.chi2_reduced_formal > 1.3
    # ε² is χ²'s excess over dof times σ²: its SE is √(2/dof) (σ² + ε²) per seed.
    dof = sol.dof
    se_eps2 = np.sqrt(2.0 / dof) * (SIGMA_M**2 + EXCESS_M**2) / np.sqrt(len(seeds))
    mean_eps2 = float(np.mean(np.square(eps)))
    assert abs(mean_eps2 - EXCESS_M**2) < 4 * se_eps2, (np.sqrt(mean_eps2), EXCESS_M)
    # With ε the formal errors match the actual ones; without it they are low by the factor
    # (σ² + ε²)/σ² = 1.51 in variance.  The mean of z² over 3750 correlated parameters and four
    # seeds scatters by ~0.03 (test_solver's dense estimate for this network); 0.12 is 4 of it.
    assert abs(np.mean(np.concatenate(z2_on)) - 1.0) < 0.12
    assert abs(np.mean(np.concatenate(z2_off)) - (1 + (EXCESS_M / SIGMA_M) ** 2)) < 0.18


def test_no_excess_is_found_where_the_formal_errors_are_right(small):
    eps2 = []
    for seed in (41, 42, 43):
        sol = solve(
            _delays(small, seed, 0.0), small.catalog_apriori, small.t_ref_s, small.obs_apriori,
            excess_noise=True,
        )  # fmt: skip
        eps2.append(sol.excess_noise_m**2)
    # ε² ≥ 0 is the positive part of a zero-mean estimate with SE √(2/dof) σ.
    assert np.mean(eps2) < 3 * np.sqrt(2.0 / sol.dof) * SIGMA_M**2


def test_reused_factorisation_gives_the_formal_errors_of_the_converged_state(small, monkeypatch):
    """The excess-noise cycles factorise at the final weights and the formal errors reuse that
    factorisation: they must equal those of a fresh factorisation at the converged state (the
    reference, forced by a negative reuse distance), and the solution that of a schedule that
    factorises in every cycle, with no loose cycle, within the tolerance."""
    import gridfit.solver as solver

    delays = _varied_delays(small, 35, EXCESS_M)
    args = (delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori)
    sol = solve(*args, excess_noise=True)
    assert sol.success and sol.extra["excess_noise_settled"]
    assert sol.extra["steps"][-1] != "final"  # the cycle's factorisation served
    # Converged to the tolerance asked for (1e-3 µas), not to the cycles' loose one.
    assert sol.max_last_update_uas < 1e-3 and "tolerance 0.001 µas" in sol.message
    assert sol.chi2_reduced == pytest.approx(1.0, abs=solver.CHI2_SETTLED)
    # ε moves the solution here (σ varied): far more than the tolerance, so a schedule that
    # stopped early or at other weights would show below.
    plain = solve(*args, excess_noise=False)
    assert np.abs(sol.params - plain.params).max() > 0.05 * solver.UAS_RAD
    monkeypatch.setattr(solver, "FORMAL_REUSE_UAS", -1.0)
    fresh = solve(*args, excess_noise=True)
    assert fresh.extra["steps"][-1] == "final"
    np.testing.assert_allclose(sol.formal_errors, fresh.formal_errors, rtol=1e-9)
    np.testing.assert_allclose(sol.tile_formal_errors, fresh.tile_formal_errors, rtol=1e-9)
    monkeypatch.setattr(solver, "EPS_FACTORISE_BELOW", np.inf)
    chords = solve(*args, excess_noise=True)
    assert chords.extra["steps"] != sol.extra["steps"]  # another path to the same fixed point
    # Both converged to 1e-3 µas, each with χ²/dof within 5e-7 of 1: with ε² a third or more of
    # the variance here, δχ²/χ² ≈ 2 (δε/ε) ε²/(σ² + ε²) puts each ε within ~1e-6 of the root.
    assert np.abs(sol.params - chords.params).max() < 2e-3 * solver.UAS_RAD
    assert sol.excess_noise_m == pytest.approx(chords.excess_noise_m, rel=2e-6)
    np.testing.assert_allclose(sol.formal_errors, chords.formal_errors, rtol=1e-5)


def test_an_excess_that_falls_to_zero_restores_the_file_weights(small, monkeypatch):
    """If a later cycle's estimate is 0 (χ² ≤ dof at the file's errors), the fit goes back to
    the file's weights and converges there: the solution and formal errors of the fit without
    excess noise, and an excess of 0.  (The estimator is replaced by one that returns a value
    once and 0 afterwards: a planted sequence for the cycle logic.)"""
    import gridfit.solver as solver

    delays = _varied_delays(small, 36, 0.0)
    args = (delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori)
    plain = solve(*args, excess_noise=False)
    calls = []

    def planted(resid_m, sigma_m, dof):
        calls.append(dof)
        return 0.2e-9 if len(calls) == 1 else 0.0

    monkeypatch.setattr(solver, "excess_noise_m", planted)
    sol = solve(*args, excess_noise=True)
    assert sol.success and sol.excess_noise_m == 0.0 and len(calls) >= 3
    assert np.abs(sol.params - plain.params).max() < 2e-3 * solver.UAS_RAD
    np.testing.assert_allclose(sol.formal_errors, plain.formal_errors, rtol=1e-9)
    # Both converged to 1e-3 µas: χ² agrees to second order in that (~1e-7 relative here).
    assert sol.chi2_reduced == pytest.approx(plain.chi2_reduced, rel=1e-6)


def test_no_factorisation_is_needed_without_formal_errors_or_diagnostics(small, monkeypatch):
    """A fit stopped at max_iterations right after a poor chord step (which drops the
    factorisation) returns its state when neither formal errors nor diagnostics are asked for
    (it used to read the dropped factorisation and fail)."""
    import gridfit.solver as solver

    monkeypatch.setattr(solver, "CHORD_CONTRACTION", 0.0)  # every chord step counts as poor
    delays = _delays(small, 37, 0.0)
    sol = solve(
        delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori, max_iterations=2,
        formal_errors=False, diagnostics=False, excess_noise=False,
    )  # fmt: skip
    assert not sol.success and sol.extra["steps"] == ["full", "chord"]
    assert np.all(np.isfinite(sol.params))
