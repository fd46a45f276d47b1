"""Unit tests of DP step 5 (:mod:`fullsim.dp`) against hand values and the model §6 formulas.

References: the predictor is checked against its model written out here — every W ms the
means of the last two complete windows (centres t₁ < t₂, in millisecond-centre time
t = ms + 0.5) are extrapolated linearly, the latest value is held before two windows exist —
with window means computed by a plain Python loop over the planted delays and, for a
quadratic, also in closed form.  The delay lines, the regularised delay and the readout
average are checked against numbers worked out by hand in the comments.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fullsim.dp import DelayLines, Predictor, average_readouts, regularised_delay

CPU = torch.device("cpu")
# Rounding of the ~1 m delays: the window sums and the slope (m₂ − m₁)/(t₂ − t₁) are exact to a
# few ulp of 1 m (2.2e-16 m each), multiplied by at most (t − t₁)/(t₂ − t₁) < 2 here.  1e-14 m
# (an rtol of 1e-14 on 1 m) is ~50 ulp; a half-millisecond error in a window centre would move
# the prediction by 0.5 ms × 2e-7 m/ms = 1e-7 m.
ATOL_M = 1e-14


def _planted(coef: np.ndarray, t: float) -> np.ndarray:
    """d(t) = a + b t + c t² per [B, C] entry; ``coef`` is [3, B, C]."""
    return coef[0] + coef[1] * t + coef[2] * t * t


def _reference_prediction(coef: np.ndarray, n_fed: int, t: float, window: int) -> np.ndarray:
    """The model §6 prediction at t after milliseconds 0 … n_fed − 1 were fed (plain loops)."""
    n_windows = n_fed // window
    if n_windows < 2:
        return _planted(coef, n_fed - 1 + 0.5)  # hold the latest value
    means, centres = [], []
    for k in (n_windows - 2, n_windows - 1):
        ms = range(k * window, (k + 1) * window)
        means.append(sum(_planted(coef, m + 0.5) for m in ms) / window)
        centres.append(sum(m + 0.5 for m in ms) / window)
    (m1, m2), (t1, t2) = means, centres
    return m1 + (t - t1) * (m2 - m1) / (t2 - t1)


def _run_predictor(coef: np.ndarray, window: int, n_ms: int):
    """Feed the planted delays millisecond by millisecond; yield (ms, prediction at ms + 0.5)
    made before millisecond ms is fed, as the 1 kHz loop does."""
    B, C = coef.shape[1:]
    pred = Predictor(B, C, window, CPU)
    for ms in range(n_ms):
        if ms > 0:
            yield ms, pred.predict(ms + 0.5).numpy()
        pred.update(torch.from_numpy(_planted(coef, ms + 0.5)), ms)


def _coefficients(rng: np.random.Generator, B: int, C: int, quadratic: bool) -> np.ndarray:
    a = rng.uniform(0.5, 1.5, (B, C))  # m
    b = rng.uniform(-3e-7, 3e-7, (B, C))  # m/ms (up to 0.3 mm/s)
    c = rng.uniform(-5e-11, 5e-11, (B, C)) if quadratic else np.zeros((B, C))  # m/ms²
    return np.stack([a, b, c])


@pytest.mark.parametrize("window", [1, 4, 10])
def test_predictor_exact_on_linear_delays(window):
    """A linear delay d = a + b t is predicted exactly (to rounding) once two windows exist."""
    coef = _coefficients(np.random.default_rng(1), 2, 3, quadratic=False)
    n_checked = 0
    for ms, p in _run_predictor(coef, window, 6 * window + 3):
        assert p.shape == (2, 3)
        if ms >= 2 * window:
            np.testing.assert_allclose(p, _planted(coef, ms + 0.5), rtol=0, atol=ATOL_M)
            n_checked += 1
    assert n_checked == 4 * window + 3


def test_predictor_quadratic_matches_two_window_extrapolation():
    """A quadratic delay: the prediction is the linear extrapolation of the two window means
    (plain loop); in closed form, with window means m_k = a + b t_k + c (t_k² + (W² − 1)/12),
    the prediction error is d − d_pred = c (t − t₁)(t − t₂) − c (W² − 1)/12."""
    W = 10
    coef = _coefficients(np.random.default_rng(2), 3, 2, quadratic=True)
    for ms, p in _run_predictor(coef, W, 7 * W + 5):
        ref = _reference_prediction(coef, ms, ms + 0.5, W)
        np.testing.assert_allclose(p, ref, rtol=0, atol=ATOL_M)
        k2 = ms // W - 1
        if k2 >= 1:
            t, t2 = ms + 0.5, k2 * W + 0.5 * W
            t1 = t2 - W
            err = coef[2] * (t - t1) * (t - t2) - coef[2] * (W * W - 1) / 12.0
            np.testing.assert_allclose(_planted(coef, t) - p, err, rtol=0, atol=ATOL_M)
    # The curvature is visible: the closed-form error is far above the tolerance.
    assert np.abs(coef[2]).min() * W * W > 1e3 * ATOL_M


def test_predictor_hand_values():
    """W = 2, values 1, 2, 4, 8 at ms 0-3: windows (1+2)/2 = 1.5 at t = 1 and (4+8)/2 = 6 at
    t = 3, slope 2.25/ms: d_pred(4.5) = 1.5 + 3.5·2.25 = 9.375, d_pred(5.5) = 11.625."""
    pred = Predictor(1, 1, 2, CPU)
    for ms, v in enumerate([1.0, 2.0, 4.0, 8.0]):
        pred.update(torch.tensor([[v]], dtype=torch.float64), ms)
    assert pred.predict(4.5).item() == 9.375
    assert pred.predict(5.5).item() == 11.625


def test_predictor_holds_latest_before_two_windows():
    """Before two complete windows the latest value is returned whatever t."""
    W = 5
    pred = Predictor(2, 3, W, CPU)
    with pytest.raises(RuntimeError):
        pred.predict(0.5)
    rng = np.random.default_rng(3)
    for ms in range(2 * W):
        v = torch.from_numpy(rng.normal(1.0, 1e-3, (2, 3)))
        pred.update(v, ms)
        if ms < 2 * W - 1:
            for t in (ms + 1.5, ms + 17.5):
                assert torch.equal(pred.predict(t), v)
    # Two windows now: a prediction that depends on t.
    assert not torch.equal(pred.predict(2 * W + 0.5), pred.predict(2 * W + 5.5))


def test_predictor_channels_independent():
    """Each [b, c] entry is predicted from its own history: changing one entry's planted delay
    changes that entry's prediction only."""
    W = 3
    coef = _coefficients(np.random.default_rng(4), 2, 3, quadratic=True)
    coef2 = coef.copy()
    coef2[:, 1, 2] *= 1.5
    p1 = dict(_run_predictor(coef, W, 4 * W))
    p2 = dict(_run_predictor(coef2, W, 4 * W))
    for ms in p1:
        diff = p1[ms] != p2[ms]
        assert diff[1, 2] and diff.sum() == 1


