"""What glibc's allocator settings cost the surrogate: Dask's ``MALLOC_TRIM_THRESHOLD_``, the
runner's fixes (not a test: run by hand on an otherwise idle machine).

    .venv/bin/python benchmarks/bench_allocator.py [--batch 512] [--span-s 30] [--repeat 3]

Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536``.  Setting it freezes
glibc's mmap threshold at 128 KiB, so each large temporary is mapped afresh and page-faulted in
(see ``studies.allocator._restore_malloc_thresholds``).  This script runs the same surrogate batch
(nominal configuration, τ = 10 ms, full 30 s observations, one torch thread) in five fresh
processes, one after the other:

- ``plain``: no variable (the baseline of the ratios; what ``bench_sim.py`` measures);
- ``dask-env``: the variable set, as in a worker before this fix;
- ``dask-env+fix``: the variable set and the thresholds restored (``_restore_malloc_thresholds``),
  as in a worker before the top pad;
- ``tuned``: no variable, ``studies.allocator.tune_allocator`` (thresholds and a 256 MiB top
  pad), as in ``simsim``'s own process now;
- ``dask-env+tuned``: the variable set and ``tune_allocator``, as in a worker now.

Each reports the best of ``--repeat`` timings, the CPU time split into user and system and
the minor page faults of the timed call.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
import torch
args = json.loads(sys.argv[1])
if args["fix"] == "restore":
    from studies.allocator import _restore_malloc_thresholds
    assert _restore_malloc_thresholds()
elif args["fix"] == "tune":
    from studies.allocator import tune_allocator
    assert tune_allocator()
from fastsim.run import simulate_batch_fast
from fullsim.mission.config import load_config
from fullsim.mission.schedule import make_schedule
sys.path.insert(0, "benchmarks")
from bench_sim import _rows
torch.set_num_threads(1)
base = load_config("configs/nominal.toml")
cfg = base.with_overrides(
    schedule={"n_tiles": max(400, args["batch"] // 10), "integration_s": args["span_s"]},
    fastsim={"step_ms": 10.0},
)
s = make_schedule(cfg)
rt, ra, gm = _rows(s, args["batch"])
simulate_batch_fast(cfg, 1, rt.iloc[:2], ra.iloc[:2], gm[:2])
best = None
for _ in range(args["repeat"]):
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    res = simulate_batch_fast(cfg, 1, rt, ra, gm)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    row = {
        "obs_steps": res.obs_ms,
        "wall_s": wall,
        "user_s": r1.ru_utime - r0.ru_utime,
        "sys_s": r1.ru_stime - r0.ru_stime,
        "minor_faults": r1.ru_minflt - r0.ru_minflt,
    }
    if best is None or wall < best["wall_s"]:
        best = row
best["obs_steps_per_s"] = best["obs_steps"] / best["wall_s"]
print(json.dumps(best))
"""

MODES = {
    "plain": {"env": None, "fix": None},
    "dask-env": {"env": "65536", "fix": None},
    "dask-env+fix": {"env": "65536", "fix": "restore"},
    "tuned": {"env": None, "fix": "tune"},
    "dask-env+tuned": {"env": "65536", "fix": "tune"},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=512, help="observations per batch")
    ap.add_argument("--span-s", type=float, default=30.0, help="integration per observation, s")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per mode (best kept)")
    ap.add_argument("--out", default="benchmarks/allocator_results.json")
    args = ap.parse_args()
    results = {
        "command": "python benchmarks/bench_allocator.py " + " ".join(sys.argv[1:]),
        "machine": {
            "platform": platform.platform(),
            "cores": os.cpu_count(),
            "loadavg_start": os.getloadavg(),
        },
        "batch": args.batch,
        "span_s": args.span_s,
        "step_ms": 10.0,
        "modes": {},
    }
    for name, mode in MODES.items():
        env = dict(os.environ)
        env.pop("MALLOC_TRIM_THRESHOLD_", None)
        if mode["env"] is not None:
            env["MALLOC_TRIM_THRESHOLD_"] = mode["env"]
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = "1"
        child_args = {"batch": args.batch, "span_s": args.span_s, "repeat": args.repeat}
        child_args["fix"] = mode["fix"]
        out = subprocess.run(
            [sys.executable, "-c", CHILD, json.dumps(child_args)],
            env=env, capture_output=True, text=True, check=True,
        )  # fmt: skip
        row = json.loads(out.stdout.strip().splitlines()[-1])
        results["modes"][name] = row
    ref = results["modes"]["plain"]["obs_steps_per_s"]
    for name, row in results["modes"].items():
        row["ratio_to_plain"] = row["obs_steps_per_s"] / ref
        print(f"{name:13s} {row['obs_steps_per_s']:9.0f} obs-steps/s"
              f"  ratio {row['ratio_to_plain']:.2f}  user {row['user_s']:.2f} s"
              f"  sys {row['sys_s']:.2f} s  faults {row['minor_faults']}", flush=True)  # fmt: skip
    results["machine"]["loadavg_end"] = os.getloadavg()
    with open(args.out, "w") as fh:
        json.dump(results, fh, indent=2)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
