"""Bad inputs through the real command line: one line, exit status 2, nothing written.

Every case runs ``simsim`` (or ``python -m calibrate``) in a subprocess, in a fresh folder, and
asserts exit status 2, exactly one line on stderr starting with ``error:``, no traceback, and no
file created, changed or removed in that folder or in the shared fixture folders (schedules,
runs) the command was pointed at.  The cases cover the configuration, the arguments, the
schedule, calibration and delay files, and scheduler addresses; no case sends traffic beyond
loopback (a non-loopback scheduler is refused before any connection).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.helpers import CONFIGS, ROOT, VENV_BIN

SIMSIM = str(VENV_BIN / "simsim")
SMALL = CONFIGS / "study_uncalibrated_test.toml"


def _tree(paths) -> dict[str, tuple[int, int]]:
    """Every file under ``paths`` with its size and modification time."""
    out = {}
    for root in paths:
        root = Path(root)
        if root.is_file():
            st = root.stat()
            out[str(root)] = (st.st_size, st.st_mtime_ns)
            continue
        for p in root.rglob("*"):
            if p.is_file():
                st = p.stat()
                out[str(p)] = (st.st_size, st.st_mtime_ns)
    return out


def _edit_parquet(src: Path, dst: Path, edit) -> None:
    """Copy a SIMsim Parquet table with ``edit(df)`` applied, keeping its metadata."""
    t = pq.read_table(src)
    df = edit(t.to_pandas())
    new = pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata(t.schema.metadata)
    pq.write_table(new, dst)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A small schedule, a second schedule, a surrogate run and altered copies of their files."""
    from fullsim.mission.config import dump_config, load_config
    from studies.common import load_study_config, make_schedule_dir
    from studies.mission import run_mission

    d = tmp_path_factory.mktemp("world")
    cfg, _ = load_study_config(SMALL)
    (d / "small.toml").write_text(dump_config(cfg))
    make_schedule_dir(cfg, 5, d / "sched", plot=False)
    make_schedule_dir(cfg, 6, d / "sched_other", plot=False)
    make_schedule_dir(load_config(CONFIGS / "narrow_angle_test.toml"), 5, d / "na_sched",
                      plot=False)  # fmt: skip
    run_mission(cfg, 5, "fast", d / "sched", d / "run", tiles=np.arange(40), batch=512,
                scheduler="synchronous", progress=False)  # fmt: skip
    delays = d / "run" / "delays.parquet"
    # Damaged copies of the inputs.
    shutil.copytree(d / "sched", d / "sched_trunc")
    p = d / "sched_trunc" / "schedule_apriori.parquet"
    p.write_bytes(p.read_bytes()[:500])
    shutil.copytree(d / "sched", d / "sched_nan")
    _edit_parquet(
        d / "sched" / "schedule_true.parquet",
        d / "sched_nan" / "schedule_true.parquet",
        lambda df: df.assign(star_x=df["star_x"].where(df.index != 3, np.nan)),
    )
    edits = {
        "float32": lambda df: df.assign(delay_m=df["delay_m"].astype(np.float32)),
        "obs_shift": lambda df: df.assign(obs_id=df["obs_id"] + 10_000_000),
        "t_shift": lambda df: df.assign(t_mid_s=df["t_mid_s"] + 1e9),
        "nan": lambda df: df.assign(delay_m=df["delay_m"].where(df.index != 2, np.nan)),
        "sigma0": lambda df: df.assign(sigma_m=df["sigma_m"].where(df.index != 2, 0.0)),
        "tile_swap": lambda df: df.assign(tile_id=df["tile_id"] + (df.index == 5)),
        "nocol": lambda df: df.drop(columns=["sigma_m"]),
    }
    for name, edit in edits.items():
        _edit_parquet(delays, d / f"delays_{name}.parquet", edit)
    (d / "not_parquet.parquet").write_text("not a table\n")
    (d / "narrow_conflict.toml").write_text(
        '[schedule]\nmode = "narrow_angle"\nintegration_s = 20.0\n'
    )
    (d / "a_file").write_text("x\n")
    cal = json.loads((ROOT / "fastsim" / "data" / "white_light_calibration.json").read_text())
    cal["A_nm"] = float("nan")
    (d / "cal_nan.json").write_text(json.dumps(cal))
    return d


def _cfg(d: Path, name: str, extra: str) -> Path:
    """A copy of the small configuration with ``extra`` TOML appended (new tables only)."""
    p = d / f"{name}.toml"
    p.write_text((d / "small.toml").read_text() + "\n" + extra + "\n")
    return p


