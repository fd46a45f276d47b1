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

from fastsim.run import _block_walk, _mapped_gauges, fast_steps
from fullsim.batch import prepare_batch
from fullsim.dp import Processing
from fullsim.gen import BlockGen
from fullsim.whpert import N_GAUGE, N_WALK, WALK_KNOT_MS, gauge_metrology

SEED = 5
TAU_MS = 10
ATOL_M = 5e-14


@pytest.fixture(scope="module")
def chunk_parts(config_test_scale, schedule_test_scale):
    cfg = config_test_scale.with_overrides(fastsim={"step_ms": float(TAU_MS)})
    rt = schedule_test_scale.obs_true.iloc[:6].reset_index(drop=True)
    ra = schedule_test_scale.obs_apriori.iloc[:6].reset_index(drop=True)
    tau, lead, integ = fast_steps(cfg)
    cfg_run = cfg.with_overrides(instrument={"lead_in_ms": lead * tau})
    su = prepare_batch(cfg_run, SEED, rt, ra, step_ms=float(tau), n_sub=1, noise_prefix="fast")
    n_steps = lead + integ
    gen = BlockGen(su.static, n_steps, su.geometry)
    proc = Processing(su, su.sig_roll)
    gauge_map = proc.gauge_map()
    knot = WALK_KNOT_MS // tau
    k = 100  # one block: ten knots
    rng = torch.Generator().manual_seed(9)
    z_walk = torch.randn(su.B, k // knot, N_WALK, dtype=torch.float64, generator=rng)
    ref_walk = copy.deepcopy(su.walk)
    _, knots, first = _block_walk(su.walk, 0, k, knot, n_steps, tau, z_walk, gauge_map)
    # The first step through DP's explicit path fixes the linearisation point.
    z0 = torch.zeros(su.B, N_GAUGE, dtype=torch.float64)
    gauge0 = gauge_metrology(su, gen(0, 1).gauge_m[:, 0], first, z0, white_scale=0.0)
    zeros = torch.zeros(su.B, dtype=torch.float64)
    proc.step(gauge0, torch.zeros(su.B, 2, dtype=torch.float64), zeros)
    # The reference walk, step by step inside each knot window.
    walk_ref = []
    for q in range(k // knot):
        ref_walk.advance(min((q + 1) * knot, n_steps) * tau * 1e-3, z_walk[:, q])
        t_s = (torch.arange(q * knot, (q + 1) * knot, dtype=torch.float64) + 0.5) * tau * 1e-3
        walk_ref.append(ref_walk.at_many(t_s)[..., :N_GAUGE])
    walk_ref = torch.cat(walk_ref, dim=1)  # [B, k, 38]
    return su, gen, proc, knots, walk_ref, gauge_map


@pytest.mark.parametrize(("c0", "first"), [(0, 1), (50, 0), (30, 0)])
def test_one_product_equals_the_explicit_gauges_mapped(chunk_parts, c0, first):
    """A chunk of 20 or 50 steps from step ``c0`` of the block (``first``: the observation's
    first step is solved explicitly and left out), against the explicit reference."""
    su, gen, proc, knots, walk_ref, gauge_map = chunk_parts
    n = 50 if c0 != 30 else 20
    sl = slice(c0, c0 + n)
    got = _mapped_gauges(gen, proc, c0 + first, (*knots[:2], knots[2][sl], knots[3][sl]), first)
    steps = slice(c0 + first, c0 + n)
    lengths = gen(0, 100).gauge_m[:, steps] - su.static.gauge0_m  # [B, k, 38], explicit
    offset = (proc.solver.lengths(proc.state.positions_m) - su.static.gauge0_m) @ gauge_map
    ref = (lengths + walk_ref[:, steps]) @ gauge_map - offset[:, None]
    assert got.shape == (su.B, gauge_map.shape[1], n - first)
    ref_t = ref.transpose(1, 2)
    assert float(ref_t.abs().max()) > 1e-10  # nanometres of vibration and walk
    np.testing.assert_allclose(got, ref_t, rtol=0, atol=ATOL_M)
    # Each part matters: without the walks or the offset the product is far off.
    assert float((ref_t - (lengths @ gauge_map).transpose(1, 2)).abs().max()) > 1e3 * ATOL_M


def test_a_still_structure_maps_the_walks_alone(chunk_parts):
    """With no vibration (no tabulated sinusoids) the product holds the walks and offset only."""
    su, gen, proc, knots, walk_ref, gauge_map = chunk_parts
    still = copy.copy(gen)
    still.vibrating = False
    got = _mapped_gauges(still, proc, 50, (*knots[:2], knots[2][50:], knots[3][50:]), 0)
    offset = (proc.solver.lengths(proc.state.positions_m) - su.static.gauge0_m) @ gauge_map
    ref = (walk_ref[:, 50:] @ gauge_map - offset[:, None]).transpose(1, 2)
    np.testing.assert_allclose(got, ref, rtol=0, atol=ATOL_M)
