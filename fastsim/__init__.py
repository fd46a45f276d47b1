"""SIMsim's fast surrogate (model §12): the same schedule, GEN and DP at 10–100 ms steps.

Public surface: :func:`simulate_batch_fast` (a batch of schedule rows → delay rows, the same
schema as the full simulator), :func:`fast_steps`, the white-light law :class:`WhiteLightLaw`
and :func:`load_law` (the shipped calibration by default).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "simulate_batch_fast": "fastsim.run",
    "fast_steps": "fastsim.run",
    "WhiteLightLaw": "fastsim.law",
    "load_law": "fastsim.law",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'fastsim' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return __all__
