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
from fullsim.dp import (
    _SERIES_MAX_RAD,
    _attitude,
    _attitude_block,
    _attitude_block_series,
    _cos_sin,
    _cos_sin_series,
)
from fullsim.fring import _per_bin, _per_bin_fused
from fullsim.gen import _vibrating_truth, _vibrating_truth_fused
from fullsim.run import simulate_batch
from fullsim.white import _expansion, _first_guess, _first_guess_fused, poisson_from_normal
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
    assert compiled._same_bits((d_new, ang_new), (d_ref, ang_ref))
    # The largest angle the series met: that of every cos_sin call, iterates included.
    met = []

    def recorder(xs):
        met.extend(float(x.abs().max()) for x in xs)
        return _cos_sin_series(xs)

    _attitude_block(recorder, *args)
    assert float(a_max) == max(met) and 0.0 < float(a_max) < _SERIES_MAX_RAD
    v_args = _vibration_inputs(B, k, seed=2 * B + k)
    assert compiled._same_bits(_vibrating_truth_fused(*v_args), _vibrating_truth(*v_args))
    assert not compiled._failed  # the fused kernels ran, not the fallback


@pytest.mark.parametrize("shape", [(3,), (130, 4, 8), (37, 4, 7)])
def test_the_fused_poisson_first_guess_gives_the_eager_bits(shape):
    """The expansion of fullsim.white.poisson_from_normal and the cells it cannot decide:
    dark and bright fringe cells, μ = 0 (NaN, so unsure) and far tails, on three shapes."""
    rng = np.random.default_rng(int(np.prod(shape)))
    mean = np.where(
        rng.random(shape) < 0.3, rng.uniform(0.0, 3.0, shape), rng.uniform(20, 40, shape)
    )
    mean.flat[0] = 0.0
    z = 3.0 * rng.standard_normal(shape)
    k, unsure = _first_guess_fused(torch.from_numpy(mean), torch.from_numpy(z))
    k_ref, unsure_ref = _first_guess(torch.from_numpy(mean), torch.from_numpy(z))
    assert unsure_ref.dtype == torch.bool and unsure.dtype == torch.float64
    assert compiled._same_bits((k, unsure), (k_ref, unsure_ref.to(torch.float64)))
    assert bool(unsure_ref.flatten()[0]) and (shape == (3,) or not bool(unsure_ref.all()))
    assert not compiled._failed  # the fused kernel ran, not the fallback


def test_the_fused_poisson_expansion_rounds_as_eager():
    """The expansion itself (x and the margin, before floor and the comparison absorb a last
    bit): eager torch.addcmul is a fused multiply-add and a compiled loop is not, so an
    expansion written with it differs on about a quarter of the cells; as products and sums
    it must not differ on any."""
    rng = np.random.default_rng(5)
    n = 200_000
    mean = torch.from_numpy(
        np.where(rng.random(n) < 0.3, rng.uniform(0, 3, n), rng.uniform(20, 40, n))
    )
    z = torch.from_numpy(3.0 * rng.standard_normal(n))
    fused_expansion = compiled.fused(_expansion)
    assert compiled._same_bits(fused_expansion(mean, z), _expansion(mean, z))
    assert not compiled._failed


def test_the_default_mode_takes_a_0d_poisson_mean(monkeypatch):
    """A 0-d mean is a batch of one: the default (auto) mode runs it eagerly, not an
    IndexError from the batch-size rule."""
    monkeypatch.delenv("SIMSIM_COMPILE", raising=False)
    k = poisson_from_normal(torch.tensor(30.0, dtype=torch.float64), torch.tensor(0.3))
    assert k.ndim == 0 and float(k) == 31.0  # Poisson(30) quantile at Φ(0.3) = 0.618: 31


