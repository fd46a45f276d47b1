"""The surrogate's white-light error law and its calibration file (model §12, 14).

In: a calibration file written by ``simsim calibrate`` (JSON).  Out: a validated
:class:`WhiteLightLaw` with σ_wl(m, τ) = A · 10^((m − 7)/B) · (τ / 1 ms)^(−C) nanometres.

The file fastsim loads by default is ``fastsim/data/white_light_calibration.json``, shipped
with the package and written by the calibrate command (its ``command`` field says how).  A
file with a missing or malformed field is refused with a message naming the field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["WhiteLightLaw", "load_law", "DEFAULT_CALIBRATION", "REQUIRED_FIELDS"]

DEFAULT_CALIBRATION = Path(__file__).resolve().parent / "data" / "white_light_calibration.json"

# field -> (type check, description of what is allowed)
REQUIRED_FIELDS = {
    "A_nm": (lambda v: _num(v) and v > 0, "a positive number (nm)"),
    "A_err_nm": (lambda v: _num(v) and v >= 0, "a non-negative number (nm)"),
    "B": (lambda v: _num(v) and v > 0, "a positive number (magnitudes per decade)"),
    "B_err": (lambda v: _num(v) and v >= 0, "a non-negative number"),
    "C": (lambda v: _num(v) and -2 < v < 2, "a number in (-2, 2)"),
    "C_err": (lambda v: _num(v) and v >= 0, "a non-negative number"),
    "n_observations": (lambda v: isinstance(v, int) and v > 0, "a positive integer"),
    "created": (lambda v: isinstance(v, str) and v != "", "a creation time string"),
    "command": (lambda v: isinstance(v, str) and v != "", "the command that wrote the file"),
    "seed": (lambda v: isinstance(v, int) and v >= 0, "a non-negative integer"),
    "code_version": (lambda v: isinstance(v, str) and v != "", "a version string"),
}


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class WhiteLightLaw:
    """σ_wl(m, τ) = A · 10^((m − 7)/B) · (τ / 1 ms)^(−C), nanometres (model §14)."""

    A_nm: float
    B: float
    C: float
    source: str = ""

    def sigma_nm(self, mag: np.ndarray, tau_ms: np.ndarray | float) -> np.ndarray:
        """σ_wl in nanometres for magnitudes ``mag`` at block lengths ``tau_ms`` (broadcast)."""
        mag = np.asarray(mag, dtype=np.float64)
        return self.A_nm * 10.0 ** ((mag - 7.0) / self.B) * np.asarray(tau_ms) ** (-self.C)

    @classmethod
    def from_record(cls, rec: dict, source: str = "") -> WhiteLightLaw:
        """The law of a calibration record or fit (keys ``A_nm``, ``B``, ``C``)."""
        return cls(float(rec["A_nm"]), float(rec["B"]), float(rec["C"]), source)

    def sigma_m(self, mag: np.ndarray, tau_ms: float) -> np.ndarray:
        """σ_wl in metres for magnitudes ``mag`` at block length ``tau_ms``."""
        mag = np.asarray(mag, dtype=np.float64)
        return 1e-9 * self.A_nm * 10.0 ** ((mag - 7.0) / self.B) * tau_ms ** (-self.C)


def load_law(path: str | Path | None = None) -> tuple[WhiteLightLaw, dict]:
    """Load and validate a calibration file (default: the shipped one).

    Returns
    -------
    law : WhiteLightLaw
    record : dict
        The whole file (provenance, fit residuals, data).

    Raises
    ------
    ValueError
        Missing file, invalid JSON, or a missing or malformed field (named).
    """
    p = Path(path) if path else DEFAULT_CALIBRATION
    if not p.is_file():
        raise ValueError(
            f"calibration file {str(p)!r} does not exist; write one with 'simsim calibrate'"
        )
    try:
        rec = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"calibration file {str(p)!r} is not valid JSON: {exc}") from None
    if not isinstance(rec, dict):
        raise ValueError(f"calibration file {str(p)!r}: expected a JSON object")
    for key, (ok, allowed) in REQUIRED_FIELDS.items():
        if key not in rec:
            raise ValueError(f"calibration file {str(p)!r}: missing field {key!r} ({allowed})")
        if not ok(rec[key]):
            raise ValueError(
                f"calibration file {str(p)!r}: field {key!r} = {rec[key]!r} is malformed; "
                f"expected {allowed}"
            )
    return WhiteLightLaw.from_record(rec, str(p)), rec
