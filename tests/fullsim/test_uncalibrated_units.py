"""The field-dependent delay-line calibration error (model §15.1, :func:`uncalibrated_error_m`).

References: the cubic form σ_u (δaz³ + δel³) worked out by hand; the random form's defining
properties (model.md, Studies): over the unit disk zero mean and unit RMS (Monte Carlo over
uniform points), and a Gaussian covariance exp(−r²/(2ℓ²)) of correlation length ℓ, so
1 − ρ(δ) ≈ δ²/(2ℓ²) for δ ≪ ℓ.

Monte Carlo tolerances: for n independent uniform points X the sample mean of g(X) has
standard error std(g)/√n and that of g(X)² has std(g²)/√n (both estimated from the sample);
5 of those are allowed.  The field is normalised on a 401² grid rather than the continuous
disk; that quadrature error (≲ 1e-3) is far below the bands.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fullsim.batch import prepare_batch
from fullsim.mission.config import Config
from fullsim.whpert import RandomField, uncalibrated_error_m

N_SIGMA = 5.0
SEED = 4


def _cfg(form: str, sigma_m: float, corr: float = 0.1) -> Config:
    return Config().with_overrides(
        errors={
            "uncalibrated_form": form,
            "uncalibrated_sigma_m": sigma_m,
            "uncalibrated_corr_length": corr,
        }
    )


def _disk_points(n: int, seed: int, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, n))
    th = rng.uniform(0.0, 2.0 * np.pi, n)
    return r * np.cos(th), r * np.sin(th)


def _check_zero_mean_unit_rms(g: np.ndarray) -> None:
    n = g.size
    assert abs(g.mean()) < N_SIGMA * g.std() / math.sqrt(n), g.mean()
    g2 = g * g
    assert abs(g2.mean() - 1.0) < N_SIGMA * g2.std() / math.sqrt(n), g2.mean()


def test_cubic_hand_values():
    """σ_u = 1.5 nm: (0.5, −0.2) → 1.5e-9 (0.125 − 0.008) = 1.755e-10 m; (0.3, 0.4) →
    1.5e-9 (0.027 + 0.064) = 1.365e-10 m; (±1, 0) → ±1.5e-9 m; (0, 0) → 0."""
    az = np.array([0.5, 0.3, 1.0, -1.0, 0.0, -0.6])
    el = np.array([-0.2, 0.4, 0.0, 0.0, 0.0, 0.6])
    out = uncalibrated_error_m(_cfg("cubic", 1.5e-9), SEED, az, el)
    ref = [1.755e-10, 1.365e-10, 1.5e-9, -1.5e-9, 0.0, 0.0]
    np.testing.assert_allclose(out, ref, rtol=1e-14, atol=1e-25)


@pytest.mark.parametrize(
    ("form", "sigma_m"), [("none", 1e-9), ("cubic", 0.0), ("random", 0.0), ("none", 0.0)]
)
def test_zero_without_the_error(form, sigma_m):
    az, el = np.array([0.5, -0.9, 0.1]), np.array([0.7, 0.2, -0.3])
    out = uncalibrated_error_m(_cfg(form, sigma_m), SEED, az, el)
    assert out.shape == (3,) and np.all(out == 0.0)


def test_cubic_enters_the_science_line_only(config_test_scale, schedule_test_scale):
    """Through prepare_batch (zero points off): the science line's fixed offset is
    σ_u (δaz³ + δel³) of each row, the guide lines' offsets are zero."""
    cfg = config_test_scale.with_overrides(
        errors={
            "uncalibrated_form": "cubic",
            "uncalibrated_sigma_m": 2e-9,
            "delay_line_zero_sigma_m": 0.0,
        }
    )
    rt = schedule_test_scale.obs_true.iloc[:20].reset_index(drop=True)
    ra = schedule_test_scale.obs_apriori.iloc[:20].reset_index(drop=True)
    su = prepare_batch(cfg, SEED, rt, ra)
    az, el = rt["offset_az"].to_numpy(), rt["offset_el"].to_numpy()
    assert np.abs(az).max() > 0.3  # offsets spread over the FoR: a real check
    np.testing.assert_allclose(su.line_offset[:, 0], 2e-9 * (az**3 + el**3), rtol=1e-14)
    assert torch.equal(su.line_offset[:, 1:], torch.zeros(20, 2, dtype=torch.float64))


