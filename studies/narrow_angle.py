"""model §17, the narrow-angle study (``simsim study narrow-angle``).

In: a resolved narrow-angle configuration (``schedule.mode = "narrow_angle"``; its
``[narrow_angle]`` section is the nominal point of every sweep), a seed and the study options
below.  Out, in the output directory: ``results.parquet`` / ``results.csv`` (one row per sweep,
sweep value, fidelity and polynomial order: the per-visit target error of
:func:`gridfit.narrow.fit_narrow_angle`), ``summary.json`` (every row, the error budget, wall
times and throughputs), ``na_dwell.png``, ``na_walk.png``, ``na_order.png``, ``na_budget.png``,
``config.toml``, and the working directories that make the study resumable: ``schedule/``
(one schedule per dwell time), ``sim/`` (the runner's manifest and parts of every simulation)
and ``points/<label>/`` (each simulation's delay file and per-visit fit tables).

Method.  Every distinct simulation (dwell time, walk scale, error-budget step, fidelity) is cut
into tasks of at most ``batch`` observations and all of them go through one call of the
parallel resumable runner (:func:`studies.runner.run_tasks` with
:func:`studies.mission.mission_task`, the task of ``simsim run``), so both workers stay busy
whatever the number of observations per simulation.  Every simulation uses the same seed:
the points of a sweep share their noise streams (common random numbers), so their
differences are less noisy than their errors.  The polynomial-order sweep refits the delays of
the nominal simulations; it never simulates again.

Options (``[study]`` table of a study file, or keyword arguments):

- ``sweeps`` (["dwell", "walk", "order", "budget"]): which sweeps to run.
- ``dwell_s`` ([5, 10, 30, 60]): dwell times, s, at the configuration's ``orientation_s``.
- ``walk_scale`` ([0, 1, 3, 10]): factors on the random-walk amplitudes of model §8 (both the
  gauges' and the delay lines'; a factor k on the amplitude is k² on the diffusion rate).
- ``orders`` ([0, 1, 2, 3]): polynomial orders p of the per-visit solution.
- ``fidelities`` (["full", "fast"]): simulators of every sweep.
- ``full_sweeps`` (all): the sweeps the full simulator runs (when in ``fidelities``); the
  others run through the surrogate only.  ``["order"]`` keeps the full simulator to the
  nominal point (the order sweep refits it): the documented subset for a nominal-scale study
  whose full-simulator campaign would not fit in a working day.
- ``models`` (["spec", "rotation"]): the per-visit solution models fitted to every simulation:
  ``spec`` is model §17 (star offsets and a polynomial per orientation); ``rotation`` adds a
  rotation of each orientation's baseline about the line of sight, with the references fixing
  the frame's orientation too (docs/model/17_narrow_angle.md: a constant attitude error per
  orientation is otherwise absorbed, exactly, by the star offsets).
- ``sweep_errors`` (None: :data:`SWEEP_ERRORS_DEFAULT`, the delay lines' zero points set to
  zero): ``errors`` overrides of the dwell, walk and order sweeps (``{}``: the
  configuration's errors).  The budget always uses the configuration's errors; rows say which
  in the ``errors`` column (``config`` or ``sweep``).
- ``batch`` (None: :func:`studies.mission.default_batch`), ``device`` ("cpu"),
  ``overwrite`` (false: refuse earlier runs made with another configuration or code).

The error budget (model §17): the per-visit error with the error sources switched on one at a
time, cumulatively, from photons and readout only (:data:`BUDGET_STEPS`).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fullsim.mission.config import Config, dump_config
from studies.common import (
    check_options,
    ensure_schedule,
    json_clean,
    write_resolved_config,
    write_results,
    write_summary,
)
from studies.runner import TaskSpec, collect, run_tasks

__all__ = ["DEFAULTS", "BUDGET_STEPS", "budget_overrides", "run_narrow_angle", "narrow_sim_task"]

SWEEPS = ("dwell", "walk", "order", "budget")
#: Solution models: "spec" (model §17: offsets and a polynomial per orientation) and
#: "rotation" (also a rotation of each orientation's baseline about the line of sight).
MODELS = ("spec", "rotation")
#: The ``errors`` overrides of the dwell, walk and order sweeps by default: the delay lines' fixed
#: zero points calibrated (zero).  Left in, their static attitude error dominates every point
#: of those sweeps (the error budget shows it) and hides what the sweeps are about.
SWEEP_ERRORS_DEFAULT = {"delay_line_zero_sigma_m": 0.0}
DEFAULTS: dict[str, Any] = {
    "sweeps": list(SWEEPS),
    "dwell_s": [5.0, 10.0, 30.0, 60.0],
    "walk_scale": [0.0, 1.0, 3.0, 10.0],
    "orders": [0, 1, 2, 3],
    "fidelities": ["full", "fast"],
    "full_sweeps": list(SWEEPS),
    "models": list(MODELS),
    "sweep_errors": None,
    "batch": None,
    "device": "cpu",
    "overwrite": False,
}

#: The error budget's cumulative steps: (label, the error switches it adds).
BUDGET_STEPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("photons+readout", ("photon", "readout")),
    ("+metrology white", ("gauge_white_m", "delay_line_white_m")),
    ("+random walks", ("gauge_walk_m", "delay_line_walk_m")),
    ("+fixed biases", ("delay_line_zero_sigma_m", "as_built")),
    ("+vibration, rocking", ("vibration", "rocking")),
    ("all", ("roll", "catalog")),
)
_ERROR_SWITCHES = tuple(k for _, keys in BUDGET_STEPS for k in keys)


def budget_overrides(cfg: Config, step: int) -> dict[str, Any]:
    """The ``errors`` overrides of budget step ``step`` (0-based, cumulative).

    Every source of the steps up to ``step`` keeps the configuration's value; the others are
    off (booleans false, magnitudes 0).  The last step is the configuration itself.
    """
    on = {k for _, keys in BUDGET_STEPS[: step + 1] for k in keys}
    e = cfg.errors.model_dump()
    return {k: (e[k] if k in on else (False if isinstance(e[k], bool) else 0.0))
            for k in _ERROR_SWITCHES}  # fmt: skip


def _validate(options: dict[str, Any]) -> dict[str, Any]:
    o = check_options("narrow-angle", options, DEFAULTS)
    sweeps = list(o["sweeps"])
    if not sweeps or any(s not in SWEEPS for s in sweeps):
        raise ValueError(f"study option sweeps = {sweeps!r}: values among {SWEEPS}")
    for key, lo, hi in (("dwell_s", 5.0, 60.0), ("walk_scale", 0.0, 1000.0)):
        vals = o[key]
        if not (isinstance(vals, list) and vals and all(isinstance(v, (int, float)) for v in vals)
                and all(lo <= v <= hi for v in vals)):  # fmt: skip
            raise ValueError(f"study option {key} = {vals!r}: a list of numbers in [{lo}, {hi}]")
    orders = o["orders"]
    if not (isinstance(orders, list) and orders
            and all(isinstance(p, int) and 0 <= p <= 6 for p in orders)):  # fmt: skip
        raise ValueError(f"study option orders = {orders!r}: a list of integers from 0 to 6")
    fids = list(o["fidelities"])
    if not fids or any(f not in ("full", "fast") for f in fids) or len(set(fids)) != len(fids):
        raise ValueError(f"study option fidelities = {fids!r}: distinct values among full, fast")
    fs = list(o["full_sweeps"])
    if any(x not in SWEEPS for x in fs):
        raise ValueError(f"study option full_sweeps = {fs!r}: values among {SWEEPS}")
    o["full_sweeps"] = fs
    ms = list(o["models"])
    if not ms or any(m not in MODELS for m in ms) or len(set(ms)) != len(ms):
        raise ValueError(f"study option models = {ms!r}: distinct values among {MODELS}")
    o["models"] = ms
    se = SWEEP_ERRORS_DEFAULT if o["sweep_errors"] is None else o["sweep_errors"]
    if not isinstance(se, dict):
        raise ValueError(f"study option sweep_errors = {se!r}: a table of [errors] keys")
    o["sweep_errors"] = dict(se)
    b = o["batch"]
    if not (b is None or (isinstance(b, int) and 1 <= b <= 100_000)):
        raise ValueError(f"study option batch = {b!r}: an integer from 1 to 100000")
    o.update(sweeps=sweeps, fidelities=fids, dwell_s=[float(v) for v in o["dwell_s"]],
             walk_scale=[float(v) for v in o["walk_scale"]])  # fmt: skip
    return o


def _points(cfg: Config, o: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Every distinct simulation: label -> dwell, walk scale, budget step, fidelity, config.

    Also records which sweep values each simulation serves (``uses``: (sweep, value)).
    """
    na = cfg.narrow_angle
    nominal = (float(na.dwell_s), 1.0, len(BUDGET_STEPS) - 1)
    sw = "sweep" if o["sweep_errors"] else "config"
    wanted: list[tuple[str, Any, tuple[float, float, int, str]]] = []
    if "dwell" in o["sweeps"]:
        wanted += [("dwell", d, (d, 1.0, nominal[2], sw)) for d in o["dwell_s"]]
    if "walk" in o["sweeps"]:
        wanted += [("walk", w, (nominal[0], w, nominal[2], sw)) for w in o["walk_scale"]]
    if "budget" in o["sweeps"]:
        wanted += [("budget", b, (nominal[0], 1.0, b, "config"))
                   for b in range(len(BUDGET_STEPS))]  # fmt: skip
    if "order" in o["sweeps"] or not wanted:
        wanted.append(("order", None, (*nominal, sw)))
    points: dict[str, dict[str, Any]] = {}
    for fid in o["fidelities"]:
        for sweep, value, (dwell, walk, step, errs) in wanted:
            if fid == "full" and sweep not in o["full_sweeps"]:
                continue
            label = f"{fid}-dwell{dwell:g}-walk{walk:g}-budget{step}"
            label += "-sweeperrors" if errs == "sweep" else ""
            if label not in points:
                errors = {**budget_overrides(cfg, step)}
                errors["gauge_walk_m"] = errors["gauge_walk_m"] * walk
                errors["delay_line_walk_m"] = errors["delay_line_walk_m"] * walk
                if errs == "sweep":
                    errors.update(o["sweep_errors"])
                c = cfg.with_overrides(narrow_angle={"dwell_s": dwell}, errors=errors)
                points[label] = dict(label=label, fidelity=fid, dwell_s=dwell, walk_scale=walk,
                                     budget_step=step, errors=errs, cfg=c, uses=[])  # fmt: skip
            points[label]["uses"].append((sweep, value))
    return points


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def narrow_sim_task(task: TaskSpec) -> pd.DataFrame:
    """Runner task: one batch of one simulation's observations (``mission_task``), labelled."""
    from studies.mission import mission_task

    df = mission_task(task)
    df["point"] = task.params["label"]
    return df


