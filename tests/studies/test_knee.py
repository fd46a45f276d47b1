"""Tests of the knee study (model §15.4, studies/knee.py).

Evidence used:
- the new error forms (a draw per observation, a field per tile, the uniform laws, the cubic in
  degrees) added to one σ_u = 0 run equal direct simulator runs with the error in the delay-line
  metrology, to < 1 pm (the surrogate for each form, the full simulator for one);
- the tile projection removes a planted tile model (offset and two baseline rotations) to
  rounding, and leaves white noise with (n − 3)/n of its variance;
- the per-tile field's exact (Bessel-function) normalisation over the disk is checked on a dense
  grid of the disk (an independent quadrature); the uniform laws have uniform moments;
- the joint fit recovers planted σ₀ and σ_k exactly without noise and within its errors (pulls)
  with noise;
- the delay-level χ² after the tile terms: planted tile terms plus white noise with a planted
  excess ε over the formal errors give χ²/dof = (σ² + ε²)/σ² with weights 1/σ² and 1 with
  weights 1/(σ² + ε²), within 4 SE, under both tile models;
- the study at test scale writes every output, with finite σ_k and a seed scatter for the anchors.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from studies.knee import (
    _tile_fields,
    delay_chi2_after_tiles,
    fit_knee,
    knee_cases,
    tile_projection,
    unit_error,
)
from tests.helpers import ROOT

KNEE_TEST = ROOT / "configs" / "study_knee_test.toml"
SIGMA_U_M = 15e-9
CASES = {c["name"]: c for c in knee_cases()}


def test_the_family_of_model_15_4():
    names = set(CASES)
    assert len(names) == 22
    ells = {c["ell"] for c in CASES.values() if c["amp"] == "gauss"}
    assert ells == {0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0}
    for draw in ("mission", "tile"):
        assert {f"field-{draw}-uniform_sym-l0.1", f"field-{draw}-uniform_pos-l0.1"} <= names
    assert {"cubic-radius", "cubic-width", "cubic-degrees"} <= names


@pytest.fixture(scope="module")
def study_sched():
    from studies.common import load_study_config

    cfg, _ = load_study_config(KNEE_TEST)
    from fullsim.mission.schedule import make_schedule

    return cfg, make_schedule(cfg)


def _simulate(fidelity, cfg, sched, obs_ids, field_error=None):
    import torch

    from fastsim.run import simulate_batch_fast
    from fullsim.run import simulate_batch

    rows_t = sched.obs_true.iloc[obs_ids].reset_index(drop=True)
    rows_a = sched.obs_apriori.iloc[obs_ids].reset_index(drop=True)
    mags = sched.catalog_true["mag"].to_numpy()
    gm = mags[np.stack([rows_t["guide_a_id"].to_numpy(), rows_t["guide_b_id"].to_numpy()], 1)]
    run = simulate_batch_fast if fidelity == "fast" else simulate_batch
    with torch.no_grad():
        return run(cfg, cfg.run.seed, rows_t, rows_a, gm, field_error=field_error).delays


@pytest.mark.parametrize(
    "fidelity, case",
    [
        ("fast", "field-obs-gauss"),
        ("fast", "field-tile-gauss-l0.1"),
        ("fast", "field-mission-uniform_pos-l0.1"),
        ("fast", "cubic-degrees"),
        ("full", "field-tile-uniform_sym-l0.1"),
    ],
)
def test_added_error_equals_a_direct_run(study_sched, fidelity, case):
    cfg, sched = study_sched
    if fidelity == "full":  # bright targets, short integrations: the full simulator in seconds
        cfg = cfg.with_overrides(schedule={"integration_s": 0.02})
        from fullsim.mission.schedule import make_schedule

        sched = make_schedule(cfg.with_overrides(sky={"grid_mag_min": 7.0, "grid_mag_max": 7.0}))
    obs_ids = np.flatnonzero(sched.obs_true["tile_id"].isin([3, 70, 141]).to_numpy())
    unit = unit_error(CASES[case], cfg, cfg.run.seed, sched.obs_true)
    scale = SIGMA_U_M / (1.0 if case != "cubic-degrees" else cfg.schedule.for_radius_deg**3)
    term = scale * unit[obs_ids]
    # The simulator's hook takes the offsets; each offset pair is one observation here.
    rows = sched.obs_true.iloc[obs_ids]
    lookup = dict(zip(zip(rows["offset_az"], rows["offset_el"], strict=True), term, strict=True))
    assert len(lookup) == len(obs_ids)

    def field_error(az, el):
        return np.array([lookup[(a, e)] for a, e in zip(az, el, strict=True)])

    base = _simulate(fidelity, cfg, sched, obs_ids)
    direct = _simulate(fidelity, cfg, sched, obs_ids, field_error)
    assert np.sqrt(np.mean(term**2)) > 2e-9
    added = base["delay_m"].to_numpy() + term
    assert np.abs(direct["delay_m"].to_numpy() - base["delay_m"].to_numpy()).max() > 2e-9
    assert np.abs(direct["delay_m"].to_numpy() - added).max() < 1e-12
    np.testing.assert_allclose(direct["sigma_m"], base["sigma_m"], rtol=0, atol=1e-15)


def test_tile_projection_removes_a_planted_tile_model(study_sched):
    _, sched = study_sched
    obs = sched.obs_true
    rng = np.random.default_rng(3)
    n_t = int(obs["tile_id"].max()) + 1
    B = obs[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy()
    z = obs[["boresight_x", "boresight_y", "boresight_z"]].to_numpy()
    s = obs[["star_x", "star_y", "star_z"]].to_numpy()
    # A rotation ω about ŷ and ẑ (⊥ B) of each tile's baseline, and an offset C.
    x = B / np.linalg.norm(B, axis=1)[:, None]
    y = np.cross(z, x)
    wy, wz, c = (rng.normal(0, 1e-7, n_t)[obs["tile_id"]] for _ in range(3))
    omega = wy[:, None] * y + wz[:, None] * z
    planted = np.sum(np.cross(omega, B) * s, axis=1) + c
    sigma = np.full(len(obs), 1e-9)
    left = tile_projection(planted, sigma, obs["tile_id"].to_numpy(), obs)
    ok = np.isfinite(left)
    assert ok.mean() > 0.95
    assert np.abs(left[ok]).max() < 1e-12 * np.abs(planted).max()
    noise = rng.normal(0, 1.0, len(obs))
    left = tile_projection(noise, sigma, obs["tile_id"].to_numpy(), obs)
    n = obs.groupby("tile_id")["obs_id"].transform("size").to_numpy()[ok]
    expect = np.mean((n - 3) / n)
    # The mean of ~1600 squared residuals: SE ≈ √(2/1600) ≈ 0.035 relative.
    assert abs(np.mean(left[ok] ** 2) / expect - 1.0) < 4 * np.sqrt(2.0 / ok.sum())


def test_delay_chi2_sees_a_planted_excess_under_both_tile_models(study_sched):
    _, sched = study_sched
    obs = sched.obs_true
    rng = np.random.default_rng(11)
    n_t = int(obs["tile_id"].max()) + 1
    B = obs[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy()
    s = obs[["star_x", "star_y", "star_z"]].to_numpy()
    # Tile terms of both models (offset and a full δB, length change included): the 4-parameter
    # fit removes them all; the grid model would leave δB's length part, so it is kept out of
    # the grid check by planting only ⊥-B terms there.
    db = rng.normal(0, 1e-9, (n_t, 3))[obs["tile_id"]]
    db_perp = db - np.sum(db * B, 1)[:, None] * B / np.sum(B * B, 1)[:, None]
    c = rng.normal(0, 1e-8, n_t)[obs["tile_id"]]
    sigma = rng.uniform(2e-10, 4e-10, len(obs))
    excess = 2e-10
    noise = np.sqrt(sigma**2 + excess**2) * rng.standard_normal(len(obs))
    ratio = np.sum(1.0 + excess**2 / sigma**2) / len(obs)  # E[r²/σ²] per residual, ≈
    for planted, models in ((c + np.sum(db_perp * s, 1), ("grid", "tile")),
                            (c + np.sum(db * s, 1), ("tile",))):  # fmt: skip
        true = np.zeros(len(obs))
        d = pd.DataFrame({"obs_id": obs["obs_id"], "tile_id": obs["tile_id"], "sigma_m": sigma,
                          "true_delay_m": true, "delay_m": planted + noise})  # fmt: skip
        out = delay_chi2_after_tiles(d.iloc[::-1], obs, excess)  # order must not matter
        for m in models:
            se = out[f"delay_err_{m}_chi2_se"]
            assert abs(out[f"delay_err_{m}_chi2_reduced_eff"] - 1.0) < 4 * se, (m, out)
            # With weights 1/σ² the residuals are heavier by (σ² + ε²)/σ² (σ varies, so the
            # expectation is the mean ratio; its scatter is larger than √(2/dof): 8 SE).
            assert abs(out[f"delay_err_{m}_chi2_reduced"] / ratio - 1.0) < 8 * se, (m, out)


def test_tile_field_normalisation_holds_on_a_dense_grid():
    n = 301
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    inside = x * x + y * y <= 1.0
    az, el = x[inside], y[inside]
    for ell in (0.03, 0.3, 3.0):
        g = _tile_fields(11, ell, "gauss", np.zeros(len(az), int), az, el, 1)
        # The analytic moments against a 70 000-point quadrature of the same field.
        assert abs(np.mean(g)) < 0.005, ell
        assert abs(np.sqrt(np.mean(g**2)) - 1.0) < 0.005, ell
        u = _tile_fields(11, ell, "uniform_sym", np.zeros(len(az), int), az, el, 1)
        assert u.min() >= -1.0 and u.max() <= 1.0
        assert abs(np.var(u) - 1.0 / 3.0) < 0.02, ell


def test_mission_uniform_laws_are_uniform_over_the_for(study_sched):
    cfg, _ = study_sched
    n = 201
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    inside = x * x + y * y <= 1.0
    obs = pd.DataFrame({"offset_az": x[inside], "offset_el": y[inside],
                        "obs_id": np.arange(inside.sum()), "tile_id": 0})  # fmt: skip
    u = unit_error(CASES["field-mission-uniform_pos-l0.1"], cfg, 5, obs)
    assert u.min() >= 0.0 and u.max() < 1.0
    # The empirical distribution over the disk: deciles at 0.1, 0.2, ... to the grid's rounding.
    np.testing.assert_allclose(np.quantile(u, np.linspace(0.1, 0.9, 9)),
                               np.linspace(0.1, 0.9, 9), atol=0.01)  # fmt: skip
    g = unit_error(CASES["field-mission-gauss-l0.1"], cfg, 5, obs)
    assert abs(np.mean(g)) < 0.01 and abs(np.std(g) - 1.0) < 0.01
    v = unit_error(CASES["field-obs-uniform_sym"], cfg, 5, obs)
    assert abs(np.mean(v)) < 0.02 and abs(np.var(v) - 1 / 3) < 0.02


def _planted(s0, sk, factors, noise, rng):
    rows = [{"case": "none", "sigma_u": 0.0}]
    for c, k in sk.items():
        rows += [{"case": c, "sigma_u": f * k} for f in factors]
    p = pd.DataFrame(rows)
    truth = np.where(
        p["case"] == "none", s0, s0 * np.sqrt(1 + (p["sigma_u"] / p["case"].map(sk).fillna(1)) ** 2)
    )
    p["err_pos_se_uas"] = noise * truth
    p["err_pos_uas"] = truth + rng.normal(0, 1, len(p)) * p["err_pos_se_uas"]
    return p


def test_joint_fit_recovers_planted_knees():
    sk = {"a": 1.7e-10, "b": 8e-10, "c": 3e-12}
    rng = np.random.default_rng(0)
    f = fit_knee(_planted(1.6, sk, [1, 3, 10], 1e-9, rng))
    assert f["sigma0_uas"] == pytest.approx(1.6, rel=1e-6)
    for c, k in sk.items():
        assert f["sigma_k"][c] == pytest.approx(k, rel=1e-5)
    pulls = []
    for seed in range(40):
        f = fit_knee(_planted(1.6, sk, [1, 3, 10], 0.013, np.random.default_rng(seed)))
        pulls += [(f["sigma_k"][c] - k) / f["sigma_k_err"][c] for c, k in sk.items()]
    # 120 pulls: their RMS is 1 within ~0.13 (4 SE of an RMS of 120 unit normals is 0.26).
    assert abs(np.sqrt(np.mean(np.square(pulls))) - 1.0) < 0.26
    assert abs(np.mean(pulls)) < 4 / np.sqrt(len(pulls)) + 0.1


def test_study_at_test_scale_writes_every_output(tmp_path):
    from studies.registry import run_study

    s = run_study("knee", KNEE_TEST, tmp_path / "knee", scheduler="synchronous", progress=False)
    for name in ("results.csv", "results.parquet", "knee.csv", "knee.parquet", "knee.png",
                 "summary.json", "config.toml"):  # fmt: skip
        assert (tmp_path / "knee" / name).is_file(), name
    table = pd.read_csv(tmp_path / "knee" / "knee.csv")
    assert list(table["case"]) == s["options"]["cases"]
    assert np.isfinite(table["sigma_k_pm"]).all() and (table["sigma_k_err_pm"] > 0).all()
    assert (table["absorbed_fraction"].between(0, 1)).all()
    # uniform on [0, 1) per tile: its mean, a constant per tile, is absorbed by the offsets.
    r = table.set_index("case")
    assert r.loc["field-tile-uniform_pos-l0.1", "absorbed_fraction"] > 0.7
    anchor = r.loc["field-mission-gauss-l0.1"]
    assert anchor["n_seeds"] == 2 and anchor["sigma_k_seed_sd_pm"] > 0
    assert r.loc["field-obs-gauss", "n_seeds"] == 1
    # The σ_u = 0 fits carry the delay-level χ² after the tile terms, before and with the
    # excess noise (which can only lower it); the other points leave it empty.
    rows = pd.read_csv(tmp_path / "knee" / "results.csv")
    zero = rows["sigma_u_m"] == 0.0
    for m in ("grid", "tile"):
        chi2 = rows[f"delay_err_{m}_chi2_reduced"]
        eff = rows[f"delay_err_{m}_chi2_reduced_eff"]
        assert zero.any() and np.isfinite(chi2[zero]).all() and chi2[~zero].isna().all()
        assert (eff[zero] <= chi2[zero]).all() and (rows[f"delay_err_{m}_chi2_se"][zero] > 0).all()
        assert ((eff[zero] < chi2[zero]) == (rows["excess_noise_nm"][zero] > 0)).all()
    # Rerunning resumes: every grid fit is found done.
    s2 = run_study("knee", KNEE_TEST, tmp_path / "knee", scheduler="synchronous", progress=False)
    assert s2["sweep"]["n_skipped"] == s2["sweep"]["n_tasks"]
    # Given delay files: the summary's scale is theirs, not the configuration's step.
    from fullsim.mission.io import MODEL_VERSION
    from studies.common import load_study_config

    cfg, _ = load_study_config(KNEE_TEST)
    step = cfg.fastsim.step_ms
    other = cfg.with_overrides(fastsim={"step_ms": 10.0 if step != 10.0 else 20.0})
    sim = tmp_path / "knee" / "sim" / f"fast-seed{s['seed']}" / "delays.parquet"
    s3 = run_study(
        "knee", other, tmp_path / "given",
        scheduler="synchronous", progress=False, delays=[str(sim)],
        schedule=str(tmp_path / "knee" / "schedule"), cases=["cubic-radius"], anchor_seeds=1,
    )  # fmt: skip
    assert s3["scale"]["step_ms"] == step and s3["scale"]["fidelity"] == "fast"
    assert s3["scale"]["model_version"] == MODEL_VERSION
    assert s3["seeds"] == [s["seed"]]
