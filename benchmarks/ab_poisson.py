"""WHITE's exact Poisson draw, an older implementation against the current one (not a test).

    git show 4be1bef:fullsim/white.py > /tmp/white_old.py
    .venv/bin/python benchmarks/ab_poisson.py /tmp/white_old.py [--batch 512] [--rounds 8]

Captures the guide draws ``[2B, n_bins, n_cells]`` of the first milliseconds of a nominal
batch (every error on), checks that both implementations give the same integers on them, then
times the two alternately in one process, one torch thread, and prints the minimum and the
median per draw over the rounds.
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import numpy as np
import torch

import fullsim.white as white
from fullsim.mission.config import load_config
from fullsim.mission.schedule import make_schedule
from fullsim.run import simulate_batch


def _captured_draws(batch: int, n_max: int = 40) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(mean, z) of the guide draws of a nominal batch's first 0.1 s."""
    caps: list = []
    orig = white.poisson_from_normal

    def spy(mean, z):
        if len(caps) < n_max and mean.shape[0] == 2 * batch:
            caps.append((mean.clone(), z.clone()))
        return orig(mean, z)

    cfg = load_config("configs/nominal.toml").with_overrides(
        schedule={"n_tiles": max(400, batch // 10), "integration_s": 0.1}
    )
    sched = make_schedule(cfg)
    rt = sched.obs_true.iloc[:batch].reset_index(drop=True)
    ra = sched.obs_apriori.iloc[:batch].reset_index(drop=True)
    gm = sched.catalog_true["mag"].to_numpy()[np.stack([rt.guide_a_id, rt.guide_b_id], 1)]
    white.poisson_from_normal = spy
    try:
        simulate_batch(cfg, 1, rt, ra, gm)
    finally:
        white.poisson_from_normal = orig
    return caps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", help="path of the older fullsim/white.py")
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(1)
    spec = importlib.util.spec_from_file_location("white_old", args.old)
    old = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old)
    draws = _captured_draws(args.batch)
    for m, z in draws:
        if not torch.equal(old.poisson_from_normal(m, z), white.poisson_from_normal(m, z)):
            raise SystemExit("the two implementations differ on a captured draw")
    times: dict[str, list[float]] = {"old": [], "new": []}
    for _ in range(args.rounds):
        for name, f in (("old", old.poisson_from_normal), ("new", white.poisson_from_normal)):
            t = time.perf_counter()
            for m, z in draws:
                f(m, z)
            times[name].append((time.perf_counter() - t) / len(draws) * 1e3)
    print(f"{len(draws)} guide draws of shape {tuple(draws[0][0].shape)}, identical integers")
    for name, v in times.items():
        print(f"{name}: min {min(v):.3f} ms, median {float(np.median(v)):.3f} ms per draw")


if __name__ == "__main__":
    main()
