"""Tests of the model §15 studies (studies/registry.py, common.py, uncalibrated.py, wl_bias.py,
feedforward.py, study_plots.py).

Evidence used:
- the linear reuse of one σ_u = 0 simulation is checked against direct simulator runs with the
  error configured (both forms, both fidelities), to < 1 pm;
- the fit of σ_catalog = σ₀ √(1 + (σ_u/σ_k)²) is checked on planted parameters, exactly and by
  Monte Carlo of its pulls;
- the white-light bias study is checked by its statistics: corrected biases consistent with
  zero (3 standard errors, χ² over offsets) where the uncorrected visibility bias is tens of
  standard errors from zero;
- the sweep at test scale must produce every file with a finite fit, resume without redoing
  work, and give the same table on a real Dask scheduler and worker started as separate
  processes as on the embedded cluster;
- plots are read back as images of the expected pixel size with real content.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from fullsim.mission.config import load_config
from studies import study_plots
from studies.common import load_study_config, parse_option
from studies.registry import STUDIES, run_study
from studies.uncalibrated import (
    add_uncalibrated,
    catalog_law,
    fit_catalog_law,
    tile_fit_residuals,
)
from tests.helpers import ROOT

TEST_STUDY = ROOT / "configs" / "study_uncalibrated_test.toml"
SIGMA_DIRECT_M = 15e-9


@pytest.fixture(scope="module")
def study_config():
    """The test-scale study file: configuration, options and the check configuration."""
    cfg, options = load_study_config(TEST_STUDY)
    ccfg = cfg.with_overrides(**options["check"]["config"])
    return cfg, options, ccfg


@pytest.fixture(scope="module")
def schedules(study_config):
    """Schedules of the main and the check scale (a fraction of a second each)."""
    from fullsim.mission.schedule import make_schedule

    cfg, _, ccfg = study_config
    return {"fast": (cfg, make_schedule(cfg)), "full": (ccfg, make_schedule(ccfg))}


def _simulate(fidelity, cfg, sched, obs_ids):
    import torch

    from fastsim.run import simulate_batch_fast
    from fullsim.run import simulate_batch

    rows_t = sched.obs_true.iloc[obs_ids].reset_index(drop=True)
    rows_a = sched.obs_apriori.iloc[obs_ids].reset_index(drop=True)
    mags = sched.catalog_true["mag"].to_numpy()
    gm = mags[np.stack([rows_t["guide_a_id"].to_numpy(), rows_t["guide_b_id"].to_numpy()], 1)]
    run = simulate_batch_fast if fidelity == "fast" else simulate_batch
    with torch.no_grad():
        return run(cfg, cfg.run.seed, rows_t, rows_a, gm).delays


@pytest.mark.parametrize(
    "fidelity, form",
    [
        ("fast", "cubic"),
        ("fast", "random"),
        ("full", "cubic"),
        pytest.param("full", "random", marks=pytest.mark.slow),
    ],
)
def test_added_error_equals_a_direct_run(schedules, fidelity, form):
    """One σ_u = 0 run plus the per-observation term equals a run with the error (< 1 pm)."""
    cfg, sched = schedules[fidelity]
    # Whole tiles, spread over the mission: a range of field offsets and several slots.
    tiles = [3, 70, 141] if fidelity == "fast" else [10, 90]
    obs_ids = np.flatnonzero(sched.obs_true["tile_id"].isin(tiles).to_numpy())
    cfg0 = cfg.with_overrides(errors={"uncalibrated_form": "none", "uncalibrated_sigma_m": 0.0})
    cfg_u = cfg.with_overrides(
        errors={"uncalibrated_form": form, "uncalibrated_sigma_m": SIGMA_DIRECT_M}
    )
    base = _simulate(fidelity, cfg0, sched, obs_ids)
    direct = _simulate(fidelity, cfg_u, sched, obs_ids)
    added, term = add_uncalibrated(base, sched.obs_true, cfg_u, cfg.run.seed)
    # The error is large and varied, so a missing or misplaced term could not pass.
    assert np.sqrt(np.mean(term**2)) > 2e-9
    assert np.ptp(term) > 5e-9
    assert np.abs(direct["delay_m"] - base["delay_m"]).max() > 2e-9
    assert np.abs(direct["delay_m"] - added["delay_m"]).max() < 1e-12
    # Nothing else moves: formal errors to rounding, flags and truth exactly.
    np.testing.assert_allclose(direct["sigma_m"], added["sigma_m"], rtol=0, atol=1e-15)
    pd.testing.assert_frame_equal(
        direct.drop(columns=["delay_m", "sigma_m"]), added.drop(columns=["delay_m", "sigma_m"])
    )


def test_add_uncalibrated_refuses_unknown_observations(schedules):
    cfg, sched = schedules["fast"]
    delays = pd.DataFrame({"obs_id": [0, len(sched.obs_true) + 5], "delay_m": [1.0, 2.0]})
    with pytest.raises(ValueError, match="not in the schedule"):
        add_uncalibrated(delays, sched.obs_true, cfg, 1)


def test_catalog_law_fit_recovers_planted_parameters():
    sigma_u = np.array([0.0, 0.03, 0.15, 0.5, 1.5, 15.0])
    s0, sk = 1.8, 70.0
    exact = catalog_law(1e3 * sigma_u, s0, sk)
    fit = fit_catalog_law(sigma_u, exact, 0.02 * exact)
    assert fit["sigma0_uas"] == pytest.approx(s0, rel=1e-7)
    assert fit["sigma_k_pm"] == pytest.approx(sk, rel=1e-7)
    assert fit["chi2"] < 1e-10 and fit["dof"] == 4
    # Pulls over noisy replicates: unit spread if the covariance is right.  With 300
    # replicates the sample SD has a standard error of 1/√600 ≈ 0.04: a 0.2 band is 5 SE.
    rng = np.random.default_rng(20261213)
    err = 0.03 * exact
    pulls = []
    for _ in range(300):
        y = exact + err * rng.standard_normal(len(exact))
        f = fit_catalog_law(sigma_u, y, err)
        # Unscaled errors: undo the χ² scaling the fit applies when χ²/dof > 1.
        scale = math.sqrt(f["chi2_reduced"]) if f["errors_scaled_by_chi2"] else 1.0
        pulls.append(
            [
                (f["sigma0_uas"] - s0) / (f["sigma0_err_uas"] / scale),
                (f["sigma_k_pm"] - sk) / (f["sigma_k_err_pm"] / scale),
            ]
        )
    pulls = np.asarray(pulls)
    assert np.all(np.abs(pulls.std(axis=0) - 1.0) < 0.2)
    assert np.all(np.abs(pulls.mean(axis=0)) < 5.0 / math.sqrt(300))


def _planted_tiles(n_tiles: int, per_tile: int, seed: int = 3):
    """Star directions within 7.5° of each tile's boresight, a planted C and δB per tile."""
    rng = np.random.default_rng(seed)
    tile = np.repeat(np.arange(n_tiles) * 7 + 2, per_tile)  # ids not 0..n-1, unsorted below
    bore = rng.standard_normal((n_tiles, 3))
    bore /= np.linalg.norm(bore, axis=1, keepdims=True)
    s_dir = bore[np.repeat(np.arange(n_tiles), per_tile)] + 0.13 * rng.standard_normal(
        (n_tiles * per_tile, 3)
    )
    s_dir /= np.linalg.norm(s_dir, axis=1, keepdims=True)
    c = rng.normal(0.0, 1e-6, n_tiles)[np.repeat(np.arange(n_tiles), per_tile)]
    db = rng.normal(0.0, 1e-7, (n_tiles, 3))[np.repeat(np.arange(n_tiles), per_tile)]
    order = rng.permutation(len(tile))
    return tile[order], s_dir[order], (c + (db * s_dir).sum(1))[order], rng


