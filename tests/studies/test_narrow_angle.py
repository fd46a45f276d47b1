"""The narrow-angle study (model §17, studies/narrow_angle.py) at the test scale.

Evidence used: the study's simulations go through the same runner task as ``simsim run`` and
give bit-identical delays to a direct :func:`studies.mission.run_mission` of the same point;
every sweep and budget step is present with every visit solved; the order sweep refits one
simulation; a rerun resumes every task; bad options and impossible dwell times are refused
before anything is written.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from fullsim.mission.config import ConfigError, load_config
from fullsim.mission.io import read_parquet
from studies.mission import run_mission
from studies.narrow_angle import BUDGET_STEPS, budget_overrides, run_narrow_angle
from tests.helpers import CONFIGS

CFG = CONFIGS / "narrow_angle_test.toml"


@pytest.fixture(scope="module")
def fast_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("na_study")
    cfg = load_config(CFG)
    s = run_narrow_angle(cfg, out, cfg.run.seed, scheduler="synchronous", progress=False,
                         fidelities=["fast"], dwell_s=[5.0, 10.0])  # fmt: skip
    return cfg, out, s


def test_every_sweep_and_file(fast_study):
    _, out, s = fast_study
    t = pd.read_csv(out / "results.csv")
    counts = t.groupby("sweep").size().to_dict()
    # Every row twice: the model §17 solution and the one with rotation terms.
    n = len(BUDGET_STEPS)
    assert counts == {"dwell": 2 * 2, "walk": 2 * 4, "order": 2 * 4, "budget": 2 * n}
    assert set(t["model"]) == {"spec", "rotation"}
    assert (t["n_visits_solved"] == 2).all() and (t["fidelity"] == "fast").all()
    assert np.isfinite(t["rms_err_uas"]).all() and np.isfinite(t["formal_uas"]).all()
    # The order sweep refits one simulation.
    assert t[t["sweep"] == "order"]["point"].nunique() == 1
    assert list(t[t["sweep"] == "order"]["order"]) == [0, 1, 2, 3] * 2
    for name in ("na_dwell.png", "na_walk.png", "na_order.png", "na_budget.png", "summary.json"):
        assert (out / name).stat().st_size > 1000, name
    summary = json.loads((out / "summary.json").read_text())
    assert [b["step"] for b in summary["budget"]] == [b[0] for b in BUDGET_STEPS] * 2
    # The budget's six steps (the last is the configuration itself), and with the delay lines'
    # zero points calibrated (the default of the other sweeps) two dwells and three more walks.
    assert summary["simulations"]["n_tasks"] == 11
    assert set(t[t["sweep"].isin(["dwell", "walk", "order"])]["errors"]) == {"sweep"}
    assert set(t[t["sweep"] == "budget"]["errors"]) == {"config"}


def test_budget_steps_are_cumulative():
    cfg = load_config(CFG)
    first = budget_overrides(cfg, 0)
    assert first["photon"] and first["readout"] and not first["as_built"]
    assert first["gauge_white_m"] == 0.0 and first["delay_line_walk_m"] == 0.0
    third = budget_overrides(cfg, 2)
    assert third["gauge_walk_m"] == cfg.errors.gauge_walk_m and third["vibration"] is False
    assert budget_overrides(cfg, len(BUDGET_STEPS) - 1) == {
        k: getattr(cfg.errors, k) for k in first
    }


def test_study_delays_equal_a_direct_run(fast_study, tmp_path):
    cfg, out, _ = fast_study
    label = "fast-dwell5-walk1-budget5"  # the configuration itself: the budget's last step
    study = read_parquet(out / "points" / label / "delays.parquet")
    run_mission(cfg, cfg.run.seed, "fast", out / "schedule" / "dwell5", tmp_path / "run",
                scheduler="synchronous", progress=False)  # fmt: skip
    direct = read_parquet(tmp_path / "run" / "delays.parquet")
    cols = [c for c in direct.columns if c != "sim_steps"]
    pd.testing.assert_frame_equal(study[cols].reset_index(drop=True),
                                  direct[cols].reset_index(drop=True))  # fmt: skip


def test_rerun_resumes(fast_study):
    cfg, out, first = fast_study
    s = run_narrow_angle(cfg, out, cfg.run.seed, scheduler="synchronous", progress=False,
                         fidelities=["fast"], dwell_s=[5.0, 10.0])  # fmt: skip
    assert s["simulations"]["n_tasks_skipped"] == s["simulations"]["n_tasks"]
    assert s["rows"] == first["rows"]


def test_another_sweep_value_reuses_the_shared_simulations(tmp_path):
    cfg = load_config(CFG)
    kw = dict(scheduler="synchronous", progress=False, fidelities=["fast"], sweeps=["dwell"])
    first = run_narrow_angle(cfg, tmp_path, cfg.run.seed, dwell_s=[5.0], **kw)
    s = run_narrow_angle(cfg, tmp_path, cfg.run.seed, dwell_s=[5.0, 10.0], **kw)
    assert first["simulations"]["n_tasks"] == 1
    assert (s["simulations"]["n_tasks"], s["simulations"]["n_tasks_skipped"]) == (2, 1)


def test_bad_options_write_nothing(tmp_path):
    cfg = load_config(CFG)
    with pytest.raises(ValueError, match="dwell_s"):
        run_narrow_angle(cfg, tmp_path / "a", 1, dwell_s=[3.0])
    with pytest.raises(ValueError, match="sweeps"):
        run_narrow_angle(cfg, tmp_path / "b", 1, sweeps=["knee"])
    # 60 s dwells do not fit nine times in the test configuration's 170 s orientations.
    with pytest.raises(ConfigError, match="narrow_angle.orientation_s"):
        run_narrow_angle(cfg, tmp_path / "c", 1, dwell_s=[60.0])
    with pytest.raises(ValueError, match="schedule.mode"):
        run_narrow_angle(load_config(CONFIGS / "test.toml"), tmp_path / "d", 1)
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_full_simulator_point(tmp_path):
    """The nominal point through the full simulator: every visit solved, finite errors."""
    cfg = load_config(CFG)
    s = run_narrow_angle(cfg, tmp_path, cfg.run.seed, scheduler="synchronous", progress=False,
                         sweeps=["order"], orders=[2])  # fmt: skip
    rows = pd.DataFrame(s["rows"])
    assert set(rows["fidelity"]) == {"full", "fast"}
    assert (rows["n_visits_solved"] == 2).all() and np.isfinite(rows["rms_err_uas"]).all()
