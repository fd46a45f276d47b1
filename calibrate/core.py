"""Calibration of the surrogate's white-light error law from the full simulator (model §14).

In: a configuration, a seed, the magnitudes and the number of observations per magnitude.
Out: the calibration file (JSON) with A, B, C of σ_wl(m, τ) = A·10^((m − 7)/B)·(τ/1 ms)^(−C)
and their uncertainties, the fit's residuals, the data behind it and the provenance; and a plot.

Procedure (model §14; choices in docs/model.md):

1. The full simulator runs with every error but the white-light process switched off: perfect
   metrology (no white errors, no walks, no zero points, no field-dependent error), perfect
   catalog, no roll error, no as-built offsets.  Photon and readout noise, the fringe fit with
   its bias corrections, the feed-forward and the spacecraft motions stay as configured — they
   are the white-light process.
2. Observations are taken from a schedule made with the configuration, their science star set
   to each calibration magnitude in turn (``n_per_mag`` observations each); the guides keep
   their catalog magnitude (7 by default).
3. The errors against truth of the measured delays — delay-line metrology plus fringe residual
   (here the fringe residual alone) — are taken at their cadence: every millisecond for the
   guides, every readout for the science star.  Block means over τ = k × cadence are formed for
   a ladder of k up to at least 1 s; σ(m, τ) is their standard deviation pooled over the
   observations (each block mean about its observation's mean, so a constant per-lock offset
   does not enter), with the standard error σ/√(2(n − 1)).
4. ln σ = ln A + ln(10)(m − 7)/B − C ln τ is fitted by weighted least squares to all points;
   the parameter covariance is the inverse normal matrix scaled by the reduced χ² when that
   exceeds one (an honest error when the law does not fit to the statistical precision).

The work runs as tasks of a few observations; :func:`run_calibration` takes a ``map_tasks``
callable so that the command line can hand it the parallel runner (``studies.runner``) without
this package depending on the studies layer.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from fastsim.law import WhiteLightLaw
from fullsim.mission.config import Config, config_from_dict, dump_config
from fullsim.mission.delayfile import FLAG_LOCK_LOSS

__all__ = [
    "calibration_config",
    "calibration_task",
    "block_statistics",
    "fit_law",
    "run_calibration",
    "TAU_LADDER",
]

# Block lengths in units of the cadence (1 ms for guides, N_co ms for the science star).
TAU_LADDER = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
_MIN_BLOCK_MS = 1000  # the ladder reaches at least 1 s


def calibration_config(cfg: Config) -> Config:
    """``cfg`` with every error but the white-light process switched off (model §14)."""
    return cfg.with_overrides(
        errors={
            "gauge_white_m": 0.0,
            "gauge_walk_m": 0.0,
            "delay_line_white_m": 0.0,
            "delay_line_walk_m": 0.0,
            "delay_line_zero_sigma_m": 0.0,
            "roll": False,
            "catalog": False,
            "as_built": False,
            "uncalibrated_form": "none",
            "uncalibrated_sigma_m": 0.0,
        },
        fringe={"perfect_fringe": False},
    )


def block_statistics(err: np.ndarray, cadence_ms: int, n_max_units: int) -> list[dict]:
    """Sums of squares of block means of one observation's error series.

    Parameters
    ----------
    err : ndarray[n]
        Errors at the cadence, metres.
    cadence_ms : int
        Cadence of the series, ms.
    n_max_units : int
        Largest block in units of the cadence.

    Returns
    -------
    list of dict
        Per block length: ``tau_ms``, ``n_blocks``, ``ss_m2`` (sum of squared deviations of the
        block means about their mean).
    """
    out = []
    ladder = [k for k in TAU_LADDER if k <= n_max_units]
    k_top = max(ladder) if ladder else 1
    while k_top * cadence_ms < _MIN_BLOCK_MS and 2 * k_top <= n_max_units:
        k_top *= 2
        ladder.append(k_top)
    for k in sorted(set(ladder)):
        nb = len(err) // k
        if nb < 2:
            continue
        means = err[: nb * k].reshape(nb, k).mean(axis=1)
        out.append(
            {
                "tau_ms": int(k * cadence_ms),
                "n_blocks": int(nb),
                "ss_m2": float(np.sum((means - means.mean()) ** 2)),
            }
        )
    return out


def calibration_task(task) -> pd.DataFrame:
    """Runner task: run a few calibration observations, return their block statistics."""
    import torch

    from fullsim.run import simulate_batch

    p = task.params if hasattr(task, "params") else task["params"]
    cfg = config_from_dict(json.loads(p["config_json"]))
    seed = int(p["seed"])
    obs_t, obs_a, mags_cat = _schedule_for(p["config_json"], seed)
    rows = np.asarray(p["rows"], dtype=np.int64)
    mags = np.asarray(p["mags"], dtype=np.float64)
    rt = obs_t.iloc[rows].reset_index(drop=True).copy()
    ra = obs_a.iloc[rows].reset_index(drop=True).copy()
    rt["mag"] = mags
    ra["mag"] = mags
    gm = mags_cat[np.stack([rt["guide_a_id"].to_numpy(), rt["guide_b_id"].to_numpy()], 1)]
    with torch.no_grad():
        res = simulate_batch(cfg, seed, rt, ra, gm, record_errors=True)
    ex = res.extra
    recs = []
    for b in range(len(rows)):
        base = {"obs_id": int(rt["obs_id"][b]), "mag": float(mags[b])}
        for g, name in ((0, "guide_a"), (1, "guide_b")):
            e = ex["guide_err_m"][b, :, g]
            for r in block_statistics(e, 1, len(e) // 2):
                recs.append({**base, "source": name, "mag": float(gm[b, g]), **r})
        n_ro, n_co = int(ex["n_ro"][b]), int(ex["n_coadd"][b])
        e = ex["sci_err_m"][b, :n_ro]
        for r in block_statistics(e, n_co, n_ro // 2):
            recs.append({**base, "source": "science", **r})
        # The observation's lock record: its delay-file flags and lost readouts.
        recs.append(
            {**base, "source": "lock", "tau_ms": 0, "n_blocks": 0, "ss_m2": 0.0,
             "flags": int(res.delays["flags"][b]),
             "n_lost_readouts": int(res.delays["n_lost_readouts"][b])}
        )  # fmt: skip
    return pd.DataFrame(recs)


@functools.lru_cache(maxsize=2)
def _schedule_for(config_json: str, seed: int):
    """The calibration schedule of a worker process, made once per configuration."""
    from fullsim.mission.schedule import make_schedule

    s = make_schedule(config_from_dict(json.loads(config_json)), seed)
    return s.obs_true, s.obs_apriori, s.catalog_true["mag"].to_numpy()


def _pool(stats: pd.DataFrame) -> pd.DataFrame:
    """σ(m, τ) per source from the per-observation sums of squares."""
    s = stats[stats["source"] != "lock"].copy()
    s["dof"] = s["n_blocks"] - 1
    s["kind"] = np.where(s["source"] == "science", "science", "guide")
    s = s.drop(columns=["flags", "n_lost_readouts"], errors="ignore")
    g = s.groupby(["kind", "mag", "tau_ms"], as_index=False).agg(
        ss_m2=("ss_m2", "sum"), dof=("dof", "sum"), n_obs=("obs_id", "nunique")
    )
    g["sigma_nm"] = np.sqrt(g["ss_m2"] / g["dof"]) * 1e9
    g["sigma_err_nm"] = g["sigma_nm"] / np.sqrt(2.0 * g["dof"])
    return g.drop(columns="ss_m2")


def fit_law(points: pd.DataFrame) -> dict:
    """Weighted least-squares fit of ln σ = ln A + ln10 (m − 7)/B − C ln τ.

    Parameters
    ----------
    points : DataFrame
        Columns ``mag``, ``tau_ms``, ``sigma_nm``, ``sigma_err_nm``.

    Returns
    -------
    dict
        ``A_nm, A_err_nm, B, B_err, C, C_err``, ``covariance`` (of A, B, C), ``chi2``, ``dof``,
        ``chi2_reduced``, ``residuals`` (normalised, per point) and ``scaled_by_chi2``.
    """
    m = points["mag"].to_numpy(float)
    tau = points["tau_ms"].to_numpy(float)
    y = np.log(points["sigma_nm"].to_numpy(float))
    w = points["sigma_nm"].to_numpy(float) / points["sigma_err_nm"].to_numpy(float)

    def model(p):
        lnA, B, C = p
        return lnA + np.log(10.0) * (m - 7.0) / B - C * np.log(tau)

    def resid(p):
        return (y - model(p)) * w

    p0 = np.array([y.max(), 5.0, 0.5])
    sol = least_squares(resid, p0, x_scale=[1.0, 1.0, 0.1], method="lm")
    J = sol.jac
    cov = np.linalg.inv(J.T @ J)
    dof = max(len(y) - 3, 1)
    chi2 = float(np.sum(sol.fun**2))
    red = chi2 / dof
    scaled = red > 1.0
    if scaled:
        cov = cov * red
    lnA, B, C = sol.x
    A = float(np.exp(lnA))
    # Error of A from that of ln A (first order).
    cov_abc = cov.copy()
    cov_abc[0, :] *= A
    cov_abc[:, 0] *= A
    err = np.sqrt(np.diag(cov_abc))
    return {
        "A_nm": A,
        "A_err_nm": float(err[0]),
        "B": float(B),
        "B_err": float(err[1]),
        "C": float(C),
        "C_err": float(err[2]),
        "covariance": cov_abc.tolist(),
        "chi2": chi2,
        "dof": int(dof),
        "chi2_reduced": float(red),
        "scaled_by_chi2": bool(scaled),
        "residuals": sol.fun.tolist(),
    }


def check_calibration_options(magnitudes, n_per_mag: int, batch: int) -> list[float]:
    """The calibration's magnitudes as floats; ``ValueError`` (one line) for bad options.

    ``magnitudes``: a sequence or a comma-separated string; at least two distinct finite values
    within [0, 25].  ``n_per_mag`` and ``batch``: 1 to 100 000.
    """
    import math

    try:
        if isinstance(magnitudes, str):
            magnitudes = [x for x in magnitudes.split(",") if x.strip()]
        mags = [float(m) for m in magnitudes]
    except (TypeError, ValueError):
        raise ValueError(
            f"--mags {magnitudes!r}: expected comma-separated magnitudes, e.g. 7,8,9,10,11,12"
        ) from None
    if (
        len(set(mags)) < 2
        or not all(math.isfinite(m) for m in mags)
        or min(mags) < 0
        or max(mags) > 25
    ):
        raise ValueError(f"--mags {mags}: need at least two distinct magnitudes within [0, 25]")
    for name, v in (("--n-per-mag", n_per_mag), ("--batch", batch)):
        if not isinstance(v, int) or not 1 <= v <= 100_000:
            raise ValueError(f"{name} {v!r}: must be an integer from 1 to 100000")
    return mags


def run_calibration(
    cfg: Config,
    seed: int,
    out_path: str | Path,
    magnitudes: Sequence[float] = (7.0, 8.0, 9.0, 10.0, 11.0, 12.0),
    n_per_mag: int = 8,
    batch: int = 8,
    map_tasks: Callable | None = None,
    command: str = "",
    plot_path: str | Path | None = None,
    code_version: str = "",
) -> dict:
    """Run the calibration observations, fit the law and write the calibration file.

    Parameters
    ----------
    cfg : Config
        Configuration (scale and physics); its errors are switched off by
        :func:`calibration_config`.
    seed : int
        Run seed.
    out_path : path
        Calibration file to write (JSON).
    magnitudes : sequence of float
        Science magnitudes (at least 7 to 12 per model §14).
    n_per_mag : int
        Observations per magnitude.
    batch : int
        Observations per task.
    map_tasks : callable, optional
        ``map_tasks(tasks, func) -> list[DataFrame]`` (e.g. the parallel runner); default:
        in-process, in order.
    command : str
        The command line, recorded in the file.
    plot_path : path, optional
        Where to draw the σ against τ and magnitude plot.
    code_version : str
        Version string recorded in the file.

    Returns
    -------
    dict
        The calibration record written to ``out_path``.
    """
    from fullsim.mission.io import write_json_atomic
    from fullsim.mission.schedule import make_schedule

    mags = check_calibration_options(magnitudes, n_per_mag, batch)
    t0 = time.perf_counter()
    # Only a few tiles' geometry is needed: a small schedule keeps the workers' set-up short.
    ccfg = calibration_config(cfg)
    ccfg = ccfg.with_overrides(schedule={"n_tiles": min(ccfg.schedule.n_tiles, 200)})
    sched = make_schedule(ccfg, seed)
    n_obs = len(mags) * n_per_mag
    if n_obs > len(sched.obs_true):
        raise ValueError(f"{n_obs} calibration observations exceed the schedule's "
                         f"{len(sched.obs_true)}")  # fmt: skip
    # Observations spread over the schedule, every magnitude on different geometry.
    rows = np.linspace(0, len(sched.obs_true) - 1, n_obs).astype(np.int64)
    mag_of = np.repeat(mags, n_per_mag)
    config_json = json.dumps(ccfg.model_dump(mode="json"), sort_keys=True)
    tasks = [
        {
            "task_id": k,
            "kind": "calibrate",
            "params": {
                "config_json": config_json,
                "seed": int(seed),
                "rows": rows[a : a + batch].tolist(),
                "mags": mag_of[a : a + batch].tolist(),
            },
        }
        for k, a in enumerate(range(0, n_obs, batch))
    ]
    if map_tasks is None:
        from tqdm import tqdm

        parts = [calibration_task(t) for t in tqdm(tasks, desc="calibration batches", unit="task")]
    else:
        parts = map_tasks(tasks, calibration_task)
    stats = pd.concat(parts, ignore_index=True)
    lock = stats[stats["source"] == "lock"]
    n_lock_lost = int(((lock["flags"].to_numpy(np.int64) & FLAG_LOCK_LOSS) != 0).sum())
    points = _pool(stats)
    fit = fit_law(points)
    model = WhiteLightLaw.from_record(fit).sigma_nm(points["mag"], points["tau_ms"])
    points = points.assign(model_nm=model, norm_resid=fit["residuals"])
    wall = time.perf_counter() - t0
    record = {
        "law": "sigma_wl(m, tau) = A_nm * 10**((m - 7)/B) * (tau/1 ms)**(-C), nanometres",
        **{k: fit[k] for k in ("A_nm", "A_err_nm", "B", "B_err", "C", "C_err")},
        "covariance_ABC": fit["covariance"],
        "chi2": fit["chi2"],
        "dof": fit["dof"],
        "chi2_reduced": fit["chi2_reduced"],
        "errors_scaled_by_chi2": fit["scaled_by_chi2"],
        "n_observations": int(n_obs),
        "n_lock_lost_observations": n_lock_lost,
        "magnitudes": mags,
        "n_per_magnitude": int(n_per_mag),
        "observation_ms_each": int(ccfg.instrument.lead_in_ms
                                   + round(ccfg.schedule.integration_s * 1000)),
        "seed": int(seed),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": command or "simsim calibrate",
        "code_version": code_version or "unknown",
        "wall_s": wall,
        "config_toml": dump_config(ccfg),
        "data": points.to_dict(orient="list"),
    }  # fmt: skip
    write_json_atomic(out_path, record)
    if plot_path is not None:
        plot_law(plot_path, points, fit)
    return record


def summary_line(rec: dict, out: str | Path) -> str:
    """The two-line report of a calibration record written to ``out`` (both command lines)."""
    out = Path(out)
    return (
        f"white-light law: A = {rec['A_nm']:.4f} ± {rec['A_err_nm']:.4f} nm, "
        f"B = {rec['B']:.4f} ± {rec['B_err']:.4f}, C = {rec['C']:.4f} ± {rec['C_err']:.4f} "
        f"(χ²/dof {rec['chi2_reduced']:.2f}) from {rec['n_observations']} observations in "
        f"{rec['wall_s']:.0f} s\n  written to {out} and {out.with_suffix('.png')}"
    )


def plot_law(path: str | Path, points: pd.DataFrame, fit: dict) -> Path:
    """σ of the block means against τ per magnitude, with the fitted law (log-log)."""
    import matplotlib
    from matplotlib.figure import Figure

    law = WhiteLightLaw.from_record(fit)
    fig = Figure(figsize=(11, 4.6), dpi=100)
    ax, ax2 = fig.subplots(1, 2)
    mags = sorted(points["mag"].unique())
    cmap = matplotlib.colormaps["viridis"]
    for i, mag in enumerate(mags):
        c = cmap(i / max(len(mags) - 1, 1))
        for kind, mk in (("science", "o"), ("guide", "s")):
            p = points[(points["mag"] == mag) & (points["kind"] == kind)]
            if p.empty:
                continue
            ax.errorbar(p["tau_ms"], p["sigma_nm"], yerr=p["sigma_err_nm"], fmt=mk, ms=4,
                        color=c, label=f"m={mag:g} {kind}")  # fmt: skip
        tt = np.geomspace(1, 2000, 50)
        ax.plot(tt, law.sigma_nm(mag, tt), "-", color=c, lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("block length τ (ms)")
    ax.set_ylabel("σ of block-mean delay error (nm)")
    ax.set_title(
        f"A = {fit['A_nm']:.3f} ± {fit['A_err_nm']:.3f} nm, "
        f"B = {fit['B']:.3f} ± {fit['B_err']:.3f}, C = {fit['C']:.3f} ± {fit['C_err']:.3f}",
        fontsize=9,
    )
    ax.legend(fontsize=6, ncol=2)
    ax.grid(True, which="both", lw=0.2)
    # σ against magnitude at τ = 100 ms (science points within a factor 2 of it).
    for tau_ref in (100, 1000):
        sel = points[(points["kind"] == "science")]
        pick = sel.loc[(np.log(sel["tau_ms"] / tau_ref)).abs().groupby(sel["mag"]).idxmin()]
        scale = (pick["tau_ms"] / tau_ref) ** fit["C"]
        ax2.errorbar(pick["mag"], pick["sigma_nm"] * scale, yerr=pick["sigma_err_nm"] * scale,
                     fmt="o", label=f"science, scaled to τ = {tau_ref} ms")  # fmt: skip
        mm = np.linspace(min(mags), max(mags), 50)
        ax2.plot(mm, law.sigma_nm(mm, tau_ref), "-")
    ax2.set_yscale("log")
    ax2.set_xlabel("magnitude")
    ax2.set_ylabel("σ_wl (nm)")
    ax2.legend(fontsize=7)
    ax2.grid(True, which="both", lw=0.2)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path
