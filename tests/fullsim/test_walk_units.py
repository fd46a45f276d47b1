"""The random walks (:func:`fullsim.whpert.walk_anchors`, :class:`fullsim.run.WalkBridge`)
against Brownian motion.

References (model.md, "Random walks"): per channel a Brownian walk of variance σ_w² t / T_w
since the tile start (zero there), σ_w = errors.gauge_walk_m or errors.delay_line_walk_m,
T_w = errors.walk_reference_s; independent increments; inside an observation an exact
Brownian bridge: from a at 0 to b at T, the value at t has mean a + (t/T)(b − a) and variance
σ² t (T − t)/T, covariance σ² s (T − t)/T for s ≤ t.

Monte Carlo tolerances: n independent normal samples of variance v give a sample variance
with relative standard deviation √(2/(n − 1)) (χ²_{n−1}/(n − 1)) and a sample mean with
standard deviation √(v/n); every check allows 5 of those (two-sided false alarm 6e-7 per
check, ~2e-4 over the ~370 checks here).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fullsim.mission.config import Config
from fullsim.whpert import N_GAUGE, N_WALK, WalkBridge, walk_anchors

N_SIGMA = 5.0
N_TILES = 1000
SEED = 11
LINE_WALK_M = 2.0e-9  # distinct from the gauges' default 0.8 nm, to see the per-channel scale


def _var_tol(n: int) -> float:
    return N_SIGMA * math.sqrt(2.0 / (n - 1))


def _check_normal(x: np.ndarray, var: float, what: str) -> None:
    """x [samples, ...] flattened: zero mean and variance ``var`` within 5 standard errors."""
    x = x.ravel()
    n = x.size
    assert abs(x.mean()) < N_SIGMA * math.sqrt(var / n), (what, x.mean(), math.sqrt(var / n))
    ratio = np.mean(x * x) / var  # the mean is known (0): n degrees of freedom
    assert abs(ratio - 1.0) < _var_tol(n), (what, ratio, _var_tol(n))


def _slot_times(cfg: Config, slot: int) -> tuple[float, float]:
    """Start (lead-in) and end of integration of a slot, seconds from the tile start."""
    s, lead = cfg.schedule, cfg.instrument.lead_in_ms * 1e-3
    t0 = s.guide_acquisition_s + slot * (s.slew_s + s.integration_s) + s.slew_s - lead
    return t0, t0 + lead + s.integration_s


@pytest.fixture(scope="module")
def tile_walks():
    """Anchors of every slot of N_TILES independent tiles (default schedule timing)."""
    cfg = Config().with_overrides(errors={"delay_line_walk_m": LINE_WALK_M})
    n_slot = cfg.schedule.max_targets
    tiles = np.repeat(np.arange(N_TILES), n_slot)
    slots = np.tile(np.arange(n_slot), N_TILES)
    start, end = walk_anchors(SEED, tiles, slots, np.zeros(len(tiles)), cfg)
    shape = (N_TILES, n_slot, N_WALK)
    return cfg, start.reshape(shape), end.reshape(shape)


def test_walk_defaults():
    """model §8: 0.8 nm per √(5 h) for gauges and delay lines, zero at each tile start."""
    e = Config().errors
    assert (e.gauge_walk_m, e.delay_line_walk_m) == (0.8e-9, 0.8e-9)
    assert e.walk_reference_s == 5 * 3600.0 and e.walk_mode == "tile"


def test_walk_variance_grows_linearly(tile_walks):
    """At every slot start and end (t = 70 s … 860 s) the walk over the tiles is N(0, σ² t/T)
    per channel: 38 000 gauge samples (±3.6 % on the variance), 3 000 delay-line samples
    (±13 %)."""
    cfg, start, end = tile_walks
    T = cfg.errors.walk_reference_s
    sig = {"gauge": cfg.errors.gauge_walk_m, "line": LINE_WALK_M}
    for slot in range(start.shape[1]):
        for t, w in zip(_slot_times(cfg, slot), (start, end), strict=True):
            for name, ch in (("gauge", slice(0, N_GAUGE)), ("line", slice(N_GAUGE, None))):
                _check_normal(w[:, slot, ch], sig[name] ** 2 * t / T, (name, slot, t))


def test_walk_zero_at_tile_start():
    """With no guide acquisition and a slew equal to the lead-in, the first slot's span starts
    at the tile start: its start anchor is exactly zero (and later anchors are not)."""
    cfg = Config().with_overrides(
        schedule={"guide_acquisition_s": 0.0, "slew_s": 0.05}, instrument={"lead_in_ms": 50}
    )
    tiles = np.repeat(np.arange(5), 2)
    slots = np.tile([0, 1], 5)
    start, end = walk_anchors(SEED, tiles, slots, np.zeros(10), cfg)
    assert np.all(start[slots == 0] == 0.0)
    assert np.all(end != 0.0) and np.all(start[slots == 1] != 0.0)


def test_walk_increments_continuous_and_independent(tile_walks):
    """Within an observation: end − start ~ N(0, σ² (lead + T_int)/T).  Between consecutive
    observations of a tile: start_{s+1} − end_s ~ N(0, σ² (slew − lead)/T) (the walk is
    continuous across the slew, no fresh draw), uncorrelated with the value reached (Brownian
    increments are independent): |r| < 5/√n."""
    cfg, start, end = tile_walks
    T = cfg.errors.walk_reference_s
    lead, s = cfg.instrument.lead_in_ms * 1e-3, cfg.schedule
    g = slice(0, N_GAUGE)
    var_g = cfg.errors.gauge_walk_m**2 / T
    n_slot = start.shape[1]
    for slot in range(n_slot):
        obs = end[:, slot, g] - start[:, slot, g]
        _check_normal(obs, var_g * (lead + s.integration_s), ("obs", slot))
        r = np.corrcoef(obs.ravel(), start[:, slot, g].ravel())[0, 1]
        assert abs(r) < N_SIGMA / math.sqrt(obs.size), (slot, r)
        if slot + 1 < n_slot:
            gap = start[:, slot + 1, g] - end[:, slot, g]
            _check_normal(gap, var_g * (s.slew_s - lead), ("gap", slot))
            r = np.corrcoef(gap.ravel(), end[:, slot, g].ravel())[0, 1]
            assert abs(r) < N_SIGMA / math.sqrt(gap.size), (slot, r)


def test_walk_tiles_independent(tile_walks):
    """Different tiles draw from different streams: the correlation of the last anchors of
    consecutive tiles is |r| < 5/√n."""
    _, _, end = tile_walks
    a, b = end[:-1, -1, :N_GAUGE].ravel(), end[1:, -1, :N_GAUGE].ravel()
    assert abs(np.corrcoef(a, b)[0, 1]) < N_SIGMA / math.sqrt(a.size)


def test_walk_anchors_do_not_depend_on_batching(tile_walks):
    """An observation's anchors are the same alone as in a batch of its whole tile."""
    cfg, start, end = tile_walks
    s1, e1 = walk_anchors(SEED, np.array([7, 3]), np.array([13, 0]), np.zeros(2), cfg)
    np.testing.assert_array_equal(s1, start[[7, 3], [13, 0]])
    np.testing.assert_array_equal(e1, end[[7, 3], [13, 0]])


