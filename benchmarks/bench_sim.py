"""Throughput of the full simulator and of the surrogate (not a test: run by hand).

    .venv/bin/python benchmarks/bench_sim.py [--quick] [--out benchmarks/sim_results.json]

Full simulator: observation-milliseconds per second per CPU core (one torch thread) at batch
sizes 1, 64 and 512, all errors on, three interferometers, nominal configuration with the
integration shortened to ``--span-s`` so every batch runs a bounded time; the batch-1 run is
the baseline of the ratios.  Surrogate: observation-steps per second per core at τ = 10 and
100 ms at batch 512, the speed-up over the full simulator in simulated observation time, and
the projected wall time of the nominal campaign on this machine's cores (workers × 1 thread).
Every figure comes from one run of this script, so the ratios compare like with like.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import torch

from fastsim.run import simulate_batch_fast
from fullsim.mission.config import load_config
from fullsim.mission.schedule import make_schedule
from fullsim.run import simulate_batch


def _rows(sched, n):
    rt = sched.obs_true.iloc[:n].reset_index(drop=True)
    ra = sched.obs_apriori.iloc[:n].reset_index(drop=True)
    gm = sched.catalog_true["mag"].to_numpy()[np.stack([rt.guide_a_id, rt.guide_b_id], 1)]
    return rt, ra, gm


def _time(fn, repeat=1):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        res = fn()
        best = min(best, time.perf_counter() - t)
    return best, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter spans (a smoke run)")
    ap.add_argument("--span-s", type=float, default=None, help="integration per observation, s")
    ap.add_argument("--batches", default="1,64,512", help="fullsim batch sizes")
    ap.add_argument("--fast-batch", type=int, default=512, help="surrogate batch size")
    ap.add_argument("--out", default="benchmarks/sim_results.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    span = args.span_s or (0.3 if args.quick else 1.0)
    base = load_config("configs/nominal.toml")
    # Enough tiles for the largest batch (~12.8 observations per tile).
    n_need = max([int(b) for b in args.batches.split(",")] + [args.fast_batch])
    cfg = base.with_overrides(schedule={"n_tiles": max(400, n_need // 10), "integration_s": span})
    sched = make_schedule(cfg)
    batches = [int(b) for b in args.batches.split(",")]
    results = {
        "command": "python benchmarks/bench_sim.py " + " ".join(sys.argv[1:]),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cores": os.cpu_count(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "loadavg_start": os.getloadavg(),
        },
        "span_s": span,
        "full": {},
        "fast": {},
    }
    for b in batches:
        rt, ra, gm = _rows(sched, b)
        simulate_batch(cfg, 1, rt.iloc[:1], ra.iloc[:1], gm[:1])  # warm-up
        dt, res = _time(lambda rt=rt, ra=ra, gm=gm: simulate_batch(cfg, 1, rt, ra, gm))
        rate = res.obs_ms / dt
        results["full"][str(b)] = {"obs_ms": res.obs_ms, "wall_s": dt, "obs_ms_per_s": rate}
        print(f"fullsim batch {b:4d}: {res.obs_ms:8d} obs-ms in {dt:7.2f} s -> "
              f"{rate:9.0f} obs-ms/s per core", flush=True)  # fmt: skip
    ref = results["full"][str(batches[0])]["obs_ms_per_s"]
    best_b = max(results["full"], key=lambda k: results["full"][k]["obs_ms_per_s"])
    for v in results["full"].values():
        v[f"ratio_to_batch_{batches[0]}"] = v["obs_ms_per_s"] / ref
    results["full_best_batch"] = int(best_b)

    nominal = make_schedule(base)
    n_obs_nominal = len(nominal.obs_true)
    for tau in (10, 100):
        fcfg = cfg.with_overrides(
            fastsim={"step_ms": float(tau)}, schedule={"integration_s": 3.0 if args.quick else 30.0}
        )
        rt, ra, gm = _rows(sched, args.fast_batch)
        simulate_batch_fast(fcfg, 1, rt.iloc[:2], ra.iloc[:2], gm[:2])
        dt, res = _time(lambda rt=rt, ra=ra, gm=gm, c=fcfg: simulate_batch_fast(c, 1, rt, ra, gm))
        rate = res.obs_ms / dt
        steps_per_obs = res.obs_ms / len(rt)
        nominal_steps = n_obs_nominal * (30000 // tau + max(1, -(-50 // tau)))
        cores = os.cpu_count() or 1
        # Simulated observation time per wall second, relative to fullsim's best batch.
        sim_ms_per_s = rate * tau
        results["fast"][str(tau)] = {
            "obs_steps": res.obs_ms,
            "steps_per_obs": steps_per_obs,
            "wall_s": dt,
            "obs_steps_per_s": rate,
            "simulated_obs_ms_per_s": sim_ms_per_s,
            "speedup_over_fullsim_best": sim_ms_per_s / results["full"][best_b]["obs_ms_per_s"],
            "nominal_obs": n_obs_nominal,
            "nominal_steps": nominal_steps,
            "projected_nominal_wall_s": nominal_steps / (rate * cores),
        }
        print(f"fastsim tau {tau:3d} ms, batch {len(rt)}: {rate:9.0f} obs-steps/s per core; "
              f"nominal campaign projected {nominal_steps / (rate * cores) / 60:.1f} min on "
              f"{cores} cores; {sim_ms_per_s / results['full'][best_b]['obs_ms_per_s']:.0f}x "
              "fullsim in simulated time", flush=True)  # fmt: skip
    results["machine"]["loadavg_end"] = os.getloadavg()
    with open(args.out, "w") as fh:
        json.dump(results, fh, indent=2)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
