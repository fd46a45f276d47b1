"""Throughput of the full simulator and of the surrogate (not a test: run by hand).

    .venv/bin/python benchmarks/bench_sim.py [--quick] [--out benchmarks/sim_results.json]

Full simulator: observation-milliseconds per second per CPU core (one torch thread) at batch
sizes 1, 64 and 512, all errors on, three interferometers, nominal configuration with the
integration shortened to ``--span-s`` so every batch runs a bounded time; the batch-1 run is
the baseline of the ratios.  Surrogate: observation-steps per second per core at τ = 10 and
100 ms at batch 512, the speed-up over the full simulator in simulated observation time, and
the projected wall time of the nominal campaign on this machine's cores (workers × 1 thread).
Every figure comes from one run of this script, so the ratios compare like with like.

Floor.  The same run measures the primitive costs on the same device and thread count (one
torch thread): a Poisson variate at mean 30 (the cheapest of numpy's generator, torch.poisson
and the project's exact inversion ``poisson_from_normal`` plus the normal it inverts, counted at
the cheapest normal's cost; fused where ``--compile on``), a standard normal
(numpy's generator, as the keyed streams draw them), a float64 cosine and one elementwise
multiply-add, each on 10⁶ elements.  The floor of a simulator is the work no implementation can
avoid, counted from the model (``--device cuda`` counts the same):

- full simulator, per observation-millisecond: 2 guides × n_bins × n_cells Poisson variates and
  as many readout normals (the guides are read every ms), the science interferometer's
  n_bins × n_cells of each every N_co ms (N_co = 1 is counted: the bright case), 38 + 3 + 1
  metrology normals, and 3 × n_bins × n_cells cosines of the expected fringes (one per cell per
  millisecond: the sub-step phases of a cell come from one cosine by the addition theorem);
- surrogate, per observation-step: its normals only (17 mapped gauge white errors, 3 delay
  lines, 1 roll, 3 white-light errors and 41 walk knots every 100 ms); the vibration sinusoids
  can be advanced by recurrence and everything else is a few elementwise operations.  (Before
  model 2026.12.5 the surrogate drew 38 gauge normals per step and the floor counted them:
  the gauges reach DP only through its 38 × 18 map of rank 17, whose law 17 normals give
  exactly, so the floor itself was lowered; a fraction of this floor is not comparable with
  one of the old.)

Each simulator's throughput is reported as the fraction floor time / measured time.

Repeats.  ``--repeat N`` times every simulator call N times and keeps the fastest, as the
primitives are (best of five): on a shared host the noise only ever adds time, so the best of
a few calls is the figure that moves least between runs (the results record N).

Allocator.  By default the process first sets glibc's allocator as ``simsim`` sets it in its
own process and in every runner worker (``studies.allocator.tune_allocator``: a 256 MiB top
pad, so the simulators' freed temporaries are not page-faulted in again), so the figures are
those of a run; ``--allocator plain`` leaves it alone.  An older commit's package without
``tune_allocator`` runs plain, as its users ran it; the results record which.

Fused kernels.  ``--compile on`` runs both simulators with their fused CPU kernels
(``fullsim.compiled``, the same bits as eager), compiled by one untimed call on the whole batch
first, as a process runs them after its first minute of simulation (a campaign's workers, a
full-simulator batch of nominal length); ``off`` (the default) times the eager kernels, as a
short process runs them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import torch

from fastsim.run import simulate_batch_fast
from fullsim.mission.config import load_config
from fullsim.mission.schedule import make_schedule
from fullsim.run import simulate_batch


def _rows(sched, n):
    rt = sched.obs_true.iloc[:n].reset_index(drop=True)
    ra = sched.obs_apriori.iloc[:n].reset_index(drop=True)
    gm = sched.catalog_true["mag"].to_numpy()[np.stack([rt.guide_a_id, rt.guide_b_id], 1)]
    return rt, ra, gm


def _time(fn, repeat=1):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        res = fn()
        best = min(best, time.perf_counter() - t)
    return best, res


def _ns_per_element(fn, n: int = 1_000_000, repeat: int = 5) -> float:
    fn(n)  # warm-up
    best, _ = _time(lambda: fn(n), repeat)
    return 1e9 * best / n


def primitive_costs(device: str = "cpu") -> dict:
    """ns per element of the primitives of the floor (see the module docstring)."""
    from fullsim.white import poisson_from_normal

    dev = torch.device(device)
    rng = np.random.default_rng(0)
    x = torch.rand(1_000_000, dtype=torch.float64, device=dev)
    mu = torch.full((1_000_000,), 30.0, dtype=torch.float64, device=dev)
    z = torch.randn(1_000_000, dtype=torch.float64, device=dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    def timed(f):
        def g(n):
            out = f(n)
            sync()
            return out

        return g

    out = {
        "normal_numpy": _ns_per_element(lambda n: rng.standard_normal(n)),
        "normal_torch": _ns_per_element(
            timed(lambda n: torch.randn(n, dtype=torch.float64, device=dev))
        ),
        "poisson_numpy": _ns_per_element(lambda n: rng.poisson(30.0, n)),
        "poisson_torch": _ns_per_element(timed(lambda n: torch.poisson(mu[:n]))),
        # The inversion on pre-drawn normals; its normal is added below at the cheapest
        # normal's cost (the simulators draw them from numpy's keyed streams).
        "poisson_inversion": _ns_per_element(timed(lambda n: poisson_from_normal(mu[:n], z[:n]))),
        "cos": _ns_per_element(timed(lambda n: torch.cos(x[:n]))),
        "fma": _ns_per_element(timed(lambda n: x[:n] * 1.0000001 + 0.5)),
    }
    out["normal"] = min(out["normal_numpy"], out["normal_torch"])
    out["poisson_inversion"] += out["normal"]
    out["poisson"] = min(out["poisson_numpy"], out["poisson_torch"], out["poisson_inversion"])
    return out


def floors_ns(cfg, prim: dict, tau_ms: float) -> dict:
    """Floor time of one full-simulator observation-ms and one surrogate step at ``tau_ms``."""
    ins = cfg.instrument
    cells = ins.n_bins * ins.substeps
    full = (
        (2 + 1) * cells * (prim["poisson"] + prim["normal"])
        + 42 * prim["normal"]
        + 3 * cells * prim["cos"]
    )
    # The surrogate's normals per step: 17 mapped gauge white errors (8 closure + 9 baseline
    # directions of DP's map; model 2026.12.5, 38 before), 3 delay lines, 1 roll, 3 white
    # light, and 41 walk channels per 100 ms knot.
    walk_per_step = 41.0 * tau_ms / 100.0 if tau_ms < 100 else 41.0
    fast = (17 + 3 + 1 + 3 + walk_per_step) * prim["normal"]
    return {"full_ns_per_obs_ms": full, "fast_ns_per_obs_step": fast}


def _bench_fast(args, cfg, sched, prim, dev, results, best_b, n_obs_nominal) -> None:
    """The surrogate at τ = 10 and 100 ms: throughput, floor fraction, projected campaign."""
    for tau in (10, 100):
        fcfg = cfg.with_overrides(
            fastsim={"step_ms": float(tau)}, schedule={"integration_s": 3.0 if args.quick else 30.0}
        )
        rt, ra, gm = _rows(sched, args.fast_batch)
        simulate_batch_fast(fcfg, 1, rt.iloc[:2], ra.iloc[:2], gm[:2], device=dev)
        if args.compile == "on":  # compile (or load) the fused kernels for this batch's shapes
            simulate_batch_fast(fcfg, 1, rt, ra, gm, device=dev)
        dt, res = _time(
            lambda rt=rt, ra=ra, gm=gm, c=fcfg: simulate_batch_fast(c, 1, rt, ra, gm, device=dev),
            args.repeat,
        )
        rate = res.obs_ms / dt
        floor_fast = floors_ns(cfg, prim, float(tau))["fast_ns_per_obs_step"]
        steps_per_obs = res.obs_ms / len(rt)
        nominal_steps = n_obs_nominal * (30000 // tau + max(1, -(-50 // tau)))
        cores = os.cpu_count() or 1
        # Simulated observation time per wall second, relative to fullsim's best batch.
        sim_ms_per_s = rate * tau
        results["fast"][str(tau)] = {
            "obs_steps": res.obs_ms,
            "steps_per_obs": steps_per_obs,
            "wall_s": dt,
            "obs_steps_per_s": rate,
            "simulated_obs_ms_per_s": sim_ms_per_s,
            "speedup_over_fullsim_best": sim_ms_per_s / results["full"][best_b]["obs_ms_per_s"],
            "nominal_obs": n_obs_nominal,
            "nominal_steps": nominal_steps,
            "projected_nominal_wall_s": nominal_steps / (rate * cores),
            "floor_ns_per_obs_step": floor_fast,
            "fraction_of_floor": floor_fast * 1e-9 * rate,
        }
        print(f"fastsim tau {tau:3d} ms, batch {len(rt)}: {rate:9.0f} obs-steps/s per core; "
              f"nominal campaign projected {nominal_steps / (rate * cores) / 60:.1f} min on "
              f"{cores} cores; {sim_ms_per_s / results['full'][best_b]['obs_ms_per_s']:.0f}x "
              f"fullsim in simulated time; {floor_fast * 1e-9 * rate:.2f} of the floor "
              f"({floor_fast:.0f} ns per step)", flush=True)  # fmt: skip


def _set_allocator(mode: str) -> str:
    """Set glibc's allocator as ``simsim`` does in its processes (``mode`` "tuned") and say what
    was done: "tuned", "plain", or "plain (no tune_allocator in this package)" for an older
    commit's package, which its users ran untuned."""
    if mode == "plain":
        return "plain"
    import importlib.util

    import studies

    # The package's own module only: with PYTHONPATH on an older tree, an editable install's
    # finder would still resolve a module that tree lacks from the installed checkout.
    spec = importlib.util.find_spec("studies.allocator")
    own = spec is not None and spec.origin is not None
    if not own or os.path.dirname(spec.origin) != os.path.dirname(studies.__file__):
        return "plain (no tune_allocator in this package)"
    from studies.allocator import tune_allocator

    return "tuned" if tune_allocator() else "plain (not glibc)"


