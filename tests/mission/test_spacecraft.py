"""Tests of fullsim.mission.spacecraft (model §4): geometry, gauges, as-built offsets, motions."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation

from fullsim.mission.spacecraft import (
    DESIGNS,
    ROCK_SHAPE_PEAK,
    SIM_CLASSIC,
    angles_from_rotation,
    as_built_offsets_m,
    gauge_lengths,
    rocking_angles,
    roll_angle,
    small_rotation,
    true_attitude,
    vibration_frequencies_hz,
    vibration_m,
    vibration_phases_rad,
)

ARCSEC = math.pi / 648000.0
G = SIM_CLASSIC

# model §4 table, typed in again here as the reference.
MODEL_TABLE = {
    "S1": (-5.00, +0.05, 0.00),
    "S2": (-3.80, -0.05, 0.00),
    "S3": (-2.20, +0.05, 0.00),
    "S4": (0.00, -0.05, 0.00),
    "S5": (+2.20, +0.05, 0.00),
    "S6": (+3.80, -0.05, 0.00),
    "S7": (+5.00, +0.05, 0.00),
    "K1": (-3.50, 0.00, 2.50),
    "K2": (+3.50, 0.00, 2.50),
    "K3": (0.00, +3.00, 3.50),
    "K4": (0.00, -3.00, 3.00),
    "R": (0.00, +1.00, 0.50),
}
KITES = ["K1", "K2", "K3", "K4"]
SIDEROSTATS = [f"S{i}" for i in range(1, 8)]


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(b):
    c, s = math.cos(b), math.sin(b)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(c_):
    c, s = math.cos(c_), math.sin(c_)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_registry_and_design_table():
    assert DESIGNS["sim_classic"] is G
    assert G.n_fiducials == 12
    for name, xyz in MODEL_TABLE.items():
        np.testing.assert_array_equal(G.design_m[G.index(name)], xyz)
    assert [G.fiducials[i] for i, r in enumerate(G.roles) if r == "kite"] == KITES
    assert G.roles[G.index("S1")] == G.roles[G.index("S7")] == "science_siderostat"
    assert G.roles[G.index("S2")] == G.roles[G.index("S6")] == "guide_a_siderostat"
    assert G.roles[G.index("S3")] == G.roles[G.index("S5")] == "guide_b_siderostat"
    assert G.roles[G.index("R")] == "roll_fiducial"


def test_baselines_are_end_minus_start():
    pairs = [(G.fiducials[a], G.fiducials[b]) for a, b in G.baselines]
    assert pairs == [("S1", "S7"), ("S2", "S6"), ("S3", "S5")]
    np.testing.assert_allclose(
        G.design_baselines_m, [[10.0, 0, 0], [7.6, 0, 0], [4.4, 0, 0]], rtol=0, atol=1e-15
    )
    np.testing.assert_allclose(G.design_baseline_lengths_m, [10.0, 7.6, 4.4], rtol=1e-15)


def test_gauges_are_the_38_of_spec():
    named = [frozenset((G.fiducials[a], G.fiducials[b])) for a, b in G.gauges]
    assert len(named) == 38
    assert len(set(named)) == 38, "duplicate gauge"
    expected = {frozenset((k, s)) for k in KITES for s in SIDEROSTATS}
    expected |= {frozenset(p) for p in itertools.combinations(KITES, 2)}
    expected |= {frozenset((k, "R")) for k in KITES}
    assert set(named) == expected
    kinds = [sorted(G.roles[i] == "kite" for i in g) for g in G.gauges]
    assert kinds.count([False, True]) == 32 and kinds.count([True, True]) == 6


def test_gauge_lengths_against_direct_distances():
    rng = np.random.default_rng(3)
    pos = G.design_m + rng.normal(0.0, 0.1, (5, 12, 3))
    got = gauge_lengths(torch.tensor(pos)).numpy()
    ref = np.empty((5, 38))
    for m, (a, b) in enumerate(G.gauges):
        for i in range(5):
            ref[i, m] = math.dist(pos[i, a], pos[i, b])
    np.testing.assert_allclose(got, ref, rtol=1e-15, atol=0)


def test_as_built_offsets_reproducible_and_gaussian():
    a = as_built_offsets_m(7, 3e-6)
    assert a.shape == (12, 3)
    np.testing.assert_array_equal(a, as_built_offsets_m(7, 3e-6))
    assert not np.array_equal(a, as_built_offsets_m(8, 3e-6))
    np.testing.assert_allclose(as_built_offsets_m(7, 6e-6), 2 * a, rtol=1e-15)
    draws = np.concatenate([as_built_offsets_m(s, 3e-6).ravel() for s in range(100)])
    # 3600 draws: the sample std has relative error 1/sqrt(2N) = 1.2 %; allow 4 sigma (5 %),
    # the mean has error sigma/sqrt(N) = 1.7 % of sigma; allow 4 sigma.
    assert abs(draws.std() / 3e-6 - 1.0) < 0.05
    assert abs(draws.mean()) < 4 * 3e-6 / math.sqrt(draws.size)


def test_small_rotation_is_rx_ry_rz_and_inverts():
    rng = np.random.default_rng(5)
    ang = rng.normal(0.0, 0.3, (20, 3))
    got = small_rotation(torch.tensor(ang)).numpy()
    for i in range(20):
        ref = _rx(ang[i, 0]) @ _ry(ang[i, 1]) @ _rz(ang[i, 2])
        np.testing.assert_allclose(got[i], ref, rtol=0, atol=2e-16)
    back = angles_from_rotation(torch.tensor(got)).numpy()
    np.testing.assert_allclose(back, ang, rtol=0, atol=1e-15)


def test_single_axis_angle_is_the_exact_axis_rotation():
    for axis in range(3):
        ang = np.zeros(3)
        ang[axis] = 3.7 * ARCSEC
        got = small_rotation(torch.tensor(ang)).numpy()
        ref = Rotation.from_rotvec(ang).as_matrix()
        np.testing.assert_allclose(got, ref, rtol=0, atol=3e-16)


def test_rocking_peak_is_amplitude_and_constant_0_6495():
    # Peak of the bare shape sin(2x) sin^2(x) found numerically, independent of the module.
    res = minimize_scalar(
        lambda x: -math.sin(2 * x) * math.sin(x) ** 2,
        bounds=(0, math.pi / 2),
        method="bounded",
        options={"xatol": 1e-12},
    )
    peak = -res.fun
    assert round(peak, 4) == 0.6495  # the model's constant is right to its 4 digits
    assert abs(ROCK_SHAPE_PEAK - peak) < 1e-15
    amp = 1.0 * ARCSEC
    for slot in range(4):
        for sign in (1.0, -1.0):

            def f(t, slot=slot, sign=sign):
                a = rocking_angles(torch.tensor([t], dtype=torch.float64), amp, 20.0)
                return -sign * a.sum().item()

            r = minimize_scalar(
                f, bounds=(20.0 * slot, 20.0 * slot + 20.0), method="bounded",
                options={"xatol": 1e-9},
            )  # fmt: skip
            assert abs(-r.fun - amp) < 1e-12 * amp


def test_rocking_axis_sequence_one_axis_at_a_time():
    t = 0.013 + 0.02 * torch.arange(6000, dtype=torch.float64)
    a = rocking_angles(t, ARCSEC, 20.0)
    nonzero = a != 0
    assert torch.all(nonzero.sum(-1) <= 1)
    slot = torch.floor(t / 20.0).long()
    assert torch.all(a[torch.arange(t.numel()), slot % 3].abs() == a.abs().sum(-1))
    assert torch.all(a.abs().sum(-1) > 0)  # never zero away from the slot ends
    # the formula at one sample, from the model's expression with its constant
    s = 45.3 - 40.0
    ref = ARCSEC / 0.6495 * math.sin(2 * math.pi * s / 20) * math.sin(math.pi * s / 20) ** 2
    got = rocking_angles(torch.tensor(45.3, dtype=torch.float64), ARCSEC, 20.0)[2].item()
    assert abs(got - ref) < 4e-5 * ARCSEC  # 0.6495 vs 3√3/8 differ by 2.9e-5


def _max_second_difference(theta: np.ndarray, h: float) -> float:
    return float(np.abs(np.diff(theta, 2, axis=0)).max() / h**2)


def test_rocking_angle_and_rate_continuous_across_slots():
    amp, T = ARCSEC, 20.0
    h = 1e-3
    # A bound on |θ''| of the smooth profile: (A/peak) (π/T)^2 max|d²/dx² sin(2x)sin²x|,
    # the latter found on a fine grid (< 4.7); a rate jump Δ at a boundary would show up as
    # a second difference Δ/h, i.e. 1000 times the bound for a bare-sine switch.
    x = np.linspace(0, np.pi, 200001)
    f2 = np.gradient(np.gradient(np.sin(2 * x) * np.sin(x) ** 2, x), x)
    bound = amp / ROCK_SHAPE_PEAK * (math.pi / T) ** 2 * np.abs(f2).max()
    for k in range(1, 6):
        t = torch.arange(-200, 201, dtype=torch.float64) * h + k * T
        theta = rocking_angles(t, amp, T).numpy()
        assert _max_second_difference(theta, h) < 1.01 * bound
        # one-sided finite-difference rates agree at the boundary (both vanish)
        rate_left = (theta[200] - theta[199]) / h
        rate_right = (theta[201] - theta[200]) / h
        assert np.abs(rate_left - rate_right).max() < 1e-6 * (2 * math.pi * amp / T)
    # The detector works: a bare sine switching axis at the boundary fails it.
    t = np.arange(-200, 201) * h + T
    bare = np.zeros((t.size, 3))
    bare[t < T, 0] = amp * np.sin(2 * np.pi * t[t < T] / T)
    bare[t >= T, 1] = amp * np.sin(2 * np.pi * (t[t >= T] - T) / T)
    assert _max_second_difference(bare, h) > 100 * bound


def test_true_attitude_rotates_about_the_body_axis():
    R_sched = torch.tensor(Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix())
    amp = 2.0 * ARCSEC
    for t_s, axis in ((7.0, 0), (27.0, 1), (47.0, 2), (67.0, 0)):
        t = torch.tensor(t_s, dtype=torch.float64)
        theta = rocking_angles(t, amp, 20.0)[axis].item()
        R_true = true_attitude(R_sched, t, amp, 20.0).numpy()
        e = np.eye(3)[axis]
        # the rotation axis (body) keeps its inertial direction; the other axes turn by θ
        np.testing.assert_allclose(R_true @ e, R_sched.numpy() @ e, rtol=0, atol=1e-16)
        other = np.eye(3)[(axis + 1) % 3]
        sinang = np.linalg.norm(np.cross(R_true @ other, R_sched.numpy() @ other))
        assert abs(math.asin(sinang) - abs(theta)) < 1e-15
        rel = R_sched.numpy().T @ R_true
        np.testing.assert_allclose(Rotation.from_matrix(rel).as_rotvec(), theta * e, atol=3e-16)


def test_roll_angle_of_planted_rotation():
    rng = np.random.default_rng(11)
    R_sched = Rotation.random(8, random_state=12).as_matrix()
    ang = rng.normal(0.0, 5.0 * ARCSEC, (8, 3))
    rel = np.stack([_rx(a) @ _ry(b) @ _rz(c) for a, b, c in ang])
    R_true = R_sched @ rel
    got = roll_angle(torch.tensor(R_sched), torch.tensor(R_true)).numpy()
    # products of order-one matrices: a few ulp of 1 (1e-16 rad = 2e-5 µas)
    np.testing.assert_allclose(got, ang[:, 0], rtol=0, atol=5e-16)
    # during rocking: roll in x slots, zero in y and z slots
    t = torch.tensor([5.0, 25.0, 45.0, 65.0], dtype=torch.float64)
    Rs = torch.tensor(R_sched[:4])
    roll = roll_angle(Rs, true_attitude(Rs, t, ARCSEC, 20.0)).numpy()
    theta = rocking_angles(t, ARCSEC, 20.0).numpy()
    np.testing.assert_allclose(roll, [theta[0, 0], 0, 0, theta[3, 0]], rtol=0, atol=5e-16)


def test_vibration_draws_and_values():
    f = vibration_frequencies_hz(3, 800.0, 1200.0)
    assert f.shape == (12, 3) and f.min() >= 800.0 and f.max() <= 1200.0
    np.testing.assert_array_equal(f, vibration_frequencies_hz(3, 800.0, 1200.0))
    ph = vibration_phases_rad(3, [4, 9, 4])
    assert ph.shape == (3, 12, 3) and ph.min() >= 0.0 and ph.max() < 2 * np.pi
    np.testing.assert_array_equal(ph[0], ph[2])  # one tile, one set of phases
    assert not np.array_equal(ph[0], ph[1])
    np.testing.assert_array_equal(ph[1], vibration_phases_rad(3, [9])[0])  # batch-independent
    t = torch.tensor(
        [[0.0, 1.25e-4, 312.0006875], [5.0, 6.0, 7.0], [0.5, 0.25, 0.125]], dtype=torch.float64
    )
    got = vibration_m(t, torch.tensor(f), torch.tensor(ph), 1e-9).numpy()
    assert got.shape == (3, 3, 12, 3)
    tn = t.numpy()
    ref = 1e-9 * np.sin(2 * np.pi * f[None, None] * tn[:, :, None, None] + ph[:, None])
    # the phase 2πft reaches 2e6 rad at t = 312 s; float64 rounds it to ~4e-10 rad, i.e.
    # ~4e-19 m of a 1 nm sinusoid, whatever the order of the products
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-18)


@pytest.mark.parametrize("factor", [-1.0, 0.0, 2.5])
def test_rocking_is_linear_in_amplitude(factor):
    t = torch.tensor([5.0, 25.0, 47.5], dtype=torch.float64)
    a = rocking_angles(t, factor * ARCSEC, 20.0)
    ref = rocking_angles(t, ARCSEC, 20.0)
    np.testing.assert_allclose(a.numpy(), factor * ref.numpy(), rtol=1e-15, atol=0)
