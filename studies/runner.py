"""Parallel, resumable task runner (DESIGN decisions 4-6; runs model §15 sweeps and mission runs).

In: a run directory, an ordered list of :class:`TaskSpec`, a top-level task function
``TaskSpec -> pandas.DataFrame`` and a *fingerprint* (the science state that decides the results:
config hash, seed, code version, command).  Out, inside the run directory::

    config.toml                 resolved configuration text given by the caller
    manifest.json               fingerprint, task list, one record per finished part
    parts/part-XXXXX.parquet    one table per task (XXXXX = task id, zero padded)
    .runner.lock                held (flock) by the driver while it runs

:func:`collect` concatenates the parts in task order and :func:`write_table` writes a final table
atomically.  The mission runs (tile batches) and the parameter sweeps plug their work in as task
functions; nothing here knows about the physics.

Contract and choices (the lead copies these into docs/model.md)
-----------------------------------------------------------------
- *Atomic files.*  Every file the runner writes (part, manifest, config, final table) goes to a
  temporary name in the same directory, is fsync'ed, moved over the target with ``os.replace``
  and the directory is fsync'ed, so a kill at any instant leaves either the old or the new file.
- *Workers write their own parts* and return only ``(path, sha256, n_rows, size)``; tables never
  travel through the scheduler.  Workers therefore need the run directory on a shared file system
  when an external cluster spans several hosts.
- *The manifest is the record.*  Only the driver writes it (compact JSON), as tasks complete,
  at most once per ``manifest_interval_s`` and never sooner after a rewrite than
  ``REWRITE_SPACING`` times that rewrite's duration, and always at the end.  A part is
  reused on a rerun only if the manifest records it with the current fingerprint and the same task
  spec, its size and SHA-256 match, its row count matches the Parquet footer, and the provenance in
  its own Parquet metadata names the same fingerprint and task.  Anything else (missing, corrupt,
  unreadable, foreign, written but never recorded because the driver died) is redone.  Unrecorded
  part files are redone rather than adopted because nothing vouches for their bytes.
- *Another fingerprint in the manifest* (other config, seed, code version...) makes
  :func:`run_tasks` refuse with :class:`RunDirError` naming the differing keys, because silently
  mixing or discarding results of another experiment is what a user least expects;
  ``overwrite=True`` discards the old parts and starts afresh.  A changed task list under the same
  fingerprint is allowed (a sweep grown by a few points): parts of tasks still present and
  unchanged are kept, parts of tasks no longer listed are deleted.
- *Determinism.*  Parts carry no timestamps and the task function receives the task spec after a
  JSON round trip, so the same inputs give byte-identical parts and, through :func:`collect` and
  :func:`write_table`, a byte-identical final table whether the run was interrupted or not.
- *No pickle on read.*  Manifests are JSON and parts Parquet; Dask pickles functions only to ship
  tasks.
- *Execution.*  ``scheduler=None``: an embedded ``distributed.LocalCluster`` with worker processes,
  listening on 127.0.0.1 only, no dashboard, its HTTP endpoint on a random loopback port, its
  event loops' periodic housekeeping slowed (:data:`QUIET_CLUSTER`: the tasks get the cores);
  ``"synchronous"`` or ``n_workers=0``: in-process, in task order (tests, debugging, profiling);
  an address ``"tcp://host:port"`` or a ``distributed.Client``: an existing cluster.
- *Threads.*  In the embedded cluster each worker process runs one task at a time (one Dask
  thread) and gives it ``threads_per_worker`` torch/BLAS threads, so that
  ``n_workers * threads_per_worker <= usable cores``; the default is one thread per worker and one
  worker per core, which suits the per-op-overhead-bound batched torch kernels best.  The thread
  count reaches the workers twice: as ``OMP_NUM_THREADS`` & co. in the environment before the
  process is spawned (read by torch and BLAS on import), and through a worker plugin that also
  calls ``torch.set_num_threads`` when torch is already imported.  On an external cluster the
  operator chose the Dask threads per worker; each task then gets ``threads_per_worker`` (default 1)
  torch/BLAS threads.
- *A second driver* on the same run directory is refused (an ``flock`` held for the whole run and
  released by the kernel even when the driver is killed).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import json
import logging
import math
import os
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from distributed.diagnostics.plugin import WorkerPlugin

from fullsim.mission.io import TMP_SUFFIX, atomic_write
from studies.allocator import tune_allocator

__all__ = [
    "runner_map",
    "run_lock",
    "SchedulerError",
    "connect_scheduler",
    "CONFIG_NAME",
    "MANIFEST_NAME",
    "PARTS_DIR",
    "RunDirError",
    "RunResult",
    "TaskFailedError",
    "TaskSpec",
    "ThreadLimits",
    "tune_allocator",
    "cluster_size",
    "collect",
    "fingerprint_sha256",
    "open_client",
    "part_path",
    "run_tasks",
    "sha256_file",
    "usable_cores",
    "write_table",
]

MANIFEST_NAME = "manifest.json"
CONFIG_NAME = "config.toml"
PARTS_DIR = "parts"
MANIFEST_FORMAT = "simsim-run-manifest"
MANIFEST_VERSION = 1
#: Parquet schema-metadata key of a part's provenance (fingerprint and task).
PART_META_KEY = b"simsim_part"
#: Parquet schema-metadata key of a final table's provenance (docs/schemas.md).
TABLE_META_KEY = b"simsim"
#: Fingerprint key the runner adds when the caller passes the config text.
CONFIG_HASH_KEY = "config_toml_sha256"
#: Environment variables that size the thread pools of OpenMP, OpenBLAS, MKL, Accelerate, numexpr.
THREAD_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
_LOCK_NAME = ".runner.lock"

logger = logging.getLogger(__name__)


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked (other fingerprint, incomplete, locked...)."""


