"""Mission runs: a schedule through a simulator into the delay file (model §11), in parallel.

In: a schedule directory (``simsim schedule``), a resolved configuration, a seed, the fidelity
(``full`` or ``fast``), an optional tile selection.  Out, in the output directory:
``delays.parquet`` (one row per observation, provenance in the metadata), ``summary.json``,
``config.toml``, and the runner's ``run/`` directory (manifest and part files) that makes the
run resumable: rerunning the same command skips finished parts.

The observations are cut into tasks of ``batch`` consecutive observations (in obs_id order);
each task reads its rows from the schedule tables and runs one simulator batch.  With
``diagnostics`` the batches run in this process and the readout, closure and fringe tables are
written too (they are meant for a few observations).
"""

from __future__ import annotations

import functools
import json
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd

from fullsim.mission.config import Config, config_from_dict, dump_config
from fullsim.mission.delayfile import FLAG_LOCK_LOSS
from fullsim.mission.io import (
    MODEL_VERSION,
    check_out_dir,
    code_version,
    command_line,
    provenance,
    read_parquet,
    write_json_atomic,
    write_parquet,
    write_text_atomic,
)
from fullsim.mission.schedule import SCHEDULE_FILES, read_schedule, schedule_digest
from studies.runner import TaskSpec, cluster_size, collect, run_lock, run_tasks

__all__ = ["parse_tiles", "run_mission", "mission_task", "tile_starts", "worker_env", "FIDELITIES"]

FIDELITIES = ("full", "fast")


#: Largest tile selection (and tile id) ``--tiles`` accepts; the nominal mission has 27 000.
MAX_TILES = 10_000_000


def parse_tiles(spec: str | None) -> np.ndarray | None:
    """Parse a tile selection such as ``"0-9,15,20-22"`` into sorted unique tile ids."""
    if spec is None or spec.strip() == "":
        return None
    too_many = f"--tiles {spec!r}: at most {MAX_TILES} tiles, with ids below {MAX_TILES}"
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        try:
            a, b = (int(x) for x in part.split("-", 1)) if "-" in part else (int(part),) * 2
        except ValueError:
            a, b = 0, -1
        if b < a or a < 0:
            raise ValueError(f"--tiles {spec!r}: {part!r} is not a tile id or a range a-b, a <= b")
        if b >= MAX_TILES or len(out) + (b - a + 1) > MAX_TILES:
            raise ValueError(too_many)  # refused before a range of billions is built
        out.extend(range(a, b + 1))
    return np.unique(np.asarray(out, dtype=np.int64))


@functools.lru_cache(maxsize=2)
def _tables(schedule_dir: str, digest: str):
    """Schedule tables of a worker process, read once (keyed by content digest)."""
    d = Path(schedule_dir)
    cat = read_parquet(d / "catalog_true.parquet")
    return (
        read_parquet(d / "schedule_true.parquet"),
        read_parquet(d / "schedule_apriori.parquet"),
        cat["mag"].to_numpy(np.float64),
    )


def _simulate(
    cfg: Config, seed: int, fidelity: str, rows_t, rows_a, mags, device, diagnostics, starts
):
    gm = mags[np.stack([rows_t["guide_a_id"].to_numpy(), rows_t["guide_b_id"].to_numpy()], 1)]
    if fidelity == "full":
        from fullsim.run import simulate_batch

        return simulate_batch(
            cfg,
            seed,
            rows_t,
            rows_a,
            gm,
            device=device,
            diagnostics=diagnostics,
            all_tile_starts_s=starts,
        )
    from fastsim.run import simulate_batch_fast

    return simulate_batch_fast(
        cfg, seed, rows_t, rows_a, gm, device=device, all_tile_starts_s=starts
    )


def tile_starts(obs_true: pd.DataFrame) -> np.ndarray:
    """Start time of every tile (index = tile id), for the mission walk mode."""
    t = obs_true.groupby("tile_id")["t_tile_s"].first()
    out = np.full(int(t.index.max()) + 1, np.nan)
    out[t.index.to_numpy()] = t.to_numpy()
    # Tiles without targets: interpolate so the walk's gaps stay positive.
    idx = np.arange(len(out))
    bad = np.isnan(out)
    if bad.any():
        out[bad] = np.interp(idx[bad], idx[~bad], out[~bad])
    return out


