"""Three probes of the full simulator's costs (not a test: run by hand, one core).

    taskset -c 1 .venv/bin/python benchmarks/probe_full.py dispatch
    taskset -c 1 .venv/bin/python benchmarks/probe_full.py ops [BATCH [INTEGRATION_S]]
    taskset -c 1 .venv/bin/python benchmarks/probe_full.py settle [BATCH [INTEGRATION_S]]

``dispatch``: µs per call of a five-operation elementwise function on ``[1024, 3]`` float64,
eager, through :func:`fullsim.compiled.fused` and through a bare ``torch.compile`` (with and
without guard evaluation): what one compiled call costs beside one eager operation.

``ops``: torch calls per simulated millisecond of an eager batch (default 128 observations ×
0.5 s of the nominal configuration), counted by a ``TorchFunctionMode`` and grouped by the
calling function of the project.

``settle``: the exact Poisson settle (``fullsim.white._poisson_exact``) on the inputs captured
from one fused batch (default 1024 × 0.2 s): calls, cells, its time per simulated
millisecond and per observation-millisecond, the μ quantiles of its cells, and the time of
``torch.special.gammaincc`` and ``torch.lgamma`` on one median-sized call.
"""

from __future__ import annotations

import collections
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
NOMINAL = os.path.join(os.path.dirname(__file__), "..", "configs", "nominal.toml")


def _us_per_call(fn, args, n: int = 20000) -> float:
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(n):
            fn(*args)
        best = min(best, (time.perf_counter() - t) / n * 1e6)
    return best


def _batch(n_obs: int, integ: float):
    from bench_sim import _rows

    from fullsim.mission.config import load_config
    from fullsim.mission.schedule import make_schedule

    cfg = load_config(NOMINAL).with_overrides(
        schedule={"n_tiles": max(400, n_obs // 10), "integration_s": integ}
    )
    return cfg, _rows(make_schedule(cfg), n_obs)


def dispatch() -> None:
    os.environ["SIMSIM_COMPILE"] = "1"
    import torch

    from fullsim.compiled import fused

    def f(a, b, c):
        return a * b + c * 2.0 - a / (b + 3.0)

    x = [torch.rand(1024, 3, dtype=torch.float64) for _ in range(3)]
    g = fused(f)
    bare = torch.compile(f, dynamic=True, fullgraph=True)
    for _ in range(3):
        g(*x), bare(*x)
    print(f"eager (5 ops) {_us_per_call(f, x):.1f} µs, fused {_us_per_call(g, x):.1f} µs, "
          f"bare torch.compile {_us_per_call(bare, x):.1f} µs")  # fmt: skip
    with torch.compiler.set_stance(skip_guard_eval_unsafe=True):
        print(f"guards skipped: fused {_us_per_call(g, x):.1f} µs, "
              f"bare {_us_per_call(bare, x):.1f} µs")  # fmt: skip


def ops(n_obs: int, integ: float) -> None:
    os.environ["SIMSIM_COMPILE"] = "0"  # the mode's frame walk cannot be traced by dynamo
    import torch
    from torch.overrides import TorchFunctionMode

    from fullsim.run import simulate_batch

    torch.set_num_threads(1)
    cfg, (rt, ra, gm) = _batch(n_obs, integ)
    simulate_batch(cfg, 1, rt, ra, gm)
    count: collections.Counter = collections.Counter()

    class Count(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            f = sys._getframe(1)
            while f is not None and "torch" in f.f_code.co_filename.split(os.sep)[-3:-1]:
                f = f.f_back  # the project's caller, not torch's own Python
            name = "?" if f is None else f"{os.path.basename(f.f_code.co_filename)}:" \
                                         f"{f.f_code.co_name}"  # fmt: skip
            count[name] += 1
            return func(*args, **(kwargs or {}))

    with Count():
        simulate_batch(cfg, 1, rt, ra, gm)
    n_ms = round(integ * 1000)
    print(f"{sum(count.values()) / n_ms:.0f} torch calls per simulated ms (eager, batch {n_obs})")
    for name, v in count.most_common(20):
        print(f"{v / n_ms:8.1f}  {name}")


def settle(n_obs: int, integ: float) -> None:
    os.environ["SIMSIM_COMPILE"] = "1"
    import torch

    import fullsim.white as white
    from fullsim.run import simulate_batch

    torch.set_num_threads(1)
    cfg, (rt, ra, gm) = _batch(n_obs, integ)
    simulate_batch(cfg, 1, rt, ra, gm)  # compile
    captured = []
    exact = white._poisson_exact

    def capture(k, mu, z):
        captured.append((k.clone(), mu.clone(), z.clone()))
        return exact(k, mu, z)

    white._poisson_exact = capture
    try:
        simulate_batch(cfg, 1, rt, ra, gm)
    finally:
        white._poisson_exact = exact
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for k, mu, z in captured:
            exact(k.clone(), mu, z)
        best = min(best, time.perf_counter() - t)
    n_ms = round(integ * 1000)
    sizes = sorted(c[1].numel() for c in captured)
    mu = torch.cat([c[1] for c in captured])
    q = torch.quantile(mu, torch.tensor([0.1, 0.5, 0.9, 0.99], dtype=torch.float64)).tolist()
    print(f"{len(captured)} calls, {sum(sizes)} cells (median {sizes[len(sizes) // 2]} per call)"
          f"; {best * 1e3:.1f} ms for {n_ms} ms of {n_obs} observations = "
          f"{best / n_ms / n_obs * 1e9:.0f} ns per obs-ms")  # fmt: skip
    print("μ quantiles 10/50/90/99 %: " + ", ".join(f"{v:.2f}" for v in q))
    k, mu1, _ = next(c for c in captured if c[1].numel() == sizes[len(sizes) // 2])
    print(f"on one median call: gammaincc "
          f"{_us_per_call(lambda: torch.special.gammaincc(k + 1, mu1), (), 2000):.1f} µs, "
          f"lgamma {_us_per_call(lambda: torch.lgamma(k + 1), (), 2000):.1f} µs")  # fmt: skip


def main() -> None:
    args = sys.argv[1:]
    if not args or args[0] not in ("dispatch", "ops", "settle"):
        raise SystemExit("usage: probe_full.py dispatch | ops [BATCH [S]] | settle [BATCH [S]]")
    if args[0] == "dispatch":
        dispatch()
        return
    default = (128, 0.5) if args[0] == "ops" else (1024, 0.2)
    n_obs = int(args[1]) if len(args) > 1 else default[0]
    integ = float(args[2]) if len(args) > 2 else default[1]
    (ops if args[0] == "ops" else settle)(n_obs, integ)


if __name__ == "__main__":
    main()
