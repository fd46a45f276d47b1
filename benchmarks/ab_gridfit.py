"""The ``simsim gridfit`` command of two source trees, alternately, on one schedule and delay file
(for A/B runs of two worktrees; not a test).

    .venv/bin/python benchmarks/ab_gridfit.py --old TREE_A --new TREE_B --schedule DIR \
        --delays FILE --config configs/nominal.toml --rounds 3 --out results.json

Each round runs the old tree's command, then the new one's, each in a fresh process whose
imports come from its tree (``PYTHONPATH``), so that both see the same machine within minutes
of each other.  From each run's ``summary.json`` it keeps the solver's own timings
(``timings``: ``total_s`` is the solve), the command's wall time (``wall_s``: read, solve,
score, write), the peak RSS and the catalog-error figures; the process's wall time (with
Python's start-up and imports) is measured around it.  It prints one line per run and writes
all of them, with the per-round ratios old/new, to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FIGURES = ("err_pos_uas", "err_pm_lon_uas_per_yr", "err_pm_lat_uas_per_yr", "err_plx_uas",
           "actual_over_formal_pos", "chi2_reduced", "excess_noise_nm")  # fmt: skip


def _git_rev(tree: str) -> str:
    out = subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True)  # fmt: skip
    return out.stdout.strip() or "unknown"


def _run(tree: str, args: argparse.Namespace, out_dir: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=tree)
    cmd = [sys.executable, "-c", "from studies.cli import main; main()", "gridfit",
           "--schedule", args.schedule, "--delays", args.delays, "--config", args.config,
           "--out", str(out_dir)]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True)
    process_s = time.perf_counter() - t0
    summary = json.loads((out_dir / "summary.json").read_text())
    return {
        "solve_s": summary["timings"]["total_s"],
        "command_s": summary["wall_s"],
        "process_s": process_s,
        "peak_rss_mb": summary["peak_rss_mb"],
        "timings": summary["timings"],
        "figures": {k: summary.get(k) for k in FIGURES},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--old", required=True)
    ap.add_argument("--new", required=True)
    ap.add_argument("--schedule", required=True)
    ap.add_argument("--delays", required=True)
    ap.add_argument("--config", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    trees = {"old": str(Path(args.old).resolve()), "new": str(Path(args.new).resolve())}
    revs = {k: _git_rev(v) for k, v in trees.items()}
    runs: list = []
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(args.rounds):
            for which in ("old", "new"):
                r = _run(trees[which], args, Path(tmp) / f"{which}_{rnd}")
                r.update(round=rnd, tree=which, rev=revs[which])
                runs.append(r)
                print(f"round {rnd} {which} ({revs[which]}): solve {r['solve_s']:.2f} s, "
                      f"command {r['command_s']:.2f} s, process {r['process_s']:.2f} s, "
                      f"peak {r['peak_rss_mb']:.0f} MB", flush=True)  # fmt: skip
    ratios = []
    for rnd in range(args.rounds):
        o, n = (
            next(r for r in runs if r["round"] == rnd and r["tree"] == w) for w in ("old", "new")
        )
        ratios.append({k: o[k] / n[k] for k in ("solve_s", "command_s", "process_s")})
    result = {
        "machine": {"node": platform.node(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "python": platform.python_version()},
        "schedule": args.schedule, "delays": args.delays, "config": args.config,
        "revisions": revs, "runs": runs, "ratios_old_over_new": ratios,
    }  # fmt: skip
    Path(args.out).write_text(json.dumps(result, indent=1))
    print("ratios old/new:", [{k: round(v, 2) for k, v in r.items()} for r in ratios])


if __name__ == "__main__":
    main()
