"""Grid solution (model §13), the ``simsim gridfit`` driver: delays in, scored catalog out.

In: a schedule directory written by ``simsim schedule`` (catalogs, schedules, ``config.toml``)
and either a delay-measurement file (model §11) or a noise level for synthetic delays.  Out, in
the output directory: ``catalog_estimated.parquet`` (parameters, formal errors, errors against
truth), ``catalog_estimated.ecsv`` (the same with units, plus ICRS RA/Dec), ``tiles_estimated
.parquet``, ``summary.json``, ``errors.png``, ``config.toml`` (resolved) and, for synthetic
runs, ``delays_synthetic.parquet`` and ``tiles_true.parquet``.

Every input is read and checked, and the whole solution computed, before anything is written;
each file is written under a temporary name and renamed into place at the end.
"""

from __future__ import annotations

import resource
import time
from pathlib import Path

import numpy as np
import pandas as pd

from fullsim.mission.config import Config, dump_config, load_config
from fullsim.mission.delayfile import validate_against_schedule, validate_delays
from fullsim.mission.io import check_out_dir
from fullsim.mission.schedule import schedule_digest
from gridfit.export import ecliptic_to_icrs
from gridfit.score import catalog_table
from gridfit.solver import BASELINE_OPTIONS, GridSolution, solve
from gridfit.synthetic import synthetic_delays

__all__ = ["run_gridfit", "SUMMARY_KEYS"]

# The keys the issue asks summary.json to hold at least.
SUMMARY_KEYS = (
    "n_observations",
    "n_stars",
    "n_tiles",
    "iterations",
    "chi2_reduced",
    "err_lon_uas",
    "err_lat_uas",
    "err_pos_uas",
    "err_pm_lon_uas_per_yr",
    "err_pm_lat_uas_per_yr",
    "err_plx_uas",
    "actual_over_formal_pos",
    "rotation_removed_uas",
    "spin_removed_uas_per_yr",
    "wall_s",
    "peak_rss_mb",
)


def _resolve_config(config, schedule_dir: Path, meta: dict) -> Config:
    if isinstance(config, Config):
        return config
    if config is not None:
        return load_config(config)
    if (schedule_dir / "config.toml").is_file():
        return load_config(schedule_dir / "config.toml")
    if "config_toml" in meta:
        import tomllib

        from fullsim.mission.config import config_from_dict

        return config_from_dict(tomllib.loads(meta["config_toml"]))
    return Config()


def read_delays(path: Path) -> tuple[pd.DataFrame, dict | None]:
    """The delay table and its provenance (None for a file without SIMsim metadata).

    The one reader of delay files in the grid fit and the narrow-angle fit: a missing or
    unreadable file is a ``ValueError`` naming it.
    """
    from fullsim.mission.io import read_parquet, read_provenance

    if not path.is_file():
        raise ValueError(f"delay file {str(path)!r} does not exist")
    try:
        df = read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a file that is not Parquet
        raise ValueError(
            f"delay file {str(path)!r} is not a readable Parquet table: {exc}"
        ) from None
    try:
        meta = read_provenance(path)
    except ValueError:
        meta = None
    return df, meta