class TaskFailedError(RuntimeError):
    """A task function raised; finished parts stay recorded, so a rerun resumes."""

    def __init__(self, task: TaskSpec, message: str) -> None:
        super().__init__(message)
        self.task = task


#: Where the tracebacks of failed tasks go, inside the run directory.
ERROR_LOG_NAME = "task_errors.log"


def _task_failed(run_dir: str | Path, task: TaskSpec, exc: BaseException) -> TaskFailedError:
    """A one-line error naming the task and the cause; the traceback goes to the run's log."""
    import traceback

    log = Path(run_dir) / ERROR_LOG_NAME
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with open(log, "a", encoding="utf-8") as f:
        f.write(f"--- {stamp} task {task.task_id} ({task.kind})\n")
        f.write("".join(traceback.format_exception(exc)) + "\n")
    text = str(exc).strip()
    cause = type(exc).__name__ + (": " + text.splitlines()[0][:300] if text else "")
    return TaskFailedError(
        task, f"task {task.task_id} ({task.kind}) failed: {cause} (traceback in {log})"
    )


# --------------------------------------------------------------------------------------------
# Small pure helpers


def _canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: one text per value, so hashes are stable."""
    try:
        return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise TypeError(
            f"not JSON-serialisable (plain str/int/float/bool/list/dict): {exc}"
        ) from exc


def _sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def fingerprint_sha256(fingerprint: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON of a fingerprint (hex)."""
    return _sha256_text(_canonical_json(dict(fingerprint)))


