"""Time the surrogate of one source tree (for A/B runs of two worktrees; not a test).

    taskset -c 1 .venv/bin/python benchmarks/ab_trees.py TREE TAU_MS [N_CALLS [INTEGRATION_S]]

Imports ``fastsim`` and ``fullsim`` from ``TREE`` (a checkout or worktree), builds the nominal
configuration with 400 tiles and ``INTEGRATION_S`` (default 30) s integrations at step
``TAU_MS``, takes the schedule's first 512 observations, warms up on two of them, then times
``N_CALLS`` (default 3) calls of ``simulate_batch_fast`` on all 512 (one torch thread) and
prints the best wall time, the best process CPU time (s), the observation-steps of one call and
the median process CPU time (s).  Run it alternately for the two trees, in fresh processes, so
both see the same machine; on a noisy host, many short calls (e.g. 12 of 10 s integrations)
and the best of them resolve a few per cent where single calls do not.
"""

from __future__ import annotations

import sys
import time


def main() -> None:
    tree, tau = sys.argv[1], float(sys.argv[2])
    n_calls = int(sys.argv[3]) if len(sys.argv) > 3 else 3
    integration_s = float(sys.argv[4]) if len(sys.argv) > 4 else 30.0
    sys.path[:0] = [tree, tree + "/benchmarks"]
    import torch

    torch.set_num_threads(1)
    from bench_sim import _rows

    from fastsim.run import simulate_batch_fast
    from fullsim.mission.config import load_config
    from fullsim.mission.schedule import make_schedule

    cfg = load_config(tree + "/configs/nominal.toml").with_overrides(
        schedule={"n_tiles": 400, "integration_s": integration_s}, fastsim={"step_ms": tau}
    )
    rt, ra, gm = _rows(make_schedule(cfg), 512)
    simulate_batch_fast(cfg, 1, rt.iloc[:2], ra.iloc[:2], gm[:2])
    wall, cpu = [], []
    for _ in range(n_calls):
        t, p = time.perf_counter(), time.process_time()
        res = simulate_batch_fast(cfg, 1, rt, ra, gm)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - p)
    print(f"{min(wall):.3f} {min(cpu):.3f} {res.obs_ms} {sorted(cpu)[len(cpu) // 2]:.3f}")


if __name__ == "__main__":
    main()
