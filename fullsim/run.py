"""The full simulator's driver (SPEC 5): owns the 1 kHz loop GEN → WHITE → WHPERT → FRING → DP.

In: the resolved configuration, a seed, rows of the true and a-priori schedule tables (one per
observation of the batch) and the guide magnitudes.  Out: one row per observation in the
delay-file schema (docs/schemas.md, SPEC 11) and, on request, per-readout diagnostics.

The loop is sequential in time within an observation and batched across observations; it is
the only place that knows the order of the steps.  What both fidelities share lives here too,
so the surrogate (:mod:`fastsim.run`) reuses it unchanged: :func:`prepare_batch` (the static
truth, catalog directions and fixed errors of a batch), :class:`WalkBridge` (random walks),
:func:`metrology` (WHPERT's gauge, delay-line and roll errors), :class:`Processing` (DP steps
1–4) and :func:`delay_table` (the SPEC 11 rows).  Random numbers come from per-observation
keyed streams (:mod:`fullsim.noise`), drawn in 100 ms blocks, so an observation's result does
not depend on the batch it runs in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from fullsim.config import Config
from fullsim.dp import DelayLines, Predictor, average_readouts, regularised_delay
from fullsim.fring import estimate_fringes, fit_matrices
from fullsim.gen import (
    GenStatic,
    gauge_linearisation,
    gen_step,
    vibration_interval_factor,
    vibration_mean_factor,
)
from fullsim.noise import (
    N_GAUGE,
    N_LINES,
    N_WALK,
    WALK_KNOT_MS,
    ObsNoise,
    delay_line_zero_points_m,
    uncalibrated_error_m,
    walk_anchors,
)
from fullsim.sky import ARCSEC_RAD
from fullsim.spacecraft import (
    DESIGNS,
    Geometry,
    as_built_positions_m,
    vibration_frequencies_hz,
    vibration_phases_rad,
)
from fullsim.structure import AttitudeSolver, StructureSolver, baselines, expected_delay
from fullsim.white import (
    bin_wavelengths_m,
    coadd_count,
    counts_per_cell,
    expected_counts,
    noisy_counts,
    pzt_cells_m,
)

__all__ = [
    "simulate_batch",
    "prepare_batch",
    "BatchSetup",
    "BatchResult",
    "WalkBridge",
    "Processing",
    "metrology",
    "delay_table",
    "FLAG_LOCK_LOSS",
    "FLAG_CLOSURE",
    "FLAG_SYNTHETIC",
]

FLAG_LOCK_LOSS = 1
FLAG_CLOSURE = 2
FLAG_SYNTHETIC = 4
# Attitude weights: a nominal guide-delay error (the system is square, 2 guides + roll for 3
# angles, so the weights only matter if a measurement is added).
_SIGMA_GUIDE_M = 5e-9
# Closure flag: a step's closure RMS above this many expected closures (σ √(8/38)), or above
# 1 nm when the gauges are noiseless.
_CLOSURE_FLAG_FACTOR = 10.0


def _vec(df: pd.DataFrame, prefix: str) -> np.ndarray:
    return df[[f"{prefix}_x", f"{prefix}_y", f"{prefix}_z"]].to_numpy(np.float64)


def _r_sched(rows: pd.DataFrame) -> np.ndarray:
    """Scheduled attitude [B, 3, 3]: columns x̂, ŷ, ẑ of the body frame (body → inertial)."""
    return np.stack([_vec(rows, "xbody"), _vec(rows, "ybody"), _vec(rows, "boresight")], axis=-1)


@dataclass
class BatchResult:
    """Outputs of one batch: the delay rows and, with diagnostics, the readout tables."""

    delays: pd.DataFrame
    readouts: pd.DataFrame | None = None
    closure: pd.DataFrame | None = None
    fringes: pd.DataFrame | None = None
    obs_ms: int = 0
    extra: dict = field(default_factory=dict)


@dataclass
class BatchSetup:
    """What both fidelities need to simulate a batch (built by :func:`prepare_batch`).

    Tensors have the batch first.  Delays and positions in metres, angles in radians.
    """

    cfg: Config
    seed: int
    device: torch.device
    geometry: Geometry
    obs_ids: np.ndarray
    rows_true: pd.DataFrame
    static: GenStatic
    s_cat_body: Tensor  # [B, 3, 3] processing directions (sci, guide A, guide B), body frame
    breg: np.ndarray  # [B, 3]
    breg_dot_scat: Tensor  # [B]
    breg_dot_strue: np.ndarray  # [B]
    line_offset: Tensor  # [B, 3] delay-line zero points (+ uncalibrated error on science)
    walk: WalkBridge
    noise: ObsNoise
    sig_roll: float
    mag_sci: np.ndarray
    lead_ms: int
    integ_ms: int
    closure_limit: float

    @property
    def B(self) -> int:
        return len(self.obs_ids)

    def tensor(self, a) -> Tensor:
        """A float64 tensor on the batch's device (copied, so numpy views stay untouched)."""
        return torch.tensor(
            np.asarray(a, dtype=np.float64), dtype=torch.float64, device=self.device
        )