def _replace(d: Path, name: str, key: str, value: str) -> Path:
    """A copy of the small configuration with one ``key = value`` line replaced."""
    lines = (d / "small.toml").read_text().splitlines()
    out = [f"{key} = {value}" if ln.split("=")[0].strip() == key else ln for ln in lines]
    p = d / f"{name}.toml"
    p.write_text("\n".join(out) + "\n")
    return p


def _cases(d: Path):
    _prepare_files(d)
    s, r = str(d / "sched"), str(d / "run")
    dl = str(d / "run" / "delays.parquet")
    small = str(d / "small.toml")
    fast = ["run", "--fidelity", "fast", "--schedule", s]
    gf = ["gridfit", "--schedule", s]
    cases = {
        # configuration files
        "config missing": (["schedule", "--config", str(d / "nope.toml"), "--out", "o"], []),
        "config non-UTF-8": (["schedule", "--config", str(d / "latin1.toml"), "--out", "o"], []),
        "config not TOML": (["schedule", "--config", str(d / "bad.toml"), "--out", "o"], []),
        "config a folder": (["schedule", "--config", str(d), "--out", "o"], []),
        "unknown section": (
            ["schedule", "--config", str(_cfg(d, "c1", "[bogus]\nx = 1")), "--out", "o"],
            [],
        ),
        "unknown key": (
            [
                "schedule",
                "--config",
                str(_replace(d, "c2", "perfect_fringe", "false\nnope = 1")),
                "--out",
                "o",
            ],
            [],
        ),
        "vibration inf": (
            fast
            + [
                "--config",
                str(_replace(d, "c3", "vibration_amplitude_m", "inf")),
                "--out",
                "o",
            ],
            [s],
        ),
        "gauge white nan": (
            ["schedule", "--config", str(_replace(d, "c4", "gauge_white_m", "nan")), "--out", "o"],
            [],
        ),
        "n_tiles negative": (
            ["schedule", "--config", str(_replace(d, "c5", "n_tiles", "-3")), "--out", "o"],
            [],
        ),
        "FoR 90 deg": (
            [
                "schedule",
                "--config",
                str(_replace(d, "c6", "for_radius_deg", "90.0")),
                "--out",
                "o",
            ],
            [],
        ),
        "roll sigma 0": (
            [
                "schedule",
                "--config",
                str(_replace(d, "c7", "roll_sigma_arcsec", "0.0")),
                "--out",
                "o",
            ],
            [],
        ),
        "visibility nan": (
            [
                "schedule",
                "--config",
                str(_replace(d, "c8", "visibility", "[1.0, nan, 1.0, 1.0]")),
                "--out",
                "o",
            ],
            [],
        ),
        "mags reversed": (
            ["schedule", "--config", str(_replace(d, "c9", "grid_mag_max", "1.0")), "--out", "o"],
            [],
        ),
        "seed negative": (["schedule", "--config", small, "--seed", "-1", "--out", "o"], []),
        # run arguments
        "fidelity medium": (["run", "--fidelity", "medium", "--schedule", s, "--out", "o"], [s]),
        "batch 0": (fast + ["--batch", "0", "--out", "o"], [s]),
        "batch not a number": (fast + ["--batch", "many", "--out", "o"], [s]),
        "device tpu": (fast + ["--device", "tpu", "--out", "o"], [s]),
        "device cuda": (fast + ["--device", "cuda", "--out", "o"], [s]),
        "tiles two billion": (fast + ["--tiles", "0-2000000000", "--out", "o"], [s]),
        "tiles garbage": (fast + ["--tiles", "a-b", "--out", "o"], [s]),
        "tiles unknown": (fast + ["--tiles", "999999", "--out", "o"], [s]),
        "workers 64": (fast + ["--workers", "64", "--out", "o"], [s]),
        "workers negative": (fast + ["--workers", "-1", "--out", "o"], [s]),
        "unknown option": (fast + ["--bogus", "--out", "o"], [s]),
        "missing option": (["run", "--schedule", s, "--out", "o"], [s]),
        "out is a file": (fast + ["--out", str(d / "a_file")], [s, d / "a_file"]),
        "out is a schedule": (fast + ["--out", str(d / "sched_other")], [s, d / "sched_other"]),
        "schedule missing": (
            ["run", "--fidelity", "fast", "--schedule", str(d / "nope"), "--out", "o"],
            [],
        ),
        "schedule truncated": (
            [
                "run",
                "--fidelity",
                "fast",
                "--schedule",
                str(d / "sched_trunc"),
                "--config",
                small,
                "--out",
                "o",
            ],
            [d / "sched_trunc"],
        ),
        "schedule NaN": (
            [
                "run",
                "--fidelity",
                "fast",
                "--schedule",
                str(d / "sched_nan"),
                "--config",
                small,
                "--out",
                "o",
            ],
            [d / "sched_nan"],
        ),
        "calibration missing": (
            fast + ["--config", str(_cal(d, "c10", d / "nope.json")), "--out", "o"],
            [s],
        ),
        "calibration NaN": (
            fast + ["--config", str(_cal(d, "c11", d / "cal_nan.json")), "--out", "o"],
            [s],
        ),
        # scheduler addresses
        "scheduler foo": (fast + ["--scheduler", "foo", "--out", "o"], [s]),
        "scheduler http": (fast + ["--scheduler", "http://127.0.0.1:8786", "--out", "o"], [s]),
        "scheduler unreachable": (
            fast + ["--scheduler", "tcp://127.0.0.1:1", "--scheduler-timeout", "2", "--out", "o"],
            [s],
        ),
        "scheduler tls no certs": (fast + ["--scheduler", "tls://127.0.0.1:1", "--out", "o"], [s]),
        "scheduler tls missing file": (
            fast
            + [
                "--scheduler",
                "tls://127.0.0.1:1",
                "--tls-ca-file",
                "ca.pem",
                "--tls-cert",
                "c.pem",
                "--tls-key",
                "k.pem",
                "--out",
                "o",
            ],
            [s],
        ),
        "scheduler tcp remote": (fast + ["--scheduler", "tcp://10.1.2.3:8786", "--out", "o"], [s]),
        # grid fit
        "gridfit no delays": (gf + ["--out", "o"], [s]),
        "gridfit both inputs": (
            gf + ["--delays", dl, "--synthetic-sigma-nm", "1", "--out", "o"],
            [s, r],
        ),
        "gridfit sigma negative": (gf + ["--synthetic-sigma-nm", "-1", "--out", "o"], [s]),
        "gridfit delays missing": (gf + ["--delays", str(d / "nope.parquet"), "--out", "o"], [s]),
        "gridfit not parquet": (
            gf + ["--delays", str(d / "not_parquet.parquet"), "--out", "o"],
            [s],
        ),
        "gridfit float32": (
            gf + ["--delays", str(d / "delays_float32.parquet"), "--out", "o"],
            [s],
        ),
        "gridfit obs_id shifted": (
            gf + ["--delays", str(d / "delays_obs_shift.parquet"), "--out", "o"],
            [s],
        ),
        "gridfit t_mid shifted": (
            gf + ["--delays", str(d / "delays_t_shift.parquet"), "--out", "o"],
            [s],
        ),
        "gridfit NaN delay": (gf + ["--delays", str(d / "delays_nan.parquet"), "--out", "o"], [s]),
        "gridfit sigma 0": (gf + ["--delays", str(d / "delays_sigma0.parquet"), "--out", "o"], [s]),
        "gridfit tile mismatch": (
            gf + ["--delays", str(d / "delays_tile_swap.parquet"), "--out", "o"],
            [s],
        ),
        "gridfit missing column": (
            gf + ["--delays", str(d / "delays_nocol.parquet"), "--out", "o"],
            [s],
        ),
        "narrow fit grid schedule": (
            ["narrow-angle-fit", "--schedule", s, "--delays", dl, "--out", "o"],
            [s, r],
        ),
        "narrow fit order 7": (
            ["narrow-angle-fit", "--schedule", s, "--delays", dl, "--out", "o", "--order", "7"],
            [s, r],
        ),
        "narrow timing conflict": (
            ["schedule", "--config", str(d / "narrow_conflict.toml"), "--out", "o"],
            [],
        ),
        "gridfit narrow schedule": (
            [
                "gridfit",
                "--schedule",
                str(d / "na_sched"),
                "--synthetic-sigma-nm",
                "1",
                "--out",
                "o",
            ],
            [d / "na_sched"],
        ),
        "grid study narrow config": (
            ["study", "knee", "--config", str(CONFIGS / "narrow_angle_test.toml"), "--out", "o"],
            [],
        ),
        "narrow study dwell 3": (
            [
                "study",
                "narrow-angle",
                "--config",
                str(CONFIGS / "narrow_angle_test.toml"),
                "--out",
                "o",
                "--option",
                "dwell_s=[3.0]",
            ],
            [],
        ),  # fmt: skip
        "gridfit other schedule": (
            ["gridfit", "--schedule", str(d / "sched_other"), "--delays", dl, "--out", "o"],
            [d / "sched_other", r],
        ),
        "gridfit out is a file": (
            gf + ["--delays", dl, "--out", str(d / "a_file")],
            [s, r, d / "a_file"],
        ),
        "gridfit out is a run": (gf + ["--delays", dl, "--out", r], [s, r]),
        "gridfit baseline wobbly": (
            gf + ["--delays", dl, "--baseline-length", "wobbly", "--out", "o"],
            [s, r],
        ),
        # calibration
        "calibrate batch 0": (
            ["calibrate", "--config", small, "--batch", "0", "--out", "o/cal.json"],
            [],
        ),
        "calibrate batch -1": (
            ["calibrate", "--config", small, "--batch", "-1", "--out", "o/cal.json"],
            [],
        ),
        "calibrate one mag": (
            ["calibrate", "--config", small, "--mags", "7", "--out", "o/cal.json"],
            [],
        ),
        "calibrate mags text": (
            ["calibrate", "--config", small, "--mags", "a,b", "--out", "o/cal.json"],
            [],
        ),
        "calibrate mags nan": (
            ["calibrate", "--config", small, "--mags", "7,nan", "--out", "o/cal.json"],
            [],
        ),
        "calibrate out a folder": (["calibrate", "--config", small, "--out", str(d)], [d]),
        "calibrate show missing": (["calibrate", "--show", "--file", str(d / "nope.json")], []),
        "calibrate show NaN": (["calibrate", "--show", "--file", str(d / "cal_nan.json")], []),
        "python -m calibrate batch 0": (
            [
                sys.executable,
                "-m",
                "calibrate",
                "--config",
                small,
                "--batch",
                "0",
                "--out",
                "o/cal.json",
            ],
            [],
        ),
        # studies, schedule, demo
        "study unknown": (["study", "nope", "--out", "o"], []),
        "study sigma nan": (
            [
                "study",
                "uncalibrated-delay",
                "--config",
                str(_study(d, "s1", "sigma_u_nm = [0.0, nan, 1.5]")),
                "--out",
                "o",
            ],
            [],
        ),
        "study unknown option": (
            [
                "study",
                "uncalibrated-delay",
                "--config",
                str(_study(d, "s2", "bogus = 1")),
                "--out",
                "o",
            ],
            [],
        ),
        "study out is a run": (["study", "calibration", "--out", r], [r]),
        "schedule out is a file": (
            ["schedule", "--config", small, "--out", str(d / "a_file")],
            [d / "a_file"],
        ),
        "schedule out is a run": (["schedule", "--config", small, "--out", r], [r]),
        "demo workers 64": (["demo", "--config", small, "--workers", "64", "--out", "o"], []),
        "demo out is a schedule": (["demo", "--config", small, "--out", s], [s]),
    }
    return cases