@pytest.mark.parametrize(
    ("B", "photon", "bias", "per_row"),
    [(3, True, True, False), (130, True, True, True), (37, False, False, False)],
)
def test_the_fused_fringe_fit_gives_the_eager_bits(B, photon, bias, per_row):
    """The elementwise part of fullsim.fring.estimate_fringes (covariances, bias corrections,
    χ² weights) on fit components of a faint and a bright fringe, with and without photon
    noise and bias correction, one readout variance or one per row."""
    g = torch.Generator().manual_seed(B)
    nb = 4
    out = torch.randn(B, 9 * nb, dtype=torch.float64, generator=g) * 20.0
    out[:, :nb] = out[:, :nb].abs() + 5.0  # the mean counts a
    out[:, 3 * nb :] = out[:, 3 * nb :].abs()  # the photon covariances
    R = torch.full((B, 1), 9.0, dtype=torch.float64) if per_row else torch.tensor(9.0)
    b, c = out[:, nb : 2 * nb], out[:, 2 * nb : 3 * nb]
    args = (out, R.double(), torch.rand(6 * nb, dtype=torch.float64, generator=g),
            torch.atan2(-c, b), b * b, c * c, b * b + c * c, torch.sqrt(b * b + c * c), nb,
            photon, bias, 1e-6)  # fmt: skip
    assert compiled._same_bits(_per_bin_fused(*args), _per_bin(*args))
    assert not compiled._failed  # the fused kernel ran, not the fallback


@pytest.mark.parametrize("case", ["series", "start beyond", "iterate beyond"])
def test_the_attitude_falls_back_where_the_series_would_not_hold(case, monkeypatch):
    """Angles at or past the series' bound (1e-3 rad): the fused path must give way to the
    eager one, which takes exact cosines there, whether the start or only an iterate is out."""
    args = list(_attitude_inputs(64, 20, seed=11))
    if case == "start beyond":
        args[5] = args[5] + 2e-3  # the block's starting attitude
    elif case == "iterate beyond":
        args[4] = args[4] + 4e-3  # a roll measurement that the first iteration pulls towards
    ref = _attitude_block(_cos_sin, *args)
    a_max = float(_attitude_block_series(*args)[2])
    assert (a_max < _SERIES_MAX_RAD) == (case == "series")
    if case == "iterate beyond":
        assert float(args[5].abs().max()) < _SERIES_MAX_RAD  # only an iterate is out
        # the series would not give the exact result here (so the fallback is needed)
        assert not compiled._same_bits(_attitude_block(_cos_sin_series, *args), ref)
    monkeypatch.setenv("SIMSIM_COMPILE", "1")
    assert compiled._same_bits(_attitude(*args), ref)
    assert not compiled._failed


def _assert_fused_equals_eager(monkeypatch, simulate) -> None:
    """``simulate()``'s delay table eager and fused: the same bits, and the fused path ran."""
    out = {}
    for mode in ("0", "1"):
        monkeypatch.setenv("SIMSIM_COMPILE", mode)
        with torch.no_grad():
            out[mode] = simulate().delays
    assert not compiled._failed  # the fused kernels ran, not the fallback
    pd.testing.assert_frame_equal(out["1"], out["0"], check_exact=True)


@pytest.mark.parametrize("tau_ms", [10, 100])
def test_a_fused_surrogate_batch_gives_the_eager_bits(
    config_test_scale, schedule_test_scale, tau_ms, monkeypatch
):
    cfg = config_test_scale.with_overrides(
        fastsim={"step_ms": float(tau_ms)}, schedule={"integration_s": 3.0}
    )
    rt, ra, gm = _rows(schedule_test_scale, np.r_[0:14, 4000:4005])
    _assert_fused_equals_eager(monkeypatch, lambda: simulate_batch_fast(cfg, 3, rt, ra, gm))


def test_a_fused_full_simulator_batch_gives_the_eager_bits(
    config_test_scale, schedule_test_scale, monkeypatch
):
    """StepGen's truth, fused, in the 1 kHz loop (feed-forward included): the same delays."""
    cfg = config_test_scale.with_overrides(schedule={"integration_s": 0.2})
    rt, ra, gm = _rows(schedule_test_scale, np.r_[0:5, 4000:4003])
    _assert_fused_equals_eager(monkeypatch, lambda: simulate_batch(cfg, 3, rt, ra, gm))


def test_the_default_waits_for_a_long_lived_process(monkeypatch):
    monkeypatch.delenv("SIMSIM_COMPILE", raising=False)
    monkeypatch.delenv("SIMSIM_COMPILE_AFTER_S", raising=False)
    monkeypatch.setattr(compiled, "_after_s", None)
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


