"""The full 1 kHz simulator end to end (model §5-10), against independent references.

The references: the schedule's own B_reg·S (no simulator code), an independent numpy model of
the rocking baseline built from the model's formulas with scipy rotations, and physical
invariants (lock held; a broken predictor loses it; batching does not change a bit).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fullsim.dp import Predictor
from fullsim.mission.config import load_config
from fullsim.mission.delayfile import FLAG_LOCK_LOSS
from fullsim.mission.schedule import make_schedule
from fullsim.mission.sky import ARCSEC_RAD
from fullsim.run import simulate_batch
from tests.helpers import CONFIGS, NO_ERRORS


@pytest.fixture(scope="module")
def nominal_small():
    cfg = load_config(CONFIGS / "nominal.toml").with_overrides(schedule={"n_tiles": 40})
    return cfg, make_schedule(cfg)


def guide_mags(sched, rows):
    return sched.catalog_true["mag"].to_numpy()[np.stack([rows.guide_a_id, rows.guide_b_id], 1)]


def run(cfg, sched, sl, rows_ap=None, **kw):
    rt = sched.obs_true.iloc[sl]
    ra = sched.obs_apriori.iloc[sl] if rows_ap is None else rows_ap
    return simulate_batch(cfg, cfg.run.seed, rt, ra, guide_mags(sched, rt), **kw)


def short(cfg, seconds, **sections):
    sections.setdefault("schedule", {})["integration_s"] = seconds
    return cfg.with_overrides(**sections)


def test_perfect_fringes_no_errors_give_breg_dot_true_star(nominal_small):
    cfg, sched = nominal_small
    cfg = short(cfg, 0.6, errors=dict(NO_ERRORS), fringe={"perfect_fringe": True})
    res = run(cfg, sched, slice(0, 6))
    d = res.delays
    ref = np.sum(
        sched.obs_true.iloc[:6][["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy()
        * sched.obs_true.iloc[:6][["star_x", "star_y", "star_z"]].to_numpy(),
        axis=1,
    )
    # Rocking and vibration are on: the processing must take them out to below 1 pm.
    assert np.max(np.abs(d["delay_m"] - ref)) < 1e-12
    assert (d["flags"] == 0).all()


def mean_true_baseline(rows, cfg, n_ms_lead, n_ms):
    """⟨R_sched R_rock(t) B_design⟩ over the integration, from model §4 with scipy rotations."""
    from fullsim.mission.spacecraft import SIM_CLASSIC

    b_body = SIM_CLASSIC.design_baselines_m[0]
    A = cfg.spacecraft.rock_amplitude_arcsec * ARCSEC_RAD
    T = cfg.spacecraft.rock_slot_s
    out = []
    for _, r in rows.iterrows():
        R_sched = np.stack(
            [
                r[["xbody_x", "xbody_y", "xbody_z"]].to_numpy(float),
                r[["ybody_x", "ybody_y", "ybody_z"]].to_numpy(float),
                r[["boresight_x", "boresight_y", "boresight_z"]].to_numpy(float),
            ],
            axis=1,
        )
        # Sub-step midpoints of every integration millisecond, relative to the tile start.
        t0 = r.t_start_s - r.t_tile_s
        t = t0 + (np.arange(n_ms)[:, None] + (np.arange(8) + 0.5) / 8) * 1e-3
        t = t.ravel()
        slot = np.floor(t / T)
        s = t - slot * T
        theta = A / (3 * np.sqrt(3) / 8) * np.sin(2 * np.pi * s / T) * np.sin(np.pi * s / T) ** 2
        axes = np.eye(3)[(slot % 3).astype(int)]
        rot = Rotation.from_rotvec(axes * theta[:, None])
        out.append(R_sched @ rot.apply(b_body).mean(axis=0))
    return np.array(out)


def test_science_catalog_error_enters_through_true_baseline(nominal_small):
    cfg, sched = nominal_small
    errs = dict(NO_ERRORS, catalog=True)
    cfg = short(cfg, 0.6, errors=errs, fringe={"perfect_fringe": True})
    cfg = cfg.with_overrides(errors={"vibration": False})
    sl = slice(0, 6)
    # Only the science star's catalog error: guides at their true positions.
    ra = sched.obs_apriori.iloc[sl].copy()
    for g in ("guide_a", "guide_b"):
        for c in "xyz":
            ra[f"{g}_{c}"] = sched.obs_true.iloc[sl][f"{g}_{c}"].to_numpy()
    res = run(cfg, sched, sl, rows_ap=ra)
    rt = sched.obs_true.iloc[sl]
    s_true = rt[["star_x", "star_y", "star_z"]].to_numpy()
    s_cat = ra[["star_x", "star_y", "star_z"]].to_numpy()
    breg = ra[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy()
    b_mean = mean_true_baseline(rt, cfg, cfg.instrument.lead_in_ms, 600)
    ref = np.sum(breg * s_cat, 1) + np.sum(b_mean * (s_true - s_cat), 1)
    d = res.delays["delay_m"].to_numpy()
    # The catalog term itself is ~µm: the check is meaningful at the pm level.
    assert np.min(np.abs(np.sum(b_mean * (s_true - s_cat), 1))) > 1e-7
    assert np.max(np.abs(d - ref)) < 1e-12


def test_noise_free_fringes_exact_without_motion(nominal_small):
    """Noise-free fringes of a still spacecraft: the fringe fit is exact (δ constant in a ramp).

    With photon and readout noise off, FRING's noise model has none either, so its bias
    corrections vanish (they would otherwise subtract a bias that is not there, ~0.1 nm).
    """
    cfg, sched = nominal_small
    errs = dict(NO_ERRORS, vibration=False, rocking=False)
    cfg = short(cfg, 0.6, errors=errs)
    d = run(cfg, sched, slice(0, 6)).delays
    assert np.max(np.abs(d["delay_m"] - d["true_catalog_delay_m"])) < 1e-12


def test_noise_free_fringes_smearing_error(nominal_small, capsys):
    """Noise-free fringes of the rocking, vibrating spacecraft: what is left is fringe smearing.

    The delay line is held for a millisecond while the geometric delay moves by up to ~20 nm
    (rocking), so the fringe drifts across the ramp and the constant-δ fit is biased.
    """
    cfg, sched = nominal_small
    cfg = short(cfg, 0.6, errors=dict(NO_ERRORS))
    res = run(cfg, sched, slice(0, 6), diagnostics=True)
    d = res.delays
    err = d["delay_m"] - d["true_catalog_delay_m"]
    r = res.readouts
    per_ro = r["resid_wl_m"] - r["resid_true_m"]
    with capsys.disabled():
        print(
            f"\n[fringe smearing] |d_reg - B_reg.S| max {np.max(np.abs(err)) * 1e12:.1f} pm, "
            f"rms {np.sqrt(np.mean(err**2)) * 1e12:.1f} pm; readout dd_est - dd_true rms "
            f"{np.sqrt(np.mean(per_ro**2)) * 1e12:.1f} pm"
        )
    # Far below one readout's photon error (~5 nm at 12th magnitude), yet not zero.
    assert 1e-12 < np.max(np.abs(err)) < 0.5e-9


def pitch_slot_rows(cfg, sched, n, seconds):
    """Observations whose simulated span starts inside a pitch slot with ``seconds`` left."""
    o = sched.obs_true
    t0 = o["t_start_s"] - o["t_tile_s"] - cfg.instrument.lead_in_ms * 1e-3
    T = cfg.spacecraft.rock_slot_s
    slot = np.floor(t0 / T)
    ok = (slot % 3 == 1) & ((slot + 1) * T - t0 > seconds)
    return np.flatnonzero(ok.to_numpy())[:n]


def test_lock_held_through_pitch_rocking_all_errors_on(nominal_small):
    """Fast version: 4 s of the fastest delay motion (pitch rocking), every error on."""
    cfg, sched = nominal_small
    cfg = short(cfg, 4.0)
    idx = pitch_slot_rows(cfg, sched, 2, 4.1)
    res = run(cfg, sched, idx, diagnostics=True)
    d = res.delays
    assert (d["n_readouts"] == 40).all()
    assert (d["flags"] & FLAG_LOCK_LOSS == 0).all()
    assert np.nanmax(np.abs(res.readouts["resid_true_m"])) < 128e-9


@pytest.mark.slow
def test_lock_held_through_full_observation_all_errors_on(nominal_small):
    cfg, sched = nominal_small
    res = run(cfg, sched, slice(0, 2), diagnostics=True)
    d = res.delays
    assert (d["n_readouts"] == 300).all()
    assert (d["n_lost_readouts"] == 0).all() and (d["n_guide_lost_ms"] == 0).all()
    assert (d["flags"] & FLAG_LOCK_LOSS == 0).all()
    # The residual white-light delay stays well inside a quarter of the shortest wavelength.
    assert np.nanmax(np.abs(res.readouts["resid_true_m"])) < 128e-9


class HeldPredictor(Predictor):
    """Broken feed-forward: holds the first value for ever (no tracking of the rocking)."""

    def predict(self, t_ms):
        if not hasattr(self, "_held"):
            self._held = self.latest.clone()
        return self._held


def test_broken_predictor_triggers_lock_loss(nominal_small):
    cfg, sched = nominal_small
    cfg = short(cfg, 2.0)
    idx = pitch_slot_rows(cfg, sched, 2, 2.1)
    res = run(cfg, sched, idx, predictor_factory=HeldPredictor)
    d = res.delays
    assert (d["flags"] & FLAG_LOCK_LOSS != 0).all()
    assert (d["n_lost_readouts"] > 0).all()


def test_batch_size_does_not_change_a_bit(nominal_small):
    cfg, sched = nominal_small
    cfg = short(cfg, 0.3)
    big = run(cfg, sched, slice(0, 32)).delays
    for k in (0, 5, 31):
        one = run(cfg, sched, slice(k, k + 1)).delays
        for col in ("delay_m", "sigma_m", "true_delay_m", "closure_max_m"):
            assert one[col].to_numpy()[0] == big[col].to_numpy()[k], (k, col)


@pytest.mark.gpu
def test_cpu_and_cuda_agree(nominal_small):
    cfg, sched = nominal_small
    cfg = short(cfg, 0.3)
    cpu = run(cfg, sched, slice(0, 4)).delays
    gpu = run(cfg, sched, slice(0, 4), device="cuda").delays
    np.testing.assert_allclose(gpu["delay_m"], cpu["delay_m"], rtol=0, atol=1e-13)
    assert torch.cuda.is_available()


def test_small_rotation_of_rows_matches_scipy():
    from fullsim.gen import rotate_rows_small

    rng = np.random.default_rng(2)
    v = rng.normal(size=(50, 3))
    for scale in (1e-6, 5e-6, 3e-5):
        rv = rng.normal(size=(50, 3)) * scale
        ref = Rotation.from_rotvec(rv).inv().apply(v)  # Rᵀ v
        got = rotate_rows_small(torch.tensor(v), torch.tensor(rv)).numpy()
        # Rounding level of |v| ~ 3 (both sides round): a few ulp.
        np.testing.assert_allclose(got, ref, rtol=0, atol=4e-15)
