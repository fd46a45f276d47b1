"""Configuration validation (DESIGN decision 7) and the schedule command's outputs."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from fullsim.mission.config import Config, ConfigError, config_from_dict, dump_config, load_config
from studies.cli import app
from tests.helpers import CONFIGS

BAD = [
    ({"sky": {"grid_mag_min": -1.0}}, ["sky.grid_mag_min", "-1.0", "greater than or equal to 0"]),
    (
        {"schedule": {"for_radius_deg": 50.0}},
        ["schedule.for_radius_deg", "50.0", "less than or equal to 45"],
    ),
    ({"fastsim": {"step_ms": 10.5}}, ["fastsim.step_ms", "10.5", "multiple of 1 ms"]),
    ({"sky": {"n_gird": 10}}, ["sky.n_gird", "unknown key", "n_grid"]),
    ({"sky": {"n_grid": "many"}}, ["sky.n_grid", "'many'", "integer"]),
    (
        {"errors": {"walk_mode": "forever"}},
        ["errors.walk_mode", "'forever'", "'tile'", "'mission'"],
    ),
    ({"schedule": {"n_tiles": 10_000_000}}, ["schedule.n_tiles", "less than or equal to 1000000"]),
    ({"schedule": {"n_tiles": 900_000}}, ["schedule.n_tiles", "do not fit", "allowed at most"]),
    ({"instrument": {"visibility": [1.0, 1.0]}}, ["instrument.visibility", "one value per bin"]),
    ({"bogus": {}}, ["bogus", "unknown key"]),
]


def toml_text(d):
    out = []
    for sec, vals in d.items():
        out.append(f"[{sec}]")
        for k, v in vals.items():
            out.append(f"{k} = {json.dumps(v)}")
    return "\n".join(out) + "\n"


@pytest.mark.parametrize(("data", "needles"), BAD)
def test_invalid_config_rejected_by_api(data, needles):
    with pytest.raises(ConfigError) as exc:
        config_from_dict(data)
    msg = str(exc.value)
    for needle in needles:
        assert needle in msg, msg


@pytest.mark.parametrize(("data", "needles"), BAD[:6])
def test_invalid_config_cli_writes_nothing(tmp_path, data, needles):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml_text(data))
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["schedule", "--config", str(cfg), "--out", str(out)])
    assert res.exit_code == 2
    for needle in needles:
        assert needle in res.output.replace("\n", " ") or needle in res.stderr
    assert not out.exists()


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "x.toml"
    bad.write_text("[sky\nn_grid = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


@pytest.mark.parametrize("name", ["test", "demo", "nominal"])
def test_shipped_configs_validate_and_round_trip(name):
    cfg = load_config(CONFIGS / f"{name}.toml")
    again = config_from_dict(tomllib.loads(dump_config(cfg)))
    assert again == cfg
    assert Config() != cfg or name == "nominal"


def test_schedule_command_outputs(tmp_path):
    out = tmp_path / "sched"
    res = CliRunner().invoke(
        app, ["schedule", "--config", str(CONFIGS / "test.toml"), "--out", str(out), "--seed", "3"]
    )
    assert res.exit_code == 0, res.output
    for name in (
        "catalog_true.parquet",
        "catalog_apriori.parquet",
        "schedule_true.parquet",
        "schedule_apriori.parquet",
        "config.toml",
        "summary.json",
        "sky.png",
    ):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "n_tiles",
        "n_observations",
        "n_grid_stars",
        "n_guide_stars",
        "obs_per_star_min",
        "obs_per_star_median",
        "targets_per_tile_mean",
        "min_sun_angle_deg",
        "max_target_offset_deg",
        "position_angle_coverage",
        "wall_s",
    ):
        assert key in summary, key
    assert summary["seed"] == 3
    resolved = load_config(out / "config.toml")
    assert resolved.run.seed == 3 and resolved.schedule.n_tiles == 2000

    from fullsim.mission.io import read_provenance

    meta = read_provenance(out / "schedule_true.parquet")
    assert meta["seed"] == 3 and meta["stage"] == "schedule"
    assert load_config_text(meta["config_toml"]) == resolved

    from PIL import Image

    with Image.open(out / "sky.png") as im:
        assert im.size == (1000, 560)
        assert len(np.unique(np.asarray(im.convert("L")))) > 20


def load_config_text(text):
    return config_from_dict(tomllib.loads(text))