def _ecsv_table(df: pd.DataFrame, meta: dict):
    import astropy.units as u
    from astropy.table import Table

    icrs = ecliptic_to_icrs(
        df["lon_rad"].to_numpy(),
        df["lat_rad"].to_numpy(),
        df["pm_lon_mas_per_yr"].to_numpy(),
        df["pm_lat_mas_per_yr"].to_numpy(),
    )
    t = Table(meta=meta)
    t["star_id"] = df["star_id"].to_numpy()
    if "mag" in df.columns:
        t["mag"] = df["mag"].to_numpy() * u.mag
    t["lon"] = np.degrees(df["lon_rad"].to_numpy()) * u.deg
    t["lat"] = np.degrees(df["lat_rad"].to_numpy()) * u.deg
    t["pm_lon_coslat"] = df["pm_lon_mas_per_yr"].to_numpy() * u.mas / u.yr
    t["pm_lat"] = df["pm_lat_mas_per_yr"].to_numpy() * u.mas / u.yr
    t["parallax"] = df["plx_mas"].to_numpy() * u.mas
    t["ra"] = icrs["ra_deg"] * u.deg
    t["dec"] = icrs["dec_deg"] * u.deg
    t["pmra"] = icrs["pmra_mas_per_yr"] * u.mas / u.yr
    t["pmdec"] = icrs["pmdec_mas_per_yr"] * u.mas / u.yr
    for src, dst, unit in [
        ("sigma_lon_uas", "sigma_lon_coslat", u.uas),
        ("sigma_lat_uas", "sigma_lat", u.uas),
        ("sigma_pm_lon_uas_per_yr", "sigma_pm_lon_coslat", u.uas / u.yr),
        ("sigma_pm_lat_uas_per_yr", "sigma_pm_lat", u.uas / u.yr),
        ("sigma_plx_uas", "sigma_parallax", u.uas),
        ("err_lon_uas", "err_lon_coslat", u.uas),
        ("err_lat_uas", "err_lat", u.uas),
        ("err_pm_lon_uas_per_yr", "err_pm_lon_coslat", u.uas / u.yr),
        ("err_pm_lat_uas_per_yr", "err_pm_lat", u.uas / u.yr),
        ("err_plx_uas", "err_parallax", u.uas),
    ]:
        t[dst] = df[src].to_numpy() * unit
    t["n_obs"] = df["n_obs"].to_numpy()
    return t


def run_gridfit(
    out_dir,
    schedule_dir,
    delays_path=None,
    synthetic_sigma_nm: float | None = None,
    config=None,
    seed: int | None = None,
    baseline_length: str | None = None,
    progress: bool = True,
    force: bool = False,
) -> dict:
    """Run the grid fit on a schedule directory and write its outputs.

    Parameters
    ----------
    out_dir : str or Path
        Output directory (created).
    schedule_dir : str or Path
        Directory written by ``simsim schedule``.
    delays_path : str or Path, optional
        Delay-measurement file (Parquet, model §11).  Exactly one of this and
        ``synthetic_sigma_nm``.
    synthetic_sigma_nm : float, optional
        Fit synthetic delays (:func:`gridfit.synthetic.synthetic_delays`) with this noise per
        observation, nanometres.
    config : Config or path, optional
        Configuration; default the schedule's ``config.toml``.  ``gridfit.tolerance_uas``,
        ``max_iterations`` and ``baseline_length`` are read from it.
    seed : int, optional
        Seed of the synthetic delays (default ``run.seed``).
    baseline_length : {"fixed", "global", "per_tile"}, optional
        Overrides ``gridfit.baseline_length``.
    progress : bool
        tqdm progress bars.
    force : bool
        Write into a folder that holds another command's outputs.

    Returns
    -------
    dict
        The summary (as written to ``summary.json``), with ``outputs``: {name: path}.

    Raises
    ------
    ValueError
        Bad inputs (missing files, NaNs, unknown ids, non-positive formal errors, a network
        that is not connected, ...), before anything is written.
    """
    from fullsim.mission.io import provenance
    from fullsim.mission.lazy import prefetched_imports

    t0 = time.perf_counter()
    check_out_dir(out_dir, "gridfit", force)
    sched, cfg, seed, t_ref_s = _inputs(schedule_dir, synthetic_sigma_nm, delays_path, config,
                                        seed, baseline_length)  # fmt: skip
    # The writers' libraries load on the other core while the solution is computed; the
    # thread is joined on every way out (an error's exit while it is inside matplotlib's
    # extension modules aborted the process).
    with prefetched_imports(
        ["matplotlib.figure", "matplotlib.backends.backend_agg", "astropy.table"]
    ):
        tiles_true = None
        delays_meta = digest = None
        if delays_path is not None:
            delays, delays_meta = read_delays(Path(delays_path))
            digest = schedule_digest(schedule_dir)
            source = {"delays": str(delays_path)}
        else:
            delays, tiles_true = synthetic_delays(
                sched["obs_true"], sched["catalog_true"], t_ref_s, synthetic_sigma_nm * 1e-9, seed
            )
            source = {"synthetic_sigma_nm": float(synthetic_sigma_nm), "synthetic_seed": seed}
        g = cfg.gridfit
        sol, cat_df, sc = fit_schedule(delays, sched, g, t_ref_s, progress=progress,
                                       delays_meta=delays_meta, schedule_sha256=digest)  # fmt: skip
        summary = {
            **_solution_summary(sol),
            "tolerance_uas": g.tolerance_uas,
            "t_ref_s": t_ref_s,
            **{k: v for k, v in sc.items()},
            **source,
        }
        meta_out = provenance(cfg, seed, "gridfit", t_ref_s=t_ref_s, gauge=sol.gauge, **source)
        tables = {
            "catalog_estimated.parquet": cat_df,
            "tiles_estimated.parquet": sol.tiles_frame(),
        }
        if tiles_true is not None:
            tables.update({"delays_synthetic.parquet": delays, "tiles_true.parquet": tiles_true})
        return _write_outputs(Path(out_dir), tables, meta_out, sol, sc, cfg, seed, t_ref_s,
                              summary, t0)  # fmt: skip


