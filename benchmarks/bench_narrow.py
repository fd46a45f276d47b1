"""Full-simulator throughput on narrow-angle dwells (benchmarks/README.md, "Narrow-angle dwells").

Times :func:`fullsim.run.simulate_batch` on the first ``n`` dwells of the medium narrow-angle
schedule (``configs/narrow_angle_medium.toml`` with 5 s dwells), target dwells only, reference
dwells only, or both, with one torch thread, and prints observation-ms/s and the wall time per
simulated millisecond.  A measurement, not a test::

    .venv/bin/python benchmarks/bench_narrow.py --batch 16 --roles target
    .venv/bin/python benchmarks/bench_narrow.py --batch 128 --roles all
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from fullsim.mission.config import load_config
from fullsim.mission.schedule import make_schedule
from fullsim.run import simulate_batch

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16, help="dwells in the batch")
    ap.add_argument("--roles", choices=("target", "ref", "all"), default="all")
    ap.add_argument("--dwell-s", type=float, default=5.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "narrow_angle_medium.toml").with_overrides(
        narrow_angle={"dwell_s": args.dwell_s}
    )
    s = make_schedule(cfg)
    ot, oa = s.obs_true, s.obs_apriori
    role = ot["star_role"].to_numpy()
    keep = {"target": role == 0, "ref": role > 0, "all": np.ones(len(ot), bool)}[args.roles]
    idx = np.flatnonzero(keep)[: args.batch]
    rt, ra = ot.iloc[idx].reset_index(drop=True), oa.iloc[idx].reset_index(drop=True)
    mags = s.catalog_true["mag"].to_numpy()
    gm = mags[np.stack([rt["guide_a_id"], rt["guide_b_id"]], axis=1)]
    with torch.no_grad():
        t0 = time.perf_counter()
        res = simulate_batch(cfg, cfg.run.seed, rt, ra, gm)
        wall = time.perf_counter() - t0
    steps = res.obs_ms / len(idx)
    print(json.dumps({
        "batch": int(len(idx)), "roles": args.roles, "dwell_s": args.dwell_s, "wall_s": wall,
        "obs_ms_per_s": res.obs_ms / wall, "wall_ms_per_simulated_ms": 1e3 * wall / steps,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
