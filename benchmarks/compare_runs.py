"""Time the same ``simsim run`` from two checkouts, alternating, on one machine in one run.

Benchmarks on shared machines drift by 2-3x from day to day, so a change is compared with the
commit before it side by side: each checkout's command runs in turn (``--repeats`` times), with
``PYTHONPATH`` pointing at that checkout, and the wall times and the ratio are printed and
written as JSON.  The schedule and the outputs live in ``--work``.

    git worktree add /tmp/before HEAD~1
    python benchmarks/compare_runs.py --before /tmp/before --after . \\
        --config configs/nominal.toml --tiles 0-159 --fidelity fast --batch 512 \\
        --work /tmp/cmp --out benchmarks/compare.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _run(repo: Path, args: list[str]) -> float:
    env = dict(os.environ, PYTHONPATH=str(repo.resolve()))
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "from studies.cli import main; main()", *args],
                   env=env, check=True, stdout=subprocess.DEVNULL)  # fmt: skip
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", type=Path, required=True)
    ap.add_argument("--after", type=Path, required=True)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--tiles", default="0-159")
    ap.add_argument("--fidelity", default="fast")
    ap.add_argument("--batch", default="512")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simsim-compare"))
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    sched = a.work / "schedule"
    if not (sched / "schedule_true.parquet").is_file():
        _run(a.after, ["schedule", "--config", str(a.config), "--out", str(sched)])
    times: dict[str, list[float]] = {"before": [], "after": []}
    for k in range(a.repeats):
        for name, repo in (("before", a.before), ("after", a.after)):
            out = a.work / f"{name}-{k}"
            shutil.rmtree(out, ignore_errors=True)
            times[name].append(_run(repo, [
                "run", "--fidelity", a.fidelity, "--schedule", str(sched), "--tiles", a.tiles,
                "--batch", a.batch, "--out", str(out)]))  # fmt: skip
            print(f"{name} {k}: {times[name][-1]:.1f} s", flush=True)
    med = {n: statistics.median(v) for n, v in times.items()}
    res = {
        "command": " ".join(sys.argv),
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cpus",
        "times_s": times,
        "median_s": med,
        "after_over_before": med["after"] / med["before"],
    }
    print(json.dumps(res, indent=2))
    if a.out:
        a.out.write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    main()
