"""The surrogate against the full simulator (model §12) and its calibration file (model §14)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fastsim.law import DEFAULT_CALIBRATION, REQUIRED_FIELDS, WhiteLightLaw, load_law
from fastsim.run import simulate_batch_fast
from fullsim.mission.config import load_config
from fullsim.mission.schedule import make_schedule
from fullsim.run import simulate_batch
from tests.helpers import CONFIGS, NO_ERRORS


@pytest.fixture(scope="module")
def small():
    cfg = load_config(CONFIGS / "nominal.toml").with_overrides(schedule={"n_tiles": 60})
    return cfg, make_schedule(cfg)


def rows(sched, sl, mag=None):
    rt = sched.obs_true.iloc[sl].reset_index(drop=True).copy()
    ra = sched.obs_apriori.iloc[sl].reset_index(drop=True).copy()
    if mag is not None:
        rt["mag"] = mag
        ra["mag"] = mag
    gm = sched.catalog_true["mag"].to_numpy()[np.stack([rt.guide_a_id, rt.guide_b_id], 1)]
    return rt, ra, gm


def test_shared_processing_is_shared(small):
    """White-light law zero, every other error off but the catalog: both fidelities give the
    same regularised delays to < 1 pm (rocking and vibration on)."""
    cfg, sched = small
    errs = dict(NO_ERRORS, catalog=True)
    cfg = cfg.with_overrides(
        errors=errs, fringe={"perfect_fringe": True}, schedule={"integration_s": 2.0}
    )
    rt, ra, gm = rows(sched, slice(0, 6))
    full = simulate_batch(cfg, 3, rt, ra, gm).delays
    fast = simulate_batch_fast(cfg, 3, rt, ra, gm, law=WhiteLightLaw(0.0, 5.0, 0.5)).delays
    # The catalog error makes the delays differ from B_reg·S by µm: a real check.
    assert np.min(np.abs(full["delay_m"] - full["true_catalog_delay_m"])) > 1e-8
    np.testing.assert_allclose(fast["delay_m"], full["delay_m"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("mag", [7.0, 12.0])
def test_fidelities_agree_on_noise_per_magnitude(small, mag):
    """Same schedule and seed, shipped calibration, every error on but the fixed delay-line
    zero points (common to both and µm-sized, they would hide the comparison): the mean formal
    error and the RMS of (reported − truth) agree per magnitude."""
    cfg, sched = small
    cfg = cfg.with_overrides(
        errors={"delay_line_zero_sigma_m": 0.0, "catalog": False},
        schedule={"integration_s": 4.0},
    )
    n = 16
    rt, ra, gm = rows(sched, slice(0, n), mag)
    full = simulate_batch(cfg, 5, rt, ra, gm).delays
    fast = simulate_batch_fast(cfg, 5, rt, ra, gm).delays
    # Formal errors: each is std/√n of ≥ 40 readouts, ~11% per observation; the mean of 16
    # has ~3% scatter, so 15% is a > 3σ band for the difference of two such means.
    f_full, f_fast = full["sigma_m"].mean(), fast["sigma_m"].mean()
    assert abs(f_fast / f_full - 1) < 0.15, (f_full, f_fast)
    # RMS over 16 observations: relative standard error 1/√(2·16) = 18% each; the ratio of
    # two has ~25%: a factor 2 is a > 3σ band.  The errors here are not only white light:
    # the attitude noise from the guides enters both through the same DP code.
    e_full = np.sqrt(np.mean((full["delay_m"] - full["true_delay_m"]) ** 2))
    e_fast = np.sqrt(np.mean((fast["delay_m"] - fast["true_delay_m"]) ** 2))
    assert 0.5 < e_fast / e_full < 2.0, (e_full, e_fast)


def test_shipped_calibration_provenance():
    law, rec = load_law()
    assert rec["command"].startswith(("simsim calibrate", "python -m calibrate"))
    assert rec["n_observations"] >= 24
    assert set(rec["magnitudes"]) >= {7.0, 8.0, 9.0, 10.0, 11.0, 12.0}
    assert law.A_nm > 0 and law.B > 0
    assert "config_toml" in rec and "data" in rec


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda r: r.pop("A_nm"), "missing field 'A_nm'"),
        (lambda r: r.update(B="five"), "field 'B'"),
        (lambda r: r.update(C=float("nan")), "field 'C'"),
        (lambda r: r.update(n_observations=-3), "field 'n_observations'"),
        (lambda r: r.pop("command"), "missing field 'command'"),
    ],
)
def test_malformed_calibration_refused(tmp_path, change, needle):
    rec = json.loads(DEFAULT_CALIBRATION.read_text())
    change(rec)
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(rec))
    with pytest.raises(ValueError, match=needle):
        load_law(p)


def test_required_fields_cover_the_show_keys():
    for key in ("A_nm", "A_err_nm", "B", "B_err", "C", "C_err", "n_observations", "created",
                "command"):  # fmt: skip
        assert key in REQUIRED_FIELDS


@pytest.mark.slow
def test_grid_fit_catalog_error_agrees_between_fidelities(tmp_path):
    """A small rigid network (25° FoR, 200 stars, 1 s integrations) through both fidelities
    and the grid fit: the catalog position errors agree.

    Tolerance: each err_pos is an RMS over 200 stars × 2 coordinates, relative scatter
    1/√(2·400) ≈ 3.5 % if independent; the two runs share the schedule but not the noise, and
    the surrogate's law averages the fullsim fringe errors, so a ±35 % band is a loose
    model-level check rather than a statistical one (~10σ); the measured ratio is printed.
    """
    from fullsim.mission.schedule import write_schedule
    from gridfit.app import run_gridfit
    from studies.mission import run_mission

    cfg = load_config(CONFIGS / "test.toml").with_overrides(
        sky={"n_grid": 200, "n_guide": 1000},
        schedule={"n_tiles": 500, "n_fields": 60, "for_radius_deg": 25.0, "integration_s": 1.0},
        fastsim={"step_ms": 10.0},
    )
    sched = make_schedule(cfg)
    sdir = tmp_path / "schedule"
    write_schedule(sched, cfg, sdir, cfg.run.seed)
    errs = {}
    for fid in ("full", "fast"):
        run_mission(cfg, cfg.run.seed, fid, sdir, tmp_path / fid, batch=512,
                    scheduler="synchronous", progress=False)  # fmt: skip
        s = run_gridfit(tmp_path / f"gf_{fid}", sdir, delays_path=tmp_path / fid /
                        "delays.parquet", config=cfg, progress=False)  # fmt: skip
        errs[fid] = s["err_pos_uas"]
    print(f"\n[grid fit] err_pos fullsim {errs['full']:.3f} µas, fastsim {errs['fast']:.3f} µas")
    assert 0.65 < errs["fast"] / errs["full"] < 1.35
