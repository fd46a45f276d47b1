"""Task functions for tests/studies/test_runner.py (a module of its own, so that Dask workers
import it by name as ``tests.runner_tasks``).

Also a small driver, ``python -c "from tests import runner_tasks; runner_tasks.main()" ARGS``,
that the kill-and-resume test starts as a subprocess and SIGKILLs part-way.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from fullsim.mission.rng import stream
from studies.runner import TaskSpec, run_tasks

#: Seconds each task sleeps (read from the environment so that it is not part of the task spec).
SLEEP_ENV = "SIMSIM_TEST_TASK_SLEEP_S"


def seeded_table(task: TaskSpec) -> pd.DataFrame:
    """A deterministic table per task: Gaussian values from the (seed, task id) stream."""
    time.sleep(float(os.environ.get(SLEEP_ENV, "0")))
    seed = int(task.params["seed"])
    n_rows = int(task.params.get("n_rows", 40))
    rng = stream(seed, "test.runner", task.task_id)
    return pd.DataFrame(
        {
            "task_id": np.full(n_rows, task.task_id, dtype=np.int64),
            "row": np.arange(n_rows, dtype=np.int64),
            "value_m": rng.standard_normal(n_rows),
            "flag": rng.random(n_rows) < 0.5,
            "label": [f"t{task.task_id}-r{i}" for i in range(n_rows)],
        }
    )


def reference_table(tasks: list[TaskSpec]) -> pd.DataFrame:
    """What a run over ``tasks`` must collect to, built without the runner."""
    return pd.concat([seeded_table(t) for t in tasks], ignore_index=True)


def must_not_run(task: TaskSpec) -> pd.DataFrame:
    """A task function for reruns that must skip everything."""
    raise AssertionError(f"task {task.task_id} was run again")


def fails_at(task: TaskSpec) -> pd.DataFrame:
    """Like :func:`seeded_table` but raises for the task id ``params['fail_id']``."""
    if task.task_id == task.params["fail_id"]:
        raise RuntimeError(f"planted failure in task {task.task_id}")
    return seeded_table(task)


#: Size and count of the temporaries :func:`page_fault_report` allocates: far above glibc's
#: static 128 KiB mmap threshold, below its dynamic 32 MiB ceiling, and below the 4 MiB from
#: which numpy asks for transparent huge pages (a huge page would turn 512 faults into one,
#: depending on where the mapping happens to be aligned).
ALLOC_BYTES = 2 << 20
N_ALLOCS = 50


def page_faults_per_allocation() -> float:
    """Minor page faults per allocate-touch-free cycle of a 2 MiB array in this thread.

    With glibc's dynamic mmap threshold the first freed block raises the threshold and later
    cycles reuse heap memory (~10 faults measured); with the threshold frozen (any
    ``MALLOC_*`` tunable set) every cycle maps fresh pages and faults each one in
    (~ALLOC_BYTES / 4096).
    """
    import resource

    who = getattr(resource, "RUSAGE_THREAD", resource.RUSAGE_SELF)
    n = ALLOC_BYTES // 8
    np.ones(n)  # the first cycle may fault whatever the setting
    before = resource.getrusage(who).ru_minflt
    for _ in range(N_ALLOCS):
        np.ones(n)
    return (resource.getrusage(who).ru_minflt - before) / N_ALLOCS


#: Temporaries of :func:`heap_churn_faults`, float64 elements: 3.6–24 MB, the sizes of a
#: surrogate task's, below glibc's 32 MiB mmap ceiling, so they come from the heap.
CHURN_ELEMENTS = (900_000, 1_800_000, 450_000, 2_500_000, 3_000_000, 1_200_000)


def heap_churn_faults(n_cycles: int = 10) -> float:
    """Minor page faults per cycle of a simulator-like churn of heap temporaries in this thread.

    Each cycle allocates the arrays of :data:`CHURN_ELEMENTS`, frees the second before the last
    two are made, then frees all: the freed memory ends at the heap's top, more than the trim
    threshold, so glibc's defaults hand it back to the OS and the next cycle faults it in again
    (~3000 faults per cycle measured); with :func:`studies.allocator.tune_allocator` the top pad
    keeps it (0 measured).  Three cycles first, which may fault whatever the setting.
    """
    import resource

    who = getattr(resource, "RUSAGE_THREAD", resource.RUSAGE_SELF)

    def cycle() -> None:
        first = [np.ones(n) for n in CHURN_ELEMENTS[:4]]
        del first[1]
        last = [np.ones(n) for n in CHURN_ELEMENTS[4:]]
        del first, last

    for _ in range(3):
        cycle()
    before = resource.getrusage(who).ru_minflt
    for _ in range(n_cycles):
        cycle()
    return (resource.getrusage(who).ru_minflt - before) / n_cycles


def page_fault_report(task: TaskSpec) -> pd.DataFrame:
    """Page faults per 2 MiB temporary and per heap-churn cycle on a worker, with the allocator
    variable it started with."""
    return pd.DataFrame(
        {
            "task_id": [task.task_id],
            "faults_per_alloc": [page_faults_per_allocation()],
            "churn_faults_per_cycle": [heap_churn_faults()],
            "malloc_trim_threshold": [os.environ.get("MALLOC_TRIM_THRESHOLD_", "")],
        }
    )


def thread_report(task: TaskSpec) -> pd.DataFrame:
    """The thread settings a task sees on its worker."""
    import torch

    env = {var: os.environ.get(var, "") for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    # The environment the process was started with (BLAS reads it when numpy is imported, which
    # may precede any change made inside the process).
    initial = {}
    with contextlib.suppress(OSError):
        raw = Path("/proc/self/environ").read_bytes().split(b"\0")
        initial = dict(item.decode().split("=", 1) for item in raw if b"=" in item)
    return pd.DataFrame(
        {
            "task_id": [task.task_id],
            "pid": [os.getpid()],
            "torch_threads": [torch.get_num_threads()],
            "omp_num_threads": [env["OMP_NUM_THREADS"]],
            "mkl_num_threads": [env["MKL_NUM_THREADS"]],
            "omp_num_threads_at_start": [initial.get("OMP_NUM_THREADS", "")],
            "compile_after_s_at_start": [initial.get("SIMSIM_COMPILE_AFTER_S", "")],
        }
    )


def make_tasks(n_tasks: int, seed: int, n_rows: int = 40) -> list[TaskSpec]:
    """``n_tasks`` seeded-table tasks."""
    return [TaskSpec(i, "test.seeded", {"seed": seed, "n_rows": n_rows}) for i in range(n_tasks)]


def main(argv: list[str] | None = None) -> None:
    """Driver: ``RUN_DIR N_TASKS SEED SCHEDULER N_WORKERS`` (SCHEDULER: synchronous|local)."""
    run_dir, n_tasks, seed, scheduler, n_workers = (argv or sys.argv[1:])[:5]
    result = run_tasks(
        Path(run_dir),
        make_tasks(int(n_tasks), int(seed)),
        seeded_table,
        fingerprint={"seed": int(seed), "code": "test"},
        scheduler=None if scheduler == "local" else scheduler,
        n_workers=int(n_workers),
        progress=False,
    )
    print(json.dumps({"n_run": result.n_run, "n_skipped": result.n_skipped}))
