"""Mission runs through the resumable runner: a SIGKILL part-way, then a rerun, gives the same
delay file byte for byte as an uninterrupted run; a corrupted part is detected and redone."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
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


def simsim(*args) -> list[str]:
    return [sys.executable, "-c", "from studies.cli import main; main()", *args]


def run_cmd(sched: Path, out: Path) -> list[str]:
    return simsim("run", "--fidelity", "fast", "--schedule", str(sched), "--out", str(out),
                  "--batch", "60", "--scheduler", "synchronous")  # fmt: skip


def n_parts(out: Path) -> int:
    try:
        return len(json.loads((out / "run" / "manifest.json").read_text())["parts"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


def test_sigkill_then_rerun_gives_the_same_delay_file(small_schedule, tmp_path):
    ref = tmp_path / "ref"
    subprocess.run(run_cmd(small_schedule, ref), check=True, cwd=ROOT, capture_output=True)
    n_total = n_parts(ref)
    assert n_total >= 4

    out = tmp_path / "killed"
    proc = subprocess.Popen(run_cmd(small_schedule, out), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    deadline = time.time() + 120
    while n_parts(out) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = n_parts(out)
    assert 0 < done < n_total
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