def mission_task(task: TaskSpec) -> pd.DataFrame:
    """Runner task: simulate one batch of observations and return its delay rows."""
    import torch

    p = task.params
    cfg = config_from_dict(json.loads(p["config_json"]))
    obs_t, obs_a, mags = _tables(p["schedule_dir"], p["schedule_digest"])
    ids = np.asarray(p["obs_ids"], dtype=np.int64)
    rows_t = obs_t.iloc[ids].reset_index(drop=True)
    rows_a = obs_a.iloc[ids].reset_index(drop=True)
    starts = tile_starts(obs_t) if cfg.errors.walk_mode == "mission" else None
    with torch.no_grad():
        res = _simulate(
            cfg, int(p["seed"]), p["fidelity"], rows_t, rows_a, mags, p["device"], False, starts
        )
    df = res.delays
    df["sim_steps"] = np.int64(res.obs_ms // max(len(df), 1))
    return df


#: Observations per runner task when none is given, per (fidelity, device).  Measured on the
#: 2-core development machine (benchmarks/README.md, "Default batch"): the full simulator's
#: campaign of the uncalibrated-delay check took 852 s at 512 against 2066 s at 64, with
#: bit-identical delays (every observation has its own streams); the surrogate gains from 64
#: to 512 too and levels off above.  On a GPU larger batches amortise the kernel launches;
#: 4096 there is a starting point, not a measurement.
DEFAULT_BATCH = {("full", "cpu"): 512, ("fast", "cpu"): 512, ("full", "cuda"): 4096,
                 ("fast", "cuda"): 4096}  # fmt: skip


def default_batch(fidelity: str, device: str = "cpu") -> int:
    """The batch a run uses when none is given (:data:`DEFAULT_BATCH`)."""
    kind = "cuda" if str(device).startswith("cuda") else "cpu"
    return DEFAULT_BATCH.get((fidelity, kind), 512)


#: Rough eager cost of one observation-step on one core of the 2-core development machine, s
#: (the surrogate ~1.5 µs per τ step at batch 512 and τ = 10 ms, the full simulator ~20 µs per
#: ms; benchmarks/README.md).  Used only to decide when the workers compile (no result
#: depends on it).
EAGER_S_PER_OBS_STEP = {"fast": 1.5e-6, "full": 2.0e-5}

#: Estimated work per worker from which a run's workers compile from their first batch
#: instead of after ``fullsim.compiled.COMPILE_AFTER_S`` (60 s) of eager work, s.  Compiling
#: costs ~15-25 s and the fused kernels run ~1.2-1.3x faster, so a worker that goes on for
#: minutes gains the ~15 s of its first minute; the margin covers the estimate's ~2x spread
#: between machines.
COMPILE_AT_ONCE_S = 180.0


def worker_env(cfg: Config, fidelity: str, device: str, n_obs: int, n_tasks: int, batch: int,
               n_workers: int | None) -> dict[str, str]:  # fmt: skip
    """Environment for a mission run's embedded workers: ``SIMSIM_COMPILE_AFTER_S=0`` when
    each worker is estimated to work for at least :data:`COMPILE_AT_ONCE_S` on CPU batches the
    default compiles (``fullsim.compiled.COMPILE_MIN_BATCH``), unless the user set the
    variable; otherwise nothing.  The estimate counts every observation of the run, also those
    whose parts a resumed run reuses (a short resume may then compile at once: ~15-25 s)."""
    from fullsim.compiled import COMPILE_MIN_BATCH

    if str(device) != "cpu" or batch < COMPILE_MIN_BATCH or n_tasks < 1 or n_workers == 0:
        return {}
    if "SIMSIM_COMPILE_AFTER_S" in os.environ:
        return {}  # the user's own setting reaches the workers as it is
    if fidelity == "fast":
        from fastsim.run import fast_steps

        _, lead, integ = fast_steps(cfg)
        steps = lead + integ
    else:
        steps = cfg.instrument.lead_in_ms + int(round(cfg.schedule.integration_s * 1000.0))
    w, _ = cluster_size(n_workers, 1, n_tasks=n_tasks)
    per_worker_s = n_obs * steps * EAGER_S_PER_OBS_STEP[fidelity] / max(w, 1)
    return {"SIMSIM_COMPILE_AFTER_S": "0"} if per_worker_s >= COMPILE_AT_ONCE_S else {}


def run_mission(
    cfg: Config,
    seed: int,
    fidelity: str,
    schedule_dir: str | Path,
    out_dir: str | Path,
    tiles: np.ndarray | None = None,
    device: str = "cpu",
    batch: int | None = None,
    diagnostics: bool = False,
    scheduler: str | None = None,
    n_workers: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Run the scheduled observations (all, or those of ``tiles``) through a simulator.

    Parameters
    ----------
    cfg : Config
        Resolved configuration.
    seed : int
        Run seed.
    fidelity : {"full", "fast"}
        The 1 kHz simulator or the surrogate.
    schedule_dir, out_dir : path
        Input schedule directory and output directory.
    tiles : ndarray of int, optional
        Tile ids to run (default: all).
    device : str
        Torch device of the kernels (``cpu`` or ``cuda``).
    batch : int, optional
        Observations per batch (one runner task each); default :func:`default_batch`.
    diagnostics : bool
        Also write ``readouts.parquet``, ``closure.parquet`` and ``fringes.parquet`` (in-process).
    scheduler : str, optional
        Dask scheduler address (default: embedded loopback cluster; ``"synchronous"``: in
        process).
    n_workers : int, optional
        Workers of the embedded cluster.
    progress : bool
        Progress bar over tasks.
    overwrite : bool
        Discard an earlier run in ``out_dir`` made with another configuration or seed.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    if fidelity not in FIDELITIES:
        raise ValueError(f"--fidelity {fidelity!r}: allowed {', '.join(FIDELITIES)}")
    if batch is None:
        batch = default_batch(fidelity, device)
    if batch < 1 or batch > 100_000:
        raise ValueError(f"--batch {batch}: must be between 1 and 100000")
    _check_device(device)
    t0 = time.perf_counter()
    sdir, obs_t, digest = _check_inputs(cfg, fidelity, schedule_dir)
    sel = _select_tiles(obs_t, tiles)
    out = Path(out_dir)
    check_out_dir(out, "run", force=overwrite)
    out.mkdir(parents=True, exist_ok=True)
    # The lock covers the whole run, the collection and the final writes included.
    with run_lock(out):
        return _run_locked(cfg, seed, fidelity, sdir, obs_t, digest, sel, out, device, batch,
                           diagnostics, scheduler, n_workers, progress, overwrite, t0)  # fmt: skip


def _check_inputs(cfg: Config, fidelity: str, schedule_dir) -> tuple[Path, pd.DataFrame, str]:
    """Everything a worker will read, checked in the driver before any output is made."""
    sdir = Path(schedule_dir)
    if not sdir.is_dir():
        raise ValueError(f"--schedule {str(sdir)!r}: not a schedule directory")
    missing = [n for n in SCHEDULE_FILES if not (sdir / n).is_file()]
    if missing:
        raise ValueError(f"--schedule {str(sdir)!r}: missing {', '.join(missing)}")
    sched = read_schedule(sdir)  # readable, finite, true and a-priori consistent
    if fidelity == "fast":
        from fastsim.law import load_law

        load_law(cfg.fastsim.calibration_file or None)
    return sdir, sched["obs_true"], schedule_digest(sdir)


def _run_locked(cfg, seed, fidelity, sdir, obs_t, digest, sel, out, device, batch, diagnostics,
                scheduler, n_workers, progress, overwrite, t0) -> dict:  # fmt: skip
    """The body of :func:`run_mission` once its inputs are checked and its folder locked."""
    config_toml = dump_config(cfg)
    config_json = json.dumps(cfg.model_dump(mode="json"), sort_keys=True)
    tasks = [
        TaskSpec(
            task_id=k,
            kind=f"{fidelity}sim",
            params={
                "obs_ids": sel[a : a + batch].tolist(),
                "schedule_dir": str(sdir.resolve()),
                "schedule_digest": digest,
                "config_json": config_json,
                "seed": int(seed),
                "fidelity": fidelity,
                "device": device,
            },
        )
        for k, a in enumerate(range(0, len(sel), batch))
    ]
    extra_tables: dict[str, pd.DataFrame] = {}
    if diagnostics:
        delays, extra_tables = _run_in_process(cfg, seed, fidelity, sdir, obs_t, tasks, device,
                                               progress)  # fmt: skip
        n_skipped, n_workers_used, threads = 0, 0, 1
        steps = int(delays["sim_steps"].sum())
    else:
        fingerprint = {
            "fidelity": fidelity,
            "seed": int(seed),
            "schedule_sha256": digest,
            "model_version": MODEL_VERSION,
            "device": device,
        }
        # An execution setting (when the workers compile), not in the fingerprint.
        env = None
        if scheduler is None:
            env = worker_env(cfg, fidelity, device, len(sel), len(tasks), batch, n_workers)
        result = run_tasks(
            out / "run",
            tasks,
            mission_task,
            fingerprint=fingerprint,
            config_text=config_toml,
            scheduler=scheduler,
            n_workers=n_workers,
            # One torch/BLAS thread per task everywhere, in-process too: the kernels are
            # batched and per-op bound, and a second thread only waits (badly so on a busy
            # machine, where each parallel region stalls for a descheduled thread).
            threads_per_worker=1,
            progress=progress,
            desc=f"{fidelity}sim batches",
            overwrite=overwrite,
            worker_env=env,
        )
        delays = collect(out / "run")
        n_skipped, n_workers_used, threads = (
            result.n_skipped,
            result.n_workers,
            result.threads_per_worker,
        )
        # Throughput counts only the work of this invocation, not parts reused from before.
        ran = set(result.task_ids_run)
        rows = [r for t in tasks if t.task_id in ran for r in t.params["obs_ids"]]
        done = np.isin(delays["obs_id"].to_numpy(), obs_t["obs_id"].to_numpy()[rows])
        steps = int(delays["sim_steps"].to_numpy()[done].sum())
    delays = delays.drop(columns="sim_steps")
    delays = delays.sort_values("obs_id", kind="stable").reset_index(drop=True)
    meta = provenance(
        cfg, seed, f"{fidelity}sim", fidelity=fidelity, schedule_sha256=digest, device=device
    )
    write_parquet(delays, out / "delays.parquet", meta)
    for name, df in extra_tables.items():
        write_parquet(df, out / f"{name}.parquet", {**meta, "table": name})
    write_text_atomic(out / "config.toml", config_toml)
    summary = _summary(cfg, seed, fidelity, device, batch, delays, steps, len(tasks), n_skipped,
                       n_workers_used, threads, digest, time.perf_counter() - t0)  # fmt: skip
    write_json_atomic(out / "summary.json", summary)
    return summary


def _summary(cfg, seed, fidelity, device, batch, delays, steps, n_tasks, n_skipped,
             n_workers_used, threads, digest, wall) -> dict:  # fmt: skip
    """The run's ``summary.json``: counts, throughput of this invocation, provenance."""
    summary = {
        "fidelity": fidelity,
        "n_observations": int(len(delays)),
        "n_lock_loss": int(((delays["flags"] & FLAG_LOCK_LOSS) != 0).sum()),
        "device": device,
        "batch": int(batch),
        "seed": int(seed),
        "wall_s": wall,
        "n_tasks": n_tasks,
        "n_tasks_skipped": int(n_skipped),
        "n_workers": int(n_workers_used),
        "threads_per_worker": int(threads),
        "schedule_sha256": digest,
        "code_version": code_version(),
        "command": command_line(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    unit = "ms" if fidelity == "full" else "steps"
    summary[f"obs_{unit}_simulated"] = steps
    summary[f"obs_{unit}_per_s"] = steps / wall
    if fidelity == "fast":
        summary["step_ms"] = cfg.fastsim.step_ms
    return summary


def _check_device(device: str) -> None:
    """Refuse a device this machine does not have (before anything is written)."""
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"--device {device!r}: CUDA is not available on this machine")
    elif device != "cpu":
        raise ValueError(f"--device {device!r}: allowed cpu or cuda")


def _select_tiles(obs_t: pd.DataFrame, tiles: np.ndarray | None) -> np.ndarray:
    """Row indices of the observations of ``tiles`` (all when None); unknown tiles refused."""
    if tiles is None:
        return np.arange(len(obs_t))
    known = np.unique(obs_t["tile_id"].to_numpy())
    unknown = np.setdiff1d(tiles, known)
    if len(unknown):
        raise ValueError(
            f"--tiles: tile(s) {unknown[:10].tolist()} have no observations in this "
            f"schedule (tile ids run 0..{known.max()})"
        )
    return np.flatnonzero(np.isin(obs_t["tile_id"].to_numpy(), tiles))


def _run_in_process(cfg, seed, fidelity, sdir, obs_t, tasks, device, progress):
    """Diagnostics runs (a few observations): in-process, keeping every per-readout table."""
    import torch
    from tqdm import tqdm

    obs_a = read_parquet(sdir / "schedule_apriori.parquet")
    mags = read_parquet(sdir / "catalog_true.parquet")["mag"].to_numpy(np.float64)
    starts = tile_starts(obs_t) if cfg.errors.walk_mode == "mission" else None
    parts: dict[str, list[pd.DataFrame]] = {
        "delays": [],
        "readouts": [],
        "closure": [],
        "fringes": [],
    }
    # One thread, as in the runner's workers: the kernels are batched and per-op bound.
    torch.set_num_threads(1)
    for task in tqdm(tasks, desc=f"{fidelity}sim batches", disable=not progress):
        ids = np.asarray(task.params["obs_ids"])
        res = _simulate(
            cfg,
            seed,
            fidelity,
            obs_t.iloc[ids].reset_index(drop=True),
            obs_a.iloc[ids].reset_index(drop=True),
            mags,
            device,
            True,
            starts,
        )
        res.delays["sim_steps"] = np.int64(res.obs_ms // len(ids))
        parts["delays"].append(res.delays)
        for name in ("readouts", "closure", "fringes"):
            if getattr(res, name, None) is not None:
                parts[name].append(getattr(res, name))
    delays = pd.concat(parts["delays"], ignore_index=True)
    extra = {n: pd.concat(v, ignore_index=True) for n, v in parts.items() if n != "delays" and v}
    return delays, extra
