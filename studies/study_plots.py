"""Figures of the model §15 studies (headless: bare matplotlib ``Figure`` on the Agg canvas).

In: the studies' result tables (pandas) and fits.  Out: PNG files of a fixed pixel size (the
figure size in inches times ``DPI``; no tight bounding box, so the size is known in advance):

- :func:`plot_uncalibrated` (15.1): catalog error against σ_u for both forms, with the fitted
  law, and the full-simulator check against the surrogate;
- :func:`plot_wl_bias` (15.2): delay and visibility bias against the fixed offset, with and
  without the bias corrections, for the two cases;
- :func:`plot_feedforward` (15.3): residual white-light delay and regularised delays of one
  observation against time; :func:`plot_fringes`: one readout's counts in the four bins with
  the model fringe;
- :func:`plot_narrow_angle` (§17): the narrow-angle target error against dwell time, walk
  scale and polynomial order, and the error budget as bars.

Never touches pyplot's global state, so it is safe in worker threads and tests.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, NullLocator

__all__ = [
    "DPI",
    "UNCALIBRATED_SIZE",
    "WL_BIAS_SIZE",
    "FEEDFORWARD_SIZE",
    "FRINGES_SIZE",
    "zero_position",
    "plot_uncalibrated",
    "plot_wl_bias",
    "plot_feedforward",
    "plot_fringes",
    "plot_narrow_angle",
    "NARROW_SIZE",
]

DPI = 100
#: Figure sizes, inches (pixels = inches x DPI).
UNCALIBRATED_SIZE = (12.0, 5.0)
WL_BIAS_SIZE = (12.0, 8.0)
FEEDFORWARD_SIZE = (11.0, 7.0)
FRINGES_SIZE = (11.0, 7.0)

_FORM_STYLE = {"cubic": ("tab:blue", "o"), "random": ("tab:orange", "s")}


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path


def zero_position(sigma_u_nm: np.ndarray) -> float:
    """Where σ_u = 0 sits on a log axis: one decade below the smallest non-zero value."""
    s = np.asarray(sigma_u_nm, dtype=np.float64)
    nz = s[s > 0]
    return float(nz.min() / 10.0) if len(nz) else 1.0


def _log_x_with_zero(ax, values: np.ndarray, x0: float) -> None:
    """Log x axis whose first tick, at ``x0``, is labelled 0, with a break mark after it."""
    ax.set_xscale("log")
    ticks = sorted({x0, *[float(v) for v in values if v > 0]})
    ax.set_xticks(ticks)
    ax.set_xticklabels(["0" if t == x0 else f"{t:g}" for t in ticks])
    ax.xaxis.set_minor_locator(NullLocator())
    nz = [t for t in ticks if t > x0]
    if nz:
        xb = np.sqrt(x0 * nz[0])
        ax.text(xb, 0.0, "//", transform=ax.get_xaxis_transform(), ha="center", va="center",
                fontsize=11, clip_on=False)  # fmt: skip
    ax.set_xlim(x0 / 2.0, max(ticks) * 2.0)


def _sig(v: float, digits: int = 2) -> str:
    """A number to ``digits`` significant digits without an exponent (230, 0.016)."""
    return np.format_float_positional(v, precision=digits, unique=False, fractional=False,
                                      trim="-")  # fmt: skip


def _log_y(ax) -> None:
    """Log y axis with plain-number labels (2, 5, 10, 20 ... rather than 2×10⁰)."""
    ax.set_yscale("log")
    fmt = FuncFormatter(lambda v, _: f"{v:g}")
    ax.yaxis.set_major_formatter(fmt)
    ax.yaxis.set_minor_formatter(fmt)
    ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))


def plot_uncalibrated(
    path: str | Path,
    points: pd.DataFrame,
    fits: dict,
    forms: list[str],
    law: Callable[[np.ndarray, float, float], np.ndarray],
    check: pd.DataFrame | None = None,
    title: str = "",
) -> Path:
    """Catalog error against σ_u (model §15.1): both forms, the fitted law, the check.

    Parameters
    ----------
    path : str or Path
        Output PNG (``UNCALIBRATED_SIZE`` at ``DPI``).
    points : DataFrame
        Main-scale points: ``form`` ("none" for the shared σ_u = 0 point), ``sigma_u_nm``,
        ``err_pos_uas``, ``err_pos_err_uas``.
    fits : dict
        Fits by form and ``"joint"`` (``sigma0_uas``, ``sigma_k_pm`` and errors).
    forms : list of str
        The forms swept.
    law : callable
        ``law(sigma_u_pm, sigma0_uas, sigma_k_pm) -> µas``: the fitted curve to draw (the
        study passes :func:`studies.uncalibrated.catalog_law`).
    check : DataFrame, optional
        Check-scale points with a ``fidelity`` column (``full``, ``fast``); drawn in a second
        panel.

    Returns
    -------
    Path
    """
    fig = Figure(figsize=UNCALIBRATED_SIZE)
    axes = fig.subplots(1, 2 if check is not None else 1, squeeze=False)[0]
    ax = axes[0]
    s_all = points["sigma_u_nm"].to_numpy()
    x0 = zero_position(s_all)
    xs = np.geomspace(x0, s_all.max() * 1.5, 300)
    zero = points[points["sigma_u_nm"] == 0.0]
    if len(zero):
        ax.errorbar(np.full(len(zero), x0), zero["err_pos_uas"], yerr=zero["err_pos_err_uas"],
                    fmt="D", color="k", ms=6, capsize=3, label="σ_u = 0 (both forms)")  # fmt: skip
    for form in forms:
        color, marker = _FORM_STYLE.get(form, ("tab:green", "^"))
        p = points[(points["form"] == form) & (points["sigma_u_nm"] > 0)]
        ax.errorbar(p["sigma_u_nm"], p["err_pos_uas"], yerr=p["err_pos_err_uas"], fmt=marker,
                    color=color, ms=6, capsize=3, label=f"{form} (surrogate)")  # fmt: skip
        if form in fits:
            f = fits[form]
            ax.plot(
                xs,
                law(1e3 * xs, f["sigma0_uas"], f["sigma_k_pm"]),
                "--",
                color=color,
                lw=1,
                label=f"{form} fit: σ_k = {f['sigma_k_pm']:.3g} ± {_sig(f['sigma_k_err_pm'])} pm",
            )
    if "joint" in fits:
        f = fits["joint"]
        ax.plot(
            xs,
            law(1e3 * xs, f["sigma0_uas"], f["sigma_k_pm"]),
            "-",
            color="k",
            lw=1.2,
            label=(
                f"joint fit: σ₀ = {f['sigma0_uas']:.3g} ± {_sig(f['sigma0_err_uas'])} "
                f"µas, σ_k = {f['sigma_k_pm']:.3g} ± {_sig(f['sigma_k_err_pm'])} pm"
            ),
        )
    _log_x_with_zero(ax, s_all, x0)
    _log_y(ax)
    ax.set_xlabel("σ_u, uncalibrated delay-line error (nm)")
    ax.set_ylabel("catalog position error (µas, RMS of λ cos β and β)")
    ax.set_title(title or "catalog error against σ_u", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(True, which="both", lw=0.3)
    if check is not None:
        ax2 = axes[1]
        sc = check["sigma_u_nm"].to_numpy()
        c0 = zero_position(sc)
        names = {"full": "full simulator", "fast": "surrogate"}
        # Full-simulator points a little left of their σ_u, surrogate points a little right.
        for fid, dx in (("full", 0.93), ("fast", 1.07)):
            z = check[(check["sigma_u_nm"] == 0.0) & (check["fidelity"] == fid)]
            ax2.errorbar(np.full(len(z), c0 * dx), z["err_pos_uas"], yerr=z["err_pos_err_uas"],
                         fmt="D", color="k", mfc="k" if fid == "full" else "none", ms=6,
                         capsize=3, label=f"σ_u = 0, {names[fid]}")  # fmt: skip
            for form in forms:
                color, marker = _FORM_STYLE.get(form, ("tab:green", "^"))
                p = check[(check["form"] == form) & (check["sigma_u_nm"] > 0)]
                p = p[p["fidelity"] == fid]
                ax2.errorbar(p["sigma_u_nm"] * dx, p["err_pos_uas"], yerr=p["err_pos_err_uas"],
                             fmt=marker, color=color, mfc=color if fid == "full" else "none",
                             ms=6, capsize=3, label=f"{form}, {names[fid]}")  # fmt: skip
        _log_x_with_zero(ax2, sc, c0)
        ax2.set_yscale("linear")
        ax2.set_xlabel("σ_u (nm)")
        ax2.set_ylabel("catalog position error (µas)")
        ax2.set_title("check scale: full simulator against the surrogate", fontsize=10)
        ax2.legend(fontsize=7, loc="upper left")
        ax2.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_wl_bias(path: str | Path, table: pd.DataFrame, title: str = "") -> Path:
    """Delay and visibility bias against the fixed offset (model §15.2).

    Parameters
    ----------
    path : str or Path
        Output PNG (``WL_BIAS_SIZE`` at ``DPI``).
    table : DataFrame
        One row per (case, offset, corrected): ``case``, ``offset_nm``, ``corrected`` (bool),
        ``delay_bias_nm``, ``delay_bias_se_nm``, ``vis_bias``, ``vis_bias_se`` (mean over
        bins).

    Returns
    -------
    Path
    """
    cases = list(dict.fromkeys(table["case"]))
    fig = Figure(figsize=WL_BIAS_SIZE)
    axes = fig.subplots(2, len(cases), squeeze=False, sharex=True)
    for j, case in enumerate(cases):
        for corr, color, marker, lab in (
            (False, "tab:red", "o", "no bias correction"),
            (True, "tab:blue", "s", "bias-corrected"),
        ):
            t = table[(table["case"] == case) & (table["corrected"] == corr)]
            axes[0, j].errorbar(t["offset_nm"], 1e3 * t["delay_bias_nm"],
                                yerr=1e3 * t["delay_bias_se_nm"], fmt=marker, color=color, ms=4,
                                capsize=2, label=lab)  # fmt: skip
            axes[1, j].errorbar(t["offset_nm"], 1e3 * t["vis_bias"], yerr=1e3 * t["vis_bias_se"],
                                fmt=marker, color=color, ms=4, capsize=2, label=lab)  # fmt: skip
        n = int(table[table["case"] == case]["n_readouts"].iloc[0])
        axes[0, j].set_title(f"{case}: {n} readouts per offset", fontsize=10)
        axes[0, j].set_ylabel("delay bias: estimated − true (pm)")
        axes[1, j].set_ylabel("visibility bias, mean of bins (×10⁻³)")
        axes[1, j].set_xlabel("fixed delay offset δd (nm)")
        for ax in axes[:, j]:
            ax.axhline(0.0, color="k", lw=0.6)
            ax.grid(True, lw=0.3)
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def plot_feedforward(
    path: str | Path, readouts: pd.DataFrame, t0_s: float, summary: dict, title: str = ""
) -> Path:
    """Residual white-light delay and regularised delays against time (model §15.3).

    Parameters
    ----------
    path : str or Path
        Output PNG (``FEEDFORWARD_SIZE`` at ``DPI``).
    readouts : DataFrame
        Per-readout table of one observation (``t_s``, ``resid_wl_m``, ``resid_true_m``,
        ``dreg_m``, ``lock_lost``).
    t0_s : float
        Integration start, s (time axis origin).
    summary : dict
        ``dreg_rms_nm``, ``resid_wl_mean_nm``, ``resid_wl_range_nm``.

    Returns
    -------
    Path
    """
    t = readouts["t_s"].to_numpy() - t0_s
    good = ~readouts["lock_lost"].to_numpy(bool)
    fig = Figure(figsize=FEEDFORWARD_SIZE)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(t, 1e9 * readouts["resid_wl_m"], ".", ms=3, color="tab:blue",
             label="δd_white_light, fringe estimate")  # fmt: skip
    ax1.plot(t, 1e9 * readouts["resid_true_m"], "-", lw=0.8, color="k",
             label="true mean residual d_geometric − d_line")  # fmt: skip
    ax1.set_ylabel("residual science delay (nm)")
    lo, hi = summary["resid_wl_range_nm"]
    ax1.set_title(
        f"residual white-light delay: mean {summary['resid_wl_mean_nm']:.3g} nm, "
        f"range [{lo:.3g}, {hi:.3g}] nm",
        fontsize=10,
    )
    ax1.legend(fontsize=8)
    ax1.grid(True, lw=0.3)
    d = readouts["dreg_m"].to_numpy()
    mean = np.mean(d[good])
    ax2.plot(t[good], 1e9 * (d[good] - mean), ".", ms=3, color="tab:green",
             label="d_reg(readout) − mean")  # fmt: skip
    if (~good).any():
        ax2.plot(t[~good], 1e9 * (d[~good] - mean), "x", color="tab:red", label="lock lost")
    rms = summary["dreg_rms_nm"]
    for s in (-rms, rms):
        ax2.axhline(s, color="k", lw=0.6, ls="--")
    ax2.set_title(f"regularised delays about their mean: RMS {rms:.3g} nm", fontsize=10)
    ax2.set_xlabel("time since integration start (s)")
    ax2.set_ylabel("d_reg − ⟨d_reg⟩ (nm)")
    ax2.legend(fontsize=8)
    ax2.grid(True, lw=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def plot_fringes(
    path: str | Path,
    fringes: pd.DataFrame,
    curves: dict,
    title: str = "",
) -> Path:
    """Counts of one readout against PZT cell in each spectral bin, with the model fringe.

    Parameters
    ----------
    path : str or Path
        Output PNG (``FRINGES_SIZE`` at ``DPI``).
    fringes : DataFrame
        ``bin``, ``cell``, ``counts``, ``cell_centre_nm`` and ``wavelength_nm`` of one readout.
    curves : dict
        ``x_nm`` (PZT positions) and, per bin index, ``model`` (expected counts at the true
        mean residual delay) and ``fit`` (the fitted a + b cos kx + c sin kx), arrays.

    Returns
    -------
    Path
    """
    bins = sorted(fringes["bin"].unique())
    fig = Figure(figsize=FRINGES_SIZE)
    axes = fig.subplots(2, (len(bins) + 1) // 2, squeeze=False).ravel()
    x = curves["x_nm"]
    for ax, b in zip(axes, bins, strict=False):
        f = fringes[fringes["bin"] == b]
        ax.plot(f["cell_centre_nm"], f["counts"], "o", color="tab:blue", label="counts")
        ax.plot(x, curves[b]["model"], "-", color="k", lw=1,
                label="model at the true mean residual")  # fmt: skip
        ax.plot(x, curves[b]["fit"], "--", color="tab:red", lw=1, label="linear fit")
        ax.set_title(f"bin {b}: λ = {f['wavelength_nm'].iloc[0]:.1f} nm", fontsize=10)
        ax.set_xlabel("PZT position, cell centre (nm)")
        ax.set_ylabel("counts per cell")
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=7)
    for ax in axes[len(bins) :]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


NARROW_SIZE = (7.0, 4.6)
_FID_STYLE = {"full": ("tab:blue", "o", "full simulator"), "fast": ("tab:orange", "s", "surrogate")}


def _narrow_groups(t: pd.DataFrame):
    """(label, colour, marker, filled, rows) per fidelity and solution model."""
    if "model" not in t:
        t = t.assign(model="spec")
    for fid in dict.fromkeys(t["fidelity"]):
        for model in sorted(set(t["model"]), key=lambda m: (m != "spec", m)):
            g = t[(t["fidelity"] == fid) & (t["model"] == model)]
            if len(g) == 0:
                continue
            color, marker, name = _FID_STYLE.get(fid, ("tab:green", "^", fid))
            suffix = "" if model == "spec" else " + rotation terms"
            yield f"{name}{suffix}", color, marker, model == "spec", g


def _narrow_panel(ax, table: pd.DataFrame, sweep: str, xlabel: str, log_x: bool) -> None:
    """One sweep's per-visit target error (pooled axes) and mean formal error per fidelity."""
    t = table[table["sweep"] == sweep]
    for name, color, marker, filled, g in _narrow_groups(t):
        g = g.sort_values("value")
        x = g["value"].to_numpy(np.float64)
        ax.errorbar(x, g["rms_err_uas"], yerr=g["rms_err_uas_unc"], fmt=marker,
                    color=color, mfc=color if filled else "none", ms=6, capsize=3, lw=1,
                    ls="-" if filled else "--", label=f"{name}: actual (RMS)")  # fmt: skip
        ax.plot(x, g["formal_uas"], ":", color=color, lw=1.2, label=f"{name}: formal")
    if log_x:
        ax.set_xscale("symlog", linthresh=1.0)
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("target error per visit (µas, RMS over visits and axes)")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=7)