def test_tile_fit_removes_planted_tile_terms_exactly():
    tile, s_dir, planted, _ = _planted_tiles(40, 9)
    sigma = np.full(len(tile), 3e-10)
    resid, used, dof = tile_fit_residuals(planted, sigma, tile, s_dir)
    assert used.all() and dof == len(tile) - 4 * 40
    # µm-level tile terms leave float64 rounding only (the tile fits are well conditioned
    # enough at 7.5°: residuals < 1e-15 m against 1e-6 m terms).
    assert np.abs(resid).max() < 1e-15


def test_tile_fit_chi2_of_white_noise_is_one():
    """Planted tile terms plus white noise of known σ: χ²/dof = 1 within 4 SE, √(2/dof)."""
    tile, s_dir, planted, rng = _planted_tiles(600, 13)
    sigma = rng.uniform(2e-10, 6e-10, len(tile))
    err = planted + sigma * rng.standard_normal(len(tile))
    resid, used, dof = tile_fit_residuals(err, sigma, tile, s_dir)
    chi2 = np.sum((resid[used] / sigma[used]) ** 2) / dof
    assert abs(chi2 - 1.0) < 4.0 * math.sqrt(2.0 / dof), chi2
    # A tile of four observations has no residual freedom: left out, NaN.
    tile4, s4, p4, _ = _planted_tiles(2, 4)
    r4, used4, dof4 = tile_fit_residuals(p4, np.full(8, 1e-10), tile4, s4)
    assert not used4.any() and dof4 == 0 and np.isnan(r4).all()