def test_mission_walk_variance():
    """Mission mode: the walk is continuous across tiles, so at time t of tile k its variance
    is σ² (t_k − t_0 + t)/T (t_k the tile starts), over 400 seeds × 38 gauges = 15 200 samples
    (±5.7 % on the variance).  Tiles of 4 slots (220 s): without the gap increments the
    variance at tile 2 would be that of 2·220 s instead of 5000 s."""
    cfg = Config().with_overrides(errors={"walk_mode": "mission"}, schedule={"max_targets": 4})
    tile_starts = np.array([2.0e4, 2.1e4, 2.5e4])
    tiles, slots = np.array([0, 1, 2, 2]), np.array([0, 0, 0, 3])
    T, sig = cfg.errors.walk_reference_s, cfg.errors.gauge_walk_m
    # Seconds into the tile: slot 0's span start, and the tile end (the last slot's end).
    t_in = np.array([_slot_times(cfg, 0)[0]] * 3 + [_slot_times(cfg, 3)[1]])
    t_mission = tile_starts[tiles] - tile_starts[0] + t_in
    with pytest.raises(ValueError):
        walk_anchors(1, tiles, slots, tile_starts[tiles], cfg)
    samples = np.stack(
        [
            walk_anchors(seed, tiles, slots, tile_starts[tiles], cfg, tile_starts)[0]
            for seed in range(400)
        ]
    )  # [seeds, 4, 41]
    for j in range(len(tiles)):
        _check_normal(samples[:, j, :N_GAUGE], sig**2 * t_mission[j] / T, ("mission", j))


# --- WalkBridge ---------------------------------------------------------------------------

N_ROWS = 20_000


