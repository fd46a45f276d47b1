"""SIMsim's fast surrogate (model §12): the same schedule, GEN and DP at 10–100 ms steps.

Public surface: :func:`simulate_batch_fast` (a batch of schedule rows → delay rows, the same
schema as the full simulator), :func:`fast_steps`, the white-light law :class:`WhiteLightLaw`
and :func:`load_law` (the shipped calibration by default).
"""

from __future__ import annotations

from fullsim.mission.lazy import lazy_exports

_EXPORTS = {
    "simulate_batch_fast": "fastsim.run",
    "fast_steps": "fastsim.run",
    "WhiteLightLaw": "fastsim.law",
    "load_law": "fastsim.law",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports("fastsim", _EXPORTS)