def _cal(d: Path, name: str, cal_file: Path) -> Path:
    return _replace(d, name, "calibration_file", f'"{cal_file}"')


def _study(d: Path, name: str, options: str) -> Path:
    return _cfg(d, name, f"[study]\n{options}")


def _prepare_files(d: Path) -> None:
    (d / "latin1.toml").write_bytes("[run]\nname = 'caf\xe9'\n".encode("latin-1"))
    (d / "bad.toml").write_text("[run\nname = 1\n")


def _run_case(args, cwd: Path, watch):
    before = _tree([cwd, *watch])
    cmd = args if args[0] == sys.executable else [SIMSIM, *args]
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120)
    after = _tree([cwd, *watch])
    return proc, before, after


@pytest.fixture(scope="module")
def results(world, tmp_path_factory):
    """Every case run once (two at a time), keyed by name."""
    cases = _cases(world)
    base = tmp_path_factory.mktemp("cases")
    jobs = {}
    with ThreadPoolExecutor(max_workers=2) as pool:
        for i, (name, (args, watch)) in enumerate(cases.items()):
            cwd = base / f"case{i:02d}"
            cwd.mkdir()
            jobs[name] = pool.submit(_run_case, args, cwd, watch)
        return {name: job.result() for name, job in jobs.items()}


