"""model §15.3, feed-forward and regularisation diagnostics (``simsim study feed-forward``).

In: a resolved configuration, a seed and the options below.  Out, in the output directory:
``results.parquet`` / ``results.csv`` (one row per science readout of the observation: time,
regularised delay, its deviation from the mean, the residual white-light delay estimated by
FRING and its true value, the measured and expected delays, the structure closure, the
lock-loss flag), ``fringes.parquet`` / ``fringes.csv`` (the counts of the middle readout in every
bin and PZT cell with the model and fitted fringes), ``delays.parquet`` (the observation's
delay-file row), ``summary.json``, ``feedforward.png`` (residual white-light delay and d_reg −
⟨d_reg⟩ against time), ``fringes.png`` (the four bins) and ``config.toml``; ``schedule/`` when
the study made its own schedule.

Method: one observation through the full simulator (:func:`fullsim.run.simulate_batch` with
``diagnostics=True``), all errors as configured, the feed-forward on.

Options: ``obs_id`` (−1: the first observation of the middle tile of the schedule, i.e. of tile
``n_tiles // 2`` or the next tile with targets: an ordinary observation, neither at a mission
edge nor picked for its result), ``schedule_dir`` ("": make the schedule of the configuration in
``<out>/schedule``; else an existing schedule directory made with the same configuration),
``device`` ("cpu").

Figures (summary.json): ``dreg_rms_nm`` (RMS of the good readouts' d_reg about their mean),
``n_readouts``, ``formal_error_nm`` (the delay file's σ = std/√n), ``resid_wl_mean_nm`` and
``resid_wl_range_nm`` (the fringe estimates δd_white_light), ``resid_wl_error_rms_nm`` (estimate
minus the true mean residual), ``closure_rms_nm`` (RMS over the readouts of the per-readout mean
closure), ``n_lock_lost``.  The model fringe drawn is F₀ N_co [1 + V sinc(πΔx/λ) cos(k(x + δ̄))]
at the readout's true mean residual δ̄ (the residual moves a little during the N_co ramps, so the
counts also carry that smearing); the fitted one is a + b cos kx + c sin kx of FRING's fit.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fullsim.mission.config import Config
from studies.common import (
    check_options,
    ensure_schedule,
    write_resolved_config,
    write_results,
    write_summary,
)
from studies.mission import tile_starts

__all__ = ["DEFAULTS", "pick_observation", "run_feedforward"]

DEFAULTS: dict[str, Any] = {"obs_id": -1, "schedule_dir": "", "device": "cpu"}


def pick_observation(obs: pd.DataFrame, n_tiles: int) -> int:
    """The default observation: the first of tile ``n_tiles // 2`` or of the next with targets."""
    tiles = np.sort(obs["tile_id"].unique())
    later = tiles[tiles >= n_tiles // 2]
    tile = int(later[0] if len(later) else tiles[-1])
    return int(obs.loc[obs["tile_id"] == tile, "obs_id"].min())


def _fringe_curves(cfg: Config, fr: pd.DataFrame, n_co: int, mag: float, resid_m: float):
    """Cell table with wavelengths and centres, and the model/fitted fringe curves per bin."""
    import torch

    from fullsim.instrument import Instrument
    from fullsim.white import cell_sinc

    ins = cfg.instrument
    inst = Instrument.from_config(cfg)
    lam, xbar, width = inst.wavelengths_m, inst.cell_centres_m, inst.cell_width_m
    fr = fr.sort_values(["bin", "cell"]).reset_index(drop=True)
    fr["cell_centre_nm"] = 1e9 * xbar[fr["cell"].to_numpy()]
    fr["wavelength_nm"] = 1e9 * lam[fr["bin"].to_numpy()]
    counts = fr["counts"].to_numpy().reshape(1, inst.n_bins, inst.n_cells)
    fe = inst.estimate(torch.tensor(np.array(counts, dtype=np.float64)), inst.matrices())
    f0 = float(inst.counts_per_cell(mag)) * n_co
    s = cell_sinc(lam, width)
    x = np.linspace(-0.5 * ins.pzt_ramp_m, 0.5 * ins.pzt_ramp_m, 400)
    curves: dict[Any, Any] = {"x_nm": 1e9 * x}
    model_cells, fit_cells = [], []
    for b in range(ins.n_bins):
        k = 2.0 * math.pi / lam[b]
        v = ins.visibility[b]

        def model(xx, k=k, v=v, sb=s[b]):
            return f0 * (1.0 + v * sb * np.cos(k * (xx + resid_m)))

        a_, b_, c_ = (float(t[0, b]) for t in (fe.a, fe.b, fe.c))

        def fit(xx, k=k, a_=a_, b_=b_, c_=c_):
            return a_ + b_ * np.cos(k * xx) + c_ * np.sin(k * xx)

        curves[b] = {"model": model(x), "fit": fit(x)}
        model_cells.append(model(xbar))
        fit_cells.append(fit(xbar))
    fr["model_counts"] = np.concatenate(model_cells)
    fr["fit_counts"] = np.concatenate(fit_cells)
    return fr, curves, fe


def run_feedforward(
    cfg: Config,
    out_dir: str | Path,
    seed: int,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Run the model §15.3 study (one observation, in this process); see the module docstring.

    ``scheduler`` and ``n_workers`` are accepted for a uniform interface and not used.
    """
    import torch

    from fullsim.mission.io import provenance, write_parquet
    from fullsim.run import simulate_batch
    from studies.study_plots import plot_feedforward, plot_fringes

    o = check_options("feed-forward", options, DEFAULTS)
    if not isinstance(o["obs_id"], int):
        raise ValueError(f"study option obs_id = {o['obs_id']!r}: an integer (-1: default)")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    obs_id, rows_t, rows_a, gm, starts, sdir = _observation(cfg, seed, o, out)
    t_sim = time.perf_counter()
    with torch.no_grad():
        res = simulate_batch(
            cfg, seed, rows_t, rows_a, gm, device=o["device"], diagnostics=True,
            all_tile_starts_s=starts,
        )  # fmt: skip
    sim_s = time.perf_counter() - t_sim
    ro, summary_fig, resid_mid, t_start = _readout_table(res, rows_t, obs_id)
    n_co, mid, mag = summary_fig["n_coadd"], summary_fig["fringe_readout"], summary_fig["mag"]
    fr, curves, _ = _fringe_curves(cfg, res.fringes, n_co, mag, resid_mid)
    dl = res.delays
    files = {"config.toml": write_resolved_config(out, cfg)}
    cols = ["obs_id", "readout", "t_s", "t_rel_s", "dreg_m", "dreg_minus_mean_nm",
            "resid_wl_nm", "resid_true_nm", "resid_wl_m", "resid_true_m", "d_meas_m",
            "d_expected_m", "closure_rms_m", "lock_lost"]  # fmt: skip
    files.update(write_results(out, ro[cols], cfg, seed, "study.feed-forward", obs_id=obs_id))
    files.update(
        write_results(out, fr, cfg, seed, "study.feed-forward", name="fringes", obs_id=obs_id)
    )
    meta = provenance(cfg, seed, "fullsim", fidelity="full", obs_id=int(obs_id))
    files["delays.parquet"] = str(write_parquet(dl, out / "delays.parquet", meta))
    title = (
        f"observation {obs_id} (tile {summary_fig['tile_id']}, star {summary_fig['star_id']}, "
        f"m = {mag:g}, {summary_fig['n_readouts']} readouts of {n_co} ms)"
    )
    files["feedforward.png"] = str(
        plot_feedforward(out / "feedforward.png", ro, t_start, summary_fig, title=title)
    )
    files["fringes.png"] = str(
        plot_fringes(
            out / "fringes.png",
            fr,
            curves,
            title=f"{title}: readout {mid}, true mean residual {1e9 * resid_mid:.2f} nm",
        )  # fmt: skip
    )
    wall = time.perf_counter() - t0
    summary = {
        "study": "feed-forward",
        "seed": seed,
        **summary_fig,
        "schedule_dir": str(sdir),
        "options": o,
        "simulate_s": sim_s,
        "obs_ms_per_s": res.obs_ms / sim_s,
        "wall_s": wall,
        "outputs": files,
    }
    return write_summary(out, summary)


def _observation(cfg: Config, seed: int, o: dict, out: Path):
    """The study's observation: its schedule rows, guide magnitudes and tile starts."""
    from fullsim.mission.io import read_parquet
    from fullsim.mission.schedule import SCHEDULE_FILES

    if o["schedule_dir"]:
        sdir = Path(o["schedule_dir"])
        missing = [n for n in SCHEDULE_FILES if not (sdir / n).is_file()]
        if missing:
            raise ValueError(f"schedule_dir {str(sdir)!r}: missing {', '.join(missing)}")
    else:
        sdir, _ = ensure_schedule(cfg, seed, out / "schedule")
    obs_t = read_parquet(sdir / "schedule_true.parquet")
    obs_a = read_parquet(sdir / "schedule_apriori.parquet")
    mags = read_parquet(sdir / "catalog_true.parquet")["mag"].to_numpy(np.float64)
    obs_id = pick_observation(obs_t, cfg.schedule.n_tiles) if o["obs_id"] < 0 else o["obs_id"]
    pos = np.flatnonzero(obs_t["obs_id"].to_numpy() == obs_id)
    if len(pos) != 1:
        raise ValueError(
            f"study option obs_id = {obs_id}: not in the schedule (0..{len(obs_t) - 1})"
        )
    rows_t = obs_t.iloc[pos].reset_index(drop=True)
    rows_a = obs_a.iloc[pos].reset_index(drop=True)
    gm = mags[np.stack([rows_t["guide_a_id"].to_numpy(), rows_t["guide_b_id"].to_numpy()], 1)]
    starts = tile_starts(obs_t) if cfg.errors.walk_mode == "mission" else None
    return obs_id, rows_t, rows_a, gm, starts, sdir


def _readout_table(res, rows_t: pd.DataFrame, obs_id: int):
    """Per-readout table of the observation and its summary figures."""
    ro = res.readouts.merge(res.closure[["readout", "closure_rms_m"]], on="readout", how="left")
    t_start = float(rows_t["t_start_s"].iloc[0])
    good = ~ro["lock_lost"].to_numpy(bool)
    d = ro["dreg_m"].to_numpy()
    # Deviations from the first readout first: d_reg is ~1 m, its scatter ~nm.
    dev = d - d[0]
    mean_dev = dev[good].mean()
    ro["t_rel_s"] = ro["t_s"] - t_start
    ro["dreg_minus_mean_nm"] = 1e9 * (dev - mean_dev)
    ro["resid_wl_nm"] = 1e9 * ro["resid_wl_m"]
    ro["resid_true_nm"] = 1e9 * ro["resid_true_m"]
    dl = res.delays
    n_co = int(round((ro["t_s"].iloc[1] - ro["t_s"].iloc[0]) * 1e3)) if len(ro) > 1 else 1
    mid = int(res.fringes["readout"].iloc[0])
    resid_mid = float(ro.loc[ro["readout"] == mid, "resid_true_m"].iloc[0])
    mag = float(rows_t["mag"].iloc[0])

    rw = ro.loc[good, "resid_wl_m"].to_numpy()
    err_wl = rw - ro.loc[good, "resid_true_m"].to_numpy()
    clos = ro["closure_rms_m"].to_numpy()
    summary_fig = {
        "obs_id": int(obs_id),
        "tile_id": int(rows_t["tile_id"].iloc[0]),
        "star_id": int(rows_t["star_id"].iloc[0]),
        "mag": mag,
        "offset_az": float(rows_t["offset_az"].iloc[0]),
        "offset_el": float(rows_t["offset_el"].iloc[0]),
        "n_coadd": n_co,
        "n_readouts": int(dl["n_readouts"].iloc[0]),
        "n_lock_lost": int((~good).sum()),
        "dreg_rms_nm": float(1e9 * np.sqrt(np.mean((dev[good] - mean_dev) ** 2))),
        "formal_error_nm": float(1e9 * dl["sigma_m"].iloc[0]),
        "resid_wl_mean_nm": float(1e9 * rw.mean()),
        "resid_wl_rms_nm": float(1e9 * np.sqrt(np.mean(rw**2))),
        "resid_wl_range_nm": [float(1e9 * rw.min()), float(1e9 * rw.max())],
        "resid_wl_error_rms_nm": float(1e9 * np.sqrt(np.mean(err_wl**2))),
        "closure_rms_nm": float(1e9 * np.sqrt(np.mean(clos**2))),
        "closure_max_nm": float(1e9 * dl["closure_max_m"].iloc[0]),
        "flags": int(dl["flags"].iloc[0]),
        "fringe_readout": mid,
    }
    return ro, summary_fig, resid_mid, t_start
