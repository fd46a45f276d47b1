"""The surrogate's block evaluation against the step-by-step loop it replaced (model §12).

Both draw the same random numbers in the same order; they differ in how DP's structure and
attitude solutions are reached: the reference tracks them with one Gauss–Newton iteration per
step from the step before, the blocks solve each step with two iterations as one linear map about
the observation's first structure solution (the attitude from the block's start).
The reference's tracking lags the exact solution by ~1e-13 m (its iteration contracts by ~1e-4
against nanometre moves per step), so the two must agree to well below a picometre per
observation, four orders below the per-observation noise (~0.3 nm), with everything else equal.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from fastsim.run import simulate_batch_fast
from tests.fastsim.stepwise_reference import simulate_batch_stepwise


def _rows(sched, obs_ids):
    rt = sched.obs_true.iloc[obs_ids].reset_index(drop=True)
    ra = sched.obs_apriori.iloc[obs_ids].reset_index(drop=True)
    mags = sched.catalog_true["mag"].to_numpy()
    gm = mags[np.stack([rt["guide_a_id"].to_numpy(), rt["guide_b_id"].to_numpy()], 1)]
    return rt, ra, gm


@pytest.mark.parametrize("tau_ms", [10, 100])
def test_blocks_equal_the_stepwise_loop(config_test_scale, schedule_test_scale, tau_ms):
    cfg = config_test_scale.with_overrides(fastsim={"step_ms": float(tau_ms)})
    obs = np.r_[0:12, 4000:4006]  # two tiles' worth early on, a few later in the mission
    rt, ra, gm = _rows(schedule_test_scale, obs)
    with torch.no_grad():
        new = simulate_batch_fast(cfg, 7, rt, ra, gm).delays
        ref = simulate_batch_stepwise(cfg, 7, rt, ra, gm).delays
    diff = np.abs(new["delay_m"].to_numpy() - ref["delay_m"].to_numpy())
    print(f"tau {tau_ms} ms: max |delay difference| {diff.max():.2e} m, max |sigma difference| "
          f"{np.abs(new['sigma_m'] - ref['sigma_m']).max():.2e} m")  # fmt: skip
    assert diff.max() < 1e-13, diff.max()
    # σ is the scatter of ~300–3000 readouts of ~10 nm each: per-readout differences of
    # ~1e-13 m move it by ~1e-15 m.
    np.testing.assert_allclose(new["sigma_m"], ref["sigma_m"], rtol=0, atol=1e-14)
    np.testing.assert_allclose(new["closure_max_m"], ref["closure_max_m"], rtol=1e-6, atol=1e-15)
    same = [c for c in new.columns if c not in ("delay_m", "sigma_m", "closure_max_m")]
    pd.testing.assert_frame_equal(new[same], ref[same])


@pytest.mark.parametrize("tau_ms", [10, 100])
def test_batch_size_does_not_change_a_bit(config_test_scale, schedule_test_scale, tau_ms):
    """Each observation's delays are the same bits alone or in a batch (resumes and any
    --batch give identical files); at 10 ms the walks ride in the mapped product, at 100 ms
    they are interpolated elementwise (fastsim.run.KNOTS_IN_PRODUCT_MAX)."""
    cfg = config_test_scale.with_overrides(
        fastsim={"step_ms": float(tau_ms)}, schedule={"integration_s": 3.0}
    )
    rt, ra, gm = _rows(schedule_test_scale, np.arange(18))
    with torch.no_grad():
        big = simulate_batch_fast(cfg, 7, rt, ra, gm).delays
        for k in (0, 5, 17):
            one = simulate_batch_fast(
                cfg, 7, rt.iloc[k : k + 1], ra.iloc[k : k + 1], gm[k : k + 1]
            ).delays
            for col in ("delay_m", "sigma_m", "true_delay_m", "closure_max_m"):
                assert one[col].to_numpy()[0] == big[col].to_numpy()[k], (k, col)


@pytest.mark.gpu
def test_cpu_and_cuda_agree(config_test_scale, schedule_test_scale):
    """The surrogate on CUDA: the same random numbers (drawn on the CPU), the same delays to
    rounding (different libm and BLAS: 1e-13 m, four orders below the noise)."""
    cfg = config_test_scale.with_overrides(
        fastsim={"step_ms": 10.0}, schedule={"integration_s": 3.0}
    )
    rt, ra, gm = _rows(schedule_test_scale, np.arange(8))
    with torch.no_grad():
        cpu = simulate_batch_fast(cfg, 7, rt, ra, gm).delays
        gpu = simulate_batch_fast(cfg, 7, rt, ra, gm, device="cuda").delays
    np.testing.assert_allclose(gpu["delay_m"], cpu["delay_m"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(gpu["sigma_m"], cpu["sigma_m"], rtol=1e-9, atol=0)
    # The closure sees the mapped white errors in the map's coordinates: the same on both
    # devices only because the map's residual basis is canonical (fullsim.dp._canonical_basis).
    np.testing.assert_allclose(gpu["closure_max_m"], cpu["closure_max_m"], rtol=1e-9, atol=0)