def test_delay_lines_acquire_then_bias_fixed_at_first_feed_forward():
    """acquire(): true + offset.  First set(p₁): the setting stays where acquisition put it,
    d_bias = p₁ − first; later set(p): p − d_bias, with d_bias unchanged."""
    lines = DelayLines()
    with pytest.raises(RuntimeError):
        lines.set(torch.tensor([1.0], dtype=torch.float64))
    true = torch.tensor([1.25, -0.5, 0.75], dtype=torch.float64)
    off = torch.tensor([25e-9, -10e-9, 0.0], dtype=torch.float64)
    first = lines.acquire(true, off)
    np.testing.assert_allclose(first, [1.250000025, -0.50000001, 0.75], rtol=0, atol=1e-15)
    p1 = torch.tensor([1.5, -0.25, 0.75 + 3e-9], dtype=torch.float64)
    np.testing.assert_allclose(lines.set(p1), first, rtol=0, atol=1e-15)
    # d_bias = p₁ − first = (0.249999975, 0.25000001, 3e-9).
    p2 = p1 + torch.tensor([1e-6, -2e-6, 0.0], dtype=torch.float64)
    np.testing.assert_allclose(lines.set(p2), [1.250001025, -0.50000201, 0.75], rtol=0, atol=1e-15)
    p3 = torch.tensor([2.0, 0.0, 1.0], dtype=torch.float64)
    np.testing.assert_allclose(
        lines.set(p3), [1.750000025, -0.25000001, 0.999999997], rtol=0, atol=1e-15
    )
    # A new lock: acquisition again and a new bias at its first feed-forward.
    second = lines.acquire(true, -off)
    np.testing.assert_allclose(lines.set(p3), second, rtol=0, atol=1e-15)


def test_regularised_delay_hand_values():
    """d_reg = B_reg·S_cat + (⟨d_line,meas − d_exp⟩ + δd): 3.2 + (2.5 nm − 1 nm) = 3.2000000015;
    the nm terms are summed before the metre term, so a 1 pm difference survives."""
    mean = torch.tensor([[2.5e-9, 0.0], [-1e-12, 4e-9]], dtype=torch.float64)
    wl = torch.tensor([[-1.0e-9, 1e-12], [0.0, -4e-9]], dtype=torch.float64)
    breg = torch.tensor([[3.2, 1.0], [-7.5, 0.0]], dtype=torch.float64)
    out = regularised_delay(mean, wl, breg)
    assert out.shape == (2, 2)
    np.testing.assert_allclose(
        out, [[3.2000000015, 1.000000000001], [-7.500000000001, 0.0]], rtol=0, atol=1e-15
    )
    # Broadcast of a scalar white-light residual (the surrogate passes 0.0).
    np.testing.assert_array_equal(regularised_delay(mean, 0.0, breg), breg + mean)


