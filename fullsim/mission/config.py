"""Configuration: typed, validated science state (DESIGN decision 7).

Reads a TOML run file and returns a frozen :class:`Config`; writes the resolved configuration
beside every output.  In: TOML text or a path.  Out: ``Config`` objects, ``ConfigError`` with
one message naming every offending key, its value and what is allowed.

Every physical parameter of the model (docs/model.md) lives here, in SI-with-unit-suffix names
(``_m``, ``_s``, ``_deg``, ``_arcsec``, ``_mas``...).  Defaults are the model's values;
``configs/*.toml`` only change the scale.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

__all__ = [
    "Config",
    "ConfigError",
    "load_config",
    "config_from_dict",
    "dump_config",
    "refuse_narrow_conflicts",
]


class ConfigError(ValueError):
    """Invalid configuration; the message names the key, the value and what is allowed."""


class _Section(BaseModel):
    # Every float finite: an inf or NaN in a configuration would reach the delays silently.
    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )


PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Magnitude = Annotated[float, Field(ge=0.0, le=25.0)]


class RunSection(_Section):
    """Run-wide settings."""

    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 1
    name: str = "simsim"


class SkySection(_Section):
    """model §2: truth and a-priori catalogs."""

    n_grid: Annotated[int, Field(ge=1, le=1_000_000)] = 3000
    n_guide: Annotated[int, Field(ge=2, le=10_000_000)] = 20_000
    grid_mag_min: Magnitude = 12.0
    grid_mag_max: Magnitude = 12.0
    guide_mag: Magnitude = 7.0
    pm_sigma_mas_per_yr: NonNegFloat = 10.0
    plx_min_mas: NonNegFloat = 0.2
    plx_max_mas: NonNegFloat = 2.0
    grid_pos_err_arcsec: NonNegFloat = 0.1
    guide_pos_err_arcsec: NonNegFloat = 0.02
    pm_err_mas_per_yr: NonNegFloat = 2.0
    plx_err_mas: NonNegFloat = 1.0

    @model_validator(mode="after")
    def _ranges(self) -> SkySection:
        if self.grid_mag_max < self.grid_mag_min:
            raise ValueError(
                f"sky.grid_mag_max = {self.grid_mag_max}: must be >= sky.grid_mag_min "
                f"= {self.grid_mag_min}"
            )
        if self.plx_max_mas < self.plx_min_mas:
            raise ValueError(
                f"sky.plx_max_mas = {self.plx_max_mas}: must be >= sky.plx_min_mas "
                f"= {self.plx_min_mas}"
            )
        return self


class ScheduleSection(_Section):
    """model §3: fields, tiles and timing."""

    # "grid": the global grid campaign (model §3); "narrow_angle": visits of a target and its
    # references (model §17), whose timing keys below are derived from [narrow_angle].
    mode: Literal["grid", "narrow_angle"] = "grid"
    mission_years: Annotated[float, Field(gt=0, le=20)] = 5.0
    n_tiles: Annotated[int, Field(ge=1, le=1_000_000)] = 27_000
    n_fields: Annotated[int, Field(ge=1, le=100_000)] = 768
    for_radius_deg: Annotated[float, Field(gt=0, le=45.0)] = 7.5
    sun_avoidance_deg: Annotated[float, Field(ge=0, lt=180.0)] = 45.0
    max_targets: Annotated[int, Field(ge=1, le=1000)] = 20
    guide_acquisition_s: NonNegFloat = 60.0
    slew_s: NonNegFloat = 10.0
    integration_s: PosFloat = 30.0
    # Targets and guides are chosen from a-priori positions, so a star whose true position
    # lies just outside the FoR could be scheduled; the planner keeps this margin inside the
    # FoR edge (many sigma of the a-priori position error).
    edge_margin_arcsec: NonNegFloat = 1.0


class SpacecraftSection(_Section):
    """model §4: geometry, as-built offsets, motions, roll estimator."""

    design: Literal["sim_classic"] = "sim_classic"
    as_built_sigma_m: NonNegFloat = 3e-6
    rock_amplitude_arcsec: NonNegFloat = 1.0
    rock_slot_s: PosFloat = 20.0
    vibration_amplitude_m: NonNegFloat = 1e-9
    vibration_fmin_hz: NonNegFloat = 800.0
    vibration_fmax_hz: NonNegFloat = 1200.0
    # > 0: it weights the attitude fit; a perfect roll estimator is errors.roll = false.
    roll_sigma_arcsec: PosFloat = 0.04

    @model_validator(mode="after")
    def _freq(self) -> SpacecraftSection:
        if self.vibration_fmax_hz < self.vibration_fmin_hz:
            raise ValueError(
                f"spacecraft.vibration_fmax_hz = {self.vibration_fmax_hz}: must be >= "
                f"spacecraft.vibration_fmin_hz = {self.vibration_fmin_hz}"
            )
        return self


class InstrumentSection(_Section):
    """model §5-7: time structure, delay lines, feed-forward and white-light fringes."""

    substeps: Annotated[int, Field(ge=1, le=64)] = 8
    lead_in_ms: Annotated[int, Field(ge=0, le=10_000)] = 50
    predictor_window_ms: Annotated[int, Field(ge=1, le=1000)] = 10
    acquisition_sigma_m: NonNegFloat = 25e-9
    pzt_ramp_m: PosFloat = 820e-9
    band_min_m: PosFloat = 450e-9
    band_max_m: PosFloat = 950e-9
    n_bins: Annotated[int, Field(ge=1, le=64)] = 4
    visibility: tuple[Annotated[float, Field(ge=0, le=1)], ...] = (1.0, 1.0, 1.0, 1.0)
    counts_per_cell_mag7: PosFloat = 30.0
    readout_sigma_counts: NonNegFloat = 3.0
    science_min_counts_per_cell: PosFloat = 30.0

    @model_validator(mode="after")
    def _bins(self) -> InstrumentSection:
        if self.band_max_m <= self.band_min_m:
            raise ValueError(
                f"instrument.band_max_m = {self.band_max_m}: must be > instrument.band_min_m "
                f"= {self.band_min_m}"
            )
        if len(self.visibility) != self.n_bins:
            raise ValueError(
                f"instrument.visibility = {list(self.visibility)}: needs one value per bin "
                f"(instrument.n_bins = {self.n_bins})"
            )
        return self


class ErrorsSection(_Section):
    """model §8: every error source, each switchable."""

    gauge_white_m: NonNegFloat = 1.3e-9
    gauge_walk_m: NonNegFloat = 0.8e-9
    delay_line_white_m: NonNegFloat = 1.3e-9
    delay_line_walk_m: NonNegFloat = 0.8e-9
    delay_line_zero_sigma_m: NonNegFloat = 3e-6
    walk_reference_s: PosFloat = 5 * 3600.0
    walk_mode: Literal["tile", "mission"] = "tile"
    roll: bool = True
    catalog: bool = True
    photon: bool = True
    readout: bool = True
    as_built: bool = True
    rocking: bool = True
    vibration: bool = True
    uncalibrated_form: Literal["none", "cubic", "random"] = "none"
    uncalibrated_sigma_m: NonNegFloat = 0.0
    uncalibrated_corr_length: Annotated[float, Field(gt=0, le=10)] = 0.1


class FringeSection(_Section):
    """model §9: fringe estimation options."""

    bias_correction: bool = True
    # Phase-consistency chi-square (3 degrees of freedom) above which a readout is lock-lost;
    # the in-lock tail measured over 1.2e7 readouts ends near 45 (fullsim/fring.py).
    lock_chi2_threshold: Annotated[float, Field(gt=0)] = 60.0
    # Test switch (model §4 tests): replace FRING's estimate by the true mean residual delay.
    perfect_fringe: bool = False


class FastsimSection(_Section):
    """model §12: the surrogate step and its calibration file."""

    step_ms: Annotated[float, Field(ge=1, le=100)] = 10.0
    calibration_file: str = ""

    @field_validator("step_ms")
    @classmethod
    def _multiple(cls, v: float) -> float:
        if abs(v - round(v)) > 1e-9:
            raise ValueError("must be a whole multiple of 1 ms, from 1 to 100")
        return float(round(v))


class GridfitSection(_Section):
    """model §13: the grid solution."""

    tolerance_uas: PosFloat = 1e-3
    max_iterations: Annotated[int, Field(ge=1, le=100)] = 10
    baseline_length: Literal["fixed", "global", "per_tile"] = "fixed"
    # Weights 1/(σ² + ε²) with ε estimated from the fit's residuals
    # (docs/model/13_grid_solution.md): the metrology random walk leaves an error that each
    # observation's readouts cannot show.
    excess_noise: bool = True


class NarrowAngleSection(_Section):
    """model §17: narrow-angle visits (used when ``schedule.mode = "narrow_angle"``)."""

    n_visits: Annotated[int, Field(ge=1, le=100_000)] = 30
    n_ref: Annotated[int, Field(ge=2, le=20)] = 4
    target_mag: Magnitude = 7.0
    ref_mag: Magnitude = 10.0
    ref_min_deg: Annotated[float, Field(gt=0, le=5.0)] = 0.5
    ref_max_deg: Annotated[float, Field(gt=0, le=5.0)] = 1.0
    orientation_s: PosFloat = 1200.0
    dwell_s: Annotated[float, Field(ge=5.0, le=60.0)] = 30.0
    switch_s: NonNegFloat = 2.0
    roll_gap_s: NonNegFloat = 300.0
    roll_deg: Annotated[float, Field(gt=0, lt=180.0)] = 90.0
    # Order p of each orientation's delay polynomial in the per-visit solution.
    order: Annotated[int, Field(ge=0, le=6)] = 2

    @model_validator(mode="after")
    def _annulus(self) -> NarrowAngleSection:
        if self.ref_max_deg < self.ref_min_deg:
            raise ValueError(
                f"narrow_angle.ref_max_deg = {self.ref_max_deg} is below narrow_angle.ref_min_deg"
                f" = {self.ref_min_deg}; allowed: ref_min_deg <= ref_max_deg"
            )
        return self

    def n_dwells(self, guide_acquisition_s: float) -> int:
        """Dwells per orientation: the longest chop sequence T R1 T R2 … that fits in
        ``orientation_s`` after the guide acquisition and ends on the target (an odd count)."""
        room = self.orientation_s - guide_acquisition_s
        n = int(math.floor(room / (self.switch_s + self.dwell_s) + 1e-9))
        return n if n % 2 == 1 else n - 1


# Keys of [schedule] that the narrow-angle mode derives from [narrow_angle].
_NARROW_DERIVED = ("n_tiles", "max_targets", "slew_s", "integration_s")


def _narrow_schedule_keys(data: dict[str, Any]) -> dict[str, Any]:
    """The derived [schedule] keys of a narrow-angle configuration (raw dict in, dict out)."""
    na = NarrowAngleSection.model_validate(data.get("narrow_angle", {}))
    acq = float(data.get("schedule", {}).get("guide_acquisition_s", 60.0))
    n = na.n_dwells(acq)
    if n < 2 * na.n_ref + 1:
        raise ValueError(
            f"narrow_angle.orientation_s = {na.orientation_s}: with narrow_angle.dwell_s = "
            f"{na.dwell_s} and switch_s = {na.switch_s} after schedule.guide_acquisition_s = "
            f"{acq} it holds {max(n, 0)} dwell(s); at least {2 * na.n_ref + 1} are needed to "
            f"visit the target and each of the {na.n_ref} references (narrow_angle.n_ref)"
        )
    return {
        "n_tiles": 2 * na.n_visits,
        "max_targets": n,
        "slew_s": na.switch_s,
        "integration_s": na.dwell_s,
    }


class Config(_Section):
    """The whole resolved configuration of a run."""

    run: RunSection = RunSection()
    sky: SkySection = SkySection()
    schedule: ScheduleSection = ScheduleSection()
    spacecraft: SpacecraftSection = SpacecraftSection()
    instrument: InstrumentSection = InstrumentSection()
    errors: ErrorsSection = ErrorsSection()
    fringe: FringeSection = FringeSection()
    fastsim: FastsimSection = FastsimSection()
    gridfit: GridfitSection = GridfitSection()
    narrow_angle: NarrowAngleSection = NarrowAngleSection()

    @model_validator(mode="before")
    @classmethod
    def _derive_narrow(cls, data: Any) -> Any:
        # In narrow-angle mode each orientation is a tile and each dwell an observation slot:
        # the [schedule] timing follows [narrow_angle], so that the simulators (which read only
        # [schedule]) step the chop sequence unchanged.  load_config refuses a file that sets
        # these keys to other values; here (copies, overrides) they are simply re-derived.
        if not isinstance(data, dict):
            return data
        sched = data.get("schedule", {})
        if not isinstance(sched, dict) or sched.get("mode") != "narrow_angle":
            return data
        try:
            derived = _narrow_schedule_keys(data)
        except ValidationError:
            return data  # the [narrow_angle] field's own validation names the bad key
        return {**data, "schedule": {**sched, **derived}}

    @model_validator(mode="after")
    def _fits_in_mission(self) -> Config:
        s = self.schedule
        tile_s = s.guide_acquisition_s + s.max_targets * (s.slew_s + s.integration_s)
        mission_s = s.mission_years * 365.25 * 86400.0
        if s.n_tiles * tile_s > mission_s:
            raise ValueError(
                f"schedule.n_tiles = {s.n_tiles}: {s.n_tiles} tiles of up to {tile_s:.0f} s do "
                f"not fit in schedule.mission_years = {s.mission_years}; allowed at most "
                f"{math.floor(mission_s / tile_s)}"
            )
        return self

    def with_overrides(self, **sections: dict[str, Any]) -> Config:
        """Return a validated copy with some keys replaced, e.g. ``errors={"photon": False}``."""
        data = self.model_dump()
        for name, values in sections.items():
            if name not in data:
                raise ConfigError(f"unknown section {name!r}; allowed: {sorted(data)}")
            data[name].update(values)
        return config_from_dict(data)


def _describe(err: dict[str, Any]) -> str:
    key = ".".join(str(p) for p in err["loc"]) or "<top level>"
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
        # Cross-field messages already name their keys.
        if err["loc"] == () or msg.split(" ", 1)[0].count(".") >= 1:
            return msg
    if err["type"] == "extra_forbidden":
        parent = err["loc"][:-1]
        allowed = _allowed_keys(parent)
        return f"{key}: unknown key; allowed keys here: {', '.join(allowed)}"
    value = err.get("input")
    return f"{key} = {value!r}: {msg}"


def _allowed_keys(loc: tuple[Any, ...]) -> list[str]:
    model: type[BaseModel] = Config
    for part in loc:
        field = model.model_fields.get(str(part))
        if field is None or not isinstance(field.annotation, type):
            return []
        model = field.annotation  # type: ignore[assignment]
    return sorted(model.model_fields)


def config_from_dict(data: dict[str, Any]) -> Config:
    """Validate a nested dict into a :class:`Config`; raise :class:`ConfigError` if invalid."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        lines = [_describe(e) for e in exc.errors()]
        raise ConfigError("invalid configuration: " + "; ".join(lines)) from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """The tables of a TOML file; :class:`ConfigError` (one line) if missing or invalid."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"configuration file {str(p)!r} is a folder, not a TOML file")
    if not p.is_file():
        raise ConfigError(f"configuration file {str(p)!r} does not exist")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"configuration file {str(p)!r} is not UTF-8 text (byte {exc.start})"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"configuration file {str(p)!r} is not valid TOML: {exc}") from None


def load_config(path: str | Path | None) -> Config:
    """Read and validate a TOML run file (``None`` gives the defaults of docs/model.md)."""
    if path is None:
        return Config()
    data = read_toml(path)
    refuse_narrow_conflicts(data)
    return config_from_dict(data)


def refuse_narrow_conflicts(data: dict[str, Any]) -> None:
    """A narrow-angle file must not set the derived [schedule] keys to other values."""
    sched = data.get("schedule", {})
    if not isinstance(sched, dict) or sched.get("mode") != "narrow_angle":
        return
    try:
        derived = _narrow_schedule_keys(data)
    except (ValueError, ValidationError):
        return  # validation proper reports it, naming the key
    bad = [
        f"schedule.{k} = {sched[k]!r} (derived: {derived[k]!r})"
        for k in _NARROW_DERIVED
        if k in sched and sched[k] != derived[k]
    ]
    if bad:
        raise ConfigError(
            "invalid configuration: in narrow-angle mode the schedule timing follows "
            "[narrow_angle] (n_visits, dwell_s, switch_s, orientation_s); remove or correct "
            + "; ".join(bad)
        )


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def dump_config(cfg: Config) -> str:
    """The resolved configuration as TOML text (every key, defaults included)."""
    out = ["# Resolved SIMsim configuration: every key, defaults included."]
    for section, values in cfg.model_dump().items():
        out.append(f"\n[{section}]")
        for key, value in values.items():
            out.append(f"{key} = {_toml_value(value)}")
    return "\n".join(out) + "\n"