def sha256_file(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (hex), read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(chunk_bytes):
            h.update(chunk)
    return h.hexdigest()


def usable_cores() -> int:
    """Cores this process may use: host count limited by CPU affinity and cgroup quota."""
    from dask.system import cpu_count

    return int(cpu_count())


def cluster_size(
    n_workers: int | None,
    threads_per_worker: int | None,
    *,
    n_cores: int | None = None,
    n_tasks: int | None = None,
) -> tuple[int, int]:
    """Worker processes and threads per worker for the embedded cluster.

    Parameters
    ----------
    n_workers : int or None
        Worker processes; default ``n_cores // threads_per_worker``, and never more than the
        number of tasks to run (idle workers only cost start-up time).
    threads_per_worker : int or None
        Torch/BLAS threads given to the one task a worker runs at a time; default 1.
    n_cores : int, optional
        Usable cores; default :func:`usable_cores`.
    n_tasks : int, optional
        Tasks still to run, to cap the default worker count.

    Returns
    -------
    (n_workers, threads_per_worker) : tuple of int
        With ``n_workers * threads_per_worker <= n_cores``.

    Raises
    ------
    ValueError
        If the requested sizes are not positive or oversubscribe the cores.
    """
    cores = usable_cores() if n_cores is None else int(n_cores)
    t = 1 if threads_per_worker is None else int(threads_per_worker)
    if t < 1:
        raise ValueError(f"threads_per_worker must be >= 1, got {t}")
    if n_workers is None:
        w = max(1, cores // t)
        if n_tasks is not None:
            w = min(w, max(1, int(n_tasks)))
    else:
        w = int(n_workers)
        if w < 1:
            raise ValueError(f"n_workers must be >= 1 for a cluster (0 means in-process), got {w}")
    if w * t > cores:
        raise ValueError(
            f"n_workers x threads_per_worker = {w} x {t} = {w * t} exceeds the {cores} usable cores"
        )
    return w, t


# --------------------------------------------------------------------------------------------
# Task and result records


@dataclass(frozen=True)
class TaskSpec:
    """One unit of work: JSON-serialisable, so it is stored in the manifest and shipped cheaply.

    Attributes
    ----------
    task_id : int
        Unique non-negative id; names the part file ``part-{task_id:05d}.parquet``.
    kind : str
        What the task does (``"fullsim.tiles"``, ``"sweep.point"``...), for the task function
        and for humans reading the manifest.
    params : dict
        JSON-serialisable parameters (tile ids, sweep values...).  The task function receives
        them after a JSON round trip (tuples become lists), identically on every path.
    """

    task_id: int
    kind: str = "task"
    params: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The plain-JSON form stored in the manifest and the part metadata."""
        return {"task_id": int(self.task_id), "kind": str(self.kind), "params": dict(self.params)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TaskSpec:
        """Inverse of :meth:`to_json`."""
        return cls(task_id=int(data["task_id"]), kind=str(data["kind"]), params=data["params"])

    def sha256(self) -> str:
        """SHA-256 of the canonical JSON of the task (hex)."""
        return _sha256_text(_canonical_json(self.to_json()))


@dataclass(frozen=True)
class RunResult:
    """What :func:`run_tasks` did.

    Attributes
    ----------
    run_dir : Path
        The run directory (absolute).
    n_tasks : int
        Tasks in the run.
    n_skipped : int
        Tasks whose recorded part was verified and reused.
    n_run : int
        Tasks executed by this call.
    redone : dict[int, str]
        Task id -> why an existing part or record was not reused (``"checksum"``, ``"foreign"``,
        ``"missing"``, ``"unreadable"``, ``"unrecorded"``, ``"task changed"``, ``"row count"``).
    elapsed_s : float
        Wall-clock time of the call, s.
    fingerprint_sha256 : str
        Hash of the fingerprint the parts carry.
    n_workers, threads_per_worker : int
        Execution resources used (0 workers: in-process; for an external cluster the workers
        the scheduler reported and the torch/BLAS threads per task).
    task_ids_run : tuple of int
        The tasks executed by this call (their parts are new).
    """

    run_dir: Path
    n_tasks: int
    n_skipped: int
    n_run: int
    redone: Mapping[int, str]
    elapsed_s: float
    fingerprint_sha256: str
    n_workers: int
    threads_per_worker: int
    task_ids_run: tuple[int, ...] = ()


# --------------------------------------------------------------------------------------------
# Atomic files and Parquet


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda f: f.write(data))


def _arrow_table(df: pd.DataFrame, extra: Mapping[bytes, bytes]) -> pa.Table:
    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"expected a pandas DataFrame, got {type(df).__name__}")
    idx = df.index
    if not (isinstance(idx, pd.RangeIndex) and idx.start == 0 and idx.step == 1):
        # The index is not stored; refuse rather than drop data silently.
        raise ValueError("the table must have a default RangeIndex; call reset_index() first")
    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta.update(extra)
    return table.replace_schema_metadata(meta)


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def write_table(
    df: pd.DataFrame, path: str | Path, *, metadata: Mapping[str, Any] | None = None
) -> str:
    """Write a final table as Parquet, atomically.

    Parameters
    ----------
    df : pandas.DataFrame
        The table, with a default RangeIndex (the index is not stored).
    path : str or Path
        Destination; its directory must exist.
    metadata : mapping, optional
        Provenance (resolved config, seed, code version, command...), stored as canonical JSON
        under the schema-metadata key ``simsim`` (docs/schemas.md).  Put no creation time here
        if byte-identical reruns are wanted.

    Returns
    -------
    str
        SHA-256 of the written file (hex).
    """
    extra = {} if metadata is None else {TABLE_META_KEY: _canonical_json(dict(metadata)).encode()}
    data = _parquet_bytes(_arrow_table(df, extra))
    _atomic_write_bytes(Path(path), data)
    return hashlib.sha256(data).hexdigest()


def part_path(run_dir: str | Path, task_id: int) -> Path:
    """Path of a task's part file inside a run directory."""
    return Path(run_dir) / PARTS_DIR / f"part-{int(task_id):05d}.parquet"


# --------------------------------------------------------------------------------------------
# Work done on the workers


def _execute_task(payload: Mapping[str, Any], func: Callable[[TaskSpec], pd.DataFrame]) -> dict:
    """Run one task and write its part; executed on a worker (or in-process).

    Returns only the part's record, so that the table never travels through the scheduler.
    """
    task = TaskSpec.from_json(payload["task"])
    df = func(task)
    provenance = {
        "fingerprint": payload["fingerprint"],
        "fingerprint_sha256": payload["fingerprint_sha256"],
        "task": task.to_json(),
        "task_sha256": task.sha256(),
    }
    table = _arrow_table(df, {PART_META_KEY: _canonical_json(provenance).encode()})
    data = _parquet_bytes(table)
    path = part_path(payload["run_dir"], task.task_id)
    _atomic_write_bytes(path, data)
    return {
        "task_id": task.task_id,
        "path": f"{PARTS_DIR}/{path.name}",
        "sha256": hashlib.sha256(data).hexdigest(),
        "n_rows": int(table.num_rows),
        "size_bytes": len(data),
    }


def _apply_thread_limits(n_threads: int) -> None:
    n = str(int(n_threads))
    for var in THREAD_ENV_VARS:
        os.environ[var] = n
    # Libraries read the variables when they load; those already loaded are told directly.
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(n_threads))
    if importlib.util.find_spec("threadpoolctl") is not None:
        import threadpoolctl

        threadpoolctl.threadpool_limits(limits=int(n_threads))


class ThreadLimits(WorkerPlugin):
    """Worker plugin: give each task ``n_threads`` torch/BLAS threads, and set glibc's allocator
    so that large temporaries do not page-fault afresh (:func:`tune_allocator`, which also
    undoes the setting of Dask's nanny, ``studies.allocator._restore_malloc_thresholds``).

    Parameters
    ----------
    n_threads : int
        Threads for torch's intra-op pool and the BLAS/OpenMP pools of the worker process.
    """

    name = "simsim-thread-limits"
    idempotent = False

    def __init__(self, n_threads: int) -> None:
        self.n_threads = int(n_threads)

    def setup(self, worker: Any) -> None:
        _apply_thread_limits(self.n_threads)
        tune_allocator()


# --------------------------------------------------------------------------------------------
# Dask clients


class SchedulerError(ValueError):
    """A scheduler address that is malformed, insecure or cannot be reached (one line)."""


#: Hosts that never leave this machine.
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")


def connect_scheduler(
    address: str,
    *,
    tls_ca_file: str | None = None,
    tls_cert: str | None = None,
    tls_key: str | None = None,
    allow_insecure: bool = False,
    timeout_s: float = 10.0,
):
    """A client of an existing Dask scheduler, refusing what would be unsafe.

    Dask messages are pickles: whoever can talk to a scheduler can run code on every worker
    and, through ``run_on_scheduler``, in the scheduler.  So ``tls://`` needs certificates
    (the options, or the Dask configuration ``distributed.comm.tls.*``), and plain ``tcp://``
    is accepted only to a loopback host unless ``allow_insecure`` (``--insecure``).

    Parameters
    ----------
    address : str
        ``tls://HOST:PORT`` or ``tcp://HOST:PORT``.
    tls_ca_file, tls_cert, tls_key : str, optional
        The CA that signed the cluster's certificates, this client's certificate and key.
    allow_insecure : bool
        Accept plain TCP to a non-loopback host.
    timeout_s : float
        How long to try to connect.

    Raises
    ------
    SchedulerError
        Malformed address, plain TCP to another host without ``allow_insecure``, TLS without
        certificates, or no scheduler reachable within ``timeout_s``.
    """
    from distributed import Client
    from distributed.security import Security

    scheme, sep, rest = str(address).partition("://")
    host = rest.rsplit(":", 1)[0] if ":" in rest else ""
    port = rest.rsplit(":", 1)[1] if ":" in rest else ""
    if not sep or scheme not in ("tcp", "tls") or not host or not port.isdigit():
        raise SchedulerError(
            f"--scheduler {address!r}: expected tls://HOST:PORT (or tcp://HOST:PORT on this "
            "machine), or 'synchronous'"
        )
    if not timeout_s > 0:
        raise SchedulerError(f"scheduler timeout {timeout_s!r}: must be > 0 seconds")
    if scheme == "tcp" and host not in LOOPBACK_HOSTS and not allow_insecure:
        raise SchedulerError(
            f"--scheduler {address}: plain TCP to another host sends unauthenticated pickles "
            "that run code on the cluster; use tls:// with certificates, or pass --insecure"
        )
    security = None
    if scheme == "tls":
        if tls_ca_file or tls_cert or tls_key:
            missing = [n for n, v in (("--tls-ca-file", tls_ca_file), ("--tls-cert", tls_cert),
                                      ("--tls-key", tls_key)) if not v]  # fmt: skip
            if missing:
                raise SchedulerError(f"--scheduler {address}: TLS also needs {', '.join(missing)}")
            for path in (tls_ca_file, tls_cert, tls_key):
                if not Path(path).is_file():
                    raise SchedulerError(f"TLS file {str(path)!r} does not exist")
            security = Security(
                tls_ca_file=tls_ca_file, tls_client_cert=tls_cert, tls_client_key=tls_key,
                require_encryption=True,
            )  # fmt: skip
        else:
            security = Security()
            if not (security.tls_ca_file and security.tls_client_cert):
                raise SchedulerError(
                    f"--scheduler {address}: TLS needs certificates: --tls-ca-file, --tls-cert "
                    "and --tls-key, or the Dask configuration distributed.comm.tls.*"
                )
    try:
        return Client(address, security=security, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        raise SchedulerError(
            f"--scheduler {address}: no scheduler reached within {timeout_s:g} s "
            f"({type(exc).__name__}: {str(exc).splitlines()[0][:160] if str(exc) else ''})"
        ) from None


@contextlib.contextmanager
def open_client(
    scheduler: Any = None,
    *,
    n_workers: int | None = None,
    threads_per_worker: int | None = None,
    n_tasks: int | None = None,
    scratch_dir: str | Path | None = None,
    http_endpoints: bool = False,
    worker_env: Mapping[str, str] | None = None,
) -> Iterator[tuple[Any, int, int]]:
    """A Dask client with the thread limits installed on its workers.

    Parameters
    ----------
    scheduler : None, str or distributed.Client
        None: start an embedded ``LocalCluster`` (worker processes, 127.0.0.1 only, TLS with
        temporary credentials that only this process holds, HTTP endpoints off) and close it
        on exit.  A string: the address of an existing scheduler, through
        :func:`connect_scheduler` (TLS certificates from the Dask configuration; plain TCP
        only on loopback).  A ``Client``: used as is and left open.
    n_workers, threads_per_worker : int or None
        Embedded cluster size, see :func:`cluster_size`; for an existing cluster only
        ``threads_per_worker`` is used (torch/BLAS threads per task, default 1).
    n_tasks : int, optional
        Tasks to run, to cap the default number of embedded workers.
    scratch_dir : path, optional
        Where the embedded workers keep their scratch space (a temporary folder inside it,
        removed at exit); default: a temporary folder of the system, removed at exit.
    http_endpoints : bool
        Serve the scheduler's and workers' HTTP routes (dashboard pages, ``/metrics``,
        ``/proxy``...) on loopback; off by default: they are unauthenticated.
    worker_env : mapping, optional
        Environment variables for the embedded workers' processes, besides the thread limits
        (ignored for an existing cluster, whose processes are already running).

    Yields
    ------
    (client, n_workers, threads_per_worker) : tuple
        The client, the number of workers and the torch/BLAS threads per task.
    """
    from distributed import Client

    if scheduler is None:
        with _embedded_cluster(
            n_workers, threads_per_worker, n_tasks, scratch_dir, http_endpoints, worker_env
        ) as (cluster, security, w, t):
            client = Client(cluster, security=security, set_as_default=False)
            try:
                client.register_plugin(ThreadLimits(t))
                yield client, w, t
            finally:
                client.close()
        return

    t = 1 if threads_per_worker is None else int(threads_per_worker)
    if t < 1:
        raise ValueError(f"threads_per_worker must be >= 1, got {t}")
    if isinstance(scheduler, Client):
        scheduler.register_plugin(ThreadLimits(t))
        yield scheduler, len(scheduler.nthreads()), t
        return
    if not isinstance(scheduler, str):
        raise TypeError(f"scheduler must be None, an address string or a Client, got {scheduler!r}")
    client = connect_scheduler(scheduler)
    try:
        client.register_plugin(ThreadLimits(t))
        yield client, len(client.nthreads()), t
    finally:
        client.close()


#: Dask settings of the embedded cluster that keep its event loops from taking CPU from the
#: tasks on a machine with no spare core: the loop-health tick every 1 s (default 20 ms), the
#: system monitor's psutil sampling every 10 s without the disk counters (default 0.5 s; it
#: feeds only dashboards), the memory thresholds checked every 1 s (default 0.1 s; a worker
#: past its limit is paused or restarted that much later).  Measured on the 2-core machine
#: during a surrogate campaign, over 20 s: the driver's loop thread 1.08 → 0.24 s of CPU, each
#: worker's 0.4 → 0.1 s, and the simulation threads 19.1–19.5 → 20.0 s (~4 % more work done).
QUIET_CLUSTER: dict[str, Any] = {
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "10s",
    "distributed.admin.system-monitor.disk": False,
    "distributed.worker.memory.monitor-interval": "1s",
}


@contextlib.contextmanager
def _embedded_cluster(
    n_workers, threads_per_worker, n_tasks, scratch_dir, http_endpoints, worker_env=None
):
    """The embedded loopback ``LocalCluster`` with TLS and its scratch folder; closed at exit."""
    import shutil
    import tempfile

    import dask
    from distributed import LocalCluster
    from distributed.security import Security

    w, t = cluster_size(n_workers, threads_per_worker, n_tasks=n_tasks)
    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ"))
    env.update({str(k): str(v) for k, v in (worker_env or {}).items()})
    env.update({var: t for var in THREAD_ENV_VARS})
    # Not exported at all for our own workers: glibc then keeps its dynamic thresholds
    # (the plugin also resets them, for clusters started by others).
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    if scratch_dir is not None:
        Path(scratch_dir).mkdir(parents=True, exist_ok=True)
    scratch = tempfile.mkdtemp(prefix=".dask-scratch-", dir=scratch_dir)
    # Certificates made for this cluster alone: no other process can attach to it.
    security = Security.temporary()
    # The nanny exports the pre-spawn variables into this process before spawning workers;
    # put the driver's own values back afterwards.
    saved = {var: os.environ.get(var) for var in env}

    def restore() -> None:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value

    try:
        # Dask lets this process's environment override pre-spawn-environ: put the intended
        # values there too, so that a value left behind (below) cannot win.
        os.environ.update({k: str(v) for k, v in env.items() if v is not None})
        # The statistical profiler samples every thread's stack every 10 ms under the GIL;
        # nothing reads those profiles here (the dashboard is off).
        settings: dict[str, Any] = {
            "distributed.nanny.pre-spawn-environ": env,
            "distributed.worker.profile.enabled": False,
            "temporary-directory": scratch,
            **QUIET_CLUSTER,
        }
        if not http_endpoints:
            settings.update({"distributed.scheduler.http.routes": [],
                             "distributed.worker.http.routes": []})  # fmt: skip
        with dask.config.set(settings):
            cluster = LocalCluster(
                n_workers=w,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                protocol="tls://",
                security=security,
                local_directory=scratch,
                dashboard_address=None,
                worker_dashboard_address=None,
                # Without an explicit address the scheduler's HTTP endpoint takes port 8787
                # and warns when it is taken; a random loopback port never collides.
                scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                silence_logs=logging.WARNING,
            )
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    finally:
        restore()
    try:
        yield cluster, security, w, t
    finally:
        cluster.close()
        # A nanny that restarted a dead worker exported its variables here again.
        restore()
        shutil.rmtree(scratch, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# Manifest


def _load_manifest(run_dir: Path) -> dict | None:
    """The manifest, or None if there is none; RunDirError if it is not a runner manifest."""
    path = run_dir / MANIFEST_NAME
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        if (run_dir / PARTS_DIR).is_dir():
            # A runner folder whose manifest was damaged (it is only ever replaced atomically,
            # so this is outside damage): the run resumes as if it had none; its parts are
            # not trusted and are redone, which gives the same final table.
            logger.warning("%s: unreadable manifest (%s); parts will be redone", path, exc)
            return None
        raise RunDirError(f"{path}: unreadable manifest ({exc})") from exc
    except OSError as exc:
        raise RunDirError(f"{path}: unreadable manifest ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise RunDirError(f"{path}: not a {MANIFEST_FORMAT} file")
    if data.get("version") != MANIFEST_VERSION:
        raise RunDirError(f"{path}: manifest version {data.get('version')!r} not supported")
    return data


#: A manifest rewrite waits at least this many times as long as the previous one took, so the
#: rewrites cost at most ~1/REWRITE_SPACING of the driver's time however large the manifest
#: (a nominal campaign's, 674 tasks, is ~3.5 MB: ~60 ms per rewrite, so one every ~3 s).
REWRITE_SPACING = 50.0


def _save_manifest(run_dir: Path, manifest: Mapping[str, Any]) -> None:
    # Compact separators and no indent: json's C encoder (an indent selects the pure-Python
    # one, ~4x slower on a campaign's manifest).  `python -m json.tool` reads it for a human.
    text = json.dumps(manifest, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n"
    _atomic_write_bytes(run_dir / MANIFEST_NAME, text.encode("utf-8"))


def _fingerprint_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [k for k in keys if _canonical_json(old.get(k)) != _canonical_json(new.get(k))]


def _part_reason(
    run_dir: Path, entry: Mapping[str, Any] | None, task: TaskSpec, fp_sha: str
) -> str | None:
    """Why a recorded part cannot be reused, or None if it can."""
    path = part_path(run_dir, task.task_id)
    if entry is None:
        return "unrecorded" if path.exists() else "missing"
    if entry.get("fingerprint_sha256") != fp_sha:
        return "foreign"
    if entry.get("task_sha256") != task.sha256():
        return "task changed"
    if not path.exists():
        return "missing"
    if path.stat().st_size != entry.get("size_bytes") or sha256_file(path) != entry.get("sha256"):
        return "checksum"
    try:
        pf = pq.ParquetFile(path)
        n_rows = pf.metadata.num_rows
        raw = (pf.schema_arrow.metadata or {}).get(PART_META_KEY)
        provenance = json.loads(raw.decode("utf-8")) if raw is not None else None
    except (OSError, pa.ArrowException, UnicodeDecodeError, json.JSONDecodeError):
        return "unreadable"
    if n_rows != entry.get("n_rows"):
        return "row count"
    if (
        not isinstance(provenance, dict)
        or provenance.get("fingerprint_sha256") != fp_sha
        or provenance.get("task_sha256") != task.sha256()
    ):
        return "foreign"
    return None


def _remove_stale(run_dir: Path, keep_ids: set[int]) -> None:
    """Delete temporary files left by a killed run and part files that are not kept."""
    for tmp in run_dir.glob(f".*{TMP_SUFFIX}"):
        tmp.unlink(missing_ok=True)
    parts = run_dir / PARTS_DIR
    for tmp in parts.glob(f".*{TMP_SUFFIX}"):
        tmp.unlink(missing_ok=True)
    for part in parts.glob("part-*.parquet"):
        stem = part.stem.removeprefix("part-")
        if not (stem.isdigit() and int(stem) in keep_ids):
            part.unlink(missing_ok=True)


@contextlib.contextmanager
def run_lock(run_dir: Path) -> Iterator[None]:
    """Hold the directory's lock (one driver at a time); :class:`RunDirError` if it is taken."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - non-POSIX: no lock
        yield
        return
    with open(run_dir / _LOCK_NAME, "a+b") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise RunDirError(f"{run_dir}: another run is using this directory") from exc
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


# --------------------------------------------------------------------------------------------
# The runner


def _check_func(func: Callable[..., Any]) -> None:
    qualname = getattr(func, "__qualname__", "")
    if not callable(func) or "<" in qualname or not getattr(func, "__module__", None):
        raise TypeError(
            f"func must be a top-level function of an importable module (so Dask ships it by "
            f"reference), got {func!r}"
        )


def _canonical_tasks(tasks: Sequence[TaskSpec]) -> list[TaskSpec]:
    out = []
    seen: set[int] = set()
    for task in tasks:
        if not isinstance(task, TaskSpec):
            raise TypeError(f"tasks must be TaskSpec, got {type(task).__name__}")
        spec = TaskSpec.from_json(json.loads(_canonical_json(task.to_json())))
        if spec.task_id < 0:
            raise ValueError(f"task ids must be >= 0, got {spec.task_id}")
        if spec.task_id in seen:
            raise ValueError(f"duplicate task id {spec.task_id}")
        seen.add(spec.task_id)
        out.append(spec)
    return out


def run_tasks(
    run_dir: str | Path,
    tasks: Sequence[TaskSpec],
    func: Callable[[TaskSpec], pd.DataFrame],
    *,
    fingerprint: Mapping[str, Any],
    config_text: str | None = None,
    scheduler: Any = None,
    n_workers: int | None = None,
    threads_per_worker: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    desc: str = "tasks",
    manifest_interval_s: float = 1.0,
    worker_env: Mapping[str, str] | None = None,
) -> RunResult:
    """Run every task not yet finished in ``run_dir``, writing one Parquet part per task.

    Parameters
    ----------
    run_dir : str or Path
        Run directory; created if needed.
    tasks : sequence of TaskSpec
        The work, in the order :func:`collect` concatenates it.  Ids must be unique.
    func : callable
        ``func(task) -> pandas.DataFrame``, a top-level function of an importable module,
        deterministic for byte-identical resumes.
    fingerprint : mapping
        JSON-serialisable science state that decides the results (config hash, seed, code
        version, command...).  Execution options (workers, threads, scheduler) do not belong
        here: they must not change results.
    config_text : str, optional
        Resolved configuration TOML; written to ``config.toml`` and its SHA-256 added to the
        fingerprint under ``config_toml_sha256``.
    scheduler : None, "synchronous", address string or distributed.Client
        Where to run: embedded LocalCluster (default), in-process, an existing cluster.
    n_workers : int, optional
        Embedded cluster workers (default: one per usable core / threads_per_worker, at most
        one per task to run); 0 runs in-process like ``scheduler="synchronous"``.
    threads_per_worker : int, optional
        Torch/BLAS threads per task (default 1).  In-process, torch's thread count is set for the
        duration of the call when given.
    overwrite : bool
        Discard a run directory recorded with another fingerprint instead of refusing.
    progress : bool
        Show a tqdm bar over tasks with an ETA.
    desc : str
        Label of the progress bar.
    manifest_interval_s : float
        Least time between two manifest rewrites while tasks complete, s (longer when a
        rewrite is slow: at least :data:`REWRITE_SPACING` times its duration); the manifest is
        always written when the run ends or stops.  Parts finished but not yet recorded when
        the driver is killed are redone.
    worker_env : mapping, optional
        Environment variables for the embedded cluster's worker processes (execution
        settings such as ``SIMSIM_COMPILE_AFTER_S``; never anything that changes results).

    Returns
    -------
    RunResult

    Raises
    ------
    RunDirError
        The directory holds a run with another fingerprint (and ``overwrite`` is False), an
        unreadable manifest, or is in use by another driver.
    TaskFailedError
        A task raised; parts finished before stay recorded.
    """
    t0 = time.perf_counter()
    _check_func(func)
    specs = _canonical_tasks(tasks)
    fp = _resolve_fingerprint(fingerprint, config_text)
    fp_sha = fingerprint_sha256(fp)

    run_dir = Path(run_dir).resolve()
    (run_dir / PARTS_DIR).mkdir(parents=True, exist_ok=True)
    with run_lock(run_dir):
        old, discarded = _previous_run(run_dir, fp, fp_sha, config_text, overwrite)
        parts, redone, todo = _plan(run_dir, specs, old, discarded, fp_sha)
        cfg_path = run_dir / CONFIG_NAME
        if config_text is not None and (
            not cfg_path.exists() or cfg_path.read_text(encoding="utf-8") != config_text
        ):
            _atomic_write_bytes(cfg_path, config_text.encode("utf-8"))
        manifest: dict[str, Any] = {
            "format": MANIFEST_FORMAT,
            "version": MANIFEST_VERSION,
            "fingerprint": fp,
            "fingerprint_sha256": fp_sha,
            "tasks": [t.to_json() for t in specs],
            "parts": parts,
            "complete": not todo,
        }
        _save_manifest(run_dir, manifest)
        n_skipped = len(specs) - len(todo)
        if redone:
            logger.info("redoing %d parts: %s", len(redone), redone)
        recorder = _Recorder(run_dir, manifest, len(specs), fp_sha, manifest_interval_s)
        payload_base = {"run_dir": str(run_dir), "fingerprint": fp, "fingerprint_sha256": fp_sha}
        w_used, t_used = 0, 1 if threads_per_worker is None else int(threads_per_worker)
        if todo:
            from tqdm.auto import tqdm

            try:
                with tqdm(
                    total=len(specs), initial=n_skipped, desc=desc, unit="task",
                    disable=not progress,
                ) as bar:  # fmt: skip
                    if scheduler == "synchronous" or n_workers == 0:
                        _run_in_process(
                            todo, func, payload_base, threads_per_worker, recorder.record, bar
                        )
                    else:
                        w_used, t_used = _run_on_dask(
                            todo, func, payload_base, scheduler, n_workers, threads_per_worker,
                            recorder.record, bar, desc, worker_env,
                        )  # fmt: skip
            finally:
                # Whatever stopped the loop (a failed task, Ctrl-C), finished parts stay recorded.
                recorder.save(force=True)
    return RunResult(
        run_dir=run_dir,
        n_tasks=len(specs),
        n_skipped=n_skipped,
        n_run=len(todo),
        redone=redone,
        elapsed_s=time.perf_counter() - t0,
        fingerprint_sha256=fp_sha,
        n_workers=w_used,
        threads_per_worker=t_used,
        task_ids_run=tuple(t.task_id for t in todo),
    )


def _resolve_fingerprint(fingerprint: Mapping[str, Any], config_text: str | None) -> dict:
    """The canonical fingerprint, with the configuration's hash when a config text is given."""
    fp = json.loads(_canonical_json(dict(fingerprint)))
    if config_text is not None:
        config_sha = _sha256_text(config_text)
        if fp.get(CONFIG_HASH_KEY, config_sha) != config_sha:
            raise ValueError(f"fingerprint[{CONFIG_HASH_KEY!r}] does not match config_text")
        fp[CONFIG_HASH_KEY] = config_sha
    return fp


def _previous_run(run_dir: Path, fp, fp_sha, config_text, overwrite) -> tuple[dict | None, bool]:
    """The earlier run's manifest if it can be resumed, and whether an earlier run was discarded."""
    discarded = False
    try:
        old = _load_manifest(run_dir)
    except RunDirError:
        if not overwrite:
            raise
        old, discarded = None, True
    if old is not None and old.get("fingerprint_sha256") != fp_sha:
        if not overwrite:
            diff = _fingerprint_diff(old.get("fingerprint", {}), fp)
            raise RunDirError(
                f"{run_dir} holds a run with another fingerprint (differs in: "
                f"{', '.join(diff) or '?'}); use a new run directory, or overwrite=True "
                f"to discard it"
            )
        old, discarded = None, True
    cfg_path = run_dir / CONFIG_NAME
    if config_text is not None and cfg_path.exists() and old is None and not overwrite:
        if cfg_path.read_text(encoding="utf-8") != config_text:
            raise RunDirError(
                f"{cfg_path} holds another configuration; use a new run directory, or "
                f"overwrite=True"
            )
    return old, discarded


def _plan(run_dir: Path, specs, old, discarded: bool, fp_sha: str):
    """Parts to keep, parts to redo (with why) and the tasks to run; stale files removed."""
    old_parts = {} if old is None else old.get("parts", {})
    parts: dict[str, dict] = {}
    redone: dict[int, str] = {}
    todo: list[TaskSpec] = []
    for task in specs:
        entry = old_parts.get(str(task.task_id))
        reason = _part_reason(run_dir, entry, task, fp_sha)
        if reason == "unrecorded" and discarded:
            reason = "foreign"
        if reason is None:
            parts[str(task.task_id)] = dict(entry)
        else:
            todo.append(task)
            if reason != "missing" or entry is not None:
                redone[task.task_id] = reason
    _remove_stale(run_dir, {int(k) for k in parts})
    return parts, redone, todo


class _Recorder:
    """Records finished parts in the manifest, rewriting it at most once per interval.

    Rewriting the manifest costs O(n_tasks); at most one rewrite per interval keeps a run of
    many small tasks linear, and a kill loses at most that interval's records (redone).
    """

    def __init__(self, run_dir: Path, manifest: dict, n_specs: int, fp_sha: str, interval_s):
        self.run_dir, self.manifest, self.n_specs = run_dir, manifest, n_specs
        self.parts = manifest["parts"]
        self.fp_sha, self.interval_s = fp_sha, interval_s
        self.gap_s = interval_s
        self.t, self.dirty = -math.inf, False

    def save(self, force: bool) -> None:
        now = time.monotonic()
        if self.dirty and (force or now - self.t >= self.gap_s):
            self.manifest["complete"] = len(self.parts) == self.n_specs
            _save_manifest(self.run_dir, self.manifest)
            done = time.monotonic()
            # The next rewrite waits REWRITE_SPACING times as long as this one took, so a
            # large manifest does not keep the driver busy (it shares the cores with the
            # workers): measured, a 674-task campaign's rewrites took 13 % of a core at 1 s.
            self.gap_s = max(self.interval_s, REWRITE_SPACING * (done - now))
            self.t, self.dirty = done, False

    def record(self, rec: Mapping[str, Any], task: TaskSpec) -> None:
        path = self.run_dir / rec["path"]
        try:
            size = path.stat().st_size
        except FileNotFoundError as exc:
            raise RunDirError(
                f"{path}: written by a worker but not visible to the driver; the run "
                f"directory must be on a file system shared with the workers"
            ) from exc
        if rec["task_id"] != task.task_id or size != rec["size_bytes"]:
            raise RunDirError(f"{path}: the worker's record does not match the file")
        self.parts[str(task.task_id)] = {
            **rec,
            "task_sha256": task.sha256(),
            "fingerprint_sha256": self.fp_sha,
        }
        self.dirty = True
        self.save(force=len(self.parts) == self.n_specs)


def _run_in_process(todo, func, payload_base, threads_per_worker, record, bar) -> None:
    saved_threads = None
    if threads_per_worker is not None:
        import torch

        saved_threads = torch.get_num_threads()
        torch.set_num_threads(int(threads_per_worker))
    try:
        for task in todo:
            try:
                rec = _execute_task({**payload_base, "task": task.to_json()}, func)
            except Exception as exc:
                raise _task_failed(payload_base["run_dir"], task, exc) from exc
            record(rec, task)
            bar.update(1)
    finally:
        if saved_threads is not None:
            import torch

            torch.set_num_threads(saved_threads)


def _run_on_dask(
    todo, func, payload_base, scheduler, n_workers, threads_per_worker, record, bar, desc,
    worker_env=None,
) -> tuple[int, int]:  # fmt: skip
    from distributed import as_completed

    with open_client(
        scheduler, n_workers=n_workers, threads_per_worker=threads_per_worker, n_tasks=len(todo),
        scratch_dir=payload_base["run_dir"], worker_env=worker_env,
    ) as (client, w, t):  # fmt: skip
        run_tag = uuid.uuid4().hex[:12]
        n = len(todo)
        futures = {}
        for i, task in enumerate(todo):
            fut = client.submit(
                _execute_task,
                {**payload_base, "task": task.to_json()},
                func,
                key=f"simsim-{desc}-{task.task_id}-{run_tag}",
                pure=False,
                # Start in task order, so that an interrupted run leaves a prefix done.
                priority=n - i,
            )
            futures[fut] = task
        try:
            for fut in as_completed(futures, loop=client.loop):
                task = futures[fut]
                try:
                    rec = fut.result()
                except Exception as exc:
                    raise _task_failed(payload_base["run_dir"], task, exc) from exc
                record(rec, task)
                bar.update(1)
        finally:
            client.cancel([f for f in futures if not f.done()])
    return w, t


# --------------------------------------------------------------------------------------------
# Reading back


def runner_map(run_dir: Path, fingerprint: dict, scheduler, workers, desc: str):
    """A ``map_tasks(tasks, func)`` over the parallel, resumable runner.

    For callers below the studies layer that take their task map as an argument (the
    calibration, :func:`calibrate.core.run_calibration`): ``tasks`` are dicts with ``task_id``,
    ``kind`` and ``params``; the tasks run in ``run_dir`` (resumable) and the collected table
    is returned as a one-element list.
    """

    def map_tasks(tasks, func):
        specs = [TaskSpec(task_id=t["task_id"], kind=t["kind"], params=t["params"]) for t in tasks]
        run_tasks(run_dir, specs, func, fingerprint=fingerprint, scheduler=scheduler,
                  n_workers=workers, desc=desc, overwrite=True)  # fmt: skip
        return [collect(run_dir)]

    return map_tasks


def collect(run_dir: str | Path) -> pd.DataFrame:
    """Concatenate a finished run's parts in task order.

    Every part is verified against its recorded SHA-256 and fingerprint before it is used.

    Parameters
    ----------
    run_dir : str or Path
        A run directory written by :func:`run_tasks`.

    Returns
    -------
    pandas.DataFrame
        All rows, task after task, with a default RangeIndex.

    Raises
    ------
    RunDirError
        No manifest, a task without a recorded part (the run is incomplete: rerun the same
        command), a part whose bytes or provenance do not match the record, or parts whose
        columns differ.
    """
    run_dir = Path(run_dir)
    manifest = _load_manifest(run_dir)
    if manifest is None:
        raise RunDirError(f"{run_dir}: no {MANIFEST_NAME}")
    fp_sha = manifest["fingerprint_sha256"]
    specs = [TaskSpec.from_json(t) for t in manifest["tasks"]]
    missing = [t.task_id for t in specs if str(t.task_id) not in manifest["parts"]]
    if missing:
        raise RunDirError(
            f"{run_dir}: run incomplete, {len(missing)} of {len(specs)} parts missing (first "
            f"task ids {missing[:10]}); rerun the same command to finish it"
        )
    tables = []
    schema = None
    pandas_meta = None
    for task in specs:
        entry = manifest["parts"][str(task.task_id)]
        path = run_dir / entry["path"]
        try:
            data = path.read_bytes()
        except FileNotFoundError as exc:
            raise RunDirError(f"{path}: missing; rerun the same command to redo it") from exc
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise RunDirError(f"{path}: checksum mismatch; rerun the same command to redo it")
        table = pq.read_table(io.BytesIO(data))
        meta = dict(table.schema.metadata or {})
        provenance = json.loads(meta.pop(PART_META_KEY, b"null").decode("utf-8"))
        if (
            not isinstance(provenance, dict)
            or provenance.get("fingerprint_sha256") != fp_sha
            or provenance.get("task_sha256") != task.sha256()
        ):
            raise RunDirError(f"{path}: part of another run; rerun the same command to redo it")
        if schema is None:
            schema = table.schema.remove_metadata()
            pandas_meta = meta
        elif not table.schema.remove_metadata().equals(schema):
            raise RunDirError(
                f"{path}: columns differ from the first part's\n{table.schema.remove_metadata()}"
                f"\nvs\n{schema}"
            )
        tables.append(table.replace_schema_metadata(pandas_meta))
    if not tables:
        return pd.DataFrame()
    return pa.concat_tables(tables).to_pandas()
