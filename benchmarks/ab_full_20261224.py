"""The full simulator's changes of 2026-12-24 against the code before them, in one process.

    taskset -c 1 .venv/bin/python benchmarks/ab_full_20261224.py full BATCH N_CALLS INTEGRATION_S

Not a test: run by hand.  "old" puts back, by monkeypatching, the eager Poisson first guess
(``fullsim.white._first_guess_fused``), the batched incidence product of the gauge lengths (as
``fullsim.structure`` calls them) and the eager per-bin fringe arithmetic
(``fullsim.fring._per_bin_fused``); "new" is the code as it is.  Both run with the other fused
kernels (``SIMSIM_COMPILE=1``).  Checks that both give the same delay table, then alternates
N_CALLS calls of each and prints the best and median process CPU time per call and their
ratios.  ``fast TAU_MS N_CALLS INTEGRATION_S`` runs the surrogate the same way (only its first
step shares the gauge lengths).  One torch thread.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def _old_gauge_lengths(positions_m, geometry):
    """``gauge_lengths`` as it was: one batched product of [3, N] matrices."""
    import torch

    from fullsim.mission.spacecraft import _incidence_t

    diff = positions_m.transpose(-1, -2) @ _incidence_t(geometry, positions_m.device)
    sq = diff * diff
    return torch.sqrt(sq[..., 0, :] + sq[..., 1, :] + sq[..., 2, :])


def main() -> None:
    import pandas as pd
    import torch
    from bench_sim import _rows

    import fullsim.compiled as compiled
    import fullsim.fring as fring
    import fullsim.structure as structure
    import fullsim.white as white
    from fastsim.run import simulate_batch_fast
    from fullsim.mission.config import load_config
    from fullsim.mission.schedule import make_schedule
    from fullsim.run import simulate_batch

    torch.set_num_threads(1)
    os.environ["SIMSIM_COMPILE"] = "1"
    kind, size, n_calls, integ = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    new = (white._first_guess_fused, structure.gauge_lengths, fring._per_bin_fused)
    old = (white._first_guess_f64, _old_gauge_lengths, fring._per_bin)

    def use(code) -> None:
        white._first_guess_fused, structure.gauge_lengths, fring._per_bin_fused = code

    base = load_config(os.path.join(os.path.dirname(__file__), "..", "configs", "nominal.toml"))
    if kind == "fast":
        n_obs, sim, over = 512, simulate_batch_fast, {"fastsim": {"step_ms": size}}
    else:
        n_obs, sim, over = int(size), simulate_batch, {}
    sched_over = {"n_tiles": max(400, n_obs // 10), "integration_s": float(integ)}
    cfg = base.with_overrides(schedule=sched_over, **over)
    rt, ra, gm = _rows(make_schedule(cfg), n_obs)
    tables = {}
    for name, code in (("new", new), ("old", old)):
        use(code)
        tables[name] = sim(cfg, 1, rt, ra, gm).delays
    pd.testing.assert_frame_equal(tables["old"], tables["new"], check_exact=True)
    cpu: dict = {"old": [], "new": []}
    for _ in range(n_calls):
        for name, code in (("old", old), ("new", new)):
            use(code)
            t = time.process_time()
            res = sim(cfg, 1, rt, ra, gm)
            cpu[name].append(time.process_time() - t)
    use(new)
    best = {m: min(v) for m, v in cpu.items()}
    med = {m: sorted(v)[len(v) // 2] for m, v in cpu.items()}
    print(
        f"{kind} {sys.argv[2]}: same bits; old best {best['old']:.3f} median {med['old']:.3f} s"
        f" | new best {best['new']:.3f} median {med['new']:.3f} s | ratio best "
        f"{best['old'] / best['new']:.3f} median {med['old'] / med['new']:.3f} "
        f"({res.obs_ms} per call; fused kernels fell back: {compiled._failed})"
    )


if __name__ == "__main__":
    main()
