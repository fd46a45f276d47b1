"""What every study shares: study files and options, results, summaries and schedule folders.

In: study TOML files (an ordinary run file plus an optional ``[study]`` table of study options),
``KEY=VALUE`` options from the command line, result tables, summaries.  Out: validated options
(unknown ones refused, named with the allowed ones), ``results.parquet``/``.csv`` with
provenance, ``summary.json``, the resolved ``config.toml`` and schedule directories (made once
and reused).  The studies import this module; it imports none of them.
"""

from __future__ import annotations

import math
import time
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fullsim.mission.config import (
    Config,
    ConfigError,
    config_from_dict,
    dump_config,
    read_toml,
    refuse_narrow_conflicts,
)

__all__ = [
    "add_field_error",
    "RESULTS_NAME",
    "load_study_config",
    "parse_option",
    "merge_options",
    "check_options",
    "json_clean",
    "write_results",
    "write_summary",
    "write_resolved_config",
    "ensure_schedule",
    "make_schedule_dir",
]

#: Name of the results table (``.parquet`` and ``.csv``) every study writes.
RESULTS_NAME = "results"


def load_study_config(path: str | Path | None) -> tuple[Config, dict[str, Any]]:
    """Read a study TOML file: the run configuration and the ``[study]`` options.

    Parameters
    ----------
    path : str, Path or None
        A TOML run file; ``None`` gives the model defaults and no options.

    Returns
    -------
    cfg : Config
        The validated configuration (every table but ``[study]``).
    options : dict
        The ``[study]`` table (empty if absent), validated later by the study itself.

    Raises
    ------
    ConfigError
        Missing or invalid file, or an invalid configuration key (named).
    """
    if path is None:
        return Config(), {}
    p = Path(path)
    data = read_toml(p)
    options = data.pop("study", {})
    if not isinstance(options, dict):
        raise ConfigError(f"{str(p)!r}: 'study' must be a table of study options")
    refuse_narrow_conflicts(data)
    return config_from_dict(data), options