def plot_narrow_angle(out_dir: str | Path, table: pd.DataFrame, title: str = "") -> dict:
    """The narrow-angle study's figures (model §17), one PNG per sweep present in ``table``.

    Parameters
    ----------
    out_dir : str or Path
        Folder of the PNGs (``NARROW_SIZE`` at ``DPI``): ``na_dwell.png`` (error against dwell
        time), ``na_walk.png`` (against the random-walk scale), ``na_order.png`` (against the
        polynomial order) and ``na_budget.png`` (the error budget as bars).
    table : DataFrame
        The study's results: ``sweep``, ``value`` (the budget rows: the step's index),
        ``budget_step`` (its label), ``fidelity``, ``model`` (``spec`` or ``rotation``; solid
        and dashed lines, full and pale bars), ``rms_err_uas``, ``rms_err_uas_unc``,
        ``formal_uas``.
    title : str
        Prefix of every panel title.

    Returns
    -------
    dict
        ``{file name: path}`` of the PNGs written.
    """
    out = Path(out_dir)
    specs = {
        "dwell": ("na_dwell.png", "dwell time τ_dwell (s), orientation length fixed", False),
        "walk": ("na_walk.png", "random-walk amplitude / model §8 value", True),
        "order": ("na_order.png", "polynomial order p per orientation", False),
    }
    files = {}
    for sweep, (name, xlabel, log_x) in specs.items():
        if not (table["sweep"] == sweep).any():
            continue
        fig = Figure(figsize=NARROW_SIZE)
        ax = fig.subplots()
        _narrow_panel(ax, table, sweep, xlabel, log_x)
        ax.set_title(f"{title}: narrow-angle target error against {sweep}", fontsize=10)
        fig.tight_layout()
        files[name] = str(_save(fig, out / name))
    b = table[table["sweep"] == "budget"]
    if len(b):
        fig = Figure(figsize=(NARROW_SIZE[0] + 2, NARROW_SIZE[1]))
        ax = fig.subplots()
        b = b.sort_values("value")
        steps = list(dict.fromkeys(b["budget_step"]))
        groups = list(_narrow_groups(b))
        w = 0.8 / len(groups)
        for i, (name, color, _, filled, g) in enumerate(groups):
            g = g.set_index("budget_step").reindex(steps)
            x = np.arange(len(steps)) + (i - (len(groups) - 1) / 2) * w
            ax.bar(x, g["rms_err_uas"], w, yerr=g["rms_err_uas_unc"], color=color,
                   alpha=1.0 if filled else 0.45, capsize=3, label=name)  # fmt: skip
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(steps)), steps, rotation=15, fontsize=8)
        ax.set_ylabel("target error per visit (µas)")
        ax.set_title(f"{title}: error budget (sources added one at a time)", fontsize=10)
        ax.grid(True, axis="y", lw=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        files["na_budget.png"] = str(_save(fig, out / "na_budget.png"))
    return files
