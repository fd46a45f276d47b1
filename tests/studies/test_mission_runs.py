"""Mission runs through the resumable runner: a SIGKILL part-way, then a rerun, gives the same
delay file byte for byte as an uninterrupted run; a corrupted part is detected and redone."""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from fullsim.mission.config import dump_config
from fullsim.mission.schedule import make_schedule, write_schedule
from tests.helpers import ROOT


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def small_schedule(tmp_path_factory, config_test_scale):
    cfg = config_test_scale.with_overrides(schedule={"n_tiles": 120}, fastsim={"step_ms": 100.0})
    d = tmp_path_factory.mktemp("sched")
    write_schedule(make_schedule(cfg), cfg, d, cfg.run.seed)
    (d / "config.toml").write_text(dump_config(cfg))
    return d


CLI_DRIVER = "from studies.cli import main; main()"


def run_cmd(sched: Path, out: Path, driver: str = CLI_DRIVER) -> list[str]:
    return [sys.executable, "-c", driver, "run", "--fidelity", "fast", "--schedule", str(sched),
            "--out", str(out), "--batch", "60", "--scheduler", "synchronous"]  # fmt: skip


def n_parts(out: Path) -> int:
    try:
        return len(json.loads((out / "run" / "manifest.json").read_text())["parts"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


#: The killed run's driver: the CLI with the runner's recorder wrapped so that the process
#: SIGKILLs itself at a fixed point of the run, whatever the machine's speed.  (Polling the
#: manifest from outside raced: the manifest is rewritten at most once a second, and on a fast
#: host the whole run's 22 parts finished between two rewrites, so the kill came too late.)
#: The manifest is forced to disk after the 2nd part; the 3rd and 4th parts' files are on disk
#: when the kill comes but may be missing from the manifest, so the rerun must redo them.
KILLING_DRIVER = """
import os, signal
import studies.runner as runner
record = runner._Recorder.record
def killing_record(self, rec, task):
    record(self, rec, task)
    if len(self.parts) == 2:
        self.save(force=True)
    if len(self.parts) == 4:
        os.kill(os.getpid(), signal.SIGKILL)
runner._Recorder.record = killing_record
from studies.cli import main
main()
"""


def test_sigkill_then_rerun_gives_the_same_delay_file(small_schedule, tmp_path):
    ref = tmp_path / "ref"
    subprocess.run(run_cmd(small_schedule, ref), check=True, cwd=ROOT, capture_output=True)
    n_total = n_parts(ref)
    assert n_total >= 5

    out = tmp_path / "killed"
    proc = subprocess.run(run_cmd(small_schedule, out, KILLING_DRIVER), cwd=ROOT,
                          capture_output=True, timeout=300)  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    done = n_parts(out)
    assert 2 <= done <= 4 < n_total
    assert len(list((out / "run" / "parts").glob("part-*.parquet"))) == 4
    assert not (out / "delays.parquet").exists()

    subprocess.run(run_cmd(small_schedule, out), check=True, cwd=ROOT, capture_output=True)
    assert sha(out / "delays.parquet") == sha(ref / "delays.parquet")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_tasks_skipped"] >= done

    # A corrupted part is detected and redone; the result is again identical.
    part = sorted((out / "run" / "parts").glob("part-*.parquet"))[1]
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    subprocess.run(run_cmd(small_schedule, out), check=True, cwd=ROOT, capture_output=True)
    assert sha(out / "delays.parquet") == sha(ref / "delays.parquet")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_tasks_skipped"] == n_total - 1


def _fast(cfg_path: Path, sched: Path, out: Path, **kw):
    from fullsim.mission.config import load_config
    from studies.mission import run_mission

    cfg = load_config(cfg_path)
    kw.setdefault("scheduler", "synchronous")
    return run_mission(cfg, cfg.run.seed, "fast", sched, out, batch=60, progress=False, **kw)


def test_the_lock_covers_the_whole_run(small_schedule, tmp_path):
    from studies.runner import RunDirError, run_lock

    out = tmp_path / "run"
    out.mkdir()
    with run_lock(out), pytest.raises(RunDirError, match="another run is using"):
        _fast(small_schedule / "config.toml", small_schedule, out)
    assert not (out / "delays.parquet").exists() and not (out / "run").exists()


def test_throughput_counts_only_this_invocation(small_schedule, tmp_path):
    first = _fast(small_schedule / "config.toml", small_schedule, tmp_path / "run")
    again = _fast(small_schedule / "config.toml", small_schedule, tmp_path / "run")
    assert first["obs_steps_simulated"] > 0 and first["n_tasks_skipped"] == 0
    assert again["n_tasks_skipped"] == again["n_tasks"]
    assert again["obs_steps_simulated"] == 0 and again["obs_steps_per_s"] == 0.0


def test_nothing_is_written_outside_out(small_schedule, tmp_path, monkeypatch):
    import tempfile

    tmp = tmp_path / "system_tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))  # the workers inherit it
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    out = tmp_path / "run"
    s = _fast(small_schedule / "config.toml", small_schedule, out, scheduler=None, n_workers=1)
    assert s["n_workers"] == 1 and (out / "delays.parquet").is_file()
    assert list(tmp.iterdir()) == []  # no Dask scratch, no lock files
    assert not list(out.rglob(".dask-scratch-*"))  # the run's own scratch removed at exit


def test_code_version_runs_no_git(monkeypatch):
    import subprocess as sp

    from fullsim.mission import io

    def no(*a, **k):
        raise AssertionError("code_version must not start a process")

    monkeypatch.setattr(sp, "run", no)
    monkeypatch.setattr(sp, "Popen", no)
    io.code_version.cache_clear()
    v = io.code_version()
    assert v.startswith("0.") or v.startswith("0+")
    io.code_version.cache_clear()


def test_gridfit_leaves_no_file_of_an_earlier_fit(tmp_path):
    from gridfit.app import run_gridfit
    from studies.common import load_study_config, make_schedule_dir

    # A rigid network small enough for a quick grid fit (the study's test scale).
    cfg, _ = load_study_config(ROOT / "configs" / "study_uncalibrated_test.toml")
    sched = tmp_path / "sched"
    make_schedule_dir(cfg, cfg.run.seed, sched, plot=False)
    out = tmp_path / "fit"
    run_gridfit(out, sched, synthetic_sigma_nm=0.5, progress=False)
    assert (out / "delays_synthetic.parquet").is_file() and (out / "tiles_true.parquet").is_file()
    _fast(sched / "config.toml", sched, tmp_path / "run")
    run_gridfit(out, sched, delays_path=tmp_path / "run" / "delays.parquet", progress=False)
    assert not (out / "delays_synthetic.parquet").exists()
    assert not (out / "tiles_true.parquet").exists()
    assert (out / "catalog_estimated.parquet").is_file()


def test_long_runs_let_their_workers_compile_from_the_first_batch(monkeypatch):
    """The workers of a run estimated at minutes of work per worker compile at once; a short
    run, small batches, another device, in-process runs or the user's own setting leave the
    default alone.  The arithmetic: the nominal τ = 10 ms campaign (345 029 observations of
    3005 steps) is ~780 s per worker of two at 1.5 µs per step, a twentieth of it ~39 s."""
    from fullsim.mission.config import load_config
    from studies.mission import COMPILE_AT_ONCE_S, EAGER_S_PER_OBS_STEP, worker_env

    monkeypatch.delenv("SIMSIM_COMPILE_AFTER_S", raising=False)
    cfg = load_config(ROOT / "configs" / "nominal.toml")
    n_obs, steps = 345_029, 3005
    assert n_obs * steps * EAGER_S_PER_OBS_STEP["fast"] / 2 > COMPILE_AT_ONCE_S
    at_once = {"SIMSIM_COMPILE_AFTER_S": "0"}
    assert worker_env(cfg, "fast", "cpu", n_obs, 674, 512, 2) == at_once
    assert worker_env(cfg, "fast", "cpu", n_obs // 20, 34, 512, 2) == {}
    assert worker_env(cfg, "fast", "cpu", n_obs, 5392, 64, 2) == {}  # batches that stay eager
    assert worker_env(cfg, "fast", "cuda", n_obs, 85, 4096, 2) == {}
    assert worker_env(cfg, "fast", "cpu", n_obs, 674, 512, 0) == {}
    # One full-simulator task of 512 observations is ~300 s of eager work.
    assert worker_env(cfg, "full", "cpu", 512, 1, 512, None) == at_once
    monkeypatch.setenv("SIMSIM_COMPILE_AFTER_S", "120")
    assert worker_env(cfg, "fast", "cpu", n_obs, 674, 512, 2) == {}