def _t(a) -> torch.Tensor:
    return torch.tensor(a, dtype=torch.float64)


def test_average_readouts_hand_values():
    """Mean of the good readouts, σ = std(ddof=1)/√n, n.
    Row 0: 1 m + (1, 3, 5) nm good, a wild bad one: mean 1 m + 3 nm, std √((4+0+4)/2) = 2 nm,
    σ = 2/√3 nm, n = 3.  Row 1: 2 m + (0, 4, 2, 6) nm: mean 2 m + 3 nm, std √(20/3) nm,
    σ = √(20/3)/2 = √(5/3) nm (ddof = 0 would give √5/2 /2 nm).  Row 2: the first readout bad
    (a finite wild value): 1 m + (1, 3) nm, std √2 nm, σ = 1 nm, n = 2."""
    d = _t(
        [
            [1 + 1e-9, 1 + 3e-9, 1 + 5e-9, 7.0],
            [2.0, 2 + 4e-9, 2 + 2e-9, 2 + 6e-9],
            [5.0, 1 + 1e-9, 1 + 3e-9, 1 + 3e-9],
        ]
    )
    good = torch.tensor(
        [[True, True, True, False], [True, True, True, True], [False, True, True, False]]
    )
    delay, sigma, n = average_readouts(d, good)
    assert n.dtype == torch.int64 and n.tolist() == [3, 4, 2]
    np.testing.assert_allclose(delay, [1 + 3e-9, 2 + 3e-9, 1 + 2e-9], rtol=0, atol=1e-15)
    # The nm offsets of ~1 m values are exact to ~1e-16 m: 1e-6 relative on σ is ample.
    ref_sigma = [2e-9 / math.sqrt(3), math.sqrt(5 / 3) * 1e-9, 1e-9]
    np.testing.assert_allclose(sigma, ref_sigma, rtol=1e-6, atol=0)


def test_average_readouts_too_few():
    """n = 1: the value, σ NaN; n = 0: n = 0, σ NaN."""
    d = _t([[1.5, 9.0, 9.0], [3.0, 4.0, 5.0]])
    good = torch.tensor([[True, False, False], [False, False, False]])
    delay, sigma, n = average_readouts(d, good)
    assert n.tolist() == [1, 0]
    assert delay[0].item() == 1.5
    assert torch.isnan(sigma).all()


def test_average_readouts_ignores_non_finite_bad_first_readout():
    d = _t([[math.nan, 1 + 1e-9, 1 + 3e-9]])
    good = torch.tensor([[False, True, True]])
    delay, sigma, n = average_readouts(d, good)
    assert n.item() == 2
    np.testing.assert_allclose(delay, [1 + 2e-9], rtol=0, atol=1e-15)
    np.testing.assert_allclose(sigma, [1e-9], rtol=1e-6)


def test_average_readouts_no_readout_in_the_batch():
    """No readout completed anywhere (R = 0): every observation as n = 0 (NaN, NaN, 0)."""
    delay, sigma, n = average_readouts(torch.zeros(3, 0, dtype=torch.float64),
                                       torch.zeros(3, 0, dtype=torch.bool))  # fmt: skip
    assert n.tolist() == [0, 0, 0]
    assert torch.isnan(delay).all() and torch.isnan(sigma).all()


@pytest.mark.parametrize("scale_rad", [5e-6, 0.2])  # the series branch and the exact one
def test_bilinear_by_components_matches_the_rotation_matrix(scale_rad):
    """DP's component form of sᵀ R(a) b (steps last) against spacecraft.small_rotation's
    3 × 3 matrix, for several stars and steps."""
    from fullsim.dp import _bilinear, _cos_sin
    from fullsim.mission.spacecraft import small_rotation

    g = torch.Generator().manual_seed(3)
    B, G, k = 5, 3, 7
    s = torch.nn.functional.normalize(
        torch.randn(B, G, 3, generator=g, dtype=torch.float64), dim=-1
    )
    b = 10.0 * torch.randn(B, k, G, 3, generator=g, dtype=torch.float64)
    ang = scale_rad * torch.randn(B, k, 3, generator=g, dtype=torch.float64)
    ref = torch.einsum("bgi,bkij,bkgj->bkg", s, small_rotation(ang), b)  # [B, k, G]
    cos, sin = _cos_sin(tuple(ang[:, None, :, c] for c in range(3)))
    out = _bilinear(
        tuple(s[:, :, c, None] for c in range(3)), cos, sin,
        tuple(b[..., c].transpose(1, 2) for c in range(3)),
    )  # fmt: skip
    torch.testing.assert_close(out.transpose(1, 2), ref, rtol=0.0, atol=1e-13)