def parse_option(text: str) -> tuple[str, Any]:
    """Parse one ``KEY=VALUE`` study option given on the command line (VALUE in TOML syntax).

    ``n_readouts=2000`` gives ``("n_readouts", 2000)``, ``forms=["cubic"]`` a list,
    ``check.enabled=false`` the nested key ``"check.enabled"``; a VALUE that is not valid TOML
    is taken as a string.
    """
    if "=" not in text:
        raise ValueError(f"study option {text!r}: expected KEY=VALUE")
    key, raw = (s.strip() for s in text.split("=", 1))
    if not key:
        raise ValueError(f"study option {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def merge_options(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``extra``; dotted keys (``check.enabled``) reach nested tables."""
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for key, value in extra.items():
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            nxt = node.get(part)
            if not isinstance(nxt, dict):
                nxt = {} if nxt is None else nxt
                if not isinstance(nxt, dict):
                    raise ValueError(f"study option {key!r}: {part!r} is not a table")
                node[part] = nxt
            node = nxt
        if isinstance(value, Mapping) and isinstance(node.get(parts[-1]), dict):
            node[parts[-1]] = merge_options(node[parts[-1]], value)
        else:
            node[parts[-1]] = value
    return out


def check_options(
    study: str, options: Mapping[str, Any], defaults: Mapping[str, Any]
) -> dict[str, Any]:
    """Study options completed with the defaults; refuse unknown keys (named, with the allowed).

    Nested tables (``defaults`` values that are dicts) are checked one level down as well,
    except a table whose default is empty (free-form, e.g. configuration overrides).
    """
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise ValueError(
            f"study {study!r}: unknown option(s) {', '.join(unknown)}; allowed: "
            f"{', '.join(sorted(defaults))}"
        )
    out: dict[str, Any] = {}
    for key, value in options.items():
        _refuse_non_finite(f"{study}: option {key}", value)
    for key, default in defaults.items():
        value = options.get(key, default)
        if isinstance(default, dict) and default:
            if not isinstance(value, Mapping):
                raise ValueError(f"study {study!r}: option {key!r} must be a table")
            out[key] = check_options(f"{study}.{key}", value, default)
        else:
            out[key] = value
    return out


def _refuse_non_finite(where: str, value: Any) -> None:
    """Every number of a study option (nested lists and tables too) is finite, or refused."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"study {where} = {value!r}: every value must be a finite number")
    if isinstance(value, Mapping):
        for k, v in value.items():
            _refuse_non_finite(f"{where}.{k}", v)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _refuse_non_finite(f"{where}[{i}]", v)


def json_clean(obj: Any) -> Any:
    """A JSON-safe copy: numpy scalars to Python, non-finite floats to None, tuples to lists."""
    if isinstance(obj, Mapping):
        return {str(k): json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [json_clean(v) for v in obj.tolist()]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_results(
    out_dir: str | Path,
    df: pd.DataFrame,
    cfg: Config,
    seed: int,
    stage: str,
    name: str = RESULTS_NAME,
    **meta: Any,
) -> dict[str, str]:
    """Write a study table as ``<name>.parquet`` (with provenance) and ``<name>.csv``.

    Returns
    -------
    dict
        ``{"<name>.parquet": path, "<name>.csv": path}``.
    """
    from fullsim.mission.io import provenance, write_parquet, write_text_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    df = df.reset_index(drop=True)
    pq_path = write_parquet(df, out / f"{name}.parquet", provenance(cfg, seed, stage, **meta))
    csv_path = write_text_atomic(out / f"{name}.csv", df.to_csv(index=False))
    return {f"{name}.parquet": str(pq_path), f"{name}.csv": str(csv_path)}


def write_resolved_config(out_dir: str | Path, cfg: Config, name: str = "config.toml") -> str:
    """Write the resolved configuration (every key) beside the study's outputs."""
    from fullsim.mission.io import write_text_atomic

    return str(write_text_atomic(Path(out_dir) / name, dump_config(cfg)))


def write_summary(out_dir: str | Path, summary: Mapping[str, Any]) -> dict[str, Any]:
    """Add provenance and write ``summary.json``; return the cleaned summary."""
    from fullsim.mission.io import code_version, command_line, write_json_atomic

    s = dict(summary)
    s.setdefault("code_version", code_version())
    s.setdefault("command", command_line())
    s.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    s = json_clean(s)
    write_json_atomic(Path(out_dir) / "summary.json", s)
    return s


def ensure_schedule(cfg: Config, seed: int, sched_dir: str | Path) -> tuple[Path, dict]:
    """The schedule of ``(cfg, seed)`` in ``sched_dir``: reused if there, else made and written.

    A schedule directory is reused when its ``config.toml`` is the resolved text of ``cfg``,
    its tables' provenance names ``seed`` and all four tables exist; schedule generation is
    deterministic, so this only saves time and keeps the files (and the digests that resumed
    runs check) unchanged.

    Returns
    -------
    sched_dir : Path
    summary : dict
        The schedule's summary figures (``fullsim.mission.schedule.summarize``).
    """
    import json

    from fullsim.mission.io import read_provenance
    from fullsim.mission.schedule import SCHEDULE_FILES

    d = Path(sched_dir)
    text = dump_config(cfg)
    cfg_path, sum_path = d / "config.toml", d / "summary.json"
    if (
        cfg_path.is_file()
        and sum_path.is_file()
        and all((d / n).is_file() for n in SCHEDULE_FILES)
        and cfg_path.read_text() == text
    ):
        try:
            same_seed = read_provenance(d / "schedule_true.parquet").get("seed") == int(seed)
        except (OSError, ValueError):
            same_seed = False
        if same_seed:
            return d, json.loads(sum_path.read_text())
    _, summary = make_schedule_dir(cfg, seed, d, plot=False)
    return d, summary


def make_schedule_dir(
    cfg: Config, seed: int, out_dir: str | Path, plot: bool = True, **summary_extra: Any
) -> tuple[Any, dict[str, Any]]:
    """Make the schedule of ``(cfg, seed)`` and write its directory (and ``sky.png``).

    Returns
    -------
    sched : fullsim.mission.schedule.Schedule
    summary : dict
        What ``summary.json`` holds (the schedule's figures, ``seed``, ``summary_extra``).
    """
    from fullsim.mission.schedule import make_schedule, write_schedule_dir
    from studies.plots import plot_sky

    t0 = time.perf_counter()
    sched = make_schedule(cfg, seed)
    out = Path(out_dir)
    if plot:
        out.mkdir(parents=True, exist_ok=True)
        plot_sky(
            out / "sky.png", sched.fields, sched.catalog_true, sched.obs_true,
            title=f"{cfg.run.name}: {len(sched.obs_true)} observations in "
            f"{cfg.schedule.n_tiles} tiles",
        )  # fmt: skip
    extra = {"wall_s": time.perf_counter() - t0, **summary_extra}
    summary = write_schedule_dir(sched, cfg, out, seed, **extra)
    return sched, summary


def add_field_error(
    delays: pd.DataFrame, obs_true: pd.DataFrame, field_error
) -> tuple[pd.DataFrame, np.ndarray]:
    """A delay table with a field-dependent delay-line error added to every reported delay.

    A calibration error of the science delay line that depends only on the star's place in the
    field enters the delay-line metrology, hence every readout's regularised delay and the
    reported delay, as one constant per observation (model §15.1): adding it to ``delay_m`` of
    a run made without it is the same as simulating with it (tested to < 1 pm, both
    fidelities, in ``tests/studies/test_studies.py``).  This is how sweeps over such an error
    reuse one simulation.

    Parameters
    ----------
    delays : DataFrame
        A delay-measurement table (model §11, docs/schemas.md).
    obs_true : DataFrame
        The true schedule (``obs_id``, ``offset_az``, ``offset_el``) of those observations.
    field_error : callable
        ``field_error(offset_az, offset_el) -> metres`` of the normalised body-frame offsets
        (arrays ``[N]``; |offset| ≤ 1 inside the FoR), e.g. a user's own error model.

    Returns
    -------
    delays : DataFrame
        A copy with ``delay_m`` increased by the error (truth columns unchanged).
    term_m : ndarray[N]
        The error added to each row, metres.
    """
    pos = pd.Index(obs_true["obs_id"].to_numpy()).get_indexer(delays["obs_id"].to_numpy())
    if (pos < 0).any():
        raise ValueError("the delay table holds observations that are not in the schedule")
    from fullsim.whpert import field_error_m

    term = field_error_m(
        field_error, obs_true["offset_az"].to_numpy()[pos], obs_true["offset_el"].to_numpy()[pos]
    )
    out = delays.copy()
    out["delay_m"] = out["delay_m"].to_numpy(np.float64) + term
    return out, term
