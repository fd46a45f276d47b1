"""The studies of SPEC 15 (``simsim study NAME``): one entry point and the files they share.

In: a study name, a resolved configuration (or a study TOML file: an ordinary run file plus an
optional ``[study]`` table of study options), an output directory, a seed, where to run (Dask
scheduler address, workers) and study options.  Out, in the output directory, for every study:
a results table (``results.parquet`` and ``results.csv``), ``summary.json``, PNG plots and the
resolved configuration ``config.toml``; each study's module lists its own further files.

Studies (``STUDIES``):

- ``uncalibrated-delay`` (SPEC 15.1): :mod:`studies.uncalibrated`;
- ``white-light-bias`` (SPEC 15.2): :mod:`studies.wl_bias`;
- ``feed-forward`` (SPEC 15.3): :mod:`studies.feedforward`;
- ``calibration`` (SPEC 14): the white-light law of the calibration file in use, plotted.

A study TOML file keeps the physical configuration (validated by
:mod:`fullsim.mission.config`, every key known) apart from the study's own options, which live
under ``[study]`` and are validated by the study (unknown options are refused with the list
of allowed ones).  Options passed as keyword arguments override those of the file.

Command line (``simsim study NAME --config FILE --out DIR [--seed N] [--scheduler ADDR]
[--workers N] [--option KEY=VALUE ...]``): pass the file's path as ``cfg`` so that its
``[study]`` table is read, and each ``--option`` through :func:`parse_option`::

    run_study(name, config_path, out, seed, scheduler=scheduler, n_workers=workers,
              **dict(parse_option(o) for o in options))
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

from fullsim.mission.config import Config, ConfigError, config_from_dict, dump_config, load_config

__all__ = [
    "STUDIES",
    "load_study_config",
    "parse_option",
    "run_study",
    "check_options",
    "write_results",
    "write_summary",
    "write_resolved_config",
    "json_clean",
    "ensure_schedule",
    "study_calibration",
]

STUDIES = ("uncalibrated-delay", "white-light-bias", "feed-forward", "calibration")

#: Name of the results table (``.parquet`` and ``.csv``) every study writes.
RESULTS_NAME = "results"


def load_study_config(path: str | Path | None) -> tuple[Config, dict[str, Any]]:
    """Read a study TOML file: the run configuration and the ``[study]`` options.

    Parameters
    ----------
    path : str, Path or None
        A TOML run file; ``None`` gives the SPEC defaults and no options.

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
        return load_config(None), {}
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"configuration file {str(p)!r} does not exist")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"configuration file {str(p)!r} is not valid TOML: {exc}") from None
    options = data.pop("study", {})
    if not isinstance(options, dict):
        raise ConfigError(f"{str(p)!r}: 'study' must be a table of study options")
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


