"""Fused against eager kernels in one process (fullsim.compiled; not a test: run by hand).

    taskset -c 1 .venv/bin/python benchmarks/ab_fused.py fast TAU_MS N_CALLS INTEGRATION_S
    taskset -c 1 .venv/bin/python benchmarks/ab_fused.py full BATCH N_CALLS INTEGRATION_S

Builds the nominal configuration (400 tiles or enough for the batch), takes the schedule's first
512 observations (``fast``, at step TAU_MS) or BATCH observations (``full``), runs one fused call
(compiling, or loading inductor's cache) and one eager call and checks that their delay tables
are the same bits, then times N_CALLS calls of each, alternating ``SIMSIM_COMPILE`` between
them, and prints the best and median process CPU time of each and their ratios.  One torch
thread.  Alternating in one process resolves a change of a few per cent that separate
processes on a drifting host do not.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def main() -> None:
    import pandas as pd
    import torch
    from bench_sim import _rows

    from fastsim.run import simulate_batch_fast
    from fullsim.mission.config import load_config
    from fullsim.mission.schedule import make_schedule
    from fullsim.run import simulate_batch

    torch.set_num_threads(1)
    kind, size, n_calls, integ = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    base = load_config(os.path.join(os.path.dirname(__file__), "..", "configs", "nominal.toml"))
    if kind == "fast":
        n_obs, sim = 512, simulate_batch_fast
        over = {"fastsim": {"step_ms": size}}
    else:
        n_obs, sim = int(size), simulate_batch
        over = {}
    sched_over = {"n_tiles": max(400, n_obs // 10), "integration_s": float(integ)}
    cfg = base.with_overrides(schedule=sched_over, **over)
    rt, ra, gm = _rows(make_schedule(cfg), n_obs)
    tables = {}
    for mode in ("1", "0"):
        os.environ["SIMSIM_COMPILE"] = mode
        tables[mode] = sim(cfg, 1, rt, ra, gm).delays
    pd.testing.assert_frame_equal(tables["0"], tables["1"], check_exact=True)
    cpu: dict = {"0": [], "1": []}
    for _ in range(n_calls):
        for mode in ("0", "1"):
            os.environ["SIMSIM_COMPILE"] = mode
            t = time.process_time()
            res = sim(cfg, 1, rt, ra, gm)
            cpu[mode].append(time.process_time() - t)
    best = {m: min(v) for m, v in cpu.items()}
    med = {m: sorted(v)[len(v) // 2] for m, v in cpu.items()}
    ratio = f"{best['0'] / best['1']:.3f} median {med['0'] / med['1']:.3f}"
    print(f"{kind} {size:g}: same bits; eager best {best['0']:.3f} median {med['0']:.3f} s | "
          f"fused best {best['1']:.3f} median {med['1']:.3f} s | ratio best {ratio} "
          f"({res.obs_ms} per call)")  # fmt: skip


if __name__ == "__main__":
    main()