def test_a_compiler_that_cannot_start_falls_back_to_eager(monkeypatch, caplog):
    """torch.compile itself raising (an unsupported Python, say) is caught too."""

    def refuse(fn, **kwargs):
        raise RuntimeError("Dynamo is not supported on this Python")

    monkeypatch.setattr(compiled, "_failed", False)
    monkeypatch.setattr(compiled.torch, "compile", refuse)
    f = compiled.fused(lambda x: 2.0 * x + 1.0)
    x = torch.arange(5, dtype=torch.float64)
    with caplog.at_level("WARNING", logger="fullsim.compiled"):
        assert torch.equal(f(x), 2.0 * x + 1.0)
        assert torch.equal(f(x), 2.0 * x + 1.0)  # and not retried
    assert caplog.text.count("not supported") == 1 and compiled._failed


def test_bits_are_compared_exactly():
    a = torch.tensor([0.0, 1.0, float("nan"), float("inf")], dtype=torch.float64)
    assert compiled._same_bits(a, a.clone())
    assert not compiled._same_bits(a, torch.tensor([-0.0, 1.0, float("nan"), float("inf")]))
    big = torch.finfo(torch.float64).max
    assert not compiled._same_bits(a, torch.tensor([0.0, 1.0, float("nan"), big]))
    assert not compiled._same_bits(a, torch.tensor([0.0, 1.0, 2.0, float("inf")]))


def test_a_new_kind_of_call_is_checked_again(monkeypatch, caplog):
    """A version compiled for new shapes is compared with eager on its first call too."""
    monkeypatch.setattr(compiled, "_failed", False)

    def wrong_for_long_inputs(fn, **kwargs):
        return lambda x: fn(x) + (1.0 if x.shape[0] > 5 else 0.0)

    monkeypatch.setattr(compiled.torch, "compile", wrong_for_long_inputs)
    f = compiled.fused(lambda x: 2.0 * x + 1.0)
    x = torch.arange(5, dtype=torch.float64)
    assert torch.equal(f(x), 2.0 * x + 1.0) and not compiled._failed
    with caplog.at_level("WARNING", logger="fullsim.compiled"):
        y = torch.arange(9, dtype=torch.float64)
        assert torch.equal(f(y), 2.0 * y + 1.0)
    assert compiled._failed and "does not give the eager bits" in caplog.text


def test_an_older_torch_is_not_compiled(monkeypatch):
    assert compiled._version("2.12.1+cpu") < compiled.MIN_TORCH
    assert compiled._version("2.13.0+cpu") >= compiled.MIN_TORCH
    assert compiled._version("2.14.0a0+git1234") >= compiled.MIN_TORCH
    assert compiled._TORCH_OK == (compiled._version(torch.__version__) >= compiled.MIN_TORCH)
    monkeypatch.setenv("SIMSIM_COMPILE", "1")
    monkeypatch.setattr(compiled, "_TORCH_OK", False)
    assert not compiled.fused_enabled(torch.zeros(1000))
    monkeypatch.setattr(compiled, "_TORCH_OK", True)
    assert compiled.fused_enabled(torch.zeros(1000))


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


def test_the_wait_is_set_by_the_environment(monkeypatch):
    """SIMSIM_COMPILE_AFTER_S = 0 (what a long mission run gives its workers) compiles from the
    first batch; the value is read once per process; a bad one is refused by name."""
    monkeypatch.delenv("SIMSIM_COMPILE", raising=False)
    monkeypatch.setattr(compiled, "_work_s", 0.0)
    big = torch.zeros(compiled.COMPILE_MIN_BATCH)
    monkeypatch.setenv("SIMSIM_COMPILE_AFTER_S", "0")
    monkeypatch.setattr(compiled, "_after_s", None)
    assert compiled.fused_enabled(big)
    assert not compiled.fused_enabled(torch.zeros(compiled.COMPILE_MIN_BATCH - 1))
    monkeypatch.setenv("SIMSIM_COMPILE_AFTER_S", "30")
    assert compiled.fused_enabled(big)  # read once: the process keeps its first value
    monkeypatch.setattr(compiled, "_after_s", None)
    assert not compiled.fused_enabled(big)
    compiled.note_work(30.0)
    assert compiled.fused_enabled(big)
    for bad in ("-1", "soon", "inf", "nan"):
        monkeypatch.setenv("SIMSIM_COMPILE_AFTER_S", bad)
        monkeypatch.setattr(compiled, "_after_s", None)
        with pytest.raises(ValueError, match="SIMSIM_COMPILE_AFTER_S.*seconds >= 0"):
            compiled.fused_enabled(big)
