"""The fused (torch.compile) kernels give the eager kernels' bits (fullsim.compiled).

Inductor compiles without contraction into fused multiply-adds and without reassociation, so
each fused chain must round exactly as the eager operations do: these tests hold that bit for
bit on the fused functions themselves (several batch sizes and chunk lengths, so the vector
loops' tails fall in different places) and on whole surrogate batches, and check the switch
and the eager fallback.  Compiling takes tens of seconds the first time on a machine.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

import fullsim.compiled as compiled
from fastsim.run import simulate_batch_fast
from fullsim.dp import _attitude_block, _attitude_block_series, _cos_sin_series
from fullsim.gen import _vibrating_truth, _vibrating_truth_fused
from fullsim.run import simulate_batch
from tests.fastsim.test_block_equivalence import _rows


def _attitude_inputs(B: int, k: int, seed: int):
    g = torch.Generator().manual_seed(seed)

    def rn(*shape, scale=1.0):
        return torch.randn(*shape, dtype=torch.float64, generator=g) * scale

    s_cat = rn(B, 3, 3)
    s_cat = s_cat / s_cat.norm(dim=-1, keepdim=True)
    return (
        rn(B, 3, 3, scale=5.0),  # baselines, m
        rn(B, 3, 3, k, scale=1e-9),  # their moves, m
        s_cat,
        rn(B, k, 2, scale=1e-6),  # guide delays, m
        rn(B, k, scale=1e-6),  # roll, rad
        rn(B, 3, scale=1e-6),  # attitude, rad
        rn(B, 3, 2, scale=1e-9),  # gains: rad per m of guide residual (~m here)
        rn(B, 3, scale=0.5),  # and per rad of roll
        2,
    )


def _vibration_inputs(B: int, k: int, seed: int):
    g = torch.Generator().manual_seed(seed)

    def rn(*shape, scale=1.0):
        return torch.randn(*shape, dtype=torch.float64, generator=g) * scale

    psi = rn(6, 3, k, scale=3.0)
    return (
        rn(B, 6, 3, 1, scale=1e-9),
        rn(B, 6, 3, 1, scale=1e-9),
        torch.cos(psi),
        torch.sin(psi),
        rn(B, 3, 3, scale=5.0),
        *(rn(B, 4, 1) for _ in range(3)),
        *(rn(B, k, scale=1e-5) for _ in range(3)),
        torch.tensor([0, 1, 2, 0]),
    )


@pytest.mark.parametrize(("B", "k"), [(3, 5), (130, 50), (37, 49)])
def test_fused_kernels_give_the_eager_bits(B, k):
    args = _attitude_inputs(B, k, seed=B + k)
    d_ref, ang_ref = _attitude_block(_cos_sin_series, *args)
    d_new, ang_new, a_max = _attitude_block_series(*args)
    assert torch.equal(d_new, d_ref) and torch.equal(ang_new, ang_ref)
    # The largest angle the series met: the start attitude or an iterate, all ~1e-6 rad.
    assert 0.0 < float(a_max) < 1e-3
    assert float(a_max) >= float(args[5].abs().max())
    v_args = _vibration_inputs(B, k, seed=2 * B + k)
    assert torch.equal(_vibrating_truth_fused(*v_args), _vibrating_truth(*v_args))
    assert not compiled._failed  # the fused kernels ran, not the fallback


@pytest.mark.parametrize("tau_ms", [10, 100])
def test_a_fused_surrogate_batch_gives_the_eager_bits(
    config_test_scale, schedule_test_scale, tau_ms, monkeypatch
):
    cfg = config_test_scale.with_overrides(
        fastsim={"step_ms": float(tau_ms)}, schedule={"integration_s": 3.0}
    )
    rt, ra, gm = _rows(schedule_test_scale, np.r_[0:14, 4000:4005])
    out = {}
    for mode in ("0", "1"):
        monkeypatch.setenv("SIMSIM_COMPILE", mode)
        with torch.no_grad():
            out[mode] = simulate_batch_fast(cfg, 3, rt, ra, gm).delays
    assert not compiled._failed  # the fused kernels ran, not the fallback
    pd.testing.assert_frame_equal(out["1"], out["0"], check_exact=True)


def test_a_fused_full_simulator_batch_gives_the_eager_bits(
    config_test_scale, schedule_test_scale, monkeypatch
):
    """StepGen's truth, fused, in the 1 kHz loop (feed-forward included): the same delays."""
    cfg = config_test_scale.with_overrides(schedule={"integration_s": 0.2})
    rt, ra, gm = _rows(schedule_test_scale, np.r_[0:5, 4000:4003])
    out = {}
    for mode in ("0", "1"):
        monkeypatch.setenv("SIMSIM_COMPILE", mode)
        with torch.no_grad():
            out[mode] = simulate_batch(cfg, 3, rt, ra, gm).delays
    assert not compiled._failed
    pd.testing.assert_frame_equal(out["1"], out["0"], check_exact=True)


def test_the_default_waits_for_a_long_lived_process(monkeypatch):
    monkeypatch.delenv("SIMSIM_COMPILE", raising=False)
    monkeypatch.setattr(compiled, "_work_s", 0.0)
    big, small = torch.zeros(compiled.COMPILE_MIN_BATCH), torch.zeros(3)
    assert not compiled.fused_enabled(big)
    compiled.note_work(0.5 * compiled.COMPILE_AFTER_S)
    assert not compiled.fused_enabled(big)
    compiled.note_work(0.5 * compiled.COMPILE_AFTER_S)
    assert compiled.fused_enabled(big) and not compiled.fused_enabled(small)
    monkeypatch.setenv("SIMSIM_COMPILE", "0")
    assert not compiled.fused_enabled(big)
    monkeypatch.setenv("SIMSIM_COMPILE", "1")
    assert compiled.fused_enabled(small)
    monkeypatch.setenv("SIMSIM_COMPILE", "yes")
    with pytest.raises(ValueError, match="SIMSIM_COMPILE.*0, 1 or auto"):
        compiled.fused_enabled(big)


def test_a_failed_compilation_falls_back_to_eager(monkeypatch, caplog):
    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(compiled, "_failed", False)
    monkeypatch.setattr(compiled.torch, "compile", lambda fn, **kw: broken)
    f = compiled.fused(lambda x: 2.0 * x + 1.0)
    x = torch.arange(5, dtype=torch.float64)
    with caplog.at_level("WARNING", logger="fullsim.compiled"):
        assert torch.equal(f(x), 2.0 * x + 1.0)
    assert "no C++ compiler" in caplog.text
    assert compiled._failed and not compiled.fused_enabled(torch.zeros(1000))


def test_a_compilation_that_changes_a_bit_is_not_used(monkeypatch, caplog):
    """A compiler that rounds differently (one ulp here) is caught by the first call's check."""
    monkeypatch.setattr(compiled, "_failed", False)

    def off_by_an_ulp(fn, **kwargs):
        return lambda x: torch.nextafter(fn(x), torch.tensor(np.inf, dtype=torch.float64))

    monkeypatch.setattr(compiled.torch, "compile", off_by_an_ulp)
    f = compiled.fused(lambda x: 2.0 * x + 1.0)
    x = torch.arange(5, dtype=torch.float64)
    with caplog.at_level("WARNING", logger="fullsim.compiled"):
        assert torch.equal(f(x), 2.0 * x + 1.0)
    assert "does not give the eager bits" in caplog.text
    assert compiled._failed and torch.equal(f(x + 1.0), 2.0 * (x + 1.0) + 1.0)
