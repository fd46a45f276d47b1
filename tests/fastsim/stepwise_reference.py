"""The surrogate's driver as it was before its steps were evaluated in blocks (test reference).

One step at a time: GEN per step, DP's one-iteration tracking of the structure and attitude
(``Processing.step``) from the step before.  ``tests/fastsim/test_block_equivalence.py`` holds
:func:`fastsim.run.simulate_batch_fast`, whose blocks solve every step from the block's start,
against this loop: the same random numbers (the gauges' mapped white errors lifted to 38
gauges, with an independent part where the map is blind), a different algorithm for the
solutions.

The original module docstring follows.

The surrogate's driver (SimSIMsim, model §12): the same GEN and DP at a step τ, with one PERT.

In: as :func:`fullsim.run.simulate_batch` (configuration, seed, true and a-priori schedule
rows, guide magnitudes) plus the white-light law (:mod:`fastsim.law`).  Out: the same
:class:`fullsim.batch.BatchResult` with rows in the same delay-file schema.

Everything but the white-light process is fullsim's code, called unchanged: the batch set-up,
GEN (one sub-step per step, every quantity a τ average), the metrology errors (white errors
scaled by 1/√(τ / 1 ms); random walks and fixed errors unchanged), DP steps 1–4 and the
delay table.  The PERT step replaces WHITE, WHPERT's detector part and FRING: the measured
guide and science delays are the true delays plus the delay-line metrology errors plus one
white error of σ_wl(m, τ).  There are no fringes and no feed-forward loop.  The lead-in is
``instrument.lead_in_ms`` rounded up to whole steps (at least one), so the structure solution
has converged when the integration starts.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import torch

from fastsim.law import WhiteLightLaw, load_law
from fullsim.batch import BatchResult, delay_table, prepare_batch
from fullsim.dp import Processing, regularised_delay
from fullsim.gen import gen_step
from fullsim.mission.config import Config
from fullsim.whpert import N_GAUGE, N_LINES, N_WALK, WALK_KNOT_MS, mapped_white_factor, metrology

__all__ = ["simulate_batch_stepwise"]


def _fast_steps(cfg: Config) -> tuple[int, int, int]:
    """(τ ms, lead-in steps, integration steps) of the surrogate for a configuration."""
    tau = int(round(cfg.fastsim.step_ms))
    lead = max(1, -(-cfg.instrument.lead_in_ms // tau))
    integ = int(round(cfg.schedule.integration_s * 1000.0)) // tau
    if integ < 2:
        raise ValueError(
            f"fastsim.step_ms = {tau}: fewer than two steps per integration of "
            f"schedule.integration_s = {cfg.schedule.integration_s} s"
        )
    return tau, lead, integ


def simulate_batch_stepwise(
    cfg: Config,
    seed: int,
    rows_true: pd.DataFrame,
    rows_apriori: pd.DataFrame,
    guide_mag: np.ndarray,
    device: str | torch.device = "cpu",
    all_tile_starts_s: np.ndarray | None = None,
    law: WhiteLightLaw | None = None,
    field_error=None,
) -> BatchResult:
    """Run a batch of observations through the surrogate at step τ = ``fastsim.step_ms``.

    Parameters
    ----------
    cfg, seed, rows_true, rows_apriori, guide_mag, device, all_tile_starts_s
        As in :func:`fullsim.run.simulate_batch`.
    law : WhiteLightLaw, optional
        The white-light law; default: loaded from ``fastsim.calibration_file`` or the shipped
        calibration.
    field_error : callable, optional
        A user-defined field-dependent science delay-line error ``f(offset_az, offset_el) ->
        metres`` (see :func:`fullsim.batch.prepare_batch`).

    Returns
    -------
    BatchResult
        ``obs_ms`` counts observation-steps (of τ) here.
    """
    if law is None:
        law = load_law(cfg.fastsim.calibration_file or None)[0]
    tau, lead, integ = _fast_steps(cfg)
    # The span starts ``lead`` steps before the integration; the walk anchors follow it.
    cfg_run = cfg.with_overrides(instrument={"lead_in_ms": lead * tau})
    su = prepare_batch(
        cfg_run, seed, rows_true, rows_apriori, device, all_tile_starts_s,
        step_ms=float(tau), n_sub=1, noise_prefix="fast", field_error=field_error,
    )  # fmt: skip
    dev, B = su.device, su.B
    n_steps = lead + integ
    scale = 1.0 / math.sqrt(tau)
    sig_wl = su.tensor(
        np.stack(
            [
                law.sigma_m(su.mag_sci, tau),
                law.sigma_m(guide_mag[:, 0], tau),
                law.sigma_m(guide_mag[:, 1], tau),
            ],
            axis=1,
        )
    )
    proc = Processing(su, su.sig_roll * scale)
    dreg = torch.zeros(B, integ, dtype=torch.float64, device=dev)
    true_reg = torch.zeros(B, integ, dtype=torch.float64, device=dev)
    clos_max = torch.zeros(B, dtype=torch.float64, device=dev)
    # Walk knots every ~100 ms; normals drawn for ~1 s of steps at a time (fewer calls).
    knot = max(1, WALK_KNOT_MS // tau)
    per_block = knot * max(1, 1000 // (knot * tau))
    nz = su.noise
    # The block surrogate draws the gauges' white errors in DP's mapped space (w, r per step)
    # after an explicit first step.  Here they are lifted to 38 gauges with an independent
    # part in the 21 directions the map discards: z = w Qᵀ + v (I − Q Qᵀ), v ~ N(0, I₃₈) from
    # a test-only stream, so z ~ N(0, I₃₈) exactly (as before the change) and z W = w R.  The
    # explicit DP of this loop sees all 38 components, so the comparison also tests that the
    # discarded directions do not matter.
    q = mapped_white_factor(proc.gauge_map())[0]
    null = torch.eye(N_GAUGE, dtype=q.dtype, device=q.device) - q @ q.T
    z_gauge0 = nz.draw("gauge", (N_GAUGE,))
    for j0 in range(0, n_steps, per_block):
        k = min(per_block, n_steps - j0)
        z_gauge = nz.draw("gauge_mapped", (k, q.shape[1])) @ q.T
        z_gauge = z_gauge + nz.draw("gauge_null", (k, N_GAUGE)) @ null
        if j0 == 0:
            z_gauge[:, 0] = z_gauge0
        z_line = nz.draw("line", (k, N_LINES))
        z_roll = nz.draw("roll", (k,))
        z_wl = nz.draw("white_light", (k, 3))
        z_walk = nz.draw("walk", (-(-k // knot), N_WALK))
        for i in range(k):
            j = j0 + i
            if i % knot == 0:
                t_knot = min(j + knot, n_steps) * tau * 1e-3
                su.walk.advance(t_knot, z_walk[:, i // knot])
            g = gen_step(su.static, j, su.geometry)
            d_true = g.delay_m[:, 0, :3]
            # PERT: the delay line sits on the true delay; measured = metrology + white light.
            gauge_meas, line_meas, roll_meas = metrology(
                su, g.gauge_m, d_true, g.roll_rad, su.walk.at((j + 0.5) * tau * 1e-3),
                z_gauge[:, i], z_line[:, i], z_roll[:, i], white_scale=scale,
            )  # fmt: skip
            measured = line_meas + sig_wl * z_wl[:, i]
            d_exp, closure = proc.step(gauge_meas, measured[:, 1:], roll_meas)
            clos_max = torch.maximum(clos_max, closure)
            if j >= lead:
                # ⟨d_line,meas⟩ + δd_wl − ⟨d_expected⟩ over one step, then + B_reg·S_cat.
                diff = (line_meas[:, 0] - d_exp) + sig_wl[:, 0] * z_wl[:, i, 0]
                dreg[:, j - lead] = regularised_delay(diff, 0.0, su.breg_dot_scat)
                true_reg[:, j - lead] = g.delay_m[:, 0, 0] - g.delay_m[:, 0, 3]
    good = torch.ones(B, integ, dtype=torch.bool, device=dev)
    zeros = torch.zeros(B, dtype=torch.int64, device=dev)
    out = delay_table(su, dreg, good, true_reg.mean(-1), zeros, zeros, clos_max)
    return BatchResult(out, obs_ms=B * n_steps, extra={"tau_ms": tau})