def test_fit_needs_two_sigma_values():
    with pytest.raises(ValueError, match="two or more"):
        fit_catalog_law([1.5, 1.5], [3.0, 3.1], [0.1, 0.1])


# ------------------------------------------------------------------------------------------
# The sweep at test scale


def _png(path: Path, size_in: tuple[float, float]) -> np.ndarray:
    img = np.asarray(Image.open(path).convert("RGB"))
    w, h = (round(v * study_plots.DPI) for v in size_in)
    assert img.shape == (h, w, 3), path
    # Real content: a good share of the pixels is not background white, in several colours.
    ink = (img < 250).any(axis=-1)
    assert ink.mean() > 0.02, path
    packed = img[..., 0].astype(np.int32) << 16 | img[..., 1].astype(np.int32) << 8 | img[..., 2]
    assert len(np.unique(packed)) > 50, path
    return img


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """The test-scale study in process (main sweep and full-simulator check)."""
    out = tmp_path_factory.mktemp("uncal") / "study"
    t0 = time.perf_counter()
    summary = run_study(
        "uncalibrated-delay", TEST_STUDY, out, scheduler="synchronous", progress=False
    )
    return out, summary, time.perf_counter() - t0


def test_sweep_writes_every_output_and_a_finite_fit(sweep, study_config):
    out, s, _ = sweep
    _, options, _ = study_config
    for name in ("results.parquet", "results.csv", "summary.json", "config.toml",
                 "uncalibrated_delay.png", "check/config.toml"):  # fmt: skip
        assert (out / name).is_file(), name
    assert load_config(out / "config.toml").schedule.n_tiles == 150
    on_disk = json.loads((out / "summary.json").read_text())
    for key in ("sigma0_uas", "sigma0_err_uas", "sigma_k_pm", "sigma_k_err_pm"):
        assert math.isfinite(on_disk[key]) and on_disk[key] > 0, key
        assert on_disk[key] == s[key]
    for fit in s["fits"].values():
        assert all(math.isfinite(fit[k]) for k in ("sigma0_err_uas", "sigma_k_err_pm"))
    table = pd.read_parquet(out / "results.parquet")
    csv = pd.read_csv(out / "results.csv")
    assert len(table) == len(csv)
    np.testing.assert_allclose(csv["err_pos_uas"], table["err_pos_uas"], rtol=1e-12)
    # Every (form, σ_u) of the sweep, and the check at 0 and 1.5 nm with both fidelities.
    main = table[table["scale"] == "main"]
    want = {(f, s_) for f in options["forms"] for s_ in options["sigma_u_nm"]}
    assert set(zip(main["form"], main["sigma_u_nm"], strict=True)) == want
    chk = table[table["scale"] == "check"]
    assert set(zip(chk["fidelity"], chk["form"], chk["sigma_u_nm"], strict=True)) == {
        (fid, f, s_) for fid in ("full", "fast") for f in options["forms"] for s_ in (0.0, 1.5)
    }
    assert np.isfinite(table["err_pos_uas"]).all() and (table["err_pos_uas"] > 0).all()
    # Delay noise after the tile terms: of the order of the formal errors at σ_u = 0.  Not for
    # the surrogate's check rows: 20 ms at τ = 10 ms is two steps per observation, so each
    # formal error is a scatter of one degree of freedom and (error/σ)² has no finite mean.
    zero = table[(table["sigma_u_nm"] == 0.0)]
    zero = zero[(zero["scale"] == "main") | (zero["fidelity"] == "full")]
    assert len(zero) == 4
    for m in ("tile", "grid"):
        assert zero[f"delay_err_{m}_chi2_reduced"].between(0.5, 2.0).all(), zero
    # The added error is what was asked: RMS of the cubic form over the FoR offsets, and unit
    # RMS of the random field times σ_u over the observed offsets (within the sampling).
    rnd = main[(main["form"] == "random") & (main["sigma_u_nm"] > 0)]
    np.testing.assert_allclose(rnd["uncal_rms_nm"] / rnd["sigma_u_nm"], 1.0, atol=0.25)
    assert len(s["points"]) == len(main)
    assert s["check"]["enabled"] and len(s["check"]["full_vs_fast"]) == 3
    for p in s["points"]:
        assert {"form", "sigma_u_nm", "err_pos_uas", "err_pos_err_uas"} <= set(p)
    for label in main["label"]:
        assert (out / "points" / label / "catalog_estimated.parquet").is_file()
    _png(out / "uncalibrated_delay.png", study_plots.UNCALIBRATED_SIZE)