class WalkBridge:
    """Random-walk values of the 41 channels (38 gauges, 3 delay lines) inside a batch.

    The walk is anchored at the start and end of each observation's simulated span
    (:func:`fullsim.noise.walk_anchors`); :meth:`advance` draws the next knot as an exact
    Brownian bridge towards the end anchor, and :meth:`at` interpolates linearly between knots.
    """

    def __init__(self, start: Tensor, end: Tensor, sigma_per_sqrt_s: Tensor, span_s: float):
        self.prev, self.end, self.sig, self.span_s = start, end, sigma_per_sqrt_s, span_s
        self.t_prev = 0.0
        self.next, self.t_next = start, 0.0

    def advance(self, t_next_s: float, z: Tensor) -> None:
        """Move the knot window to [current knot, ``t_next_s``] with bridge normals ``z[B, 41]``."""
        self.prev, self.t_prev = self.next, self.t_next
        t_a, t_b, t_e = self.t_prev, t_next_s, self.span_s
        if t_b < t_e:
            frac = (t_b - t_a) / (t_e - t_a)
            sd = self.sig * math.sqrt((t_b - t_a) * (t_e - t_b) / (t_e - t_a))
            self.next = self.prev + frac * (self.end - self.prev) + sd * z
        else:
            self.next = self.end
        self.t_next = t_b

    def at(self, t_s: float) -> Tensor:
        """Walk values ``[B, 41]`` at ``t_s`` (seconds from the span start) inside the window."""
        w = (t_s - self.t_prev) / (self.t_next - self.t_prev)
        return self.prev + w * (self.next - self.prev)


