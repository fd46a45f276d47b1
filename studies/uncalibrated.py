"""model §15.1, the uncalibrated delay-line error study (``simsim study uncalibrated-delay``).

In: a resolved configuration (its scale: schedule, fastsim step τ), a seed and the study
options below.  Out, in the output directory: ``results.parquet`` / ``results.csv`` (one row
per sweep point and seed: catalog errors of the grid fit, the fidelity and the scale),
``summary.json`` (the fit σ_catalog = σ₀ √(1 + (σ_u/σ_k)²): ``sigma0_uas``, ``sigma0_err_uas``,
``sigma_k_pm``, ``sigma_k_err_pm``, per point the catalog errors, the full-simulator check and
the wall times), ``uncalibrated_delay.png``, ``config.toml``, and the working directories that
make the study resumable: ``schedule/``, ``sim/`` (simulator runs), ``sweep/`` (runner manifest
and parts of the grid fits), ``check/`` (the check scale's schedule, runs and grid fits) and
``points/<label>/`` (every grid fit's estimated catalog and summary).

Method.  The field-dependent error of model §15.1 is a constant per observation added to the
science delay-line metrology (``BatchSetup.line_offset``); the delay lines are set by the
feed-forward from the expected and guide delays, never from the science metrology, so the
regularised delay of every readout, and the reported delay, gain exactly that constant and
nothing else changes.  Each seed is therefore simulated once with σ_u = 0, and each sweep
point adds :func:`fullsim.whpert.uncalibrated_error_m` to ``delay_m`` (:func:`add_uncalibrated`)
before its grid fit.  ``tests/studies/test_studies.py`` checks that this equals a direct run
with the error configured to < 1 pm, both forms, both fidelities.  The σ_u = 0 point is one
grid fit shared by the two forms.

Options (``[study]`` table of the study file, or keyword arguments):

- ``sigma_u_nm`` ([0, 0.15, 1.5, 15]): the sweep values of σ_u, nm.
- ``forms`` (["cubic", "random"]): the error forms.
- ``n_seeds`` (1): simulator seeds ``seed, seed + 1, ...`` on the same schedule (another
  realisation of every instrument error, the random field included; the sky and the schedule
  stay those of ``seed``).
- ``fidelity`` ("fast"): the simulator of the sweep; ``batch`` observations per task
  (default :func:`studies.mission.default_batch`);
  ``device`` ("cpu").
- ``overwrite`` (false): discard earlier runs in the output directory made with another
  configuration, seed or model version (otherwise they are refused).
- ``check`` table: ``enabled`` (true), ``sigma_u_nm`` (1.5), ``batch`` (observations per
  full-simulator task, default as ``batch``), ``config`` (configuration overrides, by section,
  that define the check scale; empty: the main scale), ``n_seeds`` (1: noise realisations per
  fidelity, seeds ``seed, seed + 1, ...``; with two or more the full-minus-fast difference is
  compared with its measured seed-to-seed scatter, see :func:`_full_vs_fast`).  The check
  runs the full simulator and the surrogate on the check schedule, with σ_u = 0 and
  σ_u = ``check.sigma_u_nm`` for each form.

Choices where the model leaves room (also for docs/model.md):

- Data errors of the fit.  A point's catalog error is an RMS over 2 N_stars coordinates; its
  statistical error is taken as err_pos / √(2 N_stars), i.e. an effective N_stars independent
  values rather than 2 N_stars, to allow for the correlations of a grid solution.  With
  ``n_seeds`` ≥ 2 the points are means over the seeds and the errors the pooled relative
  scatter over seeds (pooled over all points, 7 (n_seeds − 1) degrees of freedom at the default
  sweep) times the mean over √n_seeds.  The points of one seed share one noise realisation, so
  their errors are positively correlated; the fit treats them as independent.
- The fit is weighted least squares (scipy ``curve_fit``, absolute σ), σ₀ and σ_k ≥ 0; the
  covariance is scaled by χ²/dof when that exceeds 1 (``errors_scaled_by_chi2``).  The
  summary's top-level σ₀ and σ_k are the joint fit of both forms (the σ_u = 0 point counted
  once); the fits of each form are under ``fits``.
- Check scale (configs/study_uncalibrated.toml): a widened field of regard (30°), 200 grid
  stars and 300 tiles (about 4000 observations of 30 s, median 19 per star), a rigid network
  that the full simulator runs in 14 minutes on two idle cores at the config's batch of 512
  (measured 2026-12-13: 852 s, 140 000 observation-ms/s over two workers; 2066 s at batch 64,
  with bit-identical delays; docs/results/uncalibrated_delay_nominal);
  configs/study_uncalibrated_quick.toml uses 10 s integrations on the same network.

Resuming: the simulator runs and the grid fits are runner tasks fingerprinted with the model
version (``MODEL_VERSION``, bumped whenever the numbers change; model §16.4), the seed and the
configuration, so a rerun resumes across commits that leave the numbers alone; a run made with
another model version, seed or configuration is refused (``overwrite = true`` discards it).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fullsim.mission.config import Config, config_from_dict, dump_config
from fullsim.whpert import uncalibrated_error_m
from studies.common import (
    add_field_error,
    check_options,
    ensure_schedule,
    json_clean,
    write_resolved_config,
    write_results,
    write_summary,
)
from studies.runner import TaskSpec, collect, run_tasks, sha256_file
from studies.study_plots import plot_uncalibrated
from studies.tiles import delay_chi2_after_tiles, tile_fit_residuals

__all__ = [
    "DEFAULTS",
    "FORMS",
    "add_uncalibrated",
    "tile_fit_residuals",
    "catalog_law",
    "fit_catalog_law",
    "point_task",
    "run_uncalibrated",
]

FORMS = ("cubic", "random")
DEFAULTS: dict[str, Any] = {
    "sigma_u_nm": [0.0, 0.15, 1.5, 15.0],
    "forms": list(FORMS),
    "n_seeds": 1,
    "fidelity": "fast",
    "batch": None,
    "device": "cpu",
    "overwrite": False,
    "check": {"enabled": True, "sigma_u_nm": 1.5, "batch": None, "config": {}, "n_seeds": 1},
}
# Catalog-error columns copied from a grid fit's summary into the results table.
_ERR_KEYS = (
    "err_pos_uas",
    "err_lon_uas",
    "err_lat_uas",
    "err_pm_lon_uas_per_yr",
    "err_pm_lat_uas_per_yr",
    "err_plx_uas",
    "actual_over_formal_pos",
    "chi2_reduced",
    "n_observations",
    "n_stars",
    "n_tiles",
    "iterations",
)


def _with_uncal(cfg: Config, form: str, sigma_m: float) -> Config:
    return cfg.with_overrides(
        errors={"uncalibrated_form": form, "uncalibrated_sigma_m": float(sigma_m)}
    )


def add_uncalibrated(
    delays: pd.DataFrame, obs_true: pd.DataFrame, cfg: Config, seed: int
) -> tuple[pd.DataFrame, np.ndarray]:
    """A delay table with the uncalibrated error of ``cfg`` added to every reported delay.

    Parameters
    ----------
    delays : DataFrame
        A delay-measurement table (model §11) simulated without the uncalibrated error.
    obs_true : DataFrame
        The true schedule (``obs_id``, ``offset_az``, ``offset_el``) of those observations.
    cfg : Config
        Configuration with the error's form and σ_u.
    seed : int
        The seed the delays were simulated with.

    Returns
    -------
    delays : DataFrame
        A copy with ``delay_m`` increased by the error (truth columns unchanged).
    term_m : ndarray[N]
        The error added to each row, metres.
    """
    return add_field_error(delays, obs_true, lambda az, el: uncalibrated_error_m(cfg, seed, az, el))


def catalog_law(sigma_u_pm: np.ndarray, sigma0_uas: float, sigma_k_pm: float) -> np.ndarray:
    """σ_catalog = σ₀ √(1 + (σ_u/σ_k)²), µas, for σ_u in pm (model §15.1)."""
    s = np.asarray(sigma_u_pm, dtype=np.float64)
    return sigma0_uas * np.sqrt(1.0 + (s / sigma_k_pm) ** 2)


def fit_catalog_law(sigma_u_nm, catalog_err_uas, data_err_uas) -> dict[str, Any]:
    """Weighted least-squares fit of σ_catalog = σ₀ √(1 + (σ_u/σ_k)²), σ₀ and σ_k free.

    Parameters
    ----------
    sigma_u_nm : array[n]
        σ_u of the points, nm (n ≥ 2 distinct values).
    catalog_err_uas, data_err_uas : array[n]
        Catalog errors and their statistical errors, µas.

    Returns
    -------
    dict
        ``sigma0_uas``, ``sigma0_err_uas``, ``sigma_k_pm``, ``sigma_k_err_pm``, ``cov`` (of
        (σ₀ µas, σ_k pm), as used for the errors), ``chi2``, ``dof``, ``chi2_reduced``,
        ``errors_scaled_by_chi2`` and ``n_points``.  Errors are from the covariance with
        absolute data errors, scaled by √(χ²/dof) when χ²/dof > 1.
    """
    from scipy.optimize import curve_fit

    x = 1e3 * np.asarray(sigma_u_nm, dtype=np.float64)
    y = np.asarray(catalog_err_uas, dtype=np.float64)
    e = np.asarray(data_err_uas, dtype=np.float64)
    if len(np.unique(x)) < 2:
        raise ValueError("the fit needs points at two or more values of sigma_u")
    if not (np.isfinite(y).all() and np.isfinite(e).all() and (e > 0).all()):
        raise ValueError("catalog errors and data errors must be finite, data errors > 0")
    # Start: σ₀ from the smallest σ_u, σ_k from the largest point's excess over it.
    s0 = float(y[np.argmin(x)])
    ratio = float(y[np.argmax(x)]) / s0
    sk = float(x.max()) / math.sqrt(ratio**2 - 1.0) if ratio > 1.0 + 1e-9 else 10.0 * x.max()
    popt, pcov = curve_fit(
        catalog_law, x, y, p0=[s0, sk], sigma=e, absolute_sigma=True, bounds=(0.0, np.inf)
    )
    chi2 = float(np.sum(((y - catalog_law(x, *popt)) / e) ** 2))
    dof = len(x) - 2
    scale = chi2 / dof if dof > 0 and chi2 > dof else 1.0
    cov = pcov * scale
    return {
        "sigma0_uas": float(popt[0]),
        "sigma0_err_uas": float(math.sqrt(cov[0, 0])),
        "sigma_k_pm": float(popt[1]),
        "sigma_k_err_pm": float(math.sqrt(cov[1, 1])),
        "cov": cov.tolist(),
        "chi2": chi2,
        "dof": dof,
        "chi2_reduced": chi2 / dof if dof > 0 else None,
        "errors_scaled_by_chi2": bool(scale > 1.0),
        "n_points": len(x),
    }


def _label(scale: str, fidelity: str, form: str, sigma_u_nm: float, seed: int) -> str:
    return f"{scale}-{fidelity}-{form}-{sigma_u_nm:g}nm-seed{seed}"


def point_task(task: TaskSpec) -> pd.DataFrame:
    """Runner task: one sweep point (add the error to a simulated delay file, grid fit, score).

    ``task.params``: ``config_json`` (the point's configuration, with its form and σ_u),
    ``seed``, ``delays_path`` and ``delays_sha256`` (the σ_u = 0 run), ``schedule_dir``,
    ``point_dir`` (where the point's estimated catalog and grid-fit summary go), ``scale``,
    ``fidelity``, ``form``, ``sigma_u_nm``.  Returns one row of the results table.

    The grid fit is :func:`gridfit.solve` with the configuration's ``gridfit`` settings and
    the score :func:`gridfit.score`, as in ``simsim gridfit``, without that command's maps and
    ECSV export (its figure alone costs more than a small solve).
    """
    from fullsim.mission.io import provenance, read_parquet, write_json_atomic, write_parquet
    from fullsim.mission.schedule import read_schedule
    from gridfit import fit_schedule

    p = task.params
    cfg = config_from_dict(json.loads(p["config_json"]))
    seed = int(p["seed"])
    delays_path = Path(p["delays_path"])
    if sha256_file(delays_path) != p["delays_sha256"]:
        raise RuntimeError(f"{delays_path}: changed since the sweep was planned; rerun the study")
    sched = read_schedule(p["schedule_dir"])
    t_ref_s = float(sched["meta"]["t_ref_s"])
    delays, term = add_uncalibrated(read_parquet(delays_path), sched["obs_true"], cfg, seed)
    t0 = time.perf_counter()
    sol, cat, sc = fit_schedule(delays, sched, cfg.gridfit, t_ref_s)
    fit_s = time.perf_counter() - t0
    out = Path(p["point_dir"])
    out.mkdir(parents=True, exist_ok=True)
    meta = {k: p[k] for k in ("label", "form", "sigma_u_nm", "delays_path", "delays_sha256")}
    write_parquet(
        cat,
        out / "catalog_estimated.parquet",
        provenance(cfg, seed, "study.uncalibrated.point", t_ref_s=t_ref_s, **meta),
    )
    fit = {
        "n_observations": sol.n_observations, "n_stars": sol.n_stars, "n_tiles": sol.n_tiles,
        "iterations": sol.iterations, "success": sol.success, "message": sol.message,
        "chi2_reduced": sol.chi2_reduced, "n_obs_flagged": sol.n_obs_flagged,
        "gauge": sol.gauge, "fit_s": fit_s, **sc, **meta,
    }  # fmt: skip
    write_json_atomic(out / "summary.json", json_clean(fit))
    if not sol.success:
        raise RuntimeError(f"grid fit of {p['label']} did not converge: {sol.message}")
    # Delay noise as the catalog sees it: errors after each tile's terms are fitted away (a
    # delay-level comparison of fidelities that the network's weak modes do not blur), under
    # the grid fit's tile model and under [1, S]; with the file's errors and with ε.
    chi2 = delay_chi2_after_tiles(delays, sched["obs_true"], sol.excess_noise_m)
    row = {
        "label": p["label"],
        "scale": p["scale"],
        "fidelity": p["fidelity"],
        "form": p["form"],
        "sigma_u_nm": float(p["sigma_u_nm"]),
        "seed": seed,
        **{k: fit[k] for k in _ERR_KEYS},
        "err_pos_se_uas": fit["err_pos_uas"] / math.sqrt(2.0 * fit["n_stars"]),
        "uncal_rms_nm": float(np.sqrt(np.mean(term**2)) * 1e9),
        **chi2,
        "excess_noise_nm": sol.excess_noise_m * 1e9,
        "chi2_reduced_formal": sol.chi2_reduced_formal,
        "n_obs_flagged": int(fit["n_obs_flagged"]),
    }
    return pd.DataFrame([row])


def _validate(options: dict[str, Any]) -> dict[str, Any]:
    o = check_options("uncalibrated-delay", options, DEFAULTS)
    try:
        sig = [float(v) for v in o["sigma_u_nm"]]
    except (TypeError, ValueError):
        raise ValueError(
            f"study option sigma_u_nm = {o['sigma_u_nm']!r}: a list of numbers (nm)"
        ) from None
    if not sig or min(sig) < 0 or len(set(sig)) < 2:
        raise ValueError(
            f"study option sigma_u_nm = {sig}: two or more distinct values >= 0 (nm) are needed"
        )
    forms = list(o["forms"])
    if not forms or any(f not in FORMS for f in forms) or len(set(forms)) != len(forms):
        raise ValueError(f"study option forms = {forms!r}: distinct values among {FORMS}")
    for key, val in (("n_seeds", o["n_seeds"]), ("check.n_seeds", o["check"]["n_seeds"])):
        if not (isinstance(val, int) and 1 <= val <= 100):
            raise ValueError(f"study option {key} = {val!r}: an integer from 1 to 100")
    if o["fidelity"] not in ("fast", "full"):
        raise ValueError(f"study option fidelity = {o['fidelity']!r}: 'fast' or 'full'")
    for key, val in (("batch", o["batch"]), ("check.batch", o["check"]["batch"])):
        if not (val is None or (isinstance(val, int) and val >= 1)):
            raise ValueError(f"study option {key} = {val!r}: a positive integer")
    cs = o["check"]["sigma_u_nm"]
    if not (isinstance(cs, (int, float)) and cs > 0):
        raise ValueError(f"study option check.sigma_u_nm = {cs!r}: a number > 0 (nm)")
    if not isinstance(o["check"]["config"], dict):
        raise ValueError("study option check.config: a table of configuration sections")
    o["sigma_u_nm"] = sorted(sig)
    o["forms"] = forms
    return o


def _aggregate(df: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Points averaged over seeds with their data errors (see the module's choices)."""
    keys = ["scale", "fidelity", "form", "sigma_u_nm"]
    g = df.groupby(keys, sort=False)
    agg = g.agg(
        err_pos_uas=("err_pos_uas", "mean"),
        err_lon_uas=("err_lon_uas", "mean"),
        err_lat_uas=("err_lat_uas", "mean"),
        err_plx_uas=("err_plx_uas", "mean"),
        actual_over_formal_pos=("actual_over_formal_pos", "mean"),
        analytic_se=("err_pos_se_uas", lambda s: math.sqrt(np.mean(np.square(s)) / len(s))),
        uncal_rms_nm=("uncal_rms_nm", "mean"),
        n_seeds=("seed", "nunique"),
        n_stars=("n_stars", "first"),
        n_observations=("n_observations", "first"),
    ).reset_index()
    n = int(agg["n_seeds"].min())
    info: dict[str, Any] = {"n_seeds": n}
    if n >= 2:
        rel = df.groupby(keys, sort=False)["err_pos_uas"].transform(lambda s: s / s.mean())
        dev = (rel - 1.0).to_numpy()
        dof = len(df) - len(agg)
        r = math.sqrt(float(np.sum(dev**2)) / dof)
        agg["err_pos_err_uas"] = r * agg["err_pos_uas"] / np.sqrt(agg["n_seeds"])
        info.update(data_error="pooled relative seed scatter", relative_scatter=r, dof=dof)
    else:
        agg["err_pos_err_uas"] = agg["analytic_se"]
        info.update(data_error="err_pos / sqrt(2 n_stars)")
    return agg, info


def _fits(main: pd.DataFrame, forms: list[str]) -> dict[str, Any]:
    fits: dict[str, Any] = {}
    zero = main[main["sigma_u_nm"] == 0.0]
    for form in forms:
        pts = pd.concat([zero, main[(main["form"] == form) & (main["sigma_u_nm"] > 0)]])
        if pts["sigma_u_nm"].nunique() >= 2:
            fits[form] = fit_catalog_law(
                pts["sigma_u_nm"], pts["err_pos_uas"], pts["err_pos_err_uas"]
            )
    if main["sigma_u_nm"].nunique() >= 2:
        fits["joint"] = fit_catalog_law(
            main["sigma_u_nm"], main["err_pos_uas"], main["err_pos_err_uas"]
        )
    return fits


def _scale_info(cfg: Config, sched_summary: dict, fidelity: str) -> dict[str, Any]:
    return {
        "n_tiles": cfg.schedule.n_tiles,
        "n_grid": cfg.sky.n_grid,
        "for_radius_deg": cfg.schedule.for_radius_deg,
        "integration_s": cfg.schedule.integration_s,
        "n_observations": sched_summary.get("n_observations"),
        "obs_per_star_median": sched_summary.get("obs_per_star_median"),
        "targets_per_tile_mean": sched_summary.get("targets_per_tile_mean"),
        "fidelity": fidelity,
        "step_ms": cfg.fastsim.step_ms if fidelity == "fast" else 1.0,
    }


def run_uncalibrated(
    cfg: Config,
    out_dir: str | Path,
    seed: int,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Run the model §15.1 study; see the module docstring for the options and outputs.

    Parameters
    ----------
    cfg : Config
        Resolved configuration (the main scale).
    out_dir : str or Path
        Output directory; rerunning in it resumes.
    seed : int
        Run seed (schedule, first simulator seed).
    scheduler : None, "synchronous", address or distributed.Client
        None: one embedded loopback ``LocalCluster`` serves every simulator run and the grid
        fits (``n_workers`` workers, default one per core); see
        :func:`studies.runner.run_tasks` for the others.
    n_workers : int, optional
        Embedded cluster workers (0: in-process).
    progress : bool
        Progress bars.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    from studies.runner import open_client

    o = _validate(options)
    check = o["check"]
    # The check scale's configuration is validated before anything runs.
    ccfg = cfg.with_overrides(**check["config"]) if check["enabled"] else None
    if scheduler is None and n_workers != 0:
        # One cluster for the whole study: starting one per run costs seconds each.
        with open_client(None, n_workers=n_workers, scratch_dir=out_dir) as (client, _, _):
            return _run(
                cfg, ccfg, out_dir, seed, client, None, progress, o, "embedded LocalCluster"
            )
    label = "in-process" if scheduler in ("synchronous", None) else str(scheduler)
    return _run(cfg, ccfg, out_dir, seed, scheduler, n_workers, progress, o, label)


class _Sweep:
    """The simulations and grid-fit tasks of one uncalibrated-delay study (internal).

    Holds the output folder, the options, where the work runs, the timings and the run records,
    and the list of grid-fit tasks being planned.
    """

    def __init__(self, cfg, out: Path, seed: int, o: dict, common: dict) -> None:
        from fullsim.mission.io import MODEL_VERSION

        self.cfg, self.out, self.o, self.common = cfg, out, o, common
        self.timings: dict[str, float] = {}
        self.runs_info: list[dict[str, Any]] = []
        self.tasks: list[TaskSpec] = []
        self.fingerprint = {
            "study": "uncalibrated-delay",
            "seed": int(seed),
            "model_version": MODEL_VERSION,
        }

    def simulate(self, scale, c, fidelity, sim_seed, sdir, batch):
        """Simulate one seed at σ_u = 0; return its delay file and the file's SHA-256."""
        from studies.mission import run_mission

        t = time.perf_counter()
        run_dir = (
            self.out / ("check" if scale == "check" else "") / "sim" / f"{fidelity}-seed{sim_seed}"
        )
        s = run_mission(
            _with_uncal(c, "none", 0.0), sim_seed, fidelity, sdir, run_dir, batch=batch,
            device=self.o["device"], overwrite=self.o["overwrite"], **self.common,
        )  # fmt: skip
        self.timings[f"{scale}_{fidelity}sim_seed{sim_seed}_s"] = time.perf_counter() - t
        delays = run_dir / "delays.parquet"
        self.runs_info.append(
            {
                "scale": scale,
                "fidelity": fidelity,
                "seed": sim_seed,
                "dir": str(run_dir),
                "wall_s": s["wall_s"],
                "n_observations": s["n_observations"],
                "n_lock_loss": s["n_lock_loss"],
                "n_tasks_skipped": s["n_tasks_skipped"],
                "n_workers": s["n_workers"],
                "threads_per_worker": s["threads_per_worker"],
                "rate": s.get("obs_ms_per_s", s.get("obs_steps_per_s")),
                "rate_unit": "obs-ms/s" if fidelity == "full" else "obs-steps/s",
            }
        )
        return delays, sha256_file(delays)

    def add_points(self, scale, c, fidelity, sim_seed, sdir_, delays, sha, sigmas):
        """Plan the grid fits of one simulation's σ_u points (σ_u = 0 once, shared by forms)."""
        pts = [("none", 0.0)] if 0.0 in sigmas else []
        pts += [(f, s) for s in sigmas if s > 0 for f in self.o["forms"]]
        for form, s_nm in pts:
            label = _label(scale, fidelity, form, s_nm, sim_seed)
            pc = _with_uncal(c, form, s_nm * 1e-9)
            self.tasks.append(
                TaskSpec(
                    task_id=len(self.tasks),
                    kind="uncalibrated.point",
                    params={
                        "label": label,
                        "scale": scale,
                        "fidelity": fidelity,
                        "form": form,
                        "sigma_u_nm": float(s_nm),
                        "seed": int(sim_seed),
                        "config_json": json.dumps(pc.model_dump(mode="json"), sort_keys=True),
                        "delays_path": str(delays),
                        "delays_sha256": sha,
                        "schedule_dir": str(sdir_),
                        "point_dir": str(self.out / "points" / label),
                    },
                )
            )

    def grid_fits(self, run_dir, desc):
        """Run the planned grid fits in ``run_dir`` (resumable); return (result, rows)."""
        t = time.perf_counter()
        res = run_tasks(
            run_dir, self.tasks, point_task, fingerprint=self.fingerprint,
            config_text=dump_config(self.cfg), overwrite=self.o["overwrite"], desc=desc,
            **self.common,
        )  # fmt: skip
        self.timings[f"{desc.replace(' ', '_')}_s"] = time.perf_counter() - t
        self.tasks.clear()
        return res, collect(run_dir)


def _run(cfg, ccfg, out_dir, seed, scheduler, n_workers, progress, o, scheduler_label) -> dict:
    """The study's body: schedule, simulations, grid fits, tables, plot and summary."""
    t0 = time.perf_counter()
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    check = o["check"]
    files = {"config.toml": write_resolved_config(out, cfg)}
    if ccfg is not None:
        (out / "check").mkdir(exist_ok=True)
        files["check/config.toml"] = write_resolved_config(out / "check", ccfg)
    sw = _Sweep(
        cfg, out, seed, o, dict(scheduler=scheduler, n_workers=n_workers, progress=progress)
    )
    t = time.perf_counter()
    sdir, ssum = ensure_schedule(cfg, seed, out / "schedule")
    sw.timings["schedule_s"] = time.perf_counter() - t
    seeds = [seed + k for k in range(o["n_seeds"])]
    for s in seeds:
        delays, sha = sw.simulate("main", cfg, o["fidelity"], s, sdir, o["batch"])
        sw.add_points("main", cfg, o["fidelity"], s, sdir, delays, sha, o["sigma_u_nm"])
    # The main sweep's grid fits run before the check's simulations, so that an interrupted
    # study has its main result on disk; each part has its own runner directory.
    sweep, rows = sw.grid_fits(out / "sweep", "grid fits")
    csum = csweep = None
    if ccfg is not None:
        t = time.perf_counter()
        csdir, csum = ensure_schedule(ccfg, seed, out / "check" / "schedule")
        sw.timings["check_schedule_s"] = time.perf_counter() - t
        for cs in range(seed, seed + check["n_seeds"]):
            for fid, batch in (("full", check["batch"]), ("fast", o["batch"])):
                delays, sha = sw.simulate("check", ccfg, fid, cs, csdir, batch)
                sw.add_points(
                    "check", ccfg, fid, cs, csdir, delays, sha, [0.0, check["sigma_u_nm"]]
                )
        csweep, crows = sw.grid_fits(out / "check" / "sweep", "check grid fits")
        rows = pd.concat([rows, crows], ignore_index=True)
    # Each scale's points get their own data errors (the check may have more seeds).
    agg, err_info = _aggregate(rows[rows["scale"] == "main"])
    check_err_info = None
    if (rows["scale"] == "check").any():
        cagg, check_err_info = _aggregate(rows[rows["scale"] == "check"])
        agg = pd.concat([agg, cagg], ignore_index=True)
    main = agg[(agg["scale"] == "main")].reset_index(drop=True)
    fits = _fits(main, o["forms"])
    table = _results_table(rows, o["forms"], fits["joint"])
    files.update(
        write_results(out, table, cfg, seed, "study.uncalibrated-delay", fits=json.dumps(fits))
    )
    chk = agg[agg["scale"] == "check"].reset_index(drop=True)
    check_summary: dict[str, Any] = {"enabled": bool(ccfg is not None)}
    if ccfg is not None:
        check_summary.update(
            scale=_scale_info(ccfg, csum, "full"),
            sigma_u_nm=check["sigma_u_nm"],
            points=_point_list(chk, o["forms"], fits),
            full_vs_fast=_full_vs_fast(chk, rows[rows["scale"] == "check"]),
            n_seeds=check["n_seeds"],
            data_errors=check_err_info,
            sweep={"n_tasks": csweep.n_tasks, "n_skipped": csweep.n_skipped},
        )
    plot = plot_uncalibrated(
        out / "uncalibrated_delay.png", main, fits, o["forms"], law=catalog_law,
        check=chk if len(chk) else None,
        title=(
            f"{cfg.run.name}: {ssum.get('n_observations')} observations, "
            f"{o['fidelity']}sim" + (f" τ = {cfg.fastsim.step_ms:g} ms" if o["fidelity"] == "fast"
                                     else "")
        ),
    )  # fmt: skip
    files["uncalibrated_delay.png"] = str(plot)
    sw.timings["total_s"] = time.perf_counter() - t0
    joint = fits["joint"]
    summary = {
        "study": "uncalibrated-delay",
        "seed": seed,
        "seeds": seeds,
        "law": "sigma_catalog = sigma0 * sqrt(1 + (sigma_u / sigma_k)^2)",
        "sigma0_uas": joint["sigma0_uas"],
        "sigma0_err_uas": joint["sigma0_err_uas"],
        "sigma_k_pm": joint["sigma_k_pm"],
        "sigma_k_err_pm": joint["sigma_k_err_pm"],
        "fits": fits,
        "data_errors": err_info,
        "points": _point_list(main, o["forms"], fits),
        "scale": _scale_info(cfg, ssum, o["fidelity"]),
        "check": check_summary,
        "options": o,
        "runs": sw.runs_info,
        "sweep": {
            "n_tasks": sweep.n_tasks,
            "n_skipped": sweep.n_skipped,
            "n_workers": sweep.n_workers,
            "threads_per_worker": sweep.threads_per_worker,
            "scheduler": scheduler_label,
        },
        "timings_s": sw.timings,
        "wall_s": sw.timings["total_s"],
        "outputs": files,
    }
    return write_summary(out, summary)


def _results_table(rows: pd.DataFrame, forms: list[str], joint: dict) -> pd.DataFrame:
    """Every grid fit, the shared σ_u = 0 fit listed under each form, with the joint law."""
    zero = rows[rows["form"] == "none"]
    table = pd.concat(
        [rows[rows["form"] != "none"]] + [zero.assign(form=f) for f in forms],
        ignore_index=True,
    ).sort_values(["scale", "fidelity", "form", "sigma_u_nm", "seed"], kind="stable")
    table = table.reset_index(drop=True)
    table["model_joint_uas"] = np.where(
        table["scale"] == "main",
        catalog_law(1e3 * table["sigma_u_nm"], joint["sigma0_uas"], joint["sigma_k_pm"]),
        np.nan,
    )
    return table


def _point_list(a: pd.DataFrame, forms: list[str], fits: dict) -> list[dict[str, Any]]:
    """The aggregated points of one scale for the summary, with each form's fitted law."""
    recs = []
    for _, r in a.iterrows():
        for f in forms if r["form"] == "none" else [r["form"]]:
            rec = {
                "form": f,
                "sigma_u_nm": r["sigma_u_nm"],
                "fidelity": r["fidelity"],
                "err_pos_uas": r["err_pos_uas"],
                "err_pos_err_uas": r["err_pos_err_uas"],
                "err_lon_uas": r["err_lon_uas"],
                "err_lat_uas": r["err_lat_uas"],
                "err_plx_uas": r["err_plx_uas"],
                "actual_over_formal_pos": r["actual_over_formal_pos"],
                "uncal_rms_nm": r["uncal_rms_nm"],
                "n_seeds": r["n_seeds"],
            }
            if f in fits:
                rec["model_uas"] = float(
                    catalog_law(1e3 * r["sigma_u_nm"], fits[f]["sigma0_uas"], fits[f]["sigma_k_pm"])
                )
            recs.append(rec)
    return sorted(recs, key=lambda d: (d["form"], d["sigma_u_nm"]))


def _full_vs_fast(chk: pd.DataFrame, rows: pd.DataFrame) -> list[dict[str, Any]]:
    """The check's full-simulator points against the surrogate's, per form and σ_u.

    With one seed the difference is compared with the analytic SE of the two points.  With
    several, each seed gives a paired difference (the same network and truth, independent
    noise in the two fidelities): the mean difference is compared with its measured SE, the
    seed-to-seed scatter of the differences over √n_seeds.
    """
    comp = []
    fast = chk[chk["fidelity"] == "fast"].set_index(["form", "sigma_u_nm"])
    for _, r in chk[chk["fidelity"] == "full"].iterrows():
        f = fast.loc[(r["form"], r["sigma_u_nm"])]
        sel = rows[(rows["form"] == r["form"]) & (rows["sigma_u_nm"] == r["sigma_u_nm"])]
        per = sel.pivot_table(index="seed", columns="fidelity", values="err_pos_uas").dropna()
        rec = {
            "form": r["form"],
            "sigma_u_nm": r["sigma_u_nm"],
            "full_err_pos_uas": r["err_pos_uas"],
            "fast_err_pos_uas": f["err_pos_uas"],
            "full_over_fast": r["err_pos_uas"] / f["err_pos_uas"],
            "n_seeds": len(per),
        }
        if len(per) >= 2:
            d = (per["full"] - per["fast"]).to_numpy()
            se = float(np.std(d, ddof=1) / math.sqrt(len(d)))
            rec.update(
                difference_uas=float(np.mean(d)),
                difference_se_uas=se,
                difference_se_from="seed scatter of the paired differences",
                full_seed_sd_uas=float(per["full"].std(ddof=1)),
                fast_seed_sd_uas=float(per["fast"].std(ddof=1)),
            )
        else:
            se = math.hypot(r["err_pos_err_uas"], f["err_pos_err_uas"])
            rec.update(
                difference_uas=float(r["err_pos_uas"] - f["err_pos_uas"]),
                difference_se_uas=se,
                difference_se_from="err_pos / sqrt(2 n_stars) of each point",
            )
        rec["difference_over_se"] = rec["difference_uas"] / rec["difference_se_uas"]
        comp.append(rec)
    return comp
