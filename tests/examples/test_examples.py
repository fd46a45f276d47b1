"""The example study scripts run at the test scale, so they cannot rot (examples/)."""

from __future__ import annotations

import runpy

import pandas as pd

from tests.helpers import CONFIGS, ROOT

CONFIG = CONFIGS / "study_uncalibrated_test.toml"


def _main(name: str):
    return runpy.run_path(str(ROOT / "examples" / name), run_name="example")["main"]


def test_walk_rate_sweep(tmp_path):
    out = tmp_path / "walk"
    table = _main("sweep_walk_rate.py")(
        ["--config", str(CONFIG), "--out", str(out), "--factors", "0,10",
         "--scheduler", "synchronous"]
    )  # fmt: skip
    assert (out / "walk_rate.png").stat().st_size > 0
    assert pd.read_csv(out / "walk_rate.csv")["walk_factor"].tolist() == [0.0, 10.0]
    # Ten times the walk (8 nm per √5 h) must cost catalog accuracy well beyond the scatter.
    e0, e10 = table["err_pos_uas"], table["err_pos_err_uas"]
    assert (
        table["err_pos_uas"][1] - table["err_pos_uas"][0] > 3 * (e10[0] ** 2 + e10[1] ** 2) ** 0.5
    )
    assert e0[0] > 0


def test_custom_field_error(tmp_path):
    out = tmp_path / "bowl"
    table = _main("custom_field_error.py")(
        ["--config", str(CONFIG), "--out", str(out), "--sigma-nm", "0,1.5,150",
         "--scheduler", "synchronous"]
    )  # fmt: skip
    assert (out / "bowl.png").stat().st_size > 0
    # The bowl r² − ½ over the observed offsets: the added term scales with σ exactly.
    rms = table["term_rms_nm"].to_numpy()
    assert rms[0] == 0.0 and abs(rms[2] / rms[1] - 100.0) < 1e-9
    assert table["err_pos_uas"][2] > table["err_pos_uas"][0]