def _schedules(cfg: Config, seed: int, out: Path, points: dict) -> dict[float, tuple[Path, str]]:
    """One schedule per dwell time (made or reused): dwell -> (directory, digest)."""
    from fullsim.mission.schedule import schedule_digest

    scheds = {}
    for dwell in sorted({p["dwell_s"] for p in points.values()}):
        c = cfg.with_overrides(narrow_angle={"dwell_s": dwell})
        d, _ = ensure_schedule(c, seed, out / "schedule" / f"dwell{dwell:g}")
        scheds[dwell] = (d, schedule_digest(d))
    return scheds


def _tasks(points: dict, scheds: dict, seed: int, o: dict) -> list[TaskSpec]:
    from fullsim.mission.io import read_parquet
    from studies.mission import default_batch

    tasks: list[TaskSpec] = []
    n_obs = {d: len(read_parquet(p / "schedule_true.parquet")) for d, (p, _) in scheds.items()}
    for p in points.values():
        sdir, digest = scheds[p["dwell_s"]]
        batch = o["batch"] or default_batch(p["fidelity"], o["device"])
        cj = json.dumps(p["cfg"].model_dump(mode="json"), sort_keys=True)
        for a in range(0, n_obs[p["dwell_s"]], batch):
            ids = list(range(a, min(a + batch, n_obs[p["dwell_s"]])))
            tasks.append(TaskSpec(task_id=len(tasks), kind=f"narrow.{p['fidelity']}sim", params={
                "label": p["label"], "obs_ids": ids, "schedule_dir": str(sdir.resolve()),
                "schedule_digest": digest, "config_json": cj, "seed": int(seed),
                "fidelity": p["fidelity"], "device": o["device"],
            }))  # fmt: skip
    # Longest tasks first, so that the workers finish together.  A full-simulator batch costs
    # about its number of milliseconds (the per-step work is nearly independent of the batch
    # size at these sizes, benchmarks/README.md); the surrogate ~50 times less.
    cost = []
    for t in tasks:
        dwell = json.loads(t.params["config_json"])["narrow_angle"]["dwell_s"]
        cost.append(dwell * (1.0 if t.params["fidelity"] == "full" else 0.02))
    order = np.argsort(-np.asarray(cost), kind="stable")
    # Ids from the simulation's label and first observation, not from the position in the
    # list, so that a rerun with other sweep values reuses every simulation it shares.
    return [TaskSpec(task_id=_task_id(tasks[k].params), kind=tasks[k].kind,
                     params=tasks[k].params) for k in order]  # fmt: skip


