"""model §15.2, the white-light bias study (``simsim study white-light-bias``).

In: the instrument, error and fringe sections of a configuration, a seed and the options
below.  Out, in the output directory: ``results.parquet`` / ``results.csv`` (one row per case,
offset and correction switch: mean estimated delay minus the true offset and mean estimated
visibility minus the true visibility, per bin and averaged over the bins, with standard errors),
``summary.json`` (per case and switch: the largest and the offset-averaged biases, their χ²
against zero, the number of readouts), ``white_light_bias.png`` and ``config.toml``.

Method.  A single star with the feed-forward off and the delay line held at a fixed offset δd
from the geometric delay: the residual delay is δd at every sub-step of every ramp, so a
readout's expected counts are N_co times those of one ramp (:func:`fullsim.white.expected_counts`
with δ_j = δd), and the readouts are independent draws: no time loop is needed.  Each readout
gets Poisson photons and readout noise (:func:`fullsim.white.noisy_counts`, on-chip co-adding:
one read per readout, as in the full simulator) from standard normals of the stream
``stream(seed, "study.wl_bias", case, offset)``, and is fitted by
:func:`fullsim.fring.estimate_fringes` twice, with and without the bias corrections, on the
same counts (so the two columns differ by the corrections alone).  Photon and readout noise
follow ``errors.photon`` / ``errors.readout``, the estimator's noise model follows them too, as
in the simulator.  Readouts flagged lock-lost are left out of the means (as processing does)
and counted; with |δd| ≤ 100 nm there should be none.

Options: ``offset_max_nm`` (100) and ``n_offsets`` (21): offsets evenly spaced over
[−max, +max]; ``n_readouts`` (150 000 per case and offset: about a minute on one core);
``cases`` (a list of tables ``{mag, readout_ms}``; default a 7th-magnitude star read every
1 ms and a 12th-magnitude star read every 100 ms, co-adding 100 ramps); ``chunk`` (50 000
readouts per batched evaluation).

Note (a property of model §7-8, not a choice): the two default cases have the same expected
counts per cell and readout (F₀ N_co = 30 × 1 = 0.3 × 100) and the same readout noise, so
with a fixed offset their biases agree within the errors; they differ in the simulator only
through the motion of the fringe during the 100 co-added ramps.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from fullsim.mission.config import Config
from fullsim.mission.rng import stream
from studies.common import check_options, write_resolved_config, write_results, write_summary

__all__ = ["DEFAULTS", "bias_table", "run_wl_bias"]

DEFAULTS: dict[str, Any] = {
    "offset_max_nm": 100.0,
    "n_offsets": 21,
    "n_readouts": 150_000,
    "cases": [{"mag": 7.0, "readout_ms": 1}, {"mag": 12.0, "readout_ms": 100}],
    "chunk": 50_000,
}


def _case_name(mag: float, readout_ms: int) -> str:
    return f"m={mag:g}, read every {readout_ms} ms"


def _validate(options: dict[str, Any]) -> dict[str, Any]:
    o = check_options("white-light-bias", options, DEFAULTS)
    if not (isinstance(o["n_offsets"], int) and o["n_offsets"] >= 1):
        raise ValueError(f"study option n_offsets = {o['n_offsets']!r}: a positive integer")
    if not (isinstance(o["n_readouts"], int) and o["n_readouts"] >= 2):
        raise ValueError(f"study option n_readouts = {o['n_readouts']!r}: an integer >= 2")
    if not (isinstance(o["chunk"], int) and o["chunk"] >= 1):
        raise ValueError(f"study option chunk = {o['chunk']!r}: a positive integer")
    if not (isinstance(o["offset_max_nm"], (int, float)) and o["offset_max_nm"] >= 0):
        raise ValueError(f"study option offset_max_nm = {o['offset_max_nm']!r}: a number >= 0")
    cases = []
    for c in o["cases"]:
        if not isinstance(c, dict) or set(c) != {"mag", "readout_ms"}:
            raise ValueError(
                f"study option cases: each case is a table {{mag, readout_ms}}, got {c!r}"
            )
        if not (isinstance(c["readout_ms"], int) and c["readout_ms"] >= 1):
            raise ValueError(
                f"study option cases: readout_ms = {c['readout_ms']!r}: an integer >= 1"
            )
        if not (isinstance(c["mag"], (int, float)) and 0 <= c["mag"] <= 25):
            raise ValueError(f"study option cases: mag = {c['mag']!r}: a magnitude in [0, 25]")
        cases.append({"mag": float(c["mag"]), "readout_ms": int(c["readout_ms"])})
    if not cases:
        raise ValueError("study option cases: at least one case")
    o["cases"] = cases
    return o


def bias_table(
    cfg: Config,
    seed: int,
    offsets_nm: np.ndarray,
    cases: list[dict[str, Any]],
    n_readouts: int,
    chunk: int = 50_000,
) -> pd.DataFrame:
    """Mean delay and visibility biases of the fringe estimator at fixed offsets (model §15.2).

    Parameters
    ----------
    cfg : Config
        Instrument (bins, PZT, counts, visibility, readout noise), errors (photon, readout
        switches) and fringe (lock-loss threshold) sections are read.
    seed : int
        Seed of the streams ``("study.wl_bias", case index, offset index)``.
    offsets_nm : array[n_off]
        Fixed residual delays δd, nm.
    cases : list of dict
        ``{"mag": float, "readout_ms": int}``: the star and the ramps co-added per readout.
    n_readouts : int
        Readouts per case and offset.
    chunk : int
        Readouts per batched evaluation (memory: ~70 floats per readout).

    Returns
    -------
    DataFrame
        One row per (case, offset, corrected): ``case``, ``mag``, ``readout_ms``,
        ``counts_per_cell`` (expected counts per cell per readout, F₀ N_co), ``offset_nm``,
        ``corrected``, ``n_readouts`` (used), ``n_lock_lost``, ``delay_bias_nm``,
        ``delay_bias_se_nm``, ``delay_sd_nm``, ``vis_bias`` and ``vis_bias_se`` (mean over
        bins), ``vis_bias_bin{i}`` and ``vis_bias_se_bin{i}``.
    """
    from fullsim.instrument import Instrument
    from fullsim.white import expected_counts, noisy_counts

    ins, e = cfg.instrument, cfg.errors
    inst = Instrument.from_config(cfg)
    lam, xbar, width = inst.wavelengths_m, inst.cell_centres_m, inst.cell_width_m
    mats = inst.matrices()
    v_true = torch.as_tensor(inst.visibility)
    nb, nc = inst.n_bins, inst.n_cells
    rows = []
    for ci, case in enumerate(cases):
        mag, n_co = float(case["mag"]), int(case["readout_ms"])
        f0 = float(inst.counts_per_cell(mag)) * n_co
        for oi, off_nm in enumerate(np.asarray(offsets_nm, dtype=np.float64)):
            delta = torch.full((1, nc), off_nm * 1e-9, dtype=torch.float64)
            mu = expected_counts(delta, torch.tensor([f0], dtype=torch.float64), v_true, lam,
                                 xbar, width)  # fmt: skip
            g = stream(seed, "study.wl_bias", ci, oi)
            # Sums over the good readouts of each switch, with d = δd̂ − δd in nm and
            # v = V̂ − V per bin and its bin mean.
            acc = {
                c: {"n": 0, "lost": 0, "d": 0.0, "d2": 0.0, "v": np.zeros(nb + 1),
                    "v2": np.zeros(nb + 1)}
                for c in (False, True)
            }  # fmt: skip
            for a in range(0, n_readouts, chunk):
                n = min(chunk, n_readouts - a)
                z = torch.from_numpy(g.standard_normal((n, 2, nb, nc)))
                counts = noisy_counts(
                    mu.expand(n, nb, nc), z[:, 0], z[:, 1], ins.readout_sigma_counts,
                    photon=e.photon, readout=e.readout,
                )  # fmt: skip
                for corr in (False, True):
                    fe = inst.estimate(counts, mats, bias_correction=corr)
                    ok = ~fe.lock_lost
                    d = (fe.delay_m[ok] * 1e9 - off_nm).numpy()
                    v = (fe.visibility[ok] - v_true).numpy()
                    v = np.concatenate([v, v.mean(axis=1, keepdims=True)], axis=1)
                    s = acc[corr]
                    s["n"] += len(d)
                    s["lost"] += int((~ok).sum())
                    s["d"] += d.sum()
                    s["d2"] += (d * d).sum()
                    s["v"] += v.sum(axis=0)
                    s["v2"] += (v * v).sum(axis=0)
            for corr in (False, True):
                s = acc[corr]
                m = s["n"]
                d_mean = s["d"] / m
                d_var = max(s["d2"] / m - d_mean**2, 0.0) * m / (m - 1)
                v_mean = s["v"] / m
                v_var = np.maximum(s["v2"] / m - v_mean**2, 0.0) * m / (m - 1)
                row = {
                    "case": _case_name(mag, n_co),
                    "mag": mag,
                    "readout_ms": n_co,
                    "counts_per_cell": f0,
                    "offset_nm": float(off_nm),
                    "corrected": corr,
                    "n_readouts": int(m),
                    "n_lock_lost": int(s["lost"]),
                    "delay_bias_nm": d_mean,
                    "delay_bias_se_nm": math.sqrt(d_var / m),
                    "delay_sd_nm": math.sqrt(d_var),
                    "vis_bias": v_mean[nb],
                    "vis_bias_se": math.sqrt(v_var[nb] / m),
                }
                for i in range(nb):
                    row[f"vis_bias_bin{i}"] = v_mean[i]
                    row[f"vis_bias_se_bin{i}"] = math.sqrt(v_var[i] / m)
                rows.append(row)
    return pd.DataFrame(rows)


def _case_summary(t: pd.DataFrame) -> dict[str, Any]:
    """Figures of one case and switch over the offsets."""
    zd = t["delay_bias_nm"] / t["delay_bias_se_nm"]
    zv = t["vis_bias"] / t["vis_bias_se"]
    w_d = 1.0 / t["delay_bias_se_nm"] ** 2
    w_v = 1.0 / t["vis_bias_se"] ** 2
    return {
        "n_offsets": int(len(t)),
        "n_readouts_per_offset": int(t["n_readouts"].min()),
        "n_lock_lost": int(t["n_lock_lost"].sum()),
        "delay_bias_max_abs_nm": float(t["delay_bias_nm"].abs().max()),
        "delay_bias_mean_nm": float((w_d * t["delay_bias_nm"]).sum() / w_d.sum()),
        "delay_bias_mean_se_nm": float(1.0 / math.sqrt(w_d.sum())),
        "delay_chi2_vs_zero": float((zd**2).sum()),
        "delay_sd_nm": float(t["delay_sd_nm"].mean()),
        "vis_bias_max_abs": float(t["vis_bias"].abs().max()),
        "vis_bias_mean": float((w_v * t["vis_bias"]).sum() / w_v.sum()),
        "vis_bias_mean_se": float(1.0 / math.sqrt(w_v.sum())),
        "vis_chi2_vs_zero": float((zv**2).sum()),
    }


def run_wl_bias(
    cfg: Config,
    out_dir: str | Path,
    seed: int,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Run the model §15.2 study in this process (seconds to a minute); see the module docstring.

    ``scheduler`` and ``n_workers`` are accepted for a uniform interface and not used: the
    whole study is a few batched tensor evaluations.
    """
    from studies.study_plots import plot_wl_bias

    o = _validate(options)
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    offsets = np.linspace(-o["offset_max_nm"], o["offset_max_nm"], o["n_offsets"])
    with torch.no_grad():
        table = bias_table(cfg, seed, offsets, o["cases"], o["n_readouts"], o["chunk"])
    files = {"config.toml": write_resolved_config(out, cfg)}
    files.update(write_results(out, table, cfg, seed, "study.white-light-bias"))
    plot = plot_wl_bias(
        out / "white_light_bias.png", table,
        title="fringe-estimator bias at a fixed delay offset, feed-forward off (model §15.2)",
    )  # fmt: skip
    files["white_light_bias.png"] = str(plot)
    cases = {}
    for name in dict.fromkeys(table["case"]):
        t = table[table["case"] == name]
        cases[name] = {
            "mag": float(t["mag"].iloc[0]),
            "readout_ms": int(t["readout_ms"].iloc[0]),
            "counts_per_cell": float(t["counts_per_cell"].iloc[0]),
            "uncorrected": _case_summary(t[~t["corrected"]]),
            "corrected": _case_summary(t[t["corrected"]]),
        }
    wall = time.perf_counter() - t0
    summary = {
        "study": "white-light-bias",
        "seed": seed,
        "offsets_nm": offsets,
        "n_readouts": o["n_readouts"],
        "visibility_true": list(cfg.instrument.visibility),
        "bias_correction_default": cfg.fringe.bias_correction,
        "cases": cases,
        "options": o,
        "wall_s": wall,
        "readouts_per_s": 2 * len(offsets) * len(o["cases"]) * o["n_readouts"] / wall,
        "outputs": files,
    }
    return write_summary(out, summary)