def _merge_options(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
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
            node[parts[-1]] = _merge_options(node[parts[-1]], value)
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
    for key, default in defaults.items():
        value = options.get(key, default)
        if isinstance(default, dict) and default:
            if not isinstance(value, Mapping):
                raise ValueError(f"study {study!r}: option {key!r} must be a table")
            out[key] = check_options(f"{study}.{key}", value, default)
        else:
            out[key] = value
    return out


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

    from fullsim.mission.io import read_provenance, write_json_atomic, write_text_atomic
    from fullsim.mission.schedule import SCHEDULE_FILES, make_schedule, summarize, write_schedule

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
    t0 = time.perf_counter()
    sched = make_schedule(cfg, seed)
    d.mkdir(parents=True, exist_ok=True)
    cfg_path.unlink(missing_ok=True)
    write_schedule(sched, cfg, d, seed)
    summary = summarize(sched, cfg, time.perf_counter() - t0)
    summary["seed"] = int(seed)
    write_json_atomic(sum_path, json_clean(summary))
    # Written last: its presence with the right text marks a complete schedule directory.
    write_text_atomic(cfg_path, text)
    return d, summary


def study_calibration(
    cfg: Config,
    out_dir: str | Path,
    seed: int,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """The ``calibration`` study: plot the white-light law of the calibration file in use.

    Reads ``fastsim.calibration_file`` (default: the shipped file) with
    :func:`fastsim.law.load_law`, writes its data points as the results table,
    ``white_light_law.png`` (block-mean σ against τ per magnitude with the fitted law, by
    :func:`calibrate.core.plot_law`), ``summary.json`` (A, B, C with uncertainties, χ², the
    file's provenance) and ``config.toml``.  Options: ``calibration_file`` (overrides the
    configuration's).
    """
    from calibrate.core import plot_law
    from fastsim.law import load_law

    t0 = time.perf_counter()
    opts = check_options("calibration", options, {"calibration_file": ""})
    path = opts["calibration_file"] or cfg.fastsim.calibration_file or None
    law, rec = load_law(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    points = pd.DataFrame(rec["data"])
    files = write_results(out, points, cfg, seed, "study.calibration", source=law.source)
    plot = plot_law(out / "white_light_law.png", points, rec)
    files["white_light_law.png"] = str(plot)
    files["config.toml"] = write_resolved_config(out, cfg)
    keys = ("A_nm", "A_err_nm", "B", "B_err", "C", "C_err", "chi2", "dof", "chi2_reduced")
    summary = {
        "study": "calibration",
        "law": rec.get("law", "sigma_wl = A 10^((m-7)/B) (tau/1 ms)^-C nm"),
        "calibration_file": law.source,
        **{k: rec.get(k) for k in keys},
        "n_observations": rec.get("n_observations"),
        "calibration_seed": rec.get("seed"),
        "calibration_command": rec.get("command"),
        "calibration_code_version": rec.get("code_version"),
        "calibration_created": rec.get("created"),
        "n_points": len(points),
        "seed": seed,
        "wall_s": time.perf_counter() - t0,
        "outputs": files,
    }
    return write_summary(out, summary)


def run_study(
    name: str,
    cfg: Config | str | Path | None,
    out_dir: str | Path,
    seed: int | None = None,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Run one study of SPEC 15 and write its outputs in ``out_dir``.

    Parameters
    ----------
    name : str
        One of :data:`STUDIES`.
    cfg : Config, path or None
        The resolved configuration, or a study TOML file (its ``[study]`` table gives
        options), or None for the SPEC defaults.
    out_dir : str or Path
        Output directory (created).  Rerunning the same command in it resumes: finished
        simulator batches and sweep points are reused.
    seed : int, optional
        Run seed (default ``run.seed`` of the configuration).
    scheduler : None, "synchronous", address or distributed.Client
        Where the parallel work runs (see :func:`studies.runner.run_tasks`): default an
        embedded loopback ``LocalCluster``.
    n_workers : int, optional
        Workers of the embedded cluster (default: one per usable core).
    progress : bool
        Progress bars.
    **options
        Study options (see each study's module); dotted keys reach nested tables
        (``**{"check.enabled": False}``).  They override the file's ``[study]`` table.

    Returns
    -------
    dict
        The summary written to ``summary.json``, with ``outputs`` ({file: path}).

    Raises
    ------
    ValueError
        Unknown study or option, or invalid option values (before anything is written).
    ConfigError
        Invalid configuration.
    """
    if name not in STUDIES:
        raise ValueError(f"unknown study {name!r}; allowed: {', '.join(STUDIES)}")
    file_options: dict[str, Any] = {}
    if cfg is None or isinstance(cfg, (str, Path)):
        cfg, file_options = load_study_config(cfg)
    elif not isinstance(cfg, Config):
        raise TypeError(f"cfg must be a Config or a path, got {type(cfg).__name__}")
    opts = _merge_options(file_options, options)
    seed = cfg.run.seed if seed is None else int(seed)
    if seed != cfg.run.seed:
        cfg = cfg.with_overrides(run={"seed": seed})
    common = dict(scheduler=scheduler, n_workers=n_workers, progress=progress)
    if name == "uncalibrated-delay":
        from studies.uncalibrated import run_uncalibrated

        return run_uncalibrated(cfg, out_dir, seed, **common, **opts)
    if name == "white-light-bias":
        from studies.wl_bias import run_wl_bias

        return run_wl_bias(cfg, out_dir, seed, **common, **opts)
    if name == "feed-forward":
        from studies.feedforward import run_feedforward

        return run_feedforward(cfg, out_dir, seed, **common, **opts)
    return study_calibration(cfg, out_dir, seed, **common, **opts)