def _task_id(params: dict) -> int:
    import hashlib

    key = f"{params['label']}:{params['obs_ids'][0]}:{len(params['obs_ids'])}"
    return int(hashlib.sha256(key.encode()).hexdigest()[:12], 16)


def _write_point(out: Path, p: dict, delays: pd.DataFrame, seed: int, digest: str) -> Path:
    from fullsim.mission.io import provenance, write_parquet

    d = out / "points" / p["label"]
    d.mkdir(parents=True, exist_ok=True)
    df = delays.drop(columns=["point", "sim_steps"]).sort_values("obs_id")
    meta = provenance(p["cfg"], seed, "delays", fidelity=p["fidelity"], schedule_sha256=digest,
                      study="narrow-angle", point=p["label"])  # fmt: skip
    return write_parquet(df.reset_index(drop=True), d / "delays.parquet", meta)


def _fit_rows(
    p: dict, delays: pd.DataFrame, sched: dict, orders: list[int], models: list[str]
) -> tuple[list[dict], dict]:
    """The per-visit fits of one simulation at each wanted (model, order): one row per
    (sweep, value, model, order); and the fits by (model, order)."""
    from gridfit.narrow import fit_narrow_angle

    nominal_order = p["cfg"].narrow_angle.order
    rows = []
    fits: dict[tuple[str, int], Any] = {}
    for sweep, value in p["uses"]:
        for model in models:
            for order in orders if sweep == "order" else [nominal_order]:
                key = (model, order)
                if key not in fits:
                    fits[key] = fit_narrow_angle(delays, sched, order=order,
                                                 rotation=model == "rotation")  # fmt: skip
                rows.append(_row(p, sweep, value, model, order, fits[key].summary))
    return rows, fits


