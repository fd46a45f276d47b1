"""Two batch sizes of the full simulator in one process, alternating (not a test: run by hand).

    taskset -c 1 .venv/bin/python benchmarks/ab_batch.py [SMALL [LARGE [INTEGRATION_S [ROUNDS]]]]

Takes the nominal schedule's first LARGE (default 1024) observations with INTEGRATION_S
(default 3) s integrations.  Each round simulates them once as LARGE / SMALL calls of SMALL
(default 512) observations and once as one call of LARGE, with the fused kernels
(``SIMSIM_COMPILE=1``; both shapes are compiled by an untimed call first), and records
observation-milliseconds per second of process CPU.  Prints every round and the best and the
median of each.  One torch thread, glibc's allocator as ``simsim`` sets it.  Alternating in one
process resolves the ~10 % between two batch sizes that separate processes on a drifting host do
not.  The delay tables are the same bits at any batch (every observation has its own streams;
``tests/fullsim``), so only the time is compared.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def main() -> None:
    args = sys.argv[1:]
    small = int(args[0]) if len(args) > 0 else 512
    large = int(args[1]) if len(args) > 1 else 1024
    integ = float(args[2]) if len(args) > 2 else 3.0
    rounds = int(args[3]) if len(args) > 3 else 4
    if small < 1 or large % small:
        raise SystemExit(f"SMALL = {small} must be >= 1 and divide LARGE = {large}")
    os.environ["SIMSIM_COMPILE"] = "1"
    import torch
    from bench_sim import _rows

    from fullsim.mission.config import load_config
    from fullsim.mission.schedule import make_schedule
    from fullsim.run import simulate_batch
    from studies.allocator import tune_allocator

    tune_allocator()
    torch.set_num_threads(1)
    base = load_config(os.path.join(os.path.dirname(__file__), "..", "configs", "nominal.toml"))
    cfg = base.with_overrides(schedule={"n_tiles": max(400, large // 10), "integration_s": integ})
    rt, ra, gm = _rows(make_schedule(cfg), large)

    def run(size: int) -> int:
        return sum(
            simulate_batch(cfg, 1, rt.iloc[a : a + size], ra.iloc[a : a + size],
                           gm[a : a + size]).obs_ms
            for a in range(0, large, size)
        )  # fmt: skip

    for size in (small, large):  # compile both shapes, untimed
        simulate_batch(cfg, 1, rt.iloc[:size], ra.iloc[:size], gm[:size])
    rate: dict[int, list[float]] = {small: [], large: []}
    for _ in range(rounds):
        for size in (small, large):
            t = time.process_time()
            n = run(size)
            rate[size].append(n / (time.process_time() - t))
        print({s: round(v[-1]) for s, v in rate.items()}, flush=True)
    best = {s: max(v) for s, v in rate.items()}
    med = {s: sorted(v)[len(v) // 2] for s, v in rate.items()}
    print(f"best {small}: {best[small]:.0f}, {large}: {best[large]:.0f} obs-ms/s "
          f"({best[large] / best[small]:.3f}x); median {small}: {med[small]:.0f}, "
          f"{large}: {med[large]:.0f} ({med[large] / med[small]:.3f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
