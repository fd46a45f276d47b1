"""Fused CPU kernels for the simulators' elementwise chains (torch.compile, same bits as eager).

In: a pure tensor function (elementwise arithmetic: additions, multiplications, divisions,
reciprocal square roots, comparisons, maxima; no sums, no square roots, no fused
multiply-adds such as ``torch.addcmul`` and no transcendental functions).  Out: the same
function, run either as written (eager torch, one kernel per operation) or compiled by
torch's inductor into one fused C++ loop per chain.

Why it keeps the bits.  Inductor compiles its C++ with ``-ffp-contract=off`` and without
``-funsafe-math-optimizations`` (torch's defaults), so every operation rounds as the eager
kernel rounds it, in the same order: no fused multiply-adds and no reassociation (it does pass
``-fno-signed-zeros``, so the sign of a zero could differ; the check below counts it).  Sums (a
vectorised sum adds in another order) and transcendental functions (eager and compiled code
may take different vector and scalar paths) are left outside the compiled functions; a
maximum is exact in any order.  Square roots are left outside too: eager ``torch.sqrt`` on
float64 is not always correctly rounded on the project's CPU build (84 of 8192 uniform inputs
in [1, 2) differ from numpy's by an ulp on the AVX2 development host, contiguous or strided),
while the compiled loop's is, so the two differ on some inputs (the check caught it on its
first call); ``torch.rsqrt`` gives the same bits both ways (the tests hold it).  And so are
eager ``torch.addcmul`` and ``torch.lerp``, which are fused multiply-adds on the CPU (one
rounding; about a quarter of random inputs differ from a product then a sum), where the
compiled loop multiplies and adds (an independent review found it: the one-time check on a
call's first data can miss such a difference when a comparison absorbs it).  Torch before
:data:`MIN_TORCH` is not used (its inductor turned a division by a constant into a product
with the reciprocal).  Every call with arguments of a new kind (shapes, strides) is checked
against eager bit for bit, so a version compiled for new shapes, another torch or another
platform that rounds otherwise falls back to eager; the tests compare them on several shapes
and whole batches (``tests/fastsim/test_compiled.py``), and the model hashes hold the
simulators' delays.

When.  Compiling costs ~15–25 s once per process even with inductor's on-disk cache warm
(~40 s cold; symbolic shapes, so a few versions serve every batch size and chunk length),
and the fused surrogate runs ~1.2× faster at τ = 10 ms: it pays only in long-lived processes.
So by default (``SIMSIM_COMPILE`` unset) a process compiles, for its batches of at least
:data:`COMPILE_MIN_BATCH` observations, once it has spent :data:`COMPILE_AFTER_S` seconds in
the simulators (the surrogate counts whole batches, the full simulator every 100 ms block):
a study's workers after their first minute, a full-simulator batch after its first minute,
a short study never.  ``SIMSIM_COMPILE_AFTER_S`` sets those seconds (a mission run
sets it to 0 for its own workers when it estimates that each will work for minutes).
``SIMSIM_COMPILE=0`` turns compilation off, ``SIMSIM_COMPILE=1`` compiles from the first call
(the tests).  If compilation fails (no C++ compiler, an unsupported Python), the process falls
back to eager, with a log message, and the results are the same.  On CUDA the eager kernels
run (Triton's code would not round as they do).  The compilation sets inductor's
``compile_threads`` to 1 for the process (no worker pool).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import warnings
from collections.abc import Callable

import torch

__all__ = [
    "COMPILE_AFTER_S",
    "COMPILE_MIN_BATCH",
    "MIN_TORCH",
    "compile_after_s",
    "compile_mode",
    "fused",
    "fused_enabled",
    "note_work",
]

log = logging.getLogger(__name__)

#: Smallest batch whose calls are compiled by default (``SIMSIM_COMPILE`` unset).
COMPILE_MIN_BATCH = 128

#: Seconds a process spends in the simulators before it compiles by default: the compilation
#: (~15 s, ~40 s with a cold cache) then costs a fraction of the work still to come in any
#: process that is going to run much longer, and a short one never pays it.
COMPILE_AFTER_S = 60.0

_failed = False
_work_s = 0.0
_after_s: float | None = None  # compile_after_s(), once read


def note_work(seconds: float) -> None:
    """Count ``seconds`` of simulator work done by this process (the default's clock)."""
    global _work_s
    _work_s += float(seconds)


def compile_mode() -> str:
    """``"auto"`` (default), ``"off"`` or ``"on"``, from ``SIMSIM_COMPILE`` (unset, 0 or 1)."""
    v = os.environ.get("SIMSIM_COMPILE", "").strip()
    if v in ("", "auto"):
        return "auto"
    if v == "0":
        return "off"
    if v == "1":
        return "on"
    raise ValueError(f"SIMSIM_COMPILE = {v!r}: allowed values are 0, 1 or auto (or unset)")


def compile_after_s() -> float:
    """Seconds of simulator work before a process compiles by default: ``SIMSIM_COMPILE_AFTER_S``
    (a number ≥ 0) or, unset, :data:`COMPILE_AFTER_S`.  :func:`fused_enabled` reads it once
    per process (reading the environment costs ~1 µs, and the gate runs every millisecond)."""
    v = os.environ.get("SIMSIM_COMPILE_AFTER_S", "").strip()
    if not v:
        return COMPILE_AFTER_S
    try:
        seconds = float(v)
    except ValueError:
        seconds = math.nan
    if not (0.0 <= seconds < math.inf):
        raise ValueError(f"SIMSIM_COMPILE_AFTER_S = {v!r}: must be a number of seconds >= 0")
    return seconds


#: The oldest torch whose inductor is known to keep the eager bits on the CPU (the locked
#: version; earlier ones turned a division by a constant into a product with its reciprocal).
MIN_TORCH = (2, 13)


def _version(text: str) -> tuple[int, int]:
    """(major, minor) of a torch version string such as ``"2.13.0+cpu"``."""
    major, minor = text.split("+")[0].split(".")[:2]
    return int(major), int("".join(c for c in minor if c.isdigit()) or 0)


#: Whether this process's torch may be compiled (read once: the gate runs every millisecond).
_TORCH_OK = _version(torch.__version__) >= MIN_TORCH


def fused_enabled(x: torch.Tensor) -> bool:
    """Whether a call on the batch tensor ``x`` (first dimension the batch; a 0-d tensor is a
    batch of one) runs compiled."""
    mode = compile_mode()
    if _failed or mode == "off" or x.device.type != "cpu" or not _TORCH_OK:
        return False
    if mode == "on":
        return True
    global _after_s
    if _after_s is None:
        _after_s = compile_after_s()
    return x.ndim > 0 and x.shape[0] >= COMPILE_MIN_BATCH and _work_s >= _after_s


def _same_bits(a, b) -> bool:
    """Whether two tensors, or tuples of them, hold the same bits (NaNs alike, the sign of a
    zero counted: inductor compiles with ``-fno-signed-zeros``)."""
    if not isinstance(a, torch.Tensor):
        return len(a) == len(b) and all(_same_bits(x, y) for x, y in zip(a, b, strict=True))
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype != torch.float64:
        return bool(torch.equal(a, b))
    nan_a, nan_b = torch.isnan(a), torch.isnan(b)
    if not torch.equal(nan_a, nan_b):
        return False
    bits_a = torch.where(nan_a, 0, a.contiguous().view(torch.int64))
    bits_b = torch.where(nan_b, 0, b.contiguous().view(torch.int64))
    return bool(torch.equal(bits_a, bits_b))


def _signature(args) -> tuple:
    """What selects a compiled version: each tensor's shape, strides, dtype and grad flag (and
    grad mode), each other argument's value.  A new one is checked against eager once."""
    return (torch.is_grad_enabled(),) + tuple(
        (tuple(a.shape), a.stride(), a.dtype, a.requires_grad) if isinstance(a, torch.Tensor) else a
        for a in args
    )


def fused(fn: Callable) -> Callable:
    """``fn`` compiled on its first call (the same bits as ``fn``: module docstring).

    Callers choose between it and ``fn`` by :func:`fused_enabled`.  Every call with arguments
    of a kind not seen before (shapes, strides: :func:`_signature`; a size of 1 or a new layout
    makes dynamo compile another version) also runs ``fn`` and compares the two bit for bit.
    If compiling or running the compiled code fails, or the bits differ, ``fn`` runs instead,
    in this call and every later one of every fused function (a log message says why).
    """
    compiled = None
    checked: set = set()

    @functools.wraps(fn)
    def call(*args):
        nonlocal compiled
        global _failed
        if _failed:
            return fn(*args)
        try:
            with warnings.catch_warnings():
                # torch's compiler stack imports deprecated parts of torch (torch.jit's
                # script_method, say): its warnings, not this code's.
                warnings.simplefilter("ignore", DeprecationWarning)
                warnings.simplefilter("ignore", FutureWarning)
                if compiled is None:
                    import torch._inductor.config as inductor_config

                    # Compile in this process: the runner's workers may not start subprocesses.
                    inductor_config.compile_threads = 1
                    compiled = torch.compile(fn, dynamic=True, fullgraph=True)
                out = compiled(*args)
        except Exception as exc:  # no compiler, an unsupported Python: eager from now on
            _failed = True
            log.warning("simsim: torch.compile failed (%s); eager kernels from now on", exc)
            return fn(*args)
        sig = _signature(args)
        if sig not in checked:
            # A torch whose compiler contracts or reassociates (another version, another
            # platform), or a version compiled for new shapes, is caught here.
            ref = fn(*args)
            if not _same_bits(out, ref):
                _failed = True
                log.warning(
                    "simsim: %s compiled does not give the eager bits with torch %s; eager "
                    "kernels from now on", getattr(fn, "__name__", "a function"),
                    torch.__version__,
                )  # fmt: skip
                return ref
            if len(checked) > 1024:
                checked.clear()
            checked.add(sig)
        return out

    return call