def fit_schedule(
    delays: pd.DataFrame, sched: dict, options, t_ref_s=None, progress=False, delays_meta=None,
    schedule_sha256=None,
):  # fmt: skip
    """Solve a delay table against a schedule and score it against the schedule's truth.

    Parameters
    ----------
    delays : DataFrame
        Delay-measurement table (model §11).
    sched : dict
        A schedule as :func:`fullsim.mission.schedule.read_schedule` returns it.
    options : GridfitSection
        The configuration's ``gridfit`` section (baseline length, tolerance, iterations).
    t_ref_s : float, optional
        Catalog reference epoch (default: the schedule's).
    progress : bool
        tqdm progress bars.
    delays_meta, schedule_sha256 : optional
        The delay file's provenance and the schedule's digest: the delays must have been made
        from this schedule (:func:`fullsim.mission.delayfile.validate_against_schedule`).

    Returns
    -------
    solution : GridSolution
    catalog : DataFrame
        Estimated catalog with per-star errors (:func:`gridfit.score.catalog_table`).
    score : dict
        The catalog error and what was removed.
    """
    t_ref_s = float(sched["meta"]["t_ref_s"]) if t_ref_s is None else float(t_ref_s)
    validate_delays(delays, sched["catalog_apriori"], sched["obs_apriori"])
    validate_against_schedule(delays, sched["obs_apriori"], delays_meta, schedule_sha256)
    sol = solve(
        delays,
        sched["catalog_apriori"],
        t_ref_s,
        sched["obs_apriori"],
        baseline_length=options.baseline_length,
        tolerance_uas=options.tolerance_uas,
        max_iterations=options.max_iterations,
        excess_noise=options.excess_noise,
        progress=progress,
    )
    cat, sc = catalog_table(sol, sched["catalog_true"], sched["catalog_apriori"])
    return sol, cat, sc


def _inputs(schedule_dir, synthetic_sigma_nm, delays_path, config, seed, baseline_length):
    """Validate the arguments; read the schedule; resolve the configuration and the seed."""
    from fullsim.mission.schedule import read_schedule

    sdir = Path(schedule_dir)
    if (delays_path is None) == (synthetic_sigma_nm is None):
        raise ValueError("give exactly one of a delay file (--delays) and --synthetic-sigma-nm")
    if synthetic_sigma_nm is not None and not synthetic_sigma_nm > 0:
        raise ValueError(f"--synthetic-sigma-nm = {synthetic_sigma_nm}: must be > 0")
    if not sdir.is_dir():
        raise ValueError(f"schedule directory {str(sdir)!r} does not exist")
    try:
        sched = read_schedule(sdir)
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
    meta = sched["meta"]
    if "visit_id" in sched["obs_apriori"].columns:
        raise ValueError(
            f"schedule directory {str(sdir)!r} is a narrow-angle schedule (model §17): solve it "
            "visit by visit with simsim narrow-angle-fit, not with the global grid solution"
        )
    cfg = _resolve_config(config, sdir, meta)
    if baseline_length is not None:
        if baseline_length not in BASELINE_OPTIONS:
            raise ValueError(
                f"baseline_length = {baseline_length!r}: allowed {', '.join(BASELINE_OPTIONS)}"
            )
        cfg = cfg.with_overrides(gridfit={"baseline_length": baseline_length})
    seed = cfg.run.seed if seed is None else int(seed)
    t_ref_s = float(meta.get("t_ref_s", 0.5 * cfg.schedule.mission_years * 365.25 * 86400.0))
    return sched, cfg, seed, t_ref_s


