"""The surrogate's mapped gauges as one product per chunk (model §12, 2026.12.7).

:func:`fastsim.run._mapped_gauges` sums the vibration, the walks and DP's linearisation
offset under DP's linear map W in one batched product, [table | knots − offset | knot
differences] @ [ψ; one-hot; weights].  Reference: the same quantity built the long way round,
from explicit 38 gauge lengths — GEN's unmapped lengths (:meth:`fullsim.gen.BlockGen.__call__`,
the addmm of the still lengths and the displacements), minus the still lengths, plus the
gauge walks evaluated step by step by :meth:`fullsim.whpert.WalkBridge.at_many` on a copy of
the bridge advanced knot by knot with the same normals — mapped by W, minus W applied to the
first step's solution's lengths.

Tolerance: the reference differences ~10 m lengths (rounding ~2 × 10⁻¹⁵ m per gauge, times
W's entries of order 1 over 38 gauges: ~10⁻¹⁴ m); the mapped values are nanometres, five
orders above it (checked, so the comparison is not of zeros).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from fastsim.run import KNOTS_IN_PRODUCT_MAX, _block_walk, _mapped_gauges, fast_steps
from fullsim.batch import prepare_batch
from fullsim.dp import Processing
from fullsim.gen import BlockGen
from fullsim.whpert import N_GAUGE, N_WALK, WALK_KNOT_MS, gauge_metrology

SEED = 5
TAU_MS = 10
ATOL_M = 5e-14


def _parts(cfg, sched, tau_ms: int, integration_s: float, j0: int, k: int):
    """The batch, GEN, DP after its explicit first step, the block ``j0 … j0 + k − 1``'s mapped
    knots (:func:`_block_walk`, after the blocks before it advanced the bridge) and the
    reference walks ``[B, k, 38]`` of that block, step by step on a copy of the bridge."""
    cfg = cfg.with_overrides(
        fastsim={"step_ms": float(tau_ms)}, schedule={"integration_s": integration_s}
    )
    rt = sched.obs_true.iloc[:6].reset_index(drop=True)
    ra = sched.obs_apriori.iloc[:6].reset_index(drop=True)
    tau, lead, integ = fast_steps(cfg)
    cfg_run = cfg.with_overrides(instrument={"lead_in_ms": lead * tau})
    su = prepare_batch(cfg_run, SEED, rt, ra, step_ms=float(tau), n_sub=1, noise_prefix="fast")
    n_steps = lead + integ
    assert j0 + k <= n_steps
    gen = BlockGen(su.static, n_steps, su.geometry)
    proc = Processing(su, su.sig_roll)
    gauge_map = proc.gauge_map()
    knot = max(1, WALK_KNOT_MS // tau)
    rng = torch.Generator().manual_seed(9)

    def z_for(n):
        return torch.randn(su.B, -(-n // knot), N_WALK, dtype=torch.float64, generator=rng)

    first = None
    if j0 > 0:  # the blocks before: they advance the bridge and give the first step's walk
        _, _, first = _block_walk(su.walk, 0, j0, knot, n_steps, tau, z_for(j0), gauge_map)
    ref_walk = copy.deepcopy(su.walk)
    z_walk = z_for(k)
    _, knots, first_here = _block_walk(su.walk, j0, k, knot, n_steps, tau, z_walk, gauge_map)
    first = first_here if j0 == 0 else first
    # The first step through DP's explicit path fixes the linearisation point.
    z0 = torch.zeros(su.B, N_GAUGE, dtype=torch.float64)
    gauge0 = gauge_metrology(su, gen(0, 1).gauge_m[:, 0], first, z0, white_scale=0.0)
    zeros = torch.zeros(su.B, dtype=torch.float64)
    proc.step(gauge0, torch.zeros(su.B, 2, dtype=torch.float64), zeros)
    # The reference walk, step by step inside each knot window (the last one may be short).
    walk_ref = []
    for q in range(-(-k // knot)):
        a, b = j0 + q * knot, min(j0 + (q + 1) * knot, n_steps)
        ref_walk.advance(b * tau * 1e-3, z_walk[:, q])
        t_s = (torch.arange(a, min(b, j0 + k), dtype=torch.float64) + 0.5) * tau * 1e-3
        walk_ref.append(ref_walk.at_many(t_s)[..., :N_GAUGE])
    return su, gen, proc, knots, torch.cat(walk_ref, dim=1), gauge_map


@pytest.fixture(scope="module")
def chunk_parts(config_test_scale, schedule_test_scale):
    return _parts(config_test_scale, schedule_test_scale, TAU_MS, 30.0, 0, 100)


def _reference(su, gen, proc, walk_ref, gauge_map, j0, steps):
    """(ℓ − ℓ_still + walk) W − W (ℓ(x_ref) − ℓ_still) for the block's ``steps``, ``[B, P, k]``."""
    lengths = gen(j0, walk_ref.shape[1]).gauge_m[:, steps] - su.static.gauge0_m  # explicit
    offset = (proc.solver.lengths(proc.state.positions_m) - su.static.gauge0_m) @ gauge_map
    return ((lengths + walk_ref[:, steps]) @ gauge_map - offset[:, None]).transpose(1, 2)