def test_sweep_catalog_error_grows_with_sigma_u(sweep):
    """At 15 nm the error term dominates: both forms far above the σ_u = 0 point."""
    _, s, _ = sweep
    pts = {(p["form"], p["sigma_u_nm"]): p for p in s["points"]}
    for form in ("cubic", "random"):
        lo, hi = pts[(form, 0.0)], pts[(form, 15.0)]
        assert hi["err_pos_uas"] - lo["err_pos_uas"] > 5 * math.hypot(
            hi["err_pos_err_uas"], lo["err_pos_err_uas"]
        )


def test_rerun_resumes_without_redoing_work(sweep):
    out, s, _ = sweep
    again = run_study(
        "uncalibrated-delay", TEST_STUDY, out, scheduler="synchronous", progress=False
    )
    assert again["sweep"]["n_skipped"] == again["sweep"]["n_tasks"] == s["sweep"]["n_tasks"]
    chk = again["check"]["sweep"]
    assert chk["n_skipped"] == chk["n_tasks"] == 6
    assert all(r["n_tasks_skipped"] > 0 for r in again["runs"])
    for key in ("sigma0_uas", "sigma0_err_uas", "sigma_k_pm", "sigma_k_err_pm"):
        assert again[key] == s[key]


# The Dask comparison needs only a small sweep: one form, two points, short integrations.
SMALL_SWEEP = {
    "forms": ["cubic"],
    "sigma_u_nm": [0.0, 15.0],
    "batch": 512,
    "check": {"enabled": False},
}


def _comparable(out: Path) -> pd.DataFrame:
    return pd.read_parquet(out / "results.parquet")


def test_external_dask_cluster_gives_the_embedded_results(
    tmp_path, external_scheduler, study_config
):
    assert external_scheduler.startswith("tcp://127.0.0.1:")
    cfg = study_config[0].with_overrides(schedule={"integration_s": 3.0})
    emb = run_study(
        "uncalibrated-delay", cfg, tmp_path / "embedded", n_workers=1, progress=False,
        **SMALL_SWEEP,
    )  # fmt: skip
    ext = run_study(
        "uncalibrated-delay", cfg, tmp_path / "external", scheduler=external_scheduler,
        progress=False, **SMALL_SWEEP,
    )  # fmt: skip
    assert emb["sweep"]["scheduler"] == "embedded LocalCluster"
    assert ext["sweep"]["scheduler"] == external_scheduler
    assert emb["sweep"]["n_workers"] == ext["sweep"]["n_workers"] == 1
    assert emb["sweep"]["n_tasks"] == ext["sweep"]["n_tasks"] == 2
    # The delay files of the simulations are byte-identical, and so is every result.
    a = (tmp_path / "embedded" / "sim" / "fast-seed5" / "delays.parquet").read_bytes()
    b = (tmp_path / "external" / "sim" / "fast-seed5" / "delays.parquet").read_bytes()
    assert a == b
    pd.testing.assert_frame_equal(
        _comparable(tmp_path / "embedded"), _comparable(tmp_path / "external"), check_exact=True
    )
    for key in ("sigma0_uas", "sigma0_err_uas", "sigma_k_pm", "sigma_k_err_pm"):
        assert emb[key] == ext[key]


@pytest.mark.slow
def test_external_dask_cluster_full_sweep_matches_in_process(sweep, tmp_path, external_scheduler):
    out, s, _ = sweep
    ext = run_study(
        "uncalibrated-delay", TEST_STUDY, tmp_path / "ext", scheduler=external_scheduler,
        progress=False,
    )  # fmt: skip
    pd.testing.assert_frame_equal(_comparable(out), _comparable(tmp_path / "ext"))
    assert ext["sigma_k_pm"] == s["sigma_k_pm"]


# ------------------------------------------------------------------------------------------
# White-light bias