def prepare_batch(
    cfg: Config,
    seed: int,
    rows_true: pd.DataFrame,
    rows_apriori: pd.DataFrame,
    device: str | torch.device = "cpu",
    all_tile_starts_s: np.ndarray | None = None,
    step_ms: float = 1.0,
    n_sub: int | None = None,
    noise_prefix: str = "white",
) -> BatchSetup:
    """Static truth, processing inputs and fixed errors of a batch (shared by both fidelities).

    Parameters
    ----------
    cfg : Config
        Resolved configuration.
    seed : int
        Run seed.
    rows_true, rows_apriori : DataFrame
        The batch's rows of the true and a-priori schedule tables (same order).
    device : str or torch.device
        Tensor device.
    all_tile_starts_s : ndarray, optional
        Every tile's start (for the ``mission`` walk mode).
    step_ms : float
        Step of the loop: 1 ms (full) or τ (surrogate).
    n_sub : int, optional
        Sub-steps per step (default ``instrument.substeps``).
    noise_prefix : str
        Prefix of the per-observation noise streams (each fidelity has its own).
    """
    dev = torch.device(device)
    e, ins, sc = cfg.errors, cfg.instrument, cfg.spacecraft
    B = len(rows_true)
    if B == 0:
        raise ValueError("empty batch")
    if not np.array_equal(rows_true["obs_id"].to_numpy(), rows_apriori["obs_id"].to_numpy()):
        raise ValueError("the true and a-priori rows must list the same observations in order")
    obs_ids = rows_true["obs_id"].to_numpy(np.int64)

    def T(a) -> Tensor:
        return torch.tensor(np.asarray(a, dtype=np.float64), dtype=torch.float64, device=dev)

    geometry = DESIGNS[sc.design]
    n_sub = ins.substeps if n_sub is None else n_sub
    lead_ms = ins.lead_in_ms
    integ_ms = int(round(cfg.schedule.integration_s * 1000.0))

    R_sched = _r_sched(rows_true)
    proc = rows_apriori if e.catalog else rows_true
    S_true = np.stack(
        [_vec(rows_true, "star"), _vec(rows_true, "guide_a"), _vec(rows_true, "guide_b")], axis=1
    )
    S_cat = np.stack([_vec(proc, "star"), _vec(proc, "guide_a"), _vec(proc, "guide_b")], axis=1)
    # Directions in the scheduled body frame: s = R_schedᵀ S.
    s_true_body = np.einsum("bji,bkj->bki", R_sched, np.concatenate([S_true, S_cat[:, :1]], 1))
    s_cat_body = T(np.einsum("bji,bkj->bki", R_sched, S_cat))
    breg = rows_apriori[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy(np.float64)

    t_tile = rows_true["t_tile_s"].to_numpy(np.float64)
    t0_tile = rows_true["t_start_s"].to_numpy(np.float64) - t_tile - lead_ms * 1e-3
    pos = geometry.design_m
    if e.as_built:
        pos = as_built_positions_m(geometry, seed, sc.as_built_sigma_m)
    step_s = step_ms * 1e-3
    freq = T(vibration_frequencies_hz(seed, sc.vibration_fmin_hz, sc.vibration_fmax_hz))
    if step_ms == 1.0 and n_sub == ins.substeps:
        # Full simulator: instantaneous values at the sub-steps, discrete mean for the gauges.
        sub_factor = torch.ones_like(freq)
        mean_factor = vibration_mean_factor(freq, n_sub, step_s)
    else:
        # One sub-step stands for the whole step: every quantity is a step average.
        sub_factor = vibration_interval_factor(freq, step_s / n_sub)
        mean_factor = vibration_interval_factor(freq, step_s)
    gauge0, gauge_jac_t = gauge_linearisation(T(pos), geometry)
    static = GenStatic(
        t0_tile_s=T(t0_tile),
        s_body=T(s_true_body),
        positions_m=T(pos),
        vib_freq_hz=freq,
        vib_phase_rad=T(vibration_phases_rad(seed, rows_true["tile_id"].to_numpy())),
        vib_amplitude_m=sc.vibration_amplitude_m if e.vibration else 0.0,
        rock_amplitude_rad=sc.rock_amplitude_arcsec * ARCSEC_RAD if e.rocking else 0.0,
        rock_slot_s=sc.rock_slot_s,
        n_sub=n_sub,
        step_s=step_s,
        vib_sub_factor=sub_factor,
        vib_mean_factor=mean_factor,
        gauge0_m=gauge0,
        gauge_jac_t=gauge_jac_t,
    )

    zero = T(delay_line_zero_points_m(seed, e.delay_line_zero_sigma_m))
    uncal = T(
        uncalibrated_error_m(
            cfg, seed, rows_true["offset_az"].to_numpy(), rows_true["offset_el"].to_numpy()
        )
    )
    line_offset = zero[None, :].expand(B, 3).clone()
    line_offset[:, 0] += uncal
    w_start, w_end = walk_anchors(
        seed,
        rows_true["tile_id"].to_numpy(),
        rows_true["slot"].to_numpy(),
        t_tile,
        cfg,
        all_tile_starts_s,
    )
    sig_walk = T(
        np.concatenate([np.full(N_GAUGE, e.gauge_walk_m), np.full(N_LINES, e.delay_line_walk_m)])
        / math.sqrt(e.walk_reference_s)
    )
    walk = WalkBridge(T(w_start), T(w_end), sig_walk, (lead_ms + integ_ms) * 1e-3)
    closure_expected = e.gauge_white_m * math.sqrt((N_GAUGE - 30) / N_GAUGE)
    if step_ms != 1.0:
        closure_expected /= math.sqrt(step_ms)
    return BatchSetup(
        cfg=cfg,
        seed=seed,
        device=dev,
        geometry=geometry,
        obs_ids=obs_ids,
        rows_true=rows_true,
        static=static,
        s_cat_body=s_cat_body,
        breg=breg,
        breg_dot_scat=T(np.sum(breg * S_cat[:, 0], axis=-1)),
        breg_dot_strue=np.sum(breg * S_true[:, 0], axis=-1),
        line_offset=line_offset,
        walk=walk,
        noise=ObsNoise(obs_ids, seed, dev, prefix=noise_prefix),
        sig_roll=sc.roll_sigma_arcsec * ARCSEC_RAD,
        mag_sci=rows_true["mag"].to_numpy(np.float64),
        lead_ms=lead_ms,
        integ_ms=integ_ms,
        closure_limit=max(_CLOSURE_FLAG_FACTOR * closure_expected, 1e-9),
    )


def metrology(
    setup: BatchSetup,
    gauge_true_m: Tensor,
    line_m: Tensor,
    roll_true_rad: Tensor,
    walk_m: Tensor,
    z_gauge: Tensor,
    z_line: Tensor,
    z_roll: Tensor,
    white_scale: float = 1.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """WHPERT's metrology errors (SPEC 8): measured gauges, delay-line lengths and roll.

    Parameters
    ----------
    setup : BatchSetup
    gauge_true_m : Tensor[B, 38]
        True gauge lengths, m.
    line_m : Tensor[B, 3]
        True delay-line settings (science, guide A, guide B), m.
    roll_true_rad : Tensor[B]
        True roll relative to the scheduled attitude, rad.
    walk_m : Tensor[B, 41]
        Random-walk values of the step (gauges, then delay lines), m.
    z_gauge, z_line, z_roll : Tensor
        Standard normals ``[B, 38]``, ``[B, 3]``, ``[B]``.
    white_scale : float
        Factor on every white error: 1 at 1 ms, 1/√(τ / 1 ms) in the surrogate (SPEC 12).

    Returns
    -------
    gauge_meas_m, line_meas_m, roll_meas_rad : Tensor
        Measured values; the delay-line ones include the fixed zero points and, for the
        science line, the field-dependent calibration error.
    """
    e = setup.cfg.errors
    gauge = gauge_true_m + (e.gauge_white_m * white_scale) * z_gauge + walk_m[:, :N_GAUGE]
    white = (e.delay_line_white_m * white_scale) * z_line
    line = line_m + setup.line_offset + white + walk_m[:, N_GAUGE:]
    roll_sigma = setup.sig_roll * white_scale if e.roll else 0.0
    return gauge, line, roll_true_rad + roll_sigma * z_roll


class Processing:
    """DP steps 1–4 (SPEC 10) with their state: structure, baselines, attitude, d_expected.

    Parameters
    ----------
    setup : BatchSetup
    sigma_roll_rad : float
        Roll measurement error used for the attitude weights (> 0).
    """

    def __init__(self, setup: BatchSetup, sigma_roll_rad: float) -> None:
        self.setup = setup
        self.solver = StructureSolver(setup.geometry, device=setup.device)
        self.state = self.solver.init(setup.B)
        self.angles = torch.zeros(setup.B, 3, dtype=torch.float64, device=setup.device)
        self.attitude = AttitudeSolver([_SIGMA_GUIDE_M] * 2, sigma_roll_rad, device=setup.device)
        self.gain = None
        self.first = True

    def step(
        self, gauge_meas_m: Tensor, guide_meas_m: Tensor, roll_meas_rad: Tensor
    ) -> tuple[Tensor, Tensor]:
        """One step of processing.

        Parameters
        ----------
        gauge_meas_m : Tensor[B, 38]
            Measured gauge lengths, m.
        guide_meas_m : Tensor[B, 2]
            Measured guide delays (delay-line metrology + white-light residual), m.
        roll_meas_rad : Tensor[B]
            Roll measurement, rad.

        Returns
        -------
        d_expected_m : Tensor[B]
            Expected science delay (R B_science)·S_catalog, m.
        closure_rms_m : Tensor[B]
            Structure closure RMS, m.
        """
        # A few iterations from the design table in the first step; one per step afterwards.
        n_iter = 3 if self.first else 1
        self.state, pos, closure = self.solver.step(self.state, gauge_meas_m, n_iter=n_iter)
        base = baselines(pos, self.setup.geometry)  # [B, 3, 3]
        s_cat = self.setup.s_cat_body
        # Attitude: Gauss-Newton in the first step, then one iteration per step with the gain
        # frozen there (the Jacobian moves by ~1e-5 relative over the arcsecond rocking, so the
        # iteration contracts by ~1e-5 and tracks the solution to ~1e-14 rad).
        att = self.attitude.solve(
            s_cat[:, 1:], base[:, 1:], guide_meas_m, roll_meas_rad,
            angles0_rad=self.angles, n_iter=n_iter, gain=self.gain,
        )  # fmt: skip
        self.angles = att.angles_rad
        if self.first:
            self.gain = self.attitude.gain(s_cat[:, 1:], base[:, 1:], self.angles)
        self.first = False
        return expected_delay(att.rotation, base[:, 0], s_cat[:, 0]), closure


def delay_table(
    setup: BatchSetup,
    d_reg_m: Tensor,
    good: Tensor,
    true_reg_mean_m: Tensor,
    n_lost: Tensor,
    guide_lost: Tensor,
    closure_max_m: Tensor,
) -> pd.DataFrame:
    """The SPEC 11 rows of a batch from its per-readout regularised delays.

    Parameters
    ----------
    setup : BatchSetup
    d_reg_m : Tensor[B, R]
        Regularised delays of the readouts (or surrogate steps), m.
    good : Tensor[B, R], bool
        Readouts that count (taken and not lost).
    true_reg_mean_m : Tensor[B]
        Mean over the same readouts of ⟨B_true⟩·(S_true − S_catalog), m (the truth of d_reg
        without errors, less B_reg·S_catalog).
    n_lost : Tensor[B]
        Science readouts flagged lock-lost.
    guide_lost : Tensor[B]
        Guide milliseconds flagged lock-lost.
    closure_max_m : Tensor[B]
        Largest structure closure RMS of the observation, m.
    """
    delay, sigma, n_good = average_readouts(d_reg_m, good)
    flags = torch.where((n_lost > 0) | (guide_lost > 0), FLAG_LOCK_LOSS, 0)
    flags = flags | torch.where(closure_max_m > setup.closure_limit, FLAG_CLOSURE, 0)
    r = setup.rows_true
    return pd.DataFrame(
        {
            "obs_id": setup.obs_ids,
            "tile_id": r["tile_id"].to_numpy(np.int64),
            "star_id": r["star_id"].to_numpy(np.int64),
            "t_mid_s": r["t_mid_s"].to_numpy(np.float64),
            "delay_m": delay.cpu().numpy(),
            "sigma_m": sigma.cpu().numpy(),
            "mag": setup.mag_sci,
            "n_readouts": n_good.cpu().numpy(),
            "flags": flags.cpu().numpy().astype(np.int64),
            "breg_x_m": setup.breg[:, 0],
            "breg_y_m": setup.breg[:, 1],
            "breg_z_m": setup.breg[:, 2],
            "n_lost_readouts": n_lost.cpu().numpy().astype(np.int64),
            "n_guide_lost_ms": guide_lost.cpu().numpy().astype(np.int64),
            "closure_max_m": closure_max_m.cpu().numpy(),
            "true_delay_m": setup.breg_dot_scat.cpu().numpy() + true_reg_mean_m.cpu().numpy(),
            "true_catalog_delay_m": setup.breg_dot_strue,
        }
    )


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
