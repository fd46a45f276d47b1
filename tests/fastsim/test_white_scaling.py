"""The surrogate's white metrology errors scale as 1/√(τ / 1 ms) (model.md, Surrogate; model §12).

Reference: the configuration's σ (errors.gauge_white_m, errors.delay_line_white_m,
spacecraft.roll_sigma_arcsec) divided by √τ.  Checked (1) on :func:`fullsim.whpert.metrology`
itself with independent standard normals, and (2) on the real surrogate loop: the metrology
functions :func:`fastsim.run.simulate_batch_fast` calls are wrapped so that every call's
measured minus true values (less the walks and fixed offsets) are recorded, with the
surrogate's own normals.

Tolerance: the sample standard deviation of n normals (known zero mean) has relative standard
error 1/√(2n); each check allows 5 of those (two-sided false alarm 6e-7 per check).  The
scales compared differ by factors √10 ≈ 3.2, far outside every band.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import fastsim.run
from fastsim.law import WhiteLightLaw
from fastsim.run import simulate_batch_fast
from fullsim.batch import prepare_batch
from fullsim.dp import Processing, _canonical_basis
from fullsim.mission.sky import ARCSEC_RAD
from fullsim.whpert import N_GAUGE, N_LINES, N_WALK, mapped_white_factor, metrology

N_SIGMA = 5.0
SEED = 3
N_ROWS = 12


def _check_sd(x, sd: float, what) -> None:
    x = np.asarray(x).ravel()
    ratio = math.sqrt(np.mean(x * x)) / sd
    tol = N_SIGMA / math.sqrt(2 * x.size)
    assert abs(ratio - 1.0) < tol, (what, ratio, tol, x.size)


def _sigmas(cfg) -> dict[str, float]:
    e = cfg.errors
    return {
        "gauge": e.gauge_white_m,
        "line": e.delay_line_white_m,
        "roll": cfg.spacecraft.roll_sigma_arcsec * ARCSEC_RAD,
    }


@pytest.fixture(scope="module")
def batch(config_test_scale, schedule_test_scale):
    rt = schedule_test_scale.obs_true.iloc[:N_ROWS].reset_index(drop=True)
    ra = schedule_test_scale.obs_apriori.iloc[:N_ROWS].reset_index(drop=True)
    ids = np.stack([rt.guide_a_id, rt.guide_b_id], 1)
    gm = schedule_test_scale.catalog_true["mag"].to_numpy()[ids]
    return config_test_scale, rt, ra, gm


def _setup(cfg, rt, ra, tau):
    return prepare_batch(cfg, SEED, rt, ra, step_ms=float(tau), n_sub=1, noise_prefix="fast")


@pytest.mark.parametrize("tau", [1, 10, 100])
def test_metrology_white_error_scales(batch, tau):
    """metrology(..., white_scale = 1/√τ) over 300 draws of 12 rows: sd σ/√τ for the 38
    gauges (137 k samples, ±1 %), 3 delay lines (±3.4 %) and the roll (±5.9 %); τ = 1 uses
    the default white_scale."""
    cfg, rt, ra, _ = batch
    su = _setup(cfg, rt, ra, tau)
    B = su.B
    rng = np.random.default_rng(100 + tau)
    zeros = torch.zeros(B, dtype=torch.float64)
    gauge = torch.zeros(B, N_GAUGE, dtype=torch.float64)
    line = torch.zeros(B, N_LINES, dtype=torch.float64)
    walk = torch.zeros(B, N_WALK, dtype=torch.float64)
    kw = {} if tau == 1 else {"white_scale": 1.0 / math.sqrt(tau)}
    out = {"gauge": [], "line": [], "roll": []}
    for _ in range(300):
        zg, zl, zr = (torch.from_numpy(rng.standard_normal(s)) for s in ((B, 38), (B, 3), B))
        g, ln, r = metrology(su, gauge, line, zeros, walk, zg, zl, zr, **kw)
        out["gauge"].append(g.numpy())
        out["line"].append((ln - su.line_offset).numpy())
        out["roll"].append(r.numpy())
    for name, sd in _sigmas(cfg).items():
        _check_sd(np.stack(out[name]), sd / math.sqrt(tau), (name, tau))


def test_metrology_walks_and_fixed_errors_not_scaled(batch):
    """With zero normals the measured values are true + walk (+ the delay-line zero points)
    exactly, whatever white_scale; with errors.roll off the roll is exact despite z."""
    cfg, rt, ra, _ = batch
    su = _setup(cfg, rt, ra, 100)
    B = su.B
    rng = np.random.default_rng(7)
    gauge = torch.from_numpy(rng.uniform(1.0, 10.0, (B, N_GAUGE)))
    line = torch.from_numpy(rng.uniform(-5.0, 5.0, (B, N_LINES)))
    roll = torch.from_numpy(rng.normal(0.0, 1e-6, B))
    walk = torch.from_numpy(rng.normal(0.0, 1e-9, (B, N_WALK)))
    z0 = [torch.zeros(B, N_GAUGE), torch.zeros(B, N_LINES), torch.zeros(B)]
    z0 = [z.to(torch.float64) for z in z0]
    assert float(su.line_offset.abs().min()) > 0.0  # the zero points are on in this config
    g, ln, r = metrology(su, gauge, line, roll, walk, *z0, white_scale=0.1)
    np.testing.assert_allclose(g, gauge + walk[:, :N_GAUGE], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ln, line + su.line_offset + walk[:, N_GAUGE:], rtol=0, atol=1e-15)
    assert torch.equal(r, roll)
    su_off = _setup(cfg.with_overrides(errors={"roll": False}), rt, ra, 100)
    _, _, r = metrology(su_off, gauge, line, roll, walk, *z0[:2], torch.ones(B), white_scale=0.1)
    assert torch.equal(r, roll)


# (τ ms, integration s, steps = lead-in ⌈50 ms / τ⌉ + integration / τ)
@pytest.mark.parametrize(("tau", "integration_s", "n_steps"), [(10, 1.0, 105), (100, 4.0, 41)])
def test_surrogate_applies_one_over_sqrt_tau(batch, monkeypatch, tau, integration_s, n_steps):
    """simulate_batch_fast at τ: every step's metrology gets white_scale = 1/√τ and the white
    errors it produces from the surrogate's own normals have sd σ/√τ (12 rows × 105 or 41
    steps: delay lines ±5.8 % / ±9.2 %, roll ±10 % / ±16 %).

    The surrogate measures its gauges in two ways: the first step of an observation explicitly
    (:func:`fullsim.whpert.gauge_metrology`: 12 × 38 errors of sd σ/√τ, ±17 %), the later ones
    only as DP's linear map W sees them (:func:`fullsim.whpert.gauge_errors_mapped`, drawn in
    the map's own 17 dimensions).  Those must have the law of σ/√τ · z W with z ~ N(0, I₃₈),
    a Gaussian of covariance (σ²/τ) WᵀW = (σ²/τ) L Lᵀ (L: the Cholesky factor of WᵀW over its
    nonzero columns, computed here by numpy, not the surrogate's QR).  Checked exactly: every
    step's mapped errors equal σ/√τ · w Lᵀ for the normals w it was handed, to rounding; and
    the w are unit normals, independent: each of the 17 components' sd within 5/√(2n)
    (n = 12 × 104 or 12 × 40 steps: ±10 % / ±16 %), every correlation within 5/√n (0.14 /
    0.23; with 136 pairs the false-alarm rate is ~10⁻⁴, and the seeds are fixed)."""
    cfg, rt, ra, gm = batch
    cfg = cfg.with_overrides(fastsim={"step_ms": tau}, schedule={"integration_s": integration_s})
    seen = {"scale_gauge": [], "scale_line": [], "gauge": [], "line": [], "roll": [],
            "mapped": [], "w": [], "map": []}  # fmt: skip
    real_g, real_m, real_l = (
        fastsim.run.gauge_metrology, fastsim.run.gauge_errors_mapped, fastsim.run.line_metrology
    )  # fmt: skip

    def spy_gauge(setup, gauge_true, walk_m, z_gauge, white_scale):
        g = real_g(setup, gauge_true, walk_m, z_gauge, white_scale=white_scale)
        seen["scale_gauge"].append(white_scale)
        seen["gauge"].append((g - gauge_true - walk_m).numpy())
        return g

    def spy_mapped(setup, white_factor, rest_t, w_gauge, white_scale):
        out = real_m(setup, white_factor, rest_t, w_gauge, white_scale=white_scale)
        seen["scale_gauge"] += [white_scale] * w_gauge.shape[1]
        # [B, P, k], steps last: the errors of every step as rows [B·k, P].
        seen["mapped"].append((out - rest_t).transpose(1, 2).flatten(0, 1).numpy())
        seen["w"].append(w_gauge.flatten(0, 1).numpy())
        if not seen["map"]:  # the map that defines the law: DP's own, built afresh
            seen["map"].append(Processing(setup, 1.0).gauge_map().numpy())
        return out

    def spy_line(setup, line_m, roll_true, walk_m, z_line, z_roll, white_scale):
        ln, r = real_l(setup, line_m, roll_true, walk_m, z_line, z_roll, white_scale=white_scale)
        # The surrogate calls it for chunks of steps: [B, k, ...], time on axis 1.
        seen["scale_line"] += [white_scale] * line_m.shape[1]
        err = ln - line_m - setup.line_offset[:, None] - walk_m
        seen["line"] += list(err.numpy().swapaxes(0, 1))
        seen["roll"] += list((r - roll_true).numpy().swapaxes(0, 1))
        return ln, r

    monkeypatch.setattr(fastsim.run, "gauge_metrology", spy_gauge)
    monkeypatch.setattr(fastsim.run, "gauge_errors_mapped", spy_mapped)
    monkeypatch.setattr(fastsim.run, "line_metrology", spy_line)
    res = simulate_batch_fast(cfg, SEED, rt, ra, gm, law=WhiteLightLaw(0.0, 5.0, 0.5))
    for key in ("scale_gauge", "scale_line"):
        assert len(seen[key]) == n_steps == res.obs_ms // N_ROWS, key
        np.testing.assert_allclose(seen[key], 1.0 / math.sqrt(tau), rtol=1e-15)
    for name, sd in _sigmas(cfg).items():
        _check_sd(np.stack(seen[name]), sd / math.sqrt(tau), (name, tau))
    # The mapped gauge errors: exactly σ/√τ · w Lᵀ, L = chol(WᵀW) over W's nonzero columns.
    w_map = seen["map"][0]
    used = np.abs(w_map).max(axis=0) > 0.0
    chol = np.linalg.cholesky(w_map[:, used].T @ w_map[:, used])
    sd = _sigmas(cfg)["gauge"] / math.sqrt(tau)
    mapped, w = np.concatenate(seen["mapped"]), np.concatenate(seen["w"])  # [n, P], [n, r]
    assert w.shape[1] == int(used.sum()) == 17
    assert np.all(mapped[:, ~used] == 0.0)
    expect = sd * (w @ chol.T)
    np.testing.assert_allclose(mapped[:, used], expect, rtol=0, atol=1e-12 * np.abs(expect).max())
    # ... and the normals handed in are unit, independent normals, component by component.
    for c in range(w.shape[1]):
        _check_sd(w[:, c], 1.0, ("gauge mapped component", c, tau))
    corr = np.corrcoef(w, rowvar=False)
    off = corr - np.eye(w.shape[1])
    assert np.abs(off).max() < N_SIGMA / math.sqrt(len(w)), (tau, np.abs(off).max(), len(w))


def test_mapped_white_factor_has_the_law_of_the_38_gauges(batch):
    """σ w R (w ~ N(0, I_r)) has the law of σ z W (z ~ N(0, I₃₈)) iff RᵀR = WᵀW: checked on
    DP's real map (38 × 18, one zero column) to rounding, with Q R = W and Qᵀ Q = I (the
    lift z = w Qᵀ of the test reference gives z W = w R) and R's diagonal positive (the unique
    factor, so CPU and CUDA draw the same errors); a map with dependent columns is refused."""
    cfg, rt, ra, _ = batch
    w_map = Processing(_setup(cfg, rt, ra, 10), 1.0).gauge_map()
    q, r = mapped_white_factor(w_map)
    assert q.shape == (N_GAUGE, 17) and r.shape == (17, w_map.shape[1])
    scale = float((w_map.T @ w_map).abs().max())
    np.testing.assert_allclose(r.T @ r, w_map.T @ w_map, rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(q @ r, w_map, rtol=0, atol=1e-13 * float(w_map.abs().max()))
    np.testing.assert_allclose(q.T @ q, torch.eye(17, dtype=torch.float64), rtol=0, atol=1e-13)
    assert torch.all(r[:, w_map.abs().amax(0) == 0] == 0)
    assert torch.all(r.diagonal() > 0)  # the unique factor, whatever the LAPACK
    dependent = torch.cat([w_map[:, :3], w_map[:, :1] * 2.0], dim=1)
    with pytest.raises(ValueError, match="linearly dependent"):
        mapped_white_factor(dependent)


def test_residual_basis_does_not_depend_on_the_decomposition():
    """DP's map takes the residual space's basis from the projector alone
    (:func:`fullsim.dp._canonical_basis`): two orthonormal bases U and U O of one 8-dimensional
    space (O orthogonal, as two eigensolvers may return for a degenerate eigenvalue) give the
    same basis to rounding, orthonormal and inside the space.  Planted: a random space of R³⁸."""
    rng = np.random.default_rng(11)
    u = np.linalg.qr(rng.standard_normal((N_GAUGE, 8)))[0]
    o = np.linalg.qr(rng.standard_normal((8, 8)))[0]
    bases = [_canonical_basis(torch.from_numpy(b @ b.T), 8).numpy() for b in (u, u @ o)]
    np.testing.assert_allclose(bases[0], bases[1], rtol=0, atol=1e-13)
    np.testing.assert_allclose(bases[0].T @ bases[0], np.eye(8), rtol=0, atol=1e-13)
    np.testing.assert_allclose(u @ (u.T @ bases[0]), bases[0], rtol=0, atol=1e-13)