@pytest.fixture(scope="module")
def wl_bias(tmp_path_factory):
    out = tmp_path_factory.mktemp("wl_bias")
    s = run_study("white-light-bias", None, out, n_readouts=20_000, n_offsets=5, chunk=20_000)
    return out, s


def test_wl_bias_corrections_remove_the_bias(wl_bias):
    from scipy.stats import chi2

    out, s = wl_bias
    table = pd.read_parquet(out / "results.parquet")
    assert len(table) == 2 * 5 * 2
    assert (table["n_lock_lost"] == 0).all()
    assert set(table["counts_per_cell"]) == {30.0}
    for case, c in s["cases"].items():
        unc, cor = c["uncorrected"], c["corrected"]
        # Without corrections the visibility is biased upward by tens of standard errors.
        assert unc["vis_bias_mean"] > 10 * unc["vis_bias_mean_se"], case
        # With them, the offset-averaged biases are within 3 SE of zero (four such tests in
        # all: a false alarm rate near 1 %), and so is each offset by a χ² over the 5 offsets
        # (0.1 % quantile).
        assert abs(cor["vis_bias_mean"]) < 3 * cor["vis_bias_mean_se"], case
        assert abs(cor["delay_bias_mean_nm"]) < 3 * cor["delay_bias_mean_se_nm"], case
        assert cor["vis_chi2_vs_zero"] < chi2.ppf(0.999, 5), case
        assert cor["delay_chi2_vs_zero"] < chi2.ppf(0.999, 5), case
        # The standard errors are those of the readout scatter (σ/√N with N = 20 000).
        t = table[(table["case"] == case) & table["corrected"]]
        np.testing.assert_allclose(
            t["delay_bias_se_nm"], t["delay_sd_nm"] / math.sqrt(20_000), rtol=1e-12
        )


def test_wl_bias_outputs(wl_bias):
    out, s = wl_bias
    for name in ("results.parquet", "results.csv", "summary.json", "config.toml"):
        assert (out / name).is_file()
    assert len(pd.read_csv(out / "results.csv")) == 20
    assert s["offsets_nm"] == [-100.0, -50.0, 0.0, 50.0, 100.0]
    _png(out / "white_light_bias.png", study_plots.WL_BIAS_SIZE)


# ------------------------------------------------------------------------------------------
# Feed-forward, calibration, dispatch


@pytest.fixture(scope="module")
def feedforward(tmp_path_factory):
    cfg = load_config(ROOT / "configs" / "test.toml").with_overrides(
        schedule={"integration_s": 1.0}
    )
    out = tmp_path_factory.mktemp("ff")
    return out, cfg, run_study("feed-forward", cfg, out, progress=False)


def test_feedforward_outputs_and_figures(feedforward):
    out, cfg, s = feedforward
    for name in ("results.parquet", "results.csv", "fringes.parquet", "fringes.csv",
                 "delays.parquet", "summary.json", "config.toml"):  # fmt: skip
        assert (out / name).is_file(), name
    ro = pd.read_parquet(out / "results.parquet")
    dl = pd.read_parquet(out / "delays.parquet")
    # 12th magnitude: 100 ramps per readout, 10 readouts in 1 s.
    assert s["n_coadd"] == 100 and s["n_readouts"] == len(ro) == 10
    assert int(dl["obs_id"].iloc[0]) == s["obs_id"]
    # The figures restate the tables: RMS about the mean, and the delay file's formal error
    # std(ddof=1)/√n of the same readouts.
    dev = ro["dreg_minus_mean_nm"].to_numpy()
    assert abs(dev.mean()) < 1e-9
    assert s["dreg_rms_nm"] == pytest.approx(np.sqrt(np.mean(dev**2)), rel=1e-9)
    assert s["formal_error_nm"] == pytest.approx(dev.std(ddof=1) / np.sqrt(len(dev)), rel=1e-6)
    lo, hi = s["resid_wl_range_nm"]
    assert lo <= s["resid_wl_mean_nm"] <= hi
    assert s["closure_rms_nm"] > 0 and s["n_lock_lost"] == 0
    fr = pd.read_parquet(out / "fringes.parquet")
    assert len(fr) == cfg.instrument.n_bins * cfg.instrument.substeps
    # The fitted fringe goes through the counts in the least-squares sense: residuals sum to
    # zero per bin (the fit has a constant term).
    resid = (fr["counts"] - fr["fit_counts"]).groupby(fr["bin"]).sum()
    np.testing.assert_allclose(resid, 0.0, atol=1e-9)
    _png(out / "feedforward.png", study_plots.FEEDFORWARD_SIZE)
    _png(out / "fringes.png", study_plots.FRINGES_SIZE)