def _solution_summary(sol: GridSolution) -> dict:
    """The solution's figures of ``summary.json`` (status, χ², updates, gauge, timings...)."""
    return {
        "n_observations": sol.n_observations,
        "n_stars": sol.n_stars,
        "n_tiles": sol.n_tiles,
        "iterations": sol.iterations,
        "status": sol.status,
        "success": sol.success,
        "message": sol.message,
        "chi2": sol.chi2,
        "dof": sol.dof,
        "chi2_reduced": sol.chi2_reduced,
        "chi2_reduced_formal": sol.chi2_reduced_formal,
        "excess_noise_nm": sol.excess_noise_m * 1e9,
        "max_last_update_uas": sol.max_last_update_uas,
        "update_history_uas": sol.update_history_uas,
        "baseline_length": sol.baseline_length,
        "global_length_m": sol.global_length_m,
        "global_length_sigma_m": sol.global_length_sigma_m,
        "gauge": sol.gauge,
        "condition": sol.condition,
        "timings": sol.timings,
        "n_obs_flagged": sol.n_obs_flagged,
        "n_tiles_excluded": int(len(sol.excluded_tiles)),
    }


#: Every file a grid fit may write (an earlier run's extra files are removed by a new one).
GRIDFIT_FILES = (
    "catalog_estimated.parquet",
    "tiles_estimated.parquet",
    "delays_synthetic.parquet",
    "tiles_true.parquet",
    "catalog_estimated.ecsv",
    "errors.png",
    "config.toml",
    "summary.json",
)


def _write_outputs(out: Path, tables, meta_out, sol, sc, cfg, seed, t_ref_s, summary, t0):
    """Write every output under a temporary name, then rename them all (all or nothing)."""
    from fullsim.mission.io import (
        code_version,
        command_line,
        replace_durably,
        temp_path,
        write_json_atomic,
        write_parquet,
        write_text_atomic,
    )
    from gridfit.plots import plot_errors

    cat_df = tables["catalog_estimated.parquet"]
    names = [*tables, "catalog_estimated.ecsv", "errors.png", "config.toml", "summary.json"]
    final = {n: out / n for n in names}
    tmp = {n: temp_path(p) for n, p in final.items()}
    out.mkdir(parents=True, exist_ok=True)
    kind = {"delays_synthetic.parquet": "delays"}
    try:
        for n, df in tables.items():
            write_parquet(df, tmp[n], {**meta_out, "table": kind.get(n, n.split(".")[0])})
        ecsv_meta = {
            "description": "SIMsim grid solution (model §13): estimated catalog at t_ref",
            "frame": "ecliptic: BarycentricMeanEcliptic(equinox=J2000); ra/dec: ICRS",
            "t_ref_s": t_ref_s,
            "epoch": "t_ref, seconds from mission start (mission midpoint)",
            "gauge": sol.gauge,
            "code_version": code_version(),
            "seed": seed,
        }
        _ecsv_table(cat_df, ecsv_meta).write(
            tmp["catalog_estimated.ecsv"], format="ascii.ecsv", overwrite=True
        )
        plot_errors(
            tmp["errors.png"],
            cat_df,
            title=(
                f"{cfg.run.name}: {sol.n_stars} stars, {sol.n_observations} observations — "
                f"position error {sc['err_pos_uas']:.3g} µas, actual/formal "
                f"{sc['actual_over_formal_pos']:.3f}"
            ),
        )
        write_text_atomic(tmp["config.toml"], dump_config(cfg))
        summary.update(
            wall_s=time.perf_counter() - t0,
            peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            code_version=code_version(),
            command=command_line(),
            created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            outputs={n: str(p) for n, p in final.items()},
        )
        write_json_atomic(tmp["summary.json"], summary)
        for n in names:
            replace_durably(tmp[n], final[n])
        # An earlier grid fit's outputs that this one does not write (synthetic tables) go.
        for n in sorted(set(GRIDFIT_FILES) - set(names)):
            (out / n).unlink(missing_ok=True)
    finally:
        for p in tmp.values():
            if p.exists():
                p.unlink()
    return summary
