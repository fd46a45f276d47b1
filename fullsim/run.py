"""The full simulator's 1 kHz loop (model §5): GEN → WHITE → WHPERT → FRING → DP, each millisecond.

In: the resolved configuration, a seed, rows of the true and a-priori schedule tables (one per
observation of the batch) and the guide magnitudes.  Out: one row per observation in the
delay-file schema (docs/schemas.md, model §11) and, on request, per-readout diagnostics.

The loop is sequential in time within an observation and batched across observations; it is
the only place that knows the order of the steps.  What both fidelities share is in
:mod:`fullsim.batch` (batch set-up, delay table), :mod:`fullsim.whpert` (noise streams, walks,
metrology errors) and :mod:`fullsim.dp` (processing).  Random numbers come from
per-observation keyed streams drawn in 100 ms blocks, so an observation's result does not
depend on the batch it runs in.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from fullsim.batch import BatchResult, delay_table, prepare_batch
from fullsim.dp import DelayLines, Predictor, Processing, regularised_delay
from fullsim.fring import estimate_fringes, fit_matrices
from fullsim.gen import gen_step
from fullsim.mission.config import Config
from fullsim.white import (
    bin_wavelengths_m,
    coadd_count,
    counts_per_cell,
    expected_counts,
    noisy_counts,
    pzt_cells_m,
)
from fullsim.whpert import N_GAUGE, N_LINES, N_WALK, WALK_KNOT_MS, metrology

__all__ = ["simulate_batch"]


def simulate_batch(
    cfg: Config,
    seed: int,
    rows_true: pd.DataFrame,
    rows_apriori: pd.DataFrame,
    guide_mag: np.ndarray,
    device: str | torch.device = "cpu",
    diagnostics: bool = False,
    all_tile_starts_s: np.ndarray | None = None,
    predictor_factory=None,
    record_errors: bool = False,
) -> BatchResult:
    """Run a batch of observations through the 1 kHz loop.

    Parameters
    ----------
    cfg : Config
        Resolved configuration.
    seed : int
        Run seed (keys every random stream with the observation and tile ids).
    rows_true, rows_apriori : DataFrame
        The batch's rows of the true and a-priori schedule tables (same order).
    guide_mag : ndarray[B, 2]
        Magnitudes of guide A and guide B.
    device : str or torch.device
        Where the tensors live (``cpu`` or ``cuda``).
    diagnostics : bool
        Also return per-readout, closure and fringe tables.
    all_tile_starts_s : ndarray, optional
        Every tile's start time (the ``mission`` walk mode needs it).
    predictor_factory : callable, optional
        Test hook: ``f(batch, channels, window_ms, device)`` returning a predictor in place of
        :class:`fullsim.dp.Predictor` (e.g. a deliberately broken one).
    record_errors : bool
        Keep, for the white-light calibration (SPEC 14), the error against truth of the
        measured guide delays at every integration millisecond (``extra["guide_err_m"]``,
        ``[B, integ_ms, 2]``) and of the measured science delay at every readout
        (``extra["sci_err_m"]``, ``[B, R]``) with ``extra["n_coadd"]`` and ``extra["n_ro"]``.

    Returns
    -------
    BatchResult
    """
    su = prepare_batch(cfg, seed, rows_true, rows_apriori, device, all_tile_starts_s)
    e, ins, fr = cfg.errors, cfg.instrument, cfg.fringe
    dev, B, T = su.device, su.B, su.tensor
    n_sub, lead_ms = ins.substeps, su.lead_ms
    n_ms = lead_ms + su.integ_ms

    lam = bin_wavelengths_m(ins.band_min_m, ins.band_max_m, ins.n_bins)
    xbar, width = pzt_cells_m(ins.pzt_ramp_m, n_sub)
    mats = fit_matrices(lam, xbar, width, device=dev)
    # Tensors once, not a numpy conversion in every millisecond's expected_counts.
    lam_t, xbar_t = T(lam), T(xbar)
    vis = T(np.asarray(ins.visibility))
    f0_sci = counts_per_cell(su.mag_sci, ins.counts_per_cell_mag7)
    f0_guide = counts_per_cell(np.asarray(guide_mag, np.float64), ins.counts_per_cell_mag7)
    n_co = coadd_count(f0_sci, ins.science_min_counts_per_cell)
    n_ro = su.integ_ms // n_co
    R_max = int(n_ro.max())
    f0_sci_t, f0_guide_t = T(f0_sci), T(f0_guide.reshape(-1))
    n_co_t = torch.as_tensor(n_co, device=dev)
    n_ro_t = torch.as_tensor(n_ro, device=dev)
    acq = T(su.noise.acquisition()) * ins.acquisition_sigma_m
    nb = ins.n_bins

    # FRING's noise model is the detector's: with a noise source switched off its bias
    # corrections and weights drop that source (else they would correct a bias not there).
    fit_opts = dict(
        readout_sigma_counts=ins.readout_sigma_counts if e.readout else 0.0,
        photon_noise=e.photon,
        bias_correction=fr.bias_correction,
        lock_chi2_threshold=fr.lock_chi2_threshold,
    )
    proc = Processing(su, su.sig_roll)
    pred = (predictor_factory or Predictor)(B, 3, ins.predictor_window_ms, dev)
    lines = DelayLines()

    def zeros(*shape, dtype=torch.float64):
        return torch.zeros(*shape, dtype=dtype, device=dev)

    acc_counts = zeros(B, nb, n_sub)
    acc_diff, acc_line, acc_exp, acc_delta, acc_true, acc_clos = (zeros(B) for _ in range(6))
    dreg = torch.full((B, R_max), torch.nan, dtype=torch.float64, device=dev)
    good = zeros(B, R_max, dtype=torch.bool)
    lost_ro = zeros(B, R_max, dtype=torch.bool)
    true_reg = zeros(B, R_max)
    guide_lost = zeros(B, dtype=torch.int64)
    clos_max = zeros(B)
    if record_errors:
        guide_err = zeros(B, su.integ_ms, 2)
        sci_err = torch.full((B, R_max), torch.nan, dtype=torch.float64, device=dev)
        acc_lerr = zeros(B)
    if diagnostics:
        d_wl, d_wl_true, d_meas, d_exp_ro, clos_ro = (
            torch.full((B, R_max), torch.nan, dtype=torch.float64, device=dev) for _ in range(5)
        )
        mid_ro = torch.as_tensor(n_ro // 2, device=dev)
        fringe_counts = zeros(B, nb, n_sub)

    for m0 in range(0, n_ms, WALK_KNOT_MS):
        k_ms = min(WALK_KNOT_MS, n_ms - m0)
        # Science readouts completed before and within this block, per observation.
        done_before = np.minimum(np.maximum(m0 - lead_ms, 0) // n_co, n_ro)
        done_after = np.minimum(np.maximum(m0 + k_ms - lead_ms, 0) // n_co, n_ro)
        nz = su.noise
        z_gauge = nz.draw("gauge", (k_ms, N_GAUGE))
        z_line = nz.draw("line", (k_ms, N_LINES))
        z_roll = nz.draw("roll", (k_ms,))
        z_gph = nz.draw("guide_photon", (k_ms, 2 * nb, n_sub))
        z_grd = nz.draw("guide_readout", (k_ms, 2 * nb, n_sub))
        n_blk = done_after - done_before
        z_sph = nz.draw_ragged("sci_photon", n_blk, (nb, n_sub))
        z_srd = nz.draw_ragged("sci_readout", n_blk, (nb, n_sub))
        su.walk.advance((m0 + k_ms) * 1e-3, nz.draw("walk", (N_WALK,)))
        ro_first = torch.as_tensor(done_before, device=dev)
        for i in range(k_ms):
            m = m0 + i
            t_ms = m + 0.5
            # GEN
            g = gen_step(su.static, m, su.geometry)
            d_geo = g.delay_m[:, :, :3]  # [B, S, 3]
            # Delay lines, set by the previous millisecond's feed-forward.
            if m == 0:
                d_line = lines.acquire(d_geo.mean(1), acq)
            else:
                d_line = lines.set(pred.predict(t_ms))
            delta = d_geo - d_line[:, None, :]  # [B, S, 3] at the sub-step midpoints
            # WHITE (guides every millisecond) and WHPERT
            dg = delta[:, :, 1:].permute(0, 2, 1).reshape(2 * B, n_sub)
            exp_g = expected_counts(dg, f0_guide_t, vis, lam_t, xbar_t, width)
            gauge_meas, line_meas, roll_meas = metrology(
                su, g.gauge_m, d_line, g.roll_rad, su.walk.at(t_ms * 1e-3),
                z_gauge[:, i], z_line[:, i], z_roll[:, i],
            )  # fmt: skip
            # FRING (guides)
            if fr.perfect_fringe:
                dd_guide = delta[:, :, 1:].mean(1)
            else:
                cnt_g = noisy_counts(
                    exp_g,
                    z_gph[:, i].reshape(2 * B, nb, n_sub),
                    z_grd[:, i].reshape(2 * B, nb, n_sub),
                    ins.readout_sigma_counts,
                    photon=e.photon,
                    readout=e.readout,
                )
                fg = estimate_fringes(cnt_g, mats, **fit_opts)
                dd_guide = fg.delay_m.view(B, 2)
                guide_lost += fg.lock_lost.view(B, 2).any(-1).to(torch.int64)
            # DP: structure, baselines, attitude, expected delay; feed-forward.
            d_guide = line_meas[:, 1:] + dd_guide
            d_exp, closure = proc.step(gauge_meas, d_guide, roll_meas)
            pred.update(torch.cat([d_exp[:, None], d_guide], dim=1), m)
            clos_max = torch.maximum(clos_max, closure)
            # Science readout accumulation (integration only).
            rel = m - lead_ms + 1
            if rel <= 0:
                continue
            if record_errors:
                guide_err[:, rel - 1] = d_guide - d_geo[:, :, 1:].mean(1)
            active = rel <= n_ro_t * n_co_t
            act = active.to(torch.float64)
            exp_s = expected_counts(delta[:, :, 0], f0_sci_t, vis, lam_t, xbar_t, width)
            acc_counts += exp_s * act[:, None, None]
            # Difference the two ~1 m terms before summing (picometre resolution).
            acc_diff += (line_meas[:, 0] - d_exp) * act
            acc_delta += delta[:, :, 0].mean(1) * act
            acc_true += (g.delay_m[:, :, 0] - g.delay_m[:, :, 3]).mean(1) * act
            acc_clos += closure * act
            if record_errors:
                acc_lerr += (line_meas[:, 0] - d_line[:, 0]) * act
            if diagnostics:
                acc_line += line_meas[:, 0] * act
                acc_exp += d_exp * act
            done = active & (torch.remainder(torch.as_tensor(rel, device=dev), n_co_t) == 0)
            if not bool(done.any()):
                continue
            idx = done.nonzero(as_tuple=True)[0]
            nco = n_co_t[idx].to(torch.float64)
            ro = (rel // n_co_t[idx]) - 1
            local = ro - ro_first[idx]
            cnt = noisy_counts(
                acc_counts[idx],
                z_sph[idx, local],
                z_srd[idx, local],
                ins.readout_sigma_counts,
                photon=e.photon,
                readout=e.readout,
            )
            if fr.perfect_fringe:
                dd_sci = acc_delta[idx] / nco
                lost = torch.zeros_like(idx, dtype=torch.bool)
            else:
                fs = estimate_fringes(cnt, mats, **fit_opts)
                dd_sci, lost = fs.delay_m, fs.lock_lost
            dreg[idx, ro] = regularised_delay(acc_diff[idx] / nco, dd_sci, su.breg_dot_scat[idx])
            good[idx, ro] = ~lost
            lost_ro[idx, ro] = lost
            true_reg[idx, ro] = acc_true[idx] / nco
            if record_errors:
                sci_err[idx, ro] = (acc_lerr[idx] - acc_delta[idx]) / nco + dd_sci
                acc_lerr[idx] = 0.0
            if diagnostics:
                d_wl[idx, ro] = dd_sci
                d_wl_true[idx, ro] = acc_delta[idx] / nco
                d_meas[idx, ro] = acc_line[idx] / nco + dd_sci
                d_exp_ro[idx, ro] = acc_exp[idx] / nco
                clos_ro[idx, ro] = acc_clos[idx] / nco
                is_mid = mid_ro[idx] == ro
                if bool(is_mid.any()):
                    fringe_counts[idx[is_mid]] = cnt[is_mid]
            for acc in (acc_diff, acc_line, acc_exp, acc_delta, acc_true, acc_clos):
                acc[idx] = 0.0
            acc_counts[idx] = 0.0

    taken = torch.arange(R_max, device=dev)[None, :] < n_ro_t[:, None]
    true_mean = torch.where(taken, true_reg, 0.0).sum(-1) / n_ro_t.to(torch.float64)
    out = delay_table(su, dreg, good, true_mean, lost_ro.sum(-1), guide_lost, clos_max)
    res = BatchResult(out, obs_ms=B * n_ms)
    if record_errors:
        res.extra.update(
            guide_err_m=guide_err.cpu().numpy(),
            sci_err_m=sci_err.cpu().numpy(),
            n_coadd=n_co,
            n_ro=n_ro,
        )
    if diagnostics:
        res.readouts, res.closure, res.fringes = _diagnostic_tables(
            su.obs_ids,
            su.rows_true["t_start_s"].to_numpy(np.float64),
            n_co,
            n_ro,
            {
                "dreg_m": dreg,
                "resid_wl_m": d_wl,
                "resid_true_m": d_wl_true,
                "d_meas_m": d_meas,
                "d_expected_m": d_exp_ro,
                "lock_lost": lost_ro,
            },
            clos_ro,
            fringe_counts,
        )
    return res


def _diagnostic_tables(obs_ids, t_start, n_co, n_ro, per_readout, clos, fringe_counts):
    """Per-readout, closure and fringe tables for the studies (``--diagnostics``)."""
    cols = {k: v.cpu().numpy() for k, v in per_readout.items()}
    clos, fc = clos.cpu().numpy(), fringe_counts.cpu().numpy()
    nb, nc = fc.shape[1:]
    bins, cells = np.meshgrid(np.arange(nb), np.arange(nc), indexing="ij")
    rows, crow, frow = [], [], []
    for b, o in enumerate(obs_ids):
        n = int(n_ro[b])
        k = np.arange(n)
        # Readout mid-time: integration start + (k + 1/2) N_co ms.
        t = t_start[b] + (k + 0.5) * n_co[b] * 1e-3
        ids = np.full(n, o, np.int64)
        rows.append(
            pd.DataFrame(
                {"obs_id": ids, "readout": k, "t_s": t, **{c: v[b, :n] for c, v in cols.items()}}
            )
        )
        crow.append(pd.DataFrame({"obs_id": ids, "readout": k, "t_s": t,
                                  "closure_rms_m": clos[b, :n]}))  # fmt: skip
        frow.append(
            pd.DataFrame(
                {
                    "obs_id": np.full(nb * nc, o, np.int64),
                    "readout": np.full(nb * nc, n // 2, np.int64),
                    "bin": bins.ravel(),
                    "cell": cells.ravel(),
                    "counts": fc[b].ravel(),
                }
            )
        )
    return (
        pd.concat(rows, ignore_index=True),
        pd.concat(crow, ignore_index=True),
        pd.concat(frow, ignore_index=True),
    )
