"""Calibration fit and block statistics against planted laws and direct computation."""

from __future__ import annotations

import numpy as np
import pandas as pd

from calibrate.core import block_statistics, fit_law


def test_block_statistics_match_direct_block_means():
    rng = np.random.default_rng(1)
    e = rng.normal(0, 3e-9, 3000)
    stats = {r["tau_ms"]: r for r in block_statistics(e, 5, 600)}
    for k in (1, 10, 100):
        nb = 3000 // k
        means = e[: nb * k].reshape(nb, k).mean(1)
        r = stats[5 * k]
        assert r["n_blocks"] == nb
        np.testing.assert_allclose(r["ss_m2"], np.sum((means - means.mean()) ** 2), rtol=1e-12)
    # The ladder reaches at least 1 s.
    assert max(stats) >= 1000


def test_fit_recovers_a_planted_law_within_its_errors():
    """σ points drawn from a known law with their stated scatter: the fit's errors are honest."""
    A, B, C = 5.6, 5.0, 0.5
    rng = np.random.default_rng(7)
    pulls = []
    for _ in range(40):
        rows = []
        for m in (7, 8, 9, 10, 11, 12):
            for tau in (1, 3, 10, 30, 100, 300, 1000):
                dof = int(rng.integers(20, 4000))
                true = A * 10 ** ((m - 7) / B) * tau ** (-C)
                # Sample std of dof normal deviates: σ·sqrt(χ²_dof/dof).
                s = true * np.sqrt(rng.chisquare(dof) / dof)
                rows.append(
                    {"mag": m, "tau_ms": tau, "sigma_nm": s, "sigma_err_nm": s / np.sqrt(2 * dof)}
                )
        fit = fit_law(pd.DataFrame(rows))
        pulls.append([(fit["A_nm"] - A) / fit["A_err_nm"], (fit["B"] - B) / fit["B_err"],
                      (fit["C"] - C) / fit["C_err"]])  # fmt: skip
        assert 0.5 < fit["chi2_reduced"] < 1.6
    pulls = np.array(pulls)
    # Pulls ~ N(0, 1): with 40 fits, the mean is within 4/√40 and the std within ±35%.
    assert np.all(np.abs(pulls.mean(0)) < 4 / np.sqrt(40))
    assert np.all((pulls.std(0) > 0.65) & (pulls.std(0) < 1.35))