def _row(p: dict, sweep: str, value: Any, model: str, order: int, s: dict) -> dict:
    return {
        "sweep": sweep, "value": float(order if sweep == "order" else value),
        "fidelity": p["fidelity"], "model": model, "errors": p["errors"],
        "dwell_s": p["dwell_s"],
        "walk_scale": p["walk_scale"], "budget_step": BUDGET_STEPS[p["budget_step"]][0],
        "order": order, "point": p["label"],
        **{k: (math.nan if v is None else v) for k, v in s.items()
           if v is None or isinstance(v, (int, float, np.number))},
        "formal_uas": 0.5 * _num(s.get("mean_sigma_xi_uas"))
        + 0.5 * _num(s.get("mean_sigma_eta_uas")),
    }  # fmt: skip


def run_narrow_angle(
    cfg: Config,
    out_dir: str | Path,
    seed: int,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Run the narrow-angle study of model §17 (see the module docstring).

    Parameters
    ----------
    cfg : Config
        Resolved configuration with ``schedule.mode = "narrow_angle"``.
    out_dir : str or Path
        Output directory (created; a rerun resumes).
    seed : int
        Run seed: the sky, the schedules and every simulation's noise.
    scheduler, n_workers, progress
        Where the simulations run (:func:`studies.runner.run_tasks`).
    **options
        Study options (module docstring).

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    o = _validate(options)
    if cfg.schedule.mode != "narrow_angle":
        raise ValueError(
            "study narrow-angle: the configuration needs schedule.mode = 'narrow_angle' "
            "(e.g. configs/narrow_angle.toml)"
        )
    t0 = time.perf_counter()
    points = _points(cfg, o)  # validates every point's configuration before anything is written
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    files = {"config.toml": write_resolved_config(out, cfg)}
    scheds = _schedules(cfg, seed, out, points)
    t_sched = time.perf_counter() - t0
    rows, sims = _simulate(cfg, seed, out, points, scheds, o, scheduler, n_workers, progress)
    table = pd.DataFrame(rows)
    files.update(write_results(out, table, cfg, seed, "study.narrow-angle"))
    files.update(_plots(out, table, cfg))
    summary = {
        "study": "narrow-angle", "seed": int(seed), "options": o,
        "n_simulations": len(points), "schedules": {f"{d:g}": str(p) for d, (p, _) in
                                                    scheds.items()},
        "rows": table.to_dict(orient="records"), "budget": _budget(table, cfg),
        "simulations": sims, "wall_s": {"schedules": t_sched, **sims.pop("wall_s"),
                                         "total": time.perf_counter() - t0},
        "outputs": files,
    }  # fmt: skip
    return write_summary(out, json_clean(summary))


def _simulate(cfg, seed, out, points, scheds, o, scheduler, n_workers, progress):
    """All simulations through one runner call, then every point's fits; (rows, timings)."""
    from fullsim.mission.io import MODEL_VERSION
    from fullsim.mission.schedule import read_schedule

    t = time.perf_counter()
    tasks = _tasks(points, scheds, seed, o)
    fp = {"study": "narrow-angle", "seed": int(seed), "model_version": MODEL_VERSION}
    res = run_tasks(out / "sim", tasks, narrow_sim_task, fingerprint=fp,
                    config_text=dump_config(cfg), overwrite=o["overwrite"],
                    scheduler=scheduler, n_workers=n_workers, threads_per_worker=1,
                    progress=progress, desc="narrow-angle simulations")  # fmt: skip
    t_sim = time.perf_counter() - t
    allrows = collect(out / "sim")
    t = time.perf_counter()
    rows: list[dict] = []
    steps: dict[str, int] = {"full": 0, "fast": 0}
    sched_cache = {d: read_schedule(p) for d, (p, _) in scheds.items()}
    for label, p in points.items():
        delays = allrows[allrows["point"] == label]
        steps[p["fidelity"]] += int(delays["sim_steps"].sum())
        _write_point(out, p, delays, seed, scheds[p["dwell_s"]][1])
        r, fits = _fit_rows(p, delays.drop(columns=["point"]), sched_cache[p["dwell_s"]],
                            o["orders"], o["models"])  # fmt: skip
        rows += r
        for (model, order), f in fits.items():
            f.visits.to_csv(out / "points" / label / f"visits_{model}_p{order}.csv", index=False)
    sims = {
        "n_tasks": len(tasks), "n_tasks_skipped": res.n_skipped, "n_workers": res.n_workers,
        "full_obs_ms": steps["full"], "fast_obs_steps": steps["fast"],
        "wall_s": {"simulations": t_sim, "fits": time.perf_counter() - t},
    }  # fmt: skip
    return rows, sims


def _budget(table: pd.DataFrame, cfg: Config) -> list[dict[str, Any]]:
    """The error budget per fidelity: each step's RMS error and its quadrature increment."""
    b = table[table["sweep"] == "budget"]
    out = []
    for (fid, model), g in b.groupby(["fidelity", "model"], sort=False):
        prev = 0.0
        for _, r in g.sort_values("value").iterrows():
            v = float(r["rms_err_uas"])
            inc = math.sqrt(max(v * v - prev * prev, 0.0))
            out.append({"fidelity": fid, "model": model, "step": r["budget_step"],
                        "rms_err_uas": v,
                        "rms_err_uas_unc": float(r["rms_err_uas_unc"]),
                        "quadrature_increment_uas": inc})  # fmt: skip
            prev = v
    return out


def _plots(out: Path, table: pd.DataFrame, cfg: Config) -> dict[str, str]:
    from studies.study_plots import plot_narrow_angle

    return plot_narrow_angle(out, table, title=cfg.run.name)
