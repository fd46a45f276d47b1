"""The surrogate's driver (SimSIMsim, model §12): the same GEN and DP at a step τ, with one PERT.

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
import time
from typing import NamedTuple

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from fastsim.law import WhiteLightLaw, load_law
from fullsim.batch import BatchResult, delay_table, prepare_batch
from fullsim.compiled import note_work
from fullsim.dp import Processing, regularised_delay
from fullsim.gen import BlockGen
from fullsim.mission.config import Config
from fullsim.whpert import (
    N_GAUGE,
    N_LINES,
    N_WALK,
    WALK_KNOT_MS,
    gauge_errors_mapped,
    gauge_metrology,
    line_metrology,
    mapped_white_factor,
)

__all__ = ["simulate_batch_fast", "fast_steps"]


def fast_steps(cfg: Config) -> tuple[int, int, int]:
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


#: Steps evaluated together (rounded to whole walk knots); 10 to 100 ran within the noise of
#: each other at batch 512 and 10 ms (benchmarks/README.md).
CHUNK_STEPS = 50


def _chunk(su, gen, proc, j0: int, z: dict, walk, white, sig_wl, scale: float, clos_max):
    """GEN, PERT and DP for the k steps from ``j0`` (normals ``z[name] [B, k, ...]``, walks
    ``walk`` from :func:`_block_walk` sliced to the chunk, ``white`` = (R of
    :func:`fullsim.whpert.mapped_white_factor`, the first step's 38 gauge normals ``[B, 38]``
    or None after the first chunk)); returns the regularised delay of every step of the chunk
    and its true value ``[B, k]``, and raises ``clos_max`` in place.

    The first step of an observation is solved from explicit gauge lengths; every later step
    takes them mapped by DP's linear map (:meth:`fullsim.dp.Processing.gauge_map`), applied to
    each part of the measurement separately and summed in one product per observation
    (:func:`_mapped_gauges`: the truth's tabulated sinusoids, the walks' knots, the
    linearisation offset), to which the white errors drawn in the map's own dimension are
    added (``z["gauge_mapped"] [B, k, r]``, r = 17): no ``[B, k, 38]`` gauge array is formed.
    """
    walk_lines, walk_knots, walk_first = walk
    k = walk_lines.shape[1]
    d_exp = torch.empty(walk_lines.shape[:2], dtype=walk_lines.dtype, device=walk_lines.device)
    g = gen(j0, k, gauges=False)
    # PERT: the delay line sits on the true delay; measured = metrology + white light.
    line_meas, roll_meas = line_metrology(
        su, g.delay_m[..., :3], g.roll_rad, walk_lines, z["line"], z["roll"], white_scale=scale
    )
    guides = line_meas[..., 1:] + sig_wl[:, None, 1:] * z["white_light"][..., 1:]
    white_factor, z_gauge0 = white
    first = 1 if proc.first else 0
    if first:
        gauge0 = gauge_metrology(
            su, gen.gauges(j0, 1)[:, 0], walk_first, z_gauge0, white_scale=scale
        )
        d_exp[:, 0], closure = proc.step(gauge0, guides[:, 0], roll_meas[:, 0])
        torch.maximum(clos_max, closure, out=clos_max)
    if k > first:
        s = slice(first, k)
        rest = _mapped_gauges(gen, proc, j0 + first, walk_knots, first)
        resid = gauge_errors_mapped(
            su, white_factor, rest, z["gauge_mapped"][:, s], white_scale=scale
        )
        # The first chunk's step slices copied (same numbers): the attitude block, compiled
        # for the later chunks' whole-chunk tensors, would otherwise compile a second version
        # for views whose strides are one step longer than their length.
        g_s, r_s = (guides[:, s].clone(), roll_meas[:, s].clone()) if first else (guides, roll_meas)
        d_exp[:, s], closure = proc.step_block(resid, g_s, r_s)
        torch.maximum(clos_max, closure.max(dim=1).values, out=clos_max)
    # ⟨d_line,meas⟩ + δd_wl − ⟨d_expected⟩ over one step, then + B_reg·S_cat.
    diff = (line_meas[..., 0] - d_exp) + sig_wl[:, None, 0] * z["white_light"][..., 0]
    dreg = regularised_delay(diff, 0.0, su.breg_dot_scat[:, None])
    return dreg, g.delay_m[..., 0] - g.delay_m[..., 3]


#: Steps whose normals are drawn together, in ms of simulated time (rounded to whole chunks):
#: each stream continues across draws, so the normals are the same for any value, and fewer
#: calls (~0.8 µs each, five streams per observation) trade against a larger block in memory.
#: But the chunks' slices of the block then have other strides, and MKL's products are not
#: layout-blind to the last bit (a whole observation drawn at once moved one closure_max_m by
#: 5e-26 m on the nominal schedule): changing it needs the model-hash test and a version bump.
DRAW_BLOCK_MS = 1000

#: Knot intervals of a chunk up to which its walks ride in the mapped product (2n more columns);
#: with more (τ ≥ 30 ms, a knot every step at τ ≥ 100 ms) they are interpolated elementwise.
KNOTS_IN_PRODUCT_MAX = 8


class _Knots(NamedTuple):
    """The mapped gauge walks of a block at its knots (:func:`_block_walk`), steps last."""

    start_t: Tensor  # [B, P, n_knots]: the knots (interval starts), mapped, m
    step_t: Tensor  # [B, P, n_knots]: the differences to the next knot, m
    q: np.ndarray  # [k]: each step's interval (on the host, for the slicing)
    q_dev: Tensor  # [k]: the same on the device
    w_dev: Tensor  # [k]: each step's weight in its interval, on the device

    def chunk(self, sl: slice) -> _Knots:
        """The steps ``sl`` of the block (the knots stay the block's)."""
        return self._replace(q=self.q[sl], q_dev=self.q_dev[sl], w_dev=self.w_dev[sl])


def _mapped_gauges(gen, proc, j0: int, knots: _Knots, first: int) -> Tensor:
    """``[B, P, k]``: the mapped gauges of the steps ``j0 …`` (the chunk's from ``first``)
    without their white errors, minus DP's linearisation offset, steps last.

    Every part is linear in something tabulated, so all are one product per observation,
    [table_t | knots − offset | knot steps] @ [ψ; one-hot; weights]: the vibration
    (:meth:`fullsim.gen.BlockGen.mapped_operands`), and the walk, whose value at a step is its
    interval's start knot plus w times the knots' difference (the mapped knots of
    :func:`_block_walk`; the offset of :meth:`fullsim.dp.Processing.mapped_offset` is taken
    off the start knots, whose weights are exactly 1).  With more than
    :data:`KNOTS_IN_PRODUCT_MAX` intervals in the chunk the walks are interpolated elementwise
    instead and the vibration's product accumulated onto them (2n columns would cost more).
    """
    kn = knots.chunk(slice(first, None))
    lo, n, k = int(kn.q[0]), int(kn.q[-1]) - int(kn.q[0]) + 1, len(kn.q)
    dev = kn.start_t.device
    start = kn.start_t[..., lo : lo + n] - proc.mapped_offset()[..., None]  # [B, P, n]
    step = kn.step_t[..., lo : lo + n]
    q = kn.q_dev - lo
    ops = gen.mapped_operands(proc.gauge_map())
    B = start.shape[0]
    # One product per observation (bmm, baddbmm), so no row depends on the batch size; the
    # selection is built on the device (no host copy, so no stream synchronisation on CUDA).
    if n <= KNOTS_IN_PRODUCT_MAX:
        cols = torch.arange(k, device=dev)
        sel = torch.zeros(2 * n, k, dtype=start.dtype, device=dev)
        sel[q, cols] = 1.0
        sel[q + n, cols] = kn.w_dev
        left, right = [start, step], [sel]
        if ops is not None:
            left.insert(0, ops[0])
            right.insert(0, ops[1][:, j0 : j0 + k])
        left_t = torch.cat(left, dim=2)  # [B, P, 2·3N + 2n]
        return torch.bmm(left_t, torch.cat(right, dim=0).expand(B, -1, -1))
    if n == k:  # a knot every step (τ ≥ 100 ms): the intervals are the steps, in order
        out = start + kn.w_dev * step
    else:
        out = start.index_select(2, q) + kn.w_dev * step.index_select(2, q)
    if ops is not None:
        out = torch.baddbmm(out, ops[0], ops[1][:, j0 : j0 + k].expand(B, -1, -1))
    return out


def _block_walk(walk, j0: int, k: int, knot: int, n_steps: int, tau: int, z_walk, gauge_map):
    """Walks at the centres of steps ``j0 … j0 + k − 1``: the bridge is advanced knot by knot
    (``z_walk[:, q]`` for the q-th knot of the block) as the step loop would, and every step
    interpolated between its two knots.

    Returns
    -------
    lines : Tensor[B, k, 3]
        The delay-line channels, m.
    knots : _Knots
        The gauge channels mapped by ``gauge_map [38, P]`` at the block's knots (interval
        starts) and their differences to the next knot, steps last, with every step's interval
        q and weight w: a walk is linear between knots, so the knots are mapped (one product
        per observation) and the steps interpolated as start[q] + w · difference[q] inside
        :func:`_mapped_gauges`'s product.
    first : Tensor[B, 38] or None
        The gauge channels at step 0 (``j0 == 0``), for the first step's explicit gauges.
    """
    values, times = [walk.next], [walk.t_next]
    for q, a in enumerate(range(0, k, knot)):
        walk.advance(min(j0 + a + knot, n_steps) * tau * 1e-3, z_walk[:, q])
        values.append(walk.next)
        times.append(walk.t_next)
    knots = torch.stack(values, dim=1)  # [B, n_knots + 1, 41]
    steps = np.arange(j0, j0 + k)
    q = (steps - j0) // knot  # each step's knot interval
    t_s = (steps + 0.5) * tau * 1e-3
    t_k = np.asarray(times)
    dev = knots.device
    w = torch.as_tensor((t_s - t_k[q]) / (t_k[q + 1] - t_k[q]), device=dev)[None, :, None]
    q_t = torch.as_tensor(q, device=dev)
    start, step = knots[:, :-1], knots[:, 1:] - knots[:, :-1]  # [B, n_knots, 41]
    ends = torch.cat([start[..., :N_GAUGE], step[..., :N_GAUGE]], dim=1)
    mapped = (ends @ gauge_map.expand(ends.shape[0], -1, -1)).transpose(1, 2)  # [B, P, 2 n]
    n_knots = start.shape[1]
    lines = start[..., N_GAUGE:].index_select(1, q_t) + w * step[..., N_GAUGE:].index_select(1, q_t)
    first = None
    if j0 == 0:
        first = start[:, 0, :N_GAUGE] + w[:, 0] * step[:, 0, :N_GAUGE]
    return lines, _Knots(mapped[..., :n_knots], mapped[..., n_knots:], q, q_t, w[0, :, 0]), first


def simulate_batch_fast(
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
    t_start = time.perf_counter()
    if law is None:
        law = load_law(cfg.fastsim.calibration_file or None)[0]
    tau, lead, integ = fast_steps(cfg)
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
    # Walk knots every ~100 ms; normals drawn for ~1 s of steps at a time (fewer calls), and
    # the steps evaluated as tensors over time in chunks small enough to stay in cache: nothing
    # in a step depends on the step before except the structure and attitude solutions'
    # starting point: Processing.step_block linearises the structure about the observation's
    # first solution and starts the attitude from the chunk's start (its notes give the
    # accuracy).
    knot = max(1, WALK_KNOT_MS // tau)
    chunk = knot * max(1, CHUNK_STEPS // knot)
    # Each stream continues across draws: the block length changes no normal (DRAW_BLOCK_MS).
    per_block = chunk * max(1, DRAW_BLOCK_MS // (chunk * tau))
    nz = su.noise
    gen = BlockGen(su.static, n_steps, su.geometry)
    # The gauges' white errors reach DP only through its map W: the first step's 38 explicit
    # normals come from the stream "gauge", every step's r mapped ones from "gauge_mapped"
    # (σ w R has the law of σ z W exactly; row 0 of the first block is drawn and not used).
    white_factor = mapped_white_factor(proc.gauge_map())[1]
    z_gauge0 = nz.draw("gauge", (N_GAUGE,))
    for j0 in range(0, n_steps, per_block):
        k = min(per_block, n_steps - j0)
        z = {
            "gauge_mapped": nz.draw("gauge_mapped", (k, white_factor.shape[0])),
            "line": nz.draw("line", (k, N_LINES)),
        }
        z["roll"] = nz.draw("roll", (k,))
        z["white_light"] = nz.draw("white_light", (k, 3))
        z_walk = nz.draw("walk", (-(-k // knot), N_WALK))
        lines, knots, first = _block_walk(
            su.walk, j0, k, knot, n_steps, tau, z_walk, proc.gauge_map()
        )
        for c0 in range(0, k, chunk):
            sl = slice(c0, min(c0 + chunk, k))
            walk = (lines[:, sl], knots.chunk(sl), first if j0 + c0 == 0 else None)
            white = (white_factor, z_gauge0 if j0 + c0 == 0 else None)
            d, t = _chunk(su, gen, proc, j0 + c0, {n: v[:, sl] for n, v in z.items()}, walk,
                          white, sig_wl, scale, clos_max)  # fmt: skip
            a = max(0, lead - j0 - c0)  # integration steps of the chunk start here
            if a < d.shape[1]:
                out = slice(j0 + c0 + a - lead, j0 + sl.stop - lead)
                dreg[:, out], true_reg[:, out] = d[:, a:], t[:, a:]
    good = torch.ones(B, integ, dtype=torch.bool, device=dev)
    zeros = torch.zeros(B, dtype=torch.int64, device=dev)
    out = delay_table(su, dreg, good, true_reg.mean(-1), zeros, zeros, clos_max)
    note_work(time.perf_counter() - t_start)  # fullsim.compiled: long-lived processes fuse
    return BatchResult(out, obs_ms=B * n_steps, extra={"tau_ms": tau})
