"""The full simulator's 1 kHz loop (model §5): GEN → WHITE → WHPERT → FRING → DP, each millisecond.

In: the resolved configuration, a seed, rows of the true and a-priori schedule tables (one per
observation of the batch) and the guide magnitudes.  Out: one row per observation in the
delay-file schema (docs/schemas.md, model §11) and, on request, what observers record
(:mod:`fullsim.observers`: per-readout diagnostics, the calibration's errors).

The loop is sequential in time within an observation and batched across observations; it is
the only place that knows the order of the steps.  What both fidelities share is in
:mod:`fullsim.batch` (batch set-up, delay table), :mod:`fullsim.whpert` (noise streams, walks,
metrology errors) and :mod:`fullsim.dp` (processing).  Random numbers come from
per-observation keyed streams drawn in 100 ms blocks (:func:`_draw_block`), so an
observation's result does not depend on the batch it runs in.

Structure: :func:`simulate_batch` sets up the batch (:func:`_constants`, :class:`ScienceState`),
then for each millisecond :func:`_millisecond` runs GEN, the delay lines, WHITE and FRING of the
guides, WHPERT's metrology and DP with the feed-forward; :func:`_science_ms` accumulates the
science fringe and :func:`_readouts` closes the science readouts that complete.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from fullsim.batch import BatchResult, BatchSetup, delay_table, prepare_batch
from fullsim.compiled import note_work
from fullsim.dp import DelayLines, Predictor, Processing, regularised_delay
from fullsim.fring import FitMatrices, estimate_fringes
from fullsim.gen import StepGen
from fullsim.instrument import Instrument
from fullsim.mission.config import Config
from fullsim.observers import Diagnostics, ErrorRecorder, LoopObserver
from fullsim.white import expected_counts, noisy_counts
from fullsim.whpert import N_GAUGE, N_LINES, N_WALK, WALK_KNOT_MS, metrology

__all__ = ["simulate_batch", "LoopConstants", "ScienceState"]


@dataclass
class LoopConstants:
    """What the loop of one batch reads and never changes (tensors on the batch's device).

    ``n_co``/``n_ro`` (numpy ``[B]``): ramps per science readout and readouts per observation;
    ``f0_*``: counts per cell per ms (science ``[B]``, guides ``[2B]``); ``acq``: the fringe
    acquisition offsets ``[B, 3]``, m.
    """

    setup: BatchSetup
    instrument: Instrument
    mats: FitMatrices
    lam_t: Tensor
    xbar_t: Tensor
    vis: Tensor
    f0_sci_t: Tensor
    f0_guide_t: Tensor
    n_co: np.ndarray
    n_ro: np.ndarray
    n_co_t: Tensor
    n_ro_t: Tensor
    acq: Tensor
    fit_opts: dict
    perfect_fringe: bool
    n_ms: int
    gen: StepGen

    @property
    def B(self) -> int:
        return self.setup.B

    @property
    def device(self) -> torch.device:
        return self.setup.device

    @property
    def R_max(self) -> int:
        return int(self.n_ro.max())

    @property
    def n_bins(self) -> int:
        return self.instrument.n_bins

    @functools.cached_property
    def fringe_model(self) -> tuple:
        """(visibility, wavelengths, cell centres, cell width): WHITE's instrument arguments."""
        return (self.vis, self.lam_t, self.xbar_t, self.instrument.cell_width_m)

    @property
    def n_sub(self) -> int:
        return self.instrument.n_cells


@dataclass
class ScienceState:
    """The science readouts of a batch: running sums over the current readout, and results.

    Sums ``[B]`` (``acc_counts`` ``[B, n_bins, n_cells]``) over the readout's milliseconds:
    expected counts, ⟨d_line,meas⟩ − ⟨d_expected⟩ (``acc_diff``, differenced before summing for
    picometre resolution), the true residual δ (``acc_delta``) and the true regularised delay
    less B_reg·S_catalog (``acc_true``).  Per readout ``[B, R]``: d_reg, good, lock-lost, truth.
    """

    acc_counts: Tensor
    acc_diff: Tensor
    acc_delta: Tensor
    acc_true: Tensor
    dreg: Tensor
    good: Tensor
    lost_ro: Tensor
    true_reg: Tensor
    guide_lost: Tensor
    clos_max: Tensor

    @classmethod
    def zeros(cls, loop: LoopConstants) -> ScienceState:
        B, R, dev, f64 = loop.B, loop.R_max, loop.device, torch.float64
        return cls(
            acc_counts=torch.zeros(B, loop.n_bins, loop.n_sub, dtype=f64, device=dev),
            acc_diff=torch.zeros(B, dtype=f64, device=dev),
            acc_delta=torch.zeros(B, dtype=f64, device=dev),
            acc_true=torch.zeros(B, dtype=f64, device=dev),
            dreg=torch.full((B, R), torch.nan, dtype=f64, device=dev),
            good=torch.zeros(B, R, dtype=torch.bool, device=dev),
            lost_ro=torch.zeros(B, R, dtype=torch.bool, device=dev),
            true_reg=torch.zeros(B, R, dtype=f64, device=dev),
            guide_lost=torch.zeros(B, dtype=torch.int64, device=dev),
            clos_max=torch.zeros(B, dtype=f64, device=dev),
        )


@dataclass
class _Block:
    """The normals of one 100 ms block ``[B, k_ms, ...]`` and its science-readout bookkeeping."""

    k_ms: int
    z_gauge: Tensor
    z_line: Tensor
    z_roll: Tensor
    z_gph: Tensor
    z_grd: Tensor
    z_sph: Tensor
    z_srd: Tensor
    ro_first: Tensor


@dataclass
class _Dp:
    """DP's state across milliseconds: processing, the predictor and the delay lines."""

    proc: Processing
    pred: object
    lines: DelayLines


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
    observers: Sequence[LoopObserver] = (),
    field_error=None,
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
        Keep, for the white-light calibration (model §14), the error against truth of the
        measured guide delays at every integration millisecond (``extra["guide_err_m"]``,
        ``[B, integ_ms, 2]``) and of the measured science delay at every readout
        (``extra["sci_err_m"]``, ``[B, R]``) with ``extra["n_coadd"]`` and ``extra["n_ro"]``
        (:class:`fullsim.observers.ErrorRecorder`).
    observers : sequence of LoopObserver
        Further observers of the loop (:mod:`fullsim.observers`); ``diagnostics`` and
        ``record_errors`` add the packaged ones.
    field_error : callable, optional
        A user-defined field-dependent science delay-line error ``f(offset_az, offset_el) ->
        metres`` (see :func:`fullsim.batch.prepare_batch`).

    Returns
    -------
    BatchResult
    """
    su = prepare_batch(
        cfg, seed, rows_true, rows_apriori, device, all_tile_starts_s, field_error=field_error
    )
    loop = _constants(cfg, su, guide_mag)
    obs = list(observers)
    if diagnostics:
        obs.append(Diagnostics())
    if record_errors:
        obs.append(ErrorRecorder())
    for o in obs:
        o.start(loop)
    sci = ScienceState.zeros(loop)
    window = cfg.instrument.predictor_window_ms
    dp = _Dp(
        Processing(su, su.sig_roll),
        (predictor_factory or Predictor)(su.B, 3, window, su.device),
        DelayLines(),
    )
    for m0 in range(0, loop.n_ms, WALK_KNOT_MS):
        t_blk = time.perf_counter()
        blk = _draw_block(loop, m0)
        for i in range(blk.k_ms):
            _millisecond(loop, sci, blk, dp, m0 + i, i, obs)
        note_work(time.perf_counter() - t_blk)  # fullsim.compiled: long runs fuse kernels
    taken = torch.arange(loop.R_max, device=su.device)[None, :] < loop.n_ro_t[:, None]
    true_mean = torch.where(taken, sci.true_reg, 0.0).sum(-1) / loop.n_ro_t.to(torch.float64)
    out = delay_table(
        su, sci.dreg, sci.good, true_mean, sci.lost_ro.sum(-1), sci.guide_lost, sci.clos_max
    )
    res = BatchResult(out, obs_ms=su.B * loop.n_ms)
    for o in obs:
        o.finish(res, loop, sci)
    return res


def _constants(cfg: Config, su: BatchSetup, guide_mag: np.ndarray) -> LoopConstants:
    """The loop's constants: instrument, photometry, readout cadence, acquisition offsets."""
    ins = Instrument.from_config(cfg)
    T, dev = su.tensor, su.device
    f0_sci = ins.counts_per_cell(su.mag_sci)
    f0_guide = ins.counts_per_cell(np.asarray(guide_mag, np.float64))
    n_co = ins.coadd_count(f0_sci)
    n_ro = su.integ_ms // n_co
    return LoopConstants(
        setup=su,
        instrument=ins,
        mats=ins.matrices(dev),
        # Tensors once, not a numpy conversion in every millisecond's expected_counts.
        lam_t=T(ins.wavelengths_m),
        xbar_t=T(ins.cell_centres_m),
        vis=T(ins.visibility),
        f0_sci_t=T(f0_sci),
        f0_guide_t=T(f0_guide.reshape(-1)),
        n_co=n_co,
        n_ro=n_ro,
        n_co_t=torch.as_tensor(n_co, device=dev),
        n_ro_t=torch.as_tensor(n_ro, device=dev),
        acq=T(su.noise.acquisition()) * cfg.instrument.acquisition_sigma_m,
        fit_opts=ins.fit_options(),
        perfect_fringe=cfg.fringe.perfect_fringe,
        n_ms=su.lead_ms + su.integ_ms,
        gen=StepGen(su.static, su.geometry),
    )


def _draw_block(loop: LoopConstants, m0: int) -> _Block:
    """Every normal of the block of milliseconds starting at ``m0``, per observation stream."""
    su, nb, n_sub = loop.setup, loop.n_bins, loop.n_sub
    k_ms = min(WALK_KNOT_MS, loop.n_ms - m0)
    # Science readouts completed before and within this block, per observation.
    done_before = np.minimum(np.maximum(m0 - su.lead_ms, 0) // loop.n_co, loop.n_ro)
    done_after = np.minimum(np.maximum(m0 + k_ms - su.lead_ms, 0) // loop.n_co, loop.n_ro)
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
    ro_first = torch.as_tensor(done_before, device=su.device)
    return _Block(k_ms, z_gauge, z_line, z_roll, z_gph, z_grd, z_sph, z_srd, ro_first)


def _noisy(loop: LoopConstants, expected: Tensor, z_photon: Tensor, z_readout: Tensor) -> Tensor:
    """WHPERT's detector: Poisson photons and readout noise on expected counts."""
    e = loop.setup.cfg.errors
    return noisy_counts(
        expected,
        z_photon,
        z_readout,
        loop.instrument.readout_sigma_counts,
        photon=e.photon,
        readout=e.readout,
    )


def _millisecond(loop, sci, blk, dp, m: int, i: int, observers) -> None:
    """Millisecond ``m`` (``i`` inside its block): GEN, delay lines, guides, WHPERT, DP."""
    su, B, nb, n_sub = loop.setup, loop.B, loop.n_bins, loop.n_sub
    t_ms = m + 0.5
    # GEN
    g = loop.gen(m)
    d_geo = g.delay_m[:, :, :3]  # [B, S, 3]
    # Delay lines, set by the previous millisecond's feed-forward.
    if m == 0:
        d_line = dp.lines.acquire(d_geo.mean(1), loop.acq)
    else:
        d_line = dp.lines.set(dp.pred.predict(t_ms))
    delta = d_geo - d_line[:, None, :]  # [B, S, 3] at the sub-step midpoints
    # WHITE (guides every millisecond) and WHPERT
    dg = delta[:, :, 1:].permute(0, 2, 1).reshape(2 * B, n_sub)
    exp_g = expected_counts(dg, loop.f0_guide_t, *loop.fringe_model)
    gauge_meas, line_meas, roll_meas = metrology(
        su, g.gauge_m, d_line, g.roll_rad, su.walk.at(t_ms * 1e-3),
        blk.z_gauge[:, i], blk.z_line[:, i], blk.z_roll[:, i],
    )  # fmt: skip
    # FRING (guides)
    if loop.perfect_fringe:
        dd_guide = delta[:, :, 1:].mean(1)
    else:
        shape = (2 * B, nb, n_sub)
        cnt_g = _noisy(loop, exp_g, blk.z_gph[:, i].reshape(shape), blk.z_grd[:, i].reshape(shape))
        fg = estimate_fringes(cnt_g, loop.mats, **loop.fit_opts)
        dd_guide = fg.delay_m.view(B, 2)
        sci.guide_lost += fg.lock_lost.view(B, 2).any(-1).to(torch.int64)
    # DP: structure, baselines, attitude, expected delay; feed-forward.
    d_guide = line_meas[:, 1:] + dd_guide
    d_exp, closure = dp.proc.step(gauge_meas, d_guide, roll_meas)
    dp.pred.update(torch.cat([d_exp[:, None], d_guide], dim=1), m)
    sci.clos_max = torch.maximum(sci.clos_max, closure)
    # Science readout accumulation (integration only).
    rel = m - su.lead_ms + 1
    if rel <= 0:
        return
    for o in observers:
        o.guide_ms(rel, d_guide, d_geo)
    active = _science_ms(loop, sci, g, delta, line_meas, d_line, d_exp, closure, rel, observers)
    _readouts(loop, sci, blk, active, rel, observers)


def _science_ms(loop, sci, g, delta, line_meas, d_line, d_exp, closure, rel, observers) -> Tensor:
    """Add millisecond ``rel`` of the integration to the running science readouts."""
    active = rel <= loop.n_ro_t * loop.n_co_t
    act = active.to(torch.float64)
    exp_s = expected_counts(delta[:, :, 0], loop.f0_sci_t, *loop.fringe_model)
    sci.acc_counts += exp_s * act[:, None, None]
    # Difference the two ~1 m terms before summing (picometre resolution).
    sci.acc_diff += (line_meas[:, 0] - d_exp) * act
    sci.acc_delta += delta[:, :, 0].mean(1) * act
    sci.acc_true += (g.delay_m[:, :, 0] - g.delay_m[:, :, 3]).mean(1) * act
    for o in observers:
        o.science_ms(act, line_meas, d_line, d_exp, closure)
    return active


def _readouts(loop, sci, blk, active: Tensor, rel: int, observers) -> None:
    """Close the science readouts that complete at millisecond ``rel``: FRING and d_reg."""
    n_co_t, dev = loop.n_co_t, loop.device
    done = active & (torch.remainder(torch.as_tensor(rel, device=dev), n_co_t) == 0)
    if not bool(done.any()):
        return
    idx = done.nonzero(as_tuple=True)[0]
    nco = n_co_t[idx].to(torch.float64)
    ro = (rel // n_co_t[idx]) - 1
    local = ro - blk.ro_first[idx]
    cnt = _noisy(loop, sci.acc_counts[idx], blk.z_sph[idx, local], blk.z_srd[idx, local])
    if loop.perfect_fringe:
        dd_sci = sci.acc_delta[idx] / nco
        lost = torch.zeros_like(idx, dtype=torch.bool)
    else:
        fs = estimate_fringes(cnt, loop.mats, **loop.fit_opts)
        dd_sci, lost = fs.delay_m, fs.lock_lost
    sci.dreg[idx, ro] = regularised_delay(
        sci.acc_diff[idx] / nco, dd_sci, loop.setup.breg_dot_scat[idx]
    )
    sci.good[idx, ro] = ~lost
    sci.lost_ro[idx, ro] = lost
    sci.true_reg[idx, ro] = sci.acc_true[idx] / nco
    for o in observers:
        o.readout(idx, ro, nco, dd_sci, cnt, sci)
    for acc in (sci.acc_diff, sci.acc_delta, sci.acc_true):
        acc[idx] = 0.0
    sci.acc_counts[idx] = 0.0
