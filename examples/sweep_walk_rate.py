"""A study the packaged ones do not make: catalog error against the metrology random-walk rate.

Schedule → surrogate → grid fit for the random walks of every gauge and delay-line metrology
(model §8: 0.8 nm per √(5 h)) scaled by each factor of ``--factors``; the catalog position error
with its statistical error (err/√(2N)) is tabulated and plotted against the factor.  Every
point is its own simulation (same seed, so the white errors are the same and only the walks
differ); the schedule is made once.

    python examples/sweep_walk_rate.py --config configs/demo.toml --out runs/walk_rate

The test suite runs it at the test scale (``configs/study_uncalibrated_test.toml``) in-process.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import pandas as pd

from studies import ensure_schedule, grid_fit, load_study_config, plot_catalog_error, run_mission


def sweep(cfg, seed: int, out: Path, factors, scheduler=None, workers=None) -> pd.DataFrame:
    """One surrogate campaign and one grid fit per walk-rate factor; the results table."""
    sched_dir, _ = ensure_schedule(cfg, seed, out / "schedule")
    e = cfg.errors
    rows = []
    for k in factors:
        pcfg = cfg.with_overrides(
            errors={
                "gauge_walk_m": k * e.gauge_walk_m,
                "delay_line_walk_m": k * e.delay_line_walk_m,
            }
        )
        run_dir = out / f"fast-walk-x{k:g}"
        run = run_mission(pcfg, seed, "fast", sched_dir, run_dir, batch=512, scheduler=scheduler,
                          n_workers=workers, progress=False)  # fmt: skip
        fit = grid_fit(run_dir / "delays.parquet", sched_dir, pcfg)
        rows.append(
            {
                "walk_factor": float(k),
                "gauge_walk_nm": 1e9 * pcfg.errors.gauge_walk_m,
                "err_pos_uas": fit.err_pos_uas,
                "err_pos_err_uas": fit.err_pos_err_uas,
                "actual_over_formal_pos": fit.score["actual_over_formal_pos"],
                "chi2_reduced": fit.solution.chi2_reduced,
                "n_observations": run["n_observations"],
            }
        )
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> pd.DataFrame:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=Path("configs/demo.toml"))
    ap.add_argument("--out", type=Path, default=Path("runs/walk_rate"))
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--factors", default="0,1,3,10", help="walk-rate factors, comma-separated")
    ap.add_argument("--scheduler", default=None, help="Dask address, or 'synchronous'")
    ap.add_argument("--workers", type=int, default=None)
    a = ap.parse_args(argv)
    cfg, _ = load_study_config(a.config)  # a run file, or a study file ([study] ignored)
    seed = cfg.run.seed if a.seed is None else a.seed
    factors = [float(x) for x in a.factors.split(",")]
    t0 = time.perf_counter()
    table = sweep(cfg, seed, a.out, factors, a.scheduler, a.workers)
    table.to_csv(a.out / "walk_rate.csv", index=False)
    plot_catalog_error(
        a.out / "walk_rate.png", table["walk_factor"], table["err_pos_uas"],
        table["err_pos_err_uas"], xlabel="random-walk rate / model value (0.8 nm per √5 h)",
        title=f"{cfg.run.name}: catalog error against the metrology random-walk rate",
    )  # fmt: skip
    wall = time.perf_counter() - t0
    (a.out / "summary.json").write_text(
        json.dumps({"seed": seed, "wall_s": wall, "points": table.to_dict("records")}, indent=2)
    )
    print(table.to_string(index=False))
    print(f"written to {a.out}/ (walk_rate.csv, walk_rate.png, summary.json) in {wall:.0f} s")
    return table


if __name__ == "__main__":
    main()
