"""The task runner's own cost in the driver process (not a test: run by hand).

    .venv/bin/python benchmarks/bench_runner.py [--workers 2] [--out benchmarks/runner_results.json]

Runs :func:`studies.runner.run_tasks` on the embedded cluster with tasks that only sleep, so
every CPU second the driver process spends (``getrusage(RUSAGE_SELF)``: the scheduler, the
nannies, the client, the manifest and the progress bar all live there) is overhead that a real
campaign pays on top of its simulations.  Three shapes — many short tasks, few short tasks,
fewer long tasks — separate the cost per task from the cost per second of wall time by least
squares on

    driver CPU = a + b · n_tasks + c · wall time.

Each task's parameters carry ``--payload`` characters and 512 observation ids, the size of a
mission task's (its configuration JSON and ``obs_ids``), so the messages and the manifest are
as large as a campaign's.  The figures of 2026-12-20 are in benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from studies.runner import TaskSpec, run_tasks


def sleep_task(task: TaskSpec) -> pd.DataFrame:
    """Sleep ``params["sleep_s"]``; one row."""
    time.sleep(float(task.params["sleep_s"]))
    return pd.DataFrame({"task_id": [task.task_id]})


def _driver_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run_shape(n_tasks: int, sleep_s: float, workers: int, payload: int, work: Path) -> dict:
    """One run of ``n_tasks`` sleeping tasks; its wall time and the driver's CPU time."""
    run_dir = work / f"run-{n_tasks}-{sleep_s}"
    shutil.rmtree(run_dir, ignore_errors=True)
    pad = "x" * payload
    tasks = [
        TaskSpec(task_id=k, kind="sleep",
                 params={"sleep_s": sleep_s, "config_json": pad, "obs_ids": list(range(512))})
        for k in range(n_tasks)
    ]  # fmt: skip
    c0, t0 = _driver_cpu_s(), time.perf_counter()
    run_tasks(run_dir, tasks, sleep_task, fingerprint={"bench": "runner"}, n_workers=workers,
              progress=False, desc="sleep")  # fmt: skip
    wall, cpu = time.perf_counter() - t0, _driver_cpu_s() - c0
    return {"n_tasks": n_tasks, "sleep_s": sleep_s, "wall_s": wall, "driver_cpu_s": cpu,
            "ideal_wall_s": n_tasks * sleep_s / workers}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--payload", type=int, default=2200, help="characters of padding per task")
    ap.add_argument("--out", default="benchmarks/runner_results.json")
    ap.add_argument(
        "--shapes",
        default="20x0.5,200x0.5,100x2",
        help="runs as N_TASKSxSLEEP_S, comma-separated (three or more for the fit)",
    )
    args = ap.parse_args()
    shapes = [(int(n), float(t)) for n, t in (x.split("x") for x in args.shapes.split(","))]
    with tempfile.TemporaryDirectory(prefix="bench_runner_") as tmp:
        rows = [run_shape(n, s, args.workers, args.payload, Path(tmp)) for n, s in shapes]
    a = np.array([[1.0, r["n_tasks"], r["wall_s"]] for r in rows])
    y = np.array([r["driver_cpu_s"] for r in rows])
    coef = np.linalg.lstsq(a, y, rcond=None)[0] if len(rows) >= 3 else np.full(3, np.nan)
    for r in rows:
        print(
            f"{r['n_tasks']:4d} tasks of {r['sleep_s']} s: wall {r['wall_s']:6.1f} s "
            f"(ideal {r['ideal_wall_s']:5.1f}), driver CPU {r['driver_cpu_s']:5.2f} s"
        )
    print(f"driver: {coef[1] * 1e3:.1f} ms of CPU per task, {coef[2] * 100:.1f} % of a core "
          f"while it waits (fixed {coef[0]:.2f} s)")  # fmt: skip
    out = {"machine": platform.processor() or platform.machine(), "workers": args.workers,
           "payload_chars": args.payload, "runs": rows,
           "per_task_cpu_s": coef[1], "per_wall_s_cpu_fraction": coef[2], "fixed_cpu_s": coef[0],
           "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}  # fmt: skip
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
