"""Fused CPU kernels for the simulators' elementwise chains (torch.compile, same bits as eager).

In: a pure tensor function (elementwise arithmetic only: additions, multiplications,
divisions, square roots, no reductions and no transcendental functions).  Out: the same
function, run either as written (eager torch, one kernel per operation) or compiled by
torch's inductor into one fused C++ loop per chain.

Why it keeps the bits.  Inductor compiles its C++ with ``-ffp-contract=off`` and without
``-funsafe-math-optimizations`` (torch's defaults), so every operation rounds as the eager
kernel rounds it, in the same order: no fused multiply-adds and no reassociation.  Reductions
(a vectorised sum adds in another order) and transcendental functions (eager and compiled
code may take different vector and scalar paths) are left outside the compiled functions; the
tests compare the compiled and the eager result bit for bit, on several batch sizes and shapes
(``tests/fastsim/test_compiled.py``), and the model hashes hold the simulators' delays.

When.  Compiling costs ~15 s once per process even with inductor's on-disk cache warm
(~40 s cold; symbolic shapes, so one compilation serves every batch size and chunk length),
and the fused surrogate runs ~1.2× faster at τ = 10 ms: it pays only in long-lived processes.
So by default (``SIMSIM_COMPILE`` unset) a process compiles, for its batches of at least
:data:`COMPILE_MIN_BATCH` observations, once it has spent :data:`COMPILE_AFTER_S` seconds in
the simulators (the surrogate counts whole batches, the full simulator every 100 ms block):
the runner's workers compile early in a campaign, a full-simulator batch after its first
minute, a short study never.  ``SIMSIM_COMPILE=0`` turns
compilation off, ``SIMSIM_COMPILE=1`` compiles from the first call (the tests).  If compilation
fails (no C++ compiler, say), the process falls back to eager once, with a log message, and
the results are the same.  On CUDA the eager kernels run (Triton's code would not round as
they do).
"""

from __future__ import annotations

import functools
import logging
import os
import warnings
from collections.abc import Callable

import torch

__all__ = [
    "COMPILE_AFTER_S",
    "COMPILE_MIN_BATCH",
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


def fused_enabled(x: torch.Tensor) -> bool:
    """Whether a call on the batch tensor ``x`` (first dimension the batch) runs compiled."""
    mode = compile_mode()
    if _failed or mode == "off" or x.device.type != "cpu":
        return False
    if mode == "on":
        return True
    return x.shape[0] >= COMPILE_MIN_BATCH and _work_s >= COMPILE_AFTER_S


def _same_bits(a, b) -> bool:
    """Whether two tensors, or tuples of them, are equal element for element (NaNs alike)."""
    if isinstance(a, torch.Tensor):
        return a.shape == b.shape and bool(torch.equal(a, b) or (
            torch.isnan(a).equal(torch.isnan(b)) and torch.equal(a.nan_to_num(), b.nan_to_num())
        ))  # fmt: skip
    return len(a) == len(b) and all(_same_bits(x, y) for x, y in zip(a, b, strict=True))


def fused(fn: Callable) -> Callable:
    """``fn`` compiled on its first call (the same bits as ``fn``: module docstring).

    Callers choose between it and ``fn`` by :func:`fused_enabled`.  The first call also runs
    ``fn`` and compares the two bit for bit.  If compiling or running the compiled code fails,
    or the bits differ, ``fn`` runs instead, in this call and every later one (a log message
    says why).
    """
    compiled = None

    @functools.wraps(fn)
    def call(*args):
        nonlocal compiled
        global _failed
        if _failed:
            return fn(*args)
        first = compiled is None
        if first:
            import torch._inductor.config as inductor_config

            # Compile in this process: the runner's workers may not start subprocesses.
            inductor_config.compile_threads = 1
            compiled = torch.compile(fn, dynamic=True, fullgraph=True)
        try:
            with warnings.catch_warnings():
                # torch's compiler stack imports deprecated parts of torch (torch.jit's
                # script_method, say): its warnings, not this code's.
                warnings.simplefilter("ignore", DeprecationWarning)
                warnings.simplefilter("ignore", FutureWarning)
                out = compiled(*args)
        except Exception as exc:  # no compiler, an unsupported platform: eager from now on
            _failed = True
            log.warning("simsim: torch.compile failed (%s); eager kernels from now on", exc)
            return fn(*args)
        if first:
            # The first call is checked against eager bit for bit: a torch whose compiler
            # contracts or reassociates (another version, another platform) is caught here.
            ref = fn(*args)
            if not _same_bits(out, ref):
                _failed = True
                log.warning(
                    "simsim: %s compiled does not give the eager bits with torch %s; eager "
                    "kernels from now on", getattr(fn, "__name__", "a function"),
                    torch.__version__,
                )  # fmt: skip
                return ref
        return out

    return call
