"""A user-defined field-dependent delay-line error, swept in amplitude without editing SIMsim.

The error is a Python callable of the normalised field offsets (here a radial bowl,
σ (r² − ½), which no packaged study has); it enters the delay-line metrology as one constant
per observation, so one σ = 0 surrogate run serves every amplitude
(:func:`studies.add_field_error`, exact by linearity).  Each amplitude is grid-fitted, the
catalog-error law σ₀ √(1 + (σ/σ_k)²) is fitted and the points are plotted.

    python examples/custom_field_error.py --config configs/demo.toml --out runs/bowl
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from fullsim import read_schedule
from fullsim.mission.io import read_parquet
from studies import (
    add_field_error,
    ensure_schedule,
    fit_catalog_law,
    grid_fit,
    load_study_config,
    plot_catalog_error,
    run_mission,
)


def bowl(offset_az: np.ndarray, offset_el: np.ndarray) -> np.ndarray:
    """The error shape: r² − ½ of the normalised offsets (zero mean over the unit disk)."""
    return offset_az**2 + offset_el**2 - 0.5


def main(argv: list[str] | None = None) -> pd.DataFrame:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=Path("configs/demo.toml"))
    ap.add_argument("--out", type=Path, default=Path("runs/bowl"))
    ap.add_argument("--sigma-nm", default="0,0.15,1.5,15", help="amplitudes, nm")
    ap.add_argument("--scheduler", default=None, help="Dask address, or 'synchronous'")
    a = ap.parse_args(argv)
    cfg, _ = load_study_config(a.config)  # a run file, or a study file ([study] ignored)
    seed = cfg.run.seed
    t0 = time.perf_counter()
    sdir, _ = ensure_schedule(cfg, seed, a.out / "schedule")
    run_mission(cfg, seed, "fast", sdir, a.out / "fast", batch=512, scheduler=a.scheduler,
                progress=False)  # fmt: skip
    delays = read_parquet(a.out / "fast" / "delays.parquet")
    sched = read_schedule(sdir)
    rows = []
    for s_nm in (float(x) for x in a.sigma_nm.split(",")):
        d, term = add_field_error(
            delays, sched["obs_true"], lambda x, y, s=s_nm: s * 1e-9 * bowl(x, y)
        )
        fit = grid_fit(d, sched, cfg)
        rows.append(
            {"sigma_nm": s_nm, "term_rms_nm": 1e9 * float(np.sqrt(np.mean(term**2))),
             "err_pos_uas": fit.err_pos_uas, "err_pos_err_uas": fit.err_pos_err_uas}
        )  # fmt: skip
    table = pd.DataFrame(rows)
    law = fit_catalog_law(table["sigma_nm"], table["err_pos_uas"], table["err_pos_err_uas"])
    table.to_csv(a.out / "bowl.csv", index=False)
    plot_catalog_error(
        a.out / "bowl.png", table["sigma_nm"], table["err_pos_uas"], table["err_pos_err_uas"],
        xlabel="bowl amplitude σ (nm)", logx=True,
        title=f"σ₀ = {law['sigma0_uas']:.3g} µas, σ_k = {law['sigma_k_pm']:.3g} pm",
    )  # fmt: skip
    print(table.to_string(index=False))
    print(
        f"law: sigma0 = {law['sigma0_uas']:.3g} ± {law['sigma0_err_uas']:.2g} µas, "
        f"sigma_k = {law['sigma_k_pm']:.3g} ± {law['sigma_k_err_pm']:.2g} pm; "
        f"written to {a.out}/ in {time.perf_counter() - t0:.0f} s"
    )
    return table


if __name__ == "__main__":
    main()