#: Each case and a fragment its one-line message must hold (so it is refused for its reason).
EXPECT = {
    "config missing": "does not exist",
    "config non-UTF-8": "is not UTF-8 text",
    "config not TOML": "is not valid TOML",
    "config a folder": "is a folder, not a TOML file",
    "unknown section": "bogus: unknown key",
    "unknown key": "fringe.nope: unknown key",
    "vibration inf": "spacecraft.vibration_amplitude_m = inf: Input should be a finite number",
    "gauge white nan": "errors.gauge_white_m = nan",
    "n_tiles negative": "schedule.n_tiles = -3",
    "FoR 90 deg": "schedule.for_radius_deg = 90.0",
    "roll sigma 0": "spacecraft.roll_sigma_arcsec = 0.0",
    "visibility nan": "instrument.visibility.1 = nan",
    "mags reversed": "sky.grid_mag_max = 1.0",
    "seed negative": "run.seed = -1",
    "fidelity medium": "--fidelity 'medium'",
    "batch 0": "--batch 0",
    "batch not a number": "Invalid value for '--batch'",
    "device tpu": "--device 'tpu'",
    "device cuda": "CUDA is not available",
    "tiles two billion": "at most 10000000 tiles",
    "tiles garbage": "is not a tile id",
    "tiles unknown": "tile(s) [999999] have no observations",
    "workers 64": "--workers 64",
    "workers negative": "--workers -1",
    "unknown option": "No such option: --bogus",
    "missing option": "Missing option '--fidelity'",
    "out is a file": "is a file, not a folder",
    "out is a schedule": "holds the outputs of a schedule",
    "schedule missing": "not a schedule directory",
    "schedule truncated": "schedule_apriori.parquet: not a readable Parquet table",
    "schedule NaN": "obs_true.star_x has 1 NaN",
    "calibration missing": "nope.json' does not exist",
    "calibration NaN": "field 'A_nm' = nan is malformed",
    "scheduler foo": "--scheduler 'foo': expected tls://HOST:PORT",
    "scheduler http": "expected tls://HOST:PORT",
    "scheduler unreachable": "no scheduler reached within 2 s",
    "scheduler tls no certs": "TLS needs certificates",
    "scheduler tls missing file": "TLS file 'ca.pem' does not exist",
    "scheduler tcp remote": "plain TCP to another host",
    "gridfit no delays": "give exactly one of",
    "gridfit both inputs": "give exactly one of",
    "gridfit sigma negative": "--synthetic-sigma-nm = -1.0",
    "gridfit delays missing": "nope.parquet' does not exist",
    "gridfit not parquet": "is not a readable Parquet table",
    "gridfit float32": "'delay_m' is float32; it must be float64",
    "gridfit obs_id shifted": "obs_id 10000000 is not in the schedule",
    "gridfit t_mid shifted": "t_mid_s = 1000",
    "gridfit NaN delay": "'delay_m' has 1 NaN or infinite value(s) (obs_id 2)",
    "gridfit sigma 0": "non-positive formal error(s) (obs_id 2)",
    "gridfit tile mismatch": "B_reg varies inside tile(s) 1",
    "gridfit missing column": "lacks column(s) sigma_m",
    "narrow fit grid schedule": "not a narrow-angle schedule",
    "narrow fit order 7": "order = 7: allowed range 0..6",
    "narrow timing conflict": "schedule.integration_s = 20.0 (derived: 30.0)",
    "narrow study dwell 3": "dwell_s = [3.0]",
    "gridfit narrow schedule": "is a narrow-angle schedule",
    "grid study narrow config": "needs a grid configuration",
    "gridfit other schedule": "was made from schedule",
    "gridfit out is a file": "is a file, not a folder",
    "gridfit out is a run": "holds the outputs of a run",
    "gridfit baseline wobbly": "baseline_length = 'wobbly'",
    "calibrate batch 0": "--batch 0",
    "calibrate batch -1": "--batch -1",
    "calibrate one mag": "need at least two distinct magnitudes",
    "calibrate mags text": "expected comma-separated magnitudes",
    "calibrate mags nan": "need at least two distinct magnitudes",
    "calibrate out a folder": "is a folder; give the calibration file's path",
    "calibrate show missing": "nope.json' does not exist",
    "calibrate show NaN": "field 'A_nm' = nan is malformed",
    "python -m calibrate batch 0": "--batch 0",
    "study unknown": "unknown study 'nope'",
    "study sigma nan": "sigma_u_nm[1] = nan",
    "study unknown option": "unknown option(s) bogus",
    "study out is a run": "holds the outputs of a run",
    "schedule out is a file": "is a file, not a folder",
    "schedule out is a run": "holds the outputs of a run",
    "demo workers 64": "--workers 64",
    "demo out is a schedule": "holds the outputs of a schedule",
}


def test_every_case_has_an_expected_message(world):
    assert sorted(_cases(world)) == sorted(EXPECT)
    assert len(EXPECT) >= 40


@pytest.mark.parametrize("name", list(EXPECT))
def test_bad_input_is_one_line_exit_2_and_writes_nothing(results, name):
    proc, before, after = results[name]
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, f"exit {proc.returncode}; stderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert EXPECT[name] in lines[0], lines[0]
    changed = {k for k in set(after) | set(before) if before.get(k) != after.get(k)}
    assert not changed, "files changed: " + ", ".join(sorted(changed))
