"""Benchmark of the grid solution (model §13) on a schedule with synthetic delays.

Measures, each in a fresh process so that peak memory is the solver's own:

1. ``gridfit`` — the whole ``simsim gridfit --synthetic-sigma-nm`` path (read the schedule,
   make the delays, Gauss–Newton to 1e-3 µas, formal errors, scoring, all outputs): wall time,
   peak RSS, the solver's own timings, the catalog errors.
2. ``direct`` — one Gauss–Newton step (the linear system at the a-priori point) solved by the
   tile elimination and the supernodal factor, no formal errors: the reference solution of that
   linear system.
3. ``lsmr`` — ``scipy.sparse.linalg.lsmr`` on the same linear system, written out as the sparse
   whitened Jacobian of all star and tile parameters plus the six gauge rows, columns scaled to
   unit norm (what a user would otherwise reach for), run for a ladder of iteration counts; each
   result is compared with the direct solution, and the first that is within 1e-3 µas (µas/yr)
   on every star parameter gives lsmr's time at equal accuracy.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_gridfit.py --config configs/nominal.toml --out /tmp/bench
    .venv/bin/python benchmarks/bench_gridfit.py --config configs/test.toml --out /tmp/bench_t

``--schedule DIR`` reuses a schedule directory written before (by ``simsim schedule`` or an
earlier run of this script, ``OUT/schedule``) instead of building one, so that runs of two
versions of the code can share it; ``--skip-lsmr`` leaves out step 3 (many minutes at the
nominal scale), for timing the grid fit alone.

The machine is shared: run one nominal-scale benchmark at a time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SIGMA_NM = 0.35
TOL_UAS = 1e-3


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _child(mode: str, args: argparse.Namespace) -> dict:
    """Run one measurement in a fresh interpreter and return its JSON result."""
    cmd = [
        sys.executable,
        __file__,
        "--child",
        mode,
        "--out",
        str(args.out),
        "--seed",
        str(args.seed),
        "--schedule",
        str(args.schedule),
    ]
    if args.blas_threads is not None:
        cmd += ["--blas-threads", str(args.blas_threads)]
    cmd += ["--lsmr-ladder", ",".join(str(k) for k in args.lsmr_ladder)]
    cmd += ["--lsmr-budget-s", str(args.lsmr_budget_s)]
    subprocess.run(cmd, check=True)
    return json.loads((Path(args.out) / f"{mode}.json").read_text())


def _load(out: Path, seed: int, schedule_dir: Path):
    from fullsim.mission.io import read_parquet
    from fullsim.mission.schedule import read_schedule
    from gridfit.synthetic import synthetic_delays

    sched = read_schedule(schedule_dir)
    t_ref = float(sched["meta"]["t_ref_s"])
    path = out / "delays.parquet"
    if path.is_file():
        delays = read_parquet(path)
    else:
        delays, _ = synthetic_delays(
            sched["obs_true"], sched["catalog_true"], t_ref, SIGMA_NM * 1e-9, seed
        )
    return sched, t_ref, delays


def run_gridfit_child(args) -> dict:
    from gridfit.app import run_gridfit

    summary = run_gridfit(
        Path(args.out) / "gridfit_out",
        Path(args.schedule),
        synthetic_sigma_nm=SIGMA_NM,
        seed=args.seed,
        progress=False,
        force=True,
    )
    keep = [
        "n_observations", "n_stars", "n_tiles", "iterations", "update_history_uas",
        "chi2_reduced", "err_lon_uas", "err_lat_uas", "err_pos_uas", "err_pm_lon_uas_per_yr",
        "err_pm_lat_uas_per_yr", "err_plx_uas", "actual_over_formal_pos",
        "actual_over_formal_pm", "actual_over_formal_plx", "formal_pos_median_uas",
        "formal_pm_median_uas_per_yr", "formal_plx_median_uas", "rotation_removed_uas",
        "spin_removed_uas_per_yr", "wall_s", "peak_rss_mb", "timings", "condition",
        "max_last_update_uas", "message",
    ]  # fmt: skip
    return {k: summary[k] for k in keep}


def direct_child(args) -> dict:
    from fullsim.mission.io import write_parquet
    from fullsim.mission.sky import catalog_params
    from gridfit.solver import solve

    sched, t_ref, delays = _load(Path(args.out), args.seed, Path(args.schedule))
    write_parquet(delays, Path(args.out) / "delays.parquet", {"stage": "bench"})
    t0 = time.perf_counter()
    sol = solve(
        delays, sched["catalog_apriori"], t_ref, sched["obs_apriori"], max_iterations=1,
        formal_errors=False, diagnostics=False, blas_threads=args.blas_threads,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    ap = catalog_params(
        sched["catalog_apriori"].set_index("star_id").loc[sol.star_id].reset_index()
    )
    dx = sol.params - ap
    dx[:, 0] = (np.mod(dx[:, 0] + np.pi, 2 * np.pi) - np.pi) * np.cos(ap[:, 1])
    np.savez(Path(args.out) / "direct.npz", star_id=sol.star_id, dx=dx)
    return {"wall_s": wall, "timings": sol.timings, "peak_rss_mb": _rss_mb()}


def linear_system(delays, catalog, schedule, t_ref):
    """The whitened sparse Jacobian (stars, then tiles) at the a-priori point, its residuals
    and the six gauge rows, as the solver linearises the first iteration."""
    from scipy.sparse import coo_matrix

    from fullsim.mission.sky import catalog_params
    from gridfit.model import model_and_partials, orthonormal_axes
    from gridfit.solver import gauge_modes

    star_ids, s_idx = np.unique(delays["star_id"].to_numpy(), return_inverse=True)
    tile_ids, t_first, t_idx = np.unique(
        delays["tile_id"].to_numpy(), return_index=True, return_inverse=True
    )
    p = catalog_params(catalog.set_index("star_id").loc[star_ids].reset_index())
    B = delays[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy()
    srows = schedule.drop_duplicates("tile_id").set_index("tile_id").loc[tile_ids]
    zb = srows[["boresight_x", "boresight_y", "boresight_z"]].to_numpy()
    x, y, z = orthonormal_axes(B[t_first], zb)
    L = np.linalg.norm(B, axis=1)
    d, A, T = model_and_partials(
        p[s_idx], delays["t_mid_s"].to_numpy(), t_ref, x[t_idx], y[t_idx], z[t_idx], L,
        np.zeros(len(delays)),
    )  # fmt: skip
    w = 1.0 / delays["sigma_m"].to_numpy()
    n_obs, n_s, n_t = len(delays), len(star_ids), len(tile_ids)
    rows = np.repeat(np.arange(n_obs), 8)
    cols = np.concatenate(
        [5 * s_idx[:, None] + np.arange(5), 5 * n_s + 3 * t_idx[:, None] + np.arange(3)], axis=1
    ).ravel()
    vals = (np.concatenate([A, T[:, :3]], axis=1) * w[:, None]).ravel()
    J = coo_matrix((vals, (rows, cols)), shape=(n_obs, 5 * n_s + 3 * n_t)).tocsr()
    r = (delays["delay_m"].to_numpy() - d) * w
    G = gauge_modes(p)
    return J, r, G, star_ids


def lsmr_child(args) -> dict:
    from scipy.sparse import csr_matrix, diags, vstack
    from scipy.sparse.linalg import lsmr

    from fullsim.mission.sky import UAS_RAD
    from gridfit._threads import blas_threads

    sched, t_ref, delays = _load(Path(args.out), args.seed, Path(args.schedule))
    ref = np.load(Path(args.out) / "direct.npz")
    t0 = time.perf_counter()
    J, r, G, star_ids = linear_system(delays, sched["catalog_apriori"], sched["obs_apriori"], t_ref)
    n_x = G.shape[0]
    # Gauge rows Gᵀ δ = 0 (the a-priori point meets them), weighted to the column scale.
    colnorm = np.sqrt(np.asarray(J.multiply(J).sum(axis=0))).ravel()
    wg = np.sqrt(np.mean(colnorm[:n_x] ** 2))
    Grows = csr_matrix(np.pad(G.T * wg, ((0, 0), (0, J.shape[1] - n_x))))
    Aaug = vstack([J, Grows]).tocsr()
    colnorm = np.sqrt(np.asarray(Aaug.multiply(Aaug).sum(axis=0))).ravel()
    D = diags(1.0 / colnorm)
    As = (Aaug @ D).tocsr()
    b = np.concatenate([r, np.zeros(6)])
    build_s = time.perf_counter() - t0
    order = np.searchsorted(star_ids, ref["star_id"])
    want = ref["dx"]
    ladder = []

    def attempt(k: int) -> dict:
        t1 = time.perf_counter()
        with blas_threads(args.blas_threads):
            res = lsmr(As, b, atol=0.0, btol=0.0, conlim=0.0, maxiter=int(k))
        dt = time.perf_counter() - t1
        x = res[0] / colnorm
        got = x[:n_x].reshape(-1, 5)[order]
        err = float(np.abs(got - want).max() / UAS_RAD)
        ladder.append({"iterations": int(res[2]), "seconds": dt, "max_star_error_uas": err})
        print(f"  lsmr {int(res[2]):6d} it  {dt:8.1f} s  max error {err:.3g} µas", flush=True)
        return ladder[-1]

    reached, failed = None, None
    spent = 0.0
    for k in args.lsmr_ladder:
        step = attempt(k)
        spent += step["seconds"]
        if step["max_star_error_uas"] < TOL_UAS:
            reached = step
            break
        failed = step
        if spent > args.lsmr_budget_s:
            break
    # Narrow the factor-of-two ladder down to ~10 % in the iteration count needed.
    if reached is not None and failed is not None:
        lo, hi = failed["iterations"], reached["iterations"]
        while hi > 1.1 * lo:
            step = attempt(int(np.sqrt(lo * hi)))
            if step["max_star_error_uas"] < TOL_UAS:
                hi, reached = step["iterations"], step
            else:
                lo = step["iterations"]
    return {
        "build_s": build_s,
        "ladder": ladder,
        "reached": reached,
        "n_rows": int(As.shape[0]),
        "n_cols": int(As.shape[1]),
        "nnz": int(As.nnz),
        "peak_rss_mb": _rss_mb(),
    }


def machine() -> dict:
    cpu = ""
    try:
        for ln in open("/proc/cpuinfo"):
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import scipy

    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gb": round(mem_gb, 1),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "load_average_at_start": os.getloadavg(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "nominal.toml"))
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--blas-threads", type=int, default=1)
    ap.add_argument("--lsmr-ladder", default="500,1000,2000,4000,8000,16000,32000")
    ap.add_argument("--lsmr-budget-s", type=float, default=900.0)
    ap.add_argument("--schedule", default=None, help="reuse this schedule directory")
    ap.add_argument("--skip-lsmr", action="store_true", help="time the grid fit only")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.lsmr_ladder = [int(k) for k in str(args.lsmr_ladder).split(",")]
    out = Path(args.out)
    if args.child:
        fn = {"gridfit": run_gridfit_child, "direct": direct_child, "lsmr": lsmr_child}[args.child]
        res = fn(args)
        (out / f"{args.child}.json").write_text(json.dumps(res, indent=2))
        return

    from fullsim.mission.config import dump_config, load_config
    from fullsim.mission.io import write_text_atomic
    from fullsim.mission.schedule import make_schedule, write_schedule

    out.mkdir(parents=True, exist_ok=True)
    info = {"machine": machine(), "config": args.config, "seed": args.seed,
            "sigma_nm": SIGMA_NM, "blas_threads": args.blas_threads}  # fmt: skip
    if args.schedule is None:
        args.schedule = str(out / "schedule")
        cfg = load_config(args.config)
        t0 = time.perf_counter()
        sched = make_schedule(cfg, cfg.run.seed)
        write_schedule(sched, cfg, out / "schedule", cfg.run.seed)
        write_text_atomic(out / "schedule" / "config.toml", dump_config(cfg))
        info["schedule_s"] = time.perf_counter() - t0
        n_obs = len(sched.obs_true)
        print(f"schedule: {n_obs} observations ({info['schedule_s']:.1f} s)", flush=True)
        del sched
    info["schedule"] = args.schedule
    info["gridfit"] = _child("gridfit", args)
    g = info["gridfit"]
    print(
        f"gridfit: {g['wall_s']:.1f} s, peak {g['peak_rss_mb']:.0f} MB, {g['iterations']} "
        f"iterations, err_pos {g['err_pos_uas']:.3f} µas",
        flush=True,
    )
    info["direct"] = _child("direct", args)
    print(f"direct one step: {info['direct']['wall_s']:.1f} s", flush=True)
    if args.skip_lsmr:
        (out / "bench_gridfit.json").write_text(json.dumps(info, indent=2))
        print(json.dumps({"timings": g["timings"], "peak_rss_mb": g["peak_rss_mb"]}, indent=2))
        print(f"results in {out / 'bench_gridfit.json'}")
        return
    info["lsmr"] = _child("lsmr", args)
    lm = info["lsmr"]
    if lm["reached"]:
        info["ratio_lsmr_over_gridfit"] = lm["reached"]["seconds"] / g["timings"]["total_s"]
        info["ratio_lsmr_over_direct_step"] = lm["reached"]["seconds"] / info["direct"]["wall_s"]
    else:
        last = lm["ladder"][-1]
        info["ratio_lsmr_over_gridfit_lower_bound"] = last["seconds"] / g["timings"]["total_s"]
        info["ratio_lsmr_over_direct_step_lower_bound"] = last["seconds"] / info["direct"]["wall_s"]
    (out / "bench_gridfit.json").write_text(json.dumps(info, indent=2))
    print(json.dumps({k: v for k, v in info.items() if k.startswith("ratio")}, indent=2))
    print(f"results in {out / 'bench_gridfit.json'}")


if __name__ == "__main__":
    main()
