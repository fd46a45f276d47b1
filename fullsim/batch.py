"""What both fidelities share around the stages: the batch set-up and the delay table.

In: the resolved configuration, a seed and rows of the true and a-priori schedule tables (one per
observation of the batch).  Out: a :class:`BatchSetup` (the static truth of GEN, the catalog
directions processing uses, the fixed errors and the random-walk bridge of WHPERT, the keyed
noise streams) and, at the end of a batch, the delay-file rows (model §11,
docs/schemas.md) as a :class:`BatchResult`.

The 1 kHz loop (:mod:`fullsim.run`) and the surrogate (:mod:`fastsim.run`) both build their
batch with :func:`prepare_batch` and report it with :func:`delay_table`; neither knows the
other.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from fullsim.dp import average_readouts
from fullsim.gen import (
    GenStatic,
    gauge_linearisation,
    vibration_interval_factor,
    vibration_mean_factor,
)
from fullsim.mission.config import Config
from fullsim.mission.delayfile import FLAG_CLOSURE, FLAG_LOCK_LOSS
from fullsim.mission.sky import ARCSEC_RAD
from fullsim.mission.spacecraft import (
    DESIGNS,
    Geometry,
    as_built_positions_m,
    vibration_frequencies_hz,
    vibration_phases_rad,
)
from fullsim.whpert import (
    N_GAUGE,
    N_LINES,
    ObsNoise,
    WalkBridge,
    delay_line_zero_points_m,
    field_error_m,
    uncalibrated_error_m,
    walk_anchors,
)

__all__ = ["BatchSetup", "BatchResult", "prepare_batch", "delay_table"]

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
    field_error: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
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
    field_error : callable, optional
        A user-defined field-dependent calibration error of the science delay line:
        ``field_error(offset_az, offset_el) -> metres`` of the normalised body-frame offsets
        (arrays ``[B]``, |offset| ≤ 1 inside the FoR).  Added to the configured uncalibrated
        error (model §15.1), like it fixed for the observation.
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
    static = _gen_static(cfg, seed, rows_true, s_true_body, geometry, step_ms, n_sub, T)

    zero = T(delay_line_zero_points_m(seed, e.delay_line_zero_sigma_m))
    uncal = T(
        uncalibrated_error_m(
            cfg, seed, rows_true["offset_az"].to_numpy(), rows_true["offset_el"].to_numpy()
        )
    )
    line_offset = zero[None, :].expand(B, 3).clone()
    line_offset[:, 0] += uncal
    if field_error is not None:
        line_offset[:, 0] += T(
            field_error_m(
                field_error, rows_true["offset_az"].to_numpy(), rows_true["offset_el"].to_numpy()
            )
        )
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


def _gen_static(cfg, seed, rows_true, s_true_body, geometry, step_ms, n_sub, T) -> GenStatic:
    """GEN's static truth of a batch: geometry, motions and the gauges' linearisation."""
    e, ins, sc = cfg.errors, cfg.instrument, cfg.spacecraft
    lead_ms = ins.lead_in_ms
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
    return GenStatic(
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


def delay_table(
    setup: BatchSetup,
    d_reg_m: Tensor,
    good: Tensor,
    true_reg_mean_m: Tensor,
    n_lost: Tensor,
    guide_lost: Tensor,
    closure_max_m: Tensor,
) -> pd.DataFrame:
    """The model §11 rows of a batch from its per-readout regularised delays.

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