@pytest.fixture(scope="module")
def production_field():
    """g at 10 000 uniform disk points through uncalibrated_error_m (512 features, ℓ = 0.1),
    and the function itself (σ_u = 1 nm, divided out)."""
    cfg = _cfg("random", 1e-9)

    def g(x, y):
        return uncalibrated_error_m(cfg, SEED, x, y) / 1e-9

    x, y = _disk_points(10_000, 21)
    return g, x, y, g(x, y)


def test_random_zero_mean_unit_rms(production_field):
    """Over the disk: |mean| < 5 std/√n (0.05) and |⟨g²⟩ − 1| < 5 std(g²)/√n (~0.07)."""
    *_, gv = production_field
    _check_zero_mean_unit_rms(gv)


@pytest.mark.parametrize("corr", [0.1, 10.0])
def test_random_field_normalisation_any_length(corr):
    """The normalisation itself (64 features for speed, same code): zero mean, unit RMS over
    the disk also for ℓ = 10 (the largest allowed), where the raw field is nearly constant over
    the disk: without the mean removal the zero-mean check would fail by over 10×."""
    f = RandomField(SEED, corr, n_features=64)
    x, y = _disk_points(20_000, 22)
    _check_zero_mean_unit_rms(f(x, y))
    raw = f._raw(x, y)
    if corr == 10.0:
        assert abs(raw.mean()) > 10 * N_SIGMA * raw.std() / math.sqrt(raw.size)


def test_random_smooth_on_the_correlation_length(production_field):
    """At δ = ℓ/10 and ℓ/20: 1 − ρ(δ) ≈ δ²/(2ℓ²) = 0.005 and 0.00125, allowed a factor 2 either
    way (a realisation of 512 features over ~50 correlation areas scatters by ~10-20 %,
    and ℓ wrong by √10 moves it by 10×); the ratio of the two is 4 (quadratic, a smooth field)
    to ±25 %."""
    g, x, y, gv = production_field
    ell = 0.1
    rng = np.random.default_rng(23)
    one_minus_rho = []
    for delta in (ell / 10, ell / 20):
        m = np.hypot(x, y) < 1.0 - delta
        phi = rng.uniform(0.0, 2.0 * np.pi, m.sum())
        g2 = g(x[m] + delta * np.cos(phi), y[m] + delta * np.sin(phi))
        rho = np.corrcoef(gv[m], g2)[0, 1]
        expected = delta**2 / (2 * ell**2)
        assert 0.5 * expected < 1.0 - rho < 2.0 * expected, (delta, rho, expected)
        one_minus_rho.append(1.0 - rho)
    assert abs(one_minus_rho[0] / one_minus_rho[1] / 4.0 - 1.0) < 0.25, one_minus_rho


def test_random_deterministic_per_seed(production_field):
    """Same seed, same values (again, and point by point whatever the batch); the field is
    rebuilt identically from its seed and differs for another seed."""
    g, x, y, gv = production_field
    np.testing.assert_array_equal(g(x[:50], y[:50]), gv[:50])
    np.testing.assert_array_equal(g(x[7:8], y[7:8]), gv[7:8])
    a = RandomField(SEED, 0.1, n_features=16)
    b = RandomField(SEED, 0.1, n_features=16)
    c = RandomField(SEED + 1, 0.1, n_features=16)
    np.testing.assert_array_equal(a(x[:100], y[:100]), b(x[:100], y[:100]))
    assert np.abs(a(x[:100], y[:100]) - c(x[:100], y[:100])).max() > 0.1