def _parse_args() -> argparse.Namespace:
    """The command line (module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter spans (a smoke run)")
    ap.add_argument("--span-s", type=float, default=None, help="integration per observation, s")
    ap.add_argument("--batches", default="1,64,512", help="fullsim batch sizes")
    ap.add_argument("--fast-batch", type=int, default=512, help="surrogate batch size")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="time every simulator call this many times and keep the fastest (a noisy host "
        "only adds time, so the best of a few is the steadiest figure; default 1)",
    )
    ap.add_argument("--out", default="benchmarks/sim_results.json")
    ap.add_argument(
        "--full-only",
        action="store_true",
        help="the full simulator only (e.g. to time an older commit's package with this script)",
    )
    ap.add_argument(
        "--allocator",
        choices=("tuned", "plain"),
        default="tuned",
        help="tuned: glibc's allocator as simsim's processes and workers set it "
        "(studies.allocator.tune_allocator), where the package has it; plain: untouched",
    )
    ap.add_argument(
        "--compile",
        choices=("off", "on"),
        default="off",
        help="kernels: off = eager (a short process), on = fused (fullsim.compiled; a long-lived "
        "one), compiled by one untimed call on each batch first",
    )
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error(f"--repeat must be at least 1, got {args.repeat}")
    return args


def main() -> None:
    args = _parse_args()
    os.environ["SIMSIM_COMPILE"] = "1" if args.compile == "on" else "0"
    dev = args.device
    torch.set_num_threads(1)
    allocator = _set_allocator(args.allocator)
    span = args.span_s or (0.3 if args.quick else 1.0)
    base = load_config("configs/nominal.toml")
    # Enough tiles for the largest batch (~12.8 observations per tile).
    n_need = max([int(b) for b in args.batches.split(",")] + [args.fast_batch])
    cfg = base.with_overrides(schedule={"n_tiles": max(400, n_need // 10), "integration_s": span})
    sched = make_schedule(cfg)
    batches = [int(b) for b in args.batches.split(",")]
    results = {
        "command": "python benchmarks/bench_sim.py " + " ".join(sys.argv[1:]),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cores": os.cpu_count(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "loadavg_start": os.getloadavg(),
        },
        "span_s": span,
        "repeat": args.repeat,
        "device": dev,
        "allocator": allocator,
        "compile": args.compile,
        "primitives_ns": primitive_costs(dev),
        "full": {},
        "fast": {},
    }
    prim = results["primitives_ns"]
    print("primitives (ns/element): " + ", ".join(f"{k} {v:.1f}" for k, v in prim.items()))
    floor_full = floors_ns(cfg, prim, 10.0)["full_ns_per_obs_ms"]
    for b in batches:
        rt, ra, gm = _rows(sched, b)
        simulate_batch(cfg, 1, rt.iloc[:1], ra.iloc[:1], gm[:1], device=dev)  # warm-up
        if args.compile == "on":  # compile (or load) the fused kernels for this batch's shapes
            simulate_batch(cfg, 1, rt, ra, gm, device=dev)
        dt, res = _time(
            lambda rt=rt, ra=ra, gm=gm: simulate_batch(cfg, 1, rt, ra, gm, device=dev), args.repeat
        )
        rate = res.obs_ms / dt
        frac = floor_full * 1e-9 * rate
        results["full"][str(b)] = {"obs_ms": res.obs_ms, "wall_s": dt, "obs_ms_per_s": rate,
                                   "fraction_of_floor": frac}  # fmt: skip
        print(f"fullsim batch {b:4d}: {res.obs_ms:8d} obs-ms in {dt:7.2f} s -> "
              f"{rate:9.0f} obs-ms/s per core, {frac:.2f} of the floor "
              f"({floor_full / 1e3:.1f} µs per obs-ms)", flush=True)  # fmt: skip
    ref = results["full"][str(batches[0])]["obs_ms_per_s"]
    best_b = max(results["full"], key=lambda k: results["full"][k]["obs_ms_per_s"])
    for v in results["full"].values():
        v[f"ratio_to_batch_{batches[0]}"] = v["obs_ms_per_s"] / ref
    results["full_best_batch"] = int(best_b)

    if args.full_only:
        _write(args, results)
        return
    nominal = make_schedule(base)
    n_obs_nominal = len(nominal.obs_true)
    _bench_fast(args, cfg, sched, prim, dev, results, best_b, n_obs_nominal)
    # The nominal full-simulator campaign on this device (one process, best batch).
    full_obs_ms = n_obs_nominal * (30_000 + cfg.instrument.lead_in_ms)
    best_rate = results["full"][best_b]["obs_ms_per_s"]
    workers = 1 if dev.startswith("cuda") else (os.cpu_count() or 1)
    results["projected_nominal_fullsim_wall_s"] = full_obs_ms / (best_rate * workers)
    hours = full_obs_ms / (best_rate * workers) / 3600
    unit = "GPU" if dev.startswith("cuda") else "core(s)"
    print(f"nominal full-simulator campaign projected {hours:.1f} h on {workers} {unit}")
    _write(args, results)


def _write(args, results: dict) -> None:
    results["machine"]["loadavg_end"] = os.getloadavg()
    with open(args.out, "w") as fh:
        json.dump(results, fh, indent=2)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
