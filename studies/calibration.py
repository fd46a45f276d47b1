"""The ``calibration`` study (model §14): the white-light law of the calibration file in use.

In: the configuration (``fastsim.calibration_file``, default the shipped file) or the option
``calibration_file``.  Out: the file's data points as ``results.parquet``/``.csv``,
``white_light_law.png``, ``summary.json`` and ``config.toml``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pandas as pd

from calibrate.core import plot_law
from fastsim.law import load_law
from fullsim.mission.config import Config
from studies.common import check_options, write_resolved_config, write_results, write_summary

__all__ = ["study_calibration"]


def study_calibration(
    cfg: Config,
    out_dir: str | Path,
    seed: int,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """The ``calibration`` study: plot the white-light law of the calibration file in use.

    Reads ``fastsim.calibration_file`` (default: the shipped file) with
    :func:`fastsim.law.load_law`, writes its data points as the results table,
    ``white_light_law.png`` (block-mean σ against τ per magnitude with the fitted law, by
    :func:`calibrate.core.plot_law`), ``summary.json`` (A, B, C with uncertainties, χ², the
    file's provenance) and ``config.toml``.  Options: ``calibration_file`` (overrides the
    configuration's).
    """
    t0 = time.perf_counter()
    opts = check_options("calibration", options, {"calibration_file": ""})
    path = opts["calibration_file"] or cfg.fastsim.calibration_file or None
    law, rec = load_law(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    points = pd.DataFrame(rec["data"])
    files = write_results(out, points, cfg, seed, "study.calibration", source=law.source)
    plot = plot_law(out / "white_light_law.png", points, rec)
    files["white_light_law.png"] = str(plot)
    files["config.toml"] = write_resolved_config(out, cfg)
    keys = ("A_nm", "A_err_nm", "B", "B_err", "C", "C_err", "chi2", "dof", "chi2_reduced")
    summary = {
        "study": "calibration",
        "law": rec.get("law", "sigma_wl = A 10^((m-7)/B) (tau/1 ms)^-C nm"),
        "calibration_file": law.source,
        **{k: rec.get(k) for k in keys},
        "n_observations": rec.get("n_observations"),
        "calibration_seed": rec.get("seed"),
        "calibration_command": rec.get("command"),
        "calibration_code_version": rec.get("code_version"),
        "calibration_created": rec.get("created"),
        "n_points": len(points),
        "seed": seed,
        "wall_s": time.perf_counter() - t0,
        "outputs": files,
    }
    return write_summary(out, summary)