def _check(got, ref, parts_off):
    assert got.shape == ref.shape
    assert float(ref.abs().max()) > 1e-10  # nanometres of vibration and walk
    np.testing.assert_allclose(got, ref, rtol=0, atol=ATOL_M)
    # Each part matters: the reference without any one of them is off by 100 tolerances or
    # more (the walks of a 2 s span's first steps are the smallest part, ~1e-11 m).
    for other in parts_off:
        assert float((ref - other).abs().max()) > 100 * ATOL_M


def _without_parts(su, gen, proc, walk_ref, gauge_map, j0, steps):
    """The reference without the walks, without the vibration, without the offset."""
    still = copy.copy(gen)
    still.vibrating = False
    no_walk = _reference(su, gen, proc, torch.zeros_like(walk_ref), gauge_map, j0, steps)
    no_vib = _reference(su, still, proc, walk_ref, gauge_map, j0, steps)
    offset = (proc.solver.lengths(proc.state.positions_m) - su.static.gauge0_m) @ gauge_map
    no_offset = _reference(su, gen, proc, walk_ref, gauge_map, j0, steps) + offset[..., None]
    return no_walk, no_vib, no_offset


@pytest.mark.parametrize(("c0", "first"), [(0, 1), (50, 0), (30, 0)])
def test_one_product_equals_the_explicit_gauges_mapped(chunk_parts, c0, first):
    """A chunk of 20 or 50 steps from step ``c0`` of the first block (``first``: the
    observation's first step is solved explicitly and left out), against the explicit
    reference."""
    su, gen, proc, knots, walk_ref, gauge_map = chunk_parts
    n = 50 if c0 != 30 else 20
    got = _mapped_gauges(gen, proc, c0 + first, knots.chunk(slice(c0, c0 + n)), first)
    steps = slice(c0 + first, c0 + n)
    ref = _reference(su, gen, proc, walk_ref, gauge_map, 0, steps)
    _check(got, ref, _without_parts(su, gen, proc, walk_ref, gauge_map, 0, steps))


@pytest.mark.parametrize(
    ("tau_ms", "j0", "k", "c0", "n"),
    [
        (10, 100, 100, 50, 50),  # a later block: its sinusoids by absolute step
        (10, 200, 5, 0, 5),  # the span's last, partial block (a short last knot interval)
        (100, 0, 21, 1, 20),  # a knot every step: the walks interpolated elementwise
    ],
)
def test_later_blocks_the_span_end_and_a_knot_every_step(
    config_test_scale, schedule_test_scale, tau_ms, j0, k, c0, n
):
    """Blocks of a 2 s span (205 steps at 10 ms, 21 at 100 ms) other than the first one's start,
    against the same explicit reference."""
    parts = _parts(config_test_scale, schedule_test_scale, tau_ms, 2.0, j0, k)
    su, gen, proc, knots, walk_ref, gauge_map = parts
    if tau_ms == 100:
        assert len(np.unique(knots.q[c0 : c0 + n])) > KNOTS_IN_PRODUCT_MAX  # the other path
    got = _mapped_gauges(gen, proc, j0 + c0, knots.chunk(slice(c0, c0 + n)), 0)
    steps = slice(c0, c0 + n)
    ref = _reference(su, gen, proc, walk_ref, gauge_map, j0, steps)
    _check(got, ref, _without_parts(su, gen, proc, walk_ref, gauge_map, j0, steps))


def test_a_still_structure_maps_the_walks_alone(chunk_parts):
    """With no vibration (no tabulated sinusoids) the product holds the walks and offset only."""
    su, gen, proc, knots, walk_ref, gauge_map = chunk_parts
    still = copy.copy(gen)
    still.vibrating = False
    got = _mapped_gauges(still, proc, 50, knots.chunk(slice(50, None)), 0)
    ref = _reference(su, still, proc, walk_ref, gauge_map, 0, slice(50, None))
    np.testing.assert_allclose(got, ref, rtol=0, atol=ATOL_M)