def test_calibration_study_plots_the_shipped_law(tmp_path):
    from fastsim.law import load_law

    s = run_study("calibration", None, tmp_path, progress=False)
    law, rec = load_law()
    assert (s["A_nm"], s["B"], s["C"]) == (law.A_nm, law.B, law.C)
    assert len(pd.read_csv(tmp_path / "results.csv")) == len(rec["data"]["tau_ms"])
    img = np.asarray(Image.open(tmp_path / "white_light_law.png").convert("RGB"))
    assert img.shape == (460, 1100, 3) and (img < 250).any(axis=-1).mean() > 0.02


def test_unknown_study_and_options_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown study"):
        run_study("nope", None, tmp_path)
    with pytest.raises(ValueError, match="unknown option.*allowed"):
        run_study("white-light-bias", None, tmp_path, n_reads=3)
    with pytest.raises(ValueError, match="sigma_u_nm"):
        run_study("uncalibrated-delay", TEST_STUDY, tmp_path, sigma_u_nm=[1.0])
    with pytest.raises(ValueError, match="forms"):
        run_study("uncalibrated-delay", TEST_STUDY, tmp_path, forms=["quartic"])
    assert not any(tmp_path.iterdir())
    with pytest.raises(ValueError, match="cases = .*field-nowhere"):
        run_study("knee", None, tmp_path, cases=["field-nowhere"])
    assert not any(tmp_path.iterdir())
    assert set(STUDIES) == {
        "uncalibrated-delay", "white-light-bias", "feed-forward", "calibration", "knee",
        "narrow-angle",
    }  # fmt: skip


def test_parse_option():
    assert parse_option("n_readouts=2000") == ("n_readouts", 2000)
    assert parse_option("forms=['cubic']") == ("forms", ["cubic"])
    assert parse_option("check.enabled=false") == ("check.enabled", False)
    assert parse_option("schedule_dir=/tmp/x") == ("schedule_dir", "/tmp/x")
    with pytest.raises(ValueError):
        parse_option("novalue")


def test_study_files_load():
    for name in ("study_uncalibrated.toml", "study_uncalibrated_quick.toml",
                 "study_uncalibrated_test.toml", "study_knee.toml",
                 "study_knee_test.toml"):  # fmt: skip
        cfg, options = load_study_config(ROOT / "configs" / name)
        ccfg = cfg.with_overrides(**options.get("check", {}).get("config", {}))
        assert ccfg.schedule.n_tiles >= 1
        if "knee" in name:
            from studies.knee import _validate

            assert _validate(dict(options))["cases"]


def test_points_average_over_seeds_with_the_pooled_seed_scatter():
    from studies.uncalibrated import _aggregate

    # Three points, three seeds each; the relative deviations within each point are planted.
    rel = np.array([[-0.1, 0.0, 0.1], [0.05, -0.05, 0.0], [0.2, -0.1, -0.1]])
    means = np.array([2.0, 5.0, 40.0])
    rows = []
    for i, (m, s_nm) in enumerate(zip(means, [0.0, 1.5, 15.0], strict=True)):
        for k in range(3):
            e = m * (1.0 + rel[i, k])
            rows.append({"scale": "main", "fidelity": "fast", "form": "cubic" if i else "none",
                         "sigma_u_nm": s_nm, "seed": k, "err_pos_uas": e, "err_lon_uas": e,
                         "err_lat_uas": e, "err_plx_uas": e, "actual_over_formal_pos": 1.0,
                         "err_pos_se_uas": 0.01 * e, "uncal_rms_nm": s_nm, "n_stars": 80,
                         "n_observations": 1000})  # fmt: skip
    agg, info = _aggregate(pd.DataFrame(rows))
    # Pooled over 3 points with 2 degrees of freedom each.
    r = math.sqrt(np.sum(rel**2) / 6.0)
    assert info["n_seeds"] == 3 and info["dof"] == 6
    assert info["relative_scatter"] == pytest.approx(r, rel=1e-12)
    np.testing.assert_allclose(agg["err_pos_uas"], means, rtol=1e-12)
    np.testing.assert_allclose(agg["err_pos_err_uas"], r * means / math.sqrt(3), rtol=1e-12)
