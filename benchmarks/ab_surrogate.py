"""The surrogate's chunked evaluation against the step-by-step loop it replaced (not a test).

    .venv/bin/python benchmarks/ab_surrogate.py BATCH TAU_MS [INTEGRATION_S] [--schedule DIR]

Both run in one process, alternating twice, on the first BATCH observations of the test
configuration's schedule (made here unless ``--schedule`` names one), seed 7, one torch thread;
the reference loop is ``tests/fastsim/stepwise_reference.py``.  Prints wall time and
observation-steps per second of each run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fastsim.run import simulate_batch_fast  # noqa: E402
from fullsim.mission.config import load_config  # noqa: E402
from fullsim.mission.schedule import make_schedule  # noqa: E402
from tests.fastsim.stepwise_reference import simulate_batch_stepwise  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("batch", type=int)
    ap.add_argument("tau_ms", type=float)
    ap.add_argument("integration_s", type=float, nargs="?", default=30.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "test.toml").with_overrides(
        fastsim={"step_ms": args.tau_ms}, schedule={"integration_s": args.integration_s}
    )
    s = make_schedule(cfg)
    rt = s.obs_true.iloc[: args.batch].reset_index(drop=True)
    ra = s.obs_apriori.iloc[: args.batch].reset_index(drop=True)
    gm = s.catalog_true["mag"].to_numpy()[np.stack([rt.guide_a_id, rt.guide_b_id], 1)]
    with torch.no_grad():
        for _ in range(2):
            for name, f in (("stepwise", simulate_batch_stepwise), ("chunks", simulate_batch_fast)):
                t = time.perf_counter()
                r = f(cfg, 7, rt, ra, gm)
                dt = time.perf_counter() - t
                print(f"{name:9s} batch {args.batch} tau {args.tau_ms:g} ms: {dt:6.2f} s, "
                      f"{r.obs_ms / dt:8.0f} obs-steps/s", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