@pytest.fixture(scope="module")
def bridge_knots():
    """Knots of a bridge over T = 2.05 s (knots every 0.1 s, the last after 0.05 s) for
    N_ROWS rows and two channels of different σ."""
    a = torch.tensor([0.3, -1.0], dtype=torch.float64)
    b = torch.tensor([1.1, 2.0], dtype=torch.float64)
    sig = torch.tensor([1.0, 0.5], dtype=torch.float64)
    span = 2.05
    start, end = a.expand(N_ROWS, 2).clone(), b.expand(N_ROWS, 2).clone()
    bridge = WalkBridge(start, end, sig, span)
    rng = np.random.default_rng(5)
    times = [round(0.1 * k, 10) for k in range(1, 21)] + [span]
    knots = []
    for t in times:
        bridge.advance(t, torch.from_numpy(rng.standard_normal((N_ROWS, 2))))
        knots.append(bridge.next.numpy().copy())
    return a.numpy(), b.numpy(), sig.numpy(), span, np.array(times), np.stack(knots), end


def test_bridge_marginals(bridge_knots):
    """At every knot: mean a + (t/T)(b − a), variance σ² t (T − t)/T (20 000 rows: ±5 % on
    the variance, 5 standard errors on the mean)."""
    a, b, sig, T, times, knots, _ = bridge_knots
    n = knots.shape[1]
    for k, t in enumerate(times[:-1]):
        var = sig**2 * t * (T - t) / T
        mean = a + (t / T) * (b - a)
        x = knots[k]
        assert np.all(np.abs(x.mean(0) - mean) < N_SIGMA * np.sqrt(var / n)), (t, x.mean(0))
        ratio = np.mean((x - mean) ** 2, axis=0) / var
        assert np.all(np.abs(ratio - 1) < _var_tol(n)), (t, ratio)


def test_bridge_covariance(bridge_knots):
    """Cov(W(s), W(t)) = σ² s (T − t)/T for s < t (independent draws of the right marginals
    would give 0).  The sample covariance of a bivariate normal has standard error
    √((v_s v_t + c²)/n); 5 of those allowed."""
    a, b, sig, T, times, knots, _ = bridge_knots
    n = knots.shape[1]
    for i, j in [(0, 1), (4, 14), (9, 19)]:
        s, t = times[i], times[j]
        ms, mt = a + (s / T) * (b - a), a + (t / T) * (b - a)
        c = sig**2 * s * (T - t) / T
        vs, vt = sig**2 * s * (T - s) / T, sig**2 * t * (T - t) / T
        c_hat = np.mean((knots[i] - ms) * (knots[j] - mt), axis=0)
        assert np.all(np.abs(c_hat - c) < N_SIGMA * np.sqrt((vs * vt + c * c) / n)), (s, t)


def test_bridge_ends_on_the_end_anchor(bridge_knots):
    """The final knot is the end anchor, bit for bit."""
    *_, knots, end = bridge_knots
    assert torch.equal(torch.from_numpy(knots[-1]), end)


def test_bridge_hand_values():
    """a = 1, b = 3, σ = 2/√s, T = 1 s.  Knot at 0.25 s with z = 0.5: mean 1 + 0.25·2 = 1.5,
    sd 2√(0.25·0.75) = √3/2, so 1.5 + √3/4.  Knot at 0.5 s with z = −1 from p = 1.5 + √3/4:
    mean p + (1/3)(3 − p), sd 2√(0.25·0.5/0.75) = 2/√6.  Then the end (z ignored): 3.
    at(): linear between the two knots of the window."""
    one = torch.ones(1, 1, dtype=torch.float64)
    br = WalkBridge(one, 3.0 * one, 2.0 * one[0], 1.0)
    br.advance(0.25, 0.5 * one)
    k1 = 1.5 + math.sqrt(3.0) / 4.0  # 1.9330127018922193
    assert br.next.item() == pytest.approx(k1, rel=1e-15)
    assert br.at(0.0).item() == 1.0
    assert br.at(0.1).item() == pytest.approx(1.0 + 0.4 * (k1 - 1.0), rel=1e-15)
    assert br.at(0.25).item() == pytest.approx(k1, rel=1e-15)
    br.advance(0.5, -one)
    k2 = k1 + (3.0 - k1) / 3.0 - 2.0 / math.sqrt(6.0)  # 1.4721785...
    assert br.next.item() == pytest.approx(k2, rel=1e-15)
    assert br.at(0.375).item() == pytest.approx(0.5 * (k1 + k2), rel=1e-15)
    assert br.at(0.45).item() == pytest.approx(k1 + 0.8 * (k2 - k1), rel=1e-15)
    br.advance(1.0, 5.0 * one)
    assert br.next.item() == 3.0
    assert br.at(0.75).item() == pytest.approx(0.5 * (k2 + 3.0), rel=1e-15)
