"""SIMsim's full simulator and the mission model both fidelities share.

Public surface (imported on first use, so ``import fullsim`` is cheap and the mission layer
never pulls in torch):

- configuration: :class:`Config` (``cfg.with_overrides(errors={...})``), :func:`load_config`,
  :func:`config_from_dict`, :func:`dump_config`, :class:`ConfigError`;
- schedule: :func:`make_schedule`, :func:`read_schedule`, :func:`write_schedule_dir`;
- the 1 kHz simulator: :func:`simulate_batch` (a batch of schedule rows → delay rows),
  :class:`BatchResult`, :class:`Instrument`.

Layout (docs/model.md, "Where each stage lives"): ``fullsim.mission`` (config, rng, io,
delayfile, sky, schedule, spacecraft); the stages ``gen`` (GEN), ``white`` (WHITE), ``whpert``
(WHPERT), ``fring`` (FRING), ``structure`` and ``dp`` (DP); ``instrument``; ``batch`` (what both
fidelities share); ``observers``; ``run`` (the 1 kHz loop only).
"""

from __future__ import annotations

from fullsim.mission.lazy import lazy_exports

_EXPORTS = {
    "Config": "fullsim.mission.config",
    "ConfigError": "fullsim.mission.config",
    "load_config": "fullsim.mission.config",
    "config_from_dict": "fullsim.mission.config",
    "dump_config": "fullsim.mission.config",
    "make_schedule": "fullsim.mission.schedule",
    "read_schedule": "fullsim.mission.schedule",
    "write_schedule_dir": "fullsim.mission.schedule",
    "simulate_batch": "fullsim.run",
    "BatchResult": "fullsim.batch",
    "Instrument": "fullsim.instrument",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports("fullsim", _EXPORTS)
