"""Tests of studies/runner.py: atomic parts, resume after SIGKILL, corrupt and foreign parts,
embedded and external Dask clusters, loopback-only binding and thread limits.

The oracle for a run's content is the table built by calling the task function directly and
concatenating in task order (no runner involved); the oracle for the final file is that table
written by ``write_table`` (Parquet writing is deterministic, so equal tables give equal bytes).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pandas as pd
import psutil
import pytest

# The task functions live in a module of their own (tests.runner_tasks) so that worker
# processes import it by name, with the repository root on their path.
from studies import runner
from studies.runner import (
    MANIFEST_NAME,
    RunDirError,
    TaskFailedError,
    TaskSpec,
    cluster_size,
    collect,
    part_path,
    run_tasks,
    sha256_file,
    usable_cores,
    write_table,
)
from tests import runner_tasks as rt
from tests.helpers import ROOT

N_TASKS = 6
SEED = 11
FP = {"seed": SEED, "code": "test"}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT)
    return env


def _final_sha(run_dir: Path, out: Path) -> str:
    write_table(collect(run_dir), out)
    return sha256_file(out)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """Independent reference: the task function called directly, concatenated, written."""
    d = tmp_path_factory.mktemp("reference")
    tasks = rt.make_tasks(N_TASKS, SEED)
    table = rt.reference_table(tasks)
    out = d / "ref.parquet"
    write_table(table, out)
    return {"tasks": tasks, "table": table, "sha": sha256_file(out)}


def _run(run_dir: Path, tasks, func=rt.seeded_table, **kw):
    kw.setdefault("fingerprint", FP)
    kw.setdefault("scheduler", "synchronous")
    kw.setdefault("progress", False)
    return run_tasks(run_dir, tasks, func, **kw)


def _manifest(run_dir: Path) -> dict:
    return json.loads((run_dir / MANIFEST_NAME).read_text())


def _write_manifest(run_dir: Path, manifest: dict) -> None:
    (run_dir / MANIFEST_NAME).write_text(json.dumps(manifest))


# ---------------------------------------------------------------------------------------------
# In-process runs: content, skip, corrupt, foreign


def test_run_collects_the_tasks_in_order(tmp_path, reference):
    # Tasks given out of id order: collect must follow the given order, not the ids.
    tasks = list(reversed(reference["tasks"]))
    result = _run(tmp_path / "run", tasks)
    assert (result.n_run, result.n_skipped, dict(result.redone)) == (N_TASKS, 0, {})
    expected = rt.reference_table(tasks)
    pd.testing.assert_frame_equal(collect(tmp_path / "run"), expected)
    manifest = _manifest(tmp_path / "run")
    assert manifest["complete"] is True
    for task in tasks:
        entry = manifest["parts"][str(task.task_id)]
        path = part_path(tmp_path / "run", task.task_id)
        assert entry["sha256"] == sha256_file(path)
        assert entry["n_rows"] == 40
        assert entry["fingerprint_sha256"] == result.fingerprint_sha256
    assert not list((tmp_path / "run" / "parts").glob(".*"))


def test_final_table_equals_independent_reference(tmp_path, reference):
    _run(tmp_path / "run", reference["tasks"])
    pd.testing.assert_frame_equal(collect(tmp_path / "run"), reference["table"])
    assert _final_sha(tmp_path / "run", tmp_path / "final.parquet") == reference["sha"]


def test_finished_run_reruns_instantly_with_all_parts_skipped(tmp_path, reference):
    _run(tmp_path / "run", reference["tasks"])
    # Default scheduler: a rerun with nothing to do must not even start a cluster.
    result = _run(tmp_path / "run", reference["tasks"], rt.must_not_run, scheduler=None)
    assert (result.n_run, result.n_skipped, result.n_workers) == (0, N_TASKS, 0)
    assert result.elapsed_s < 2.0
    assert _final_sha(tmp_path / "run", tmp_path / "final.parquet") == reference["sha"]


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 16] = bytes(b ^ 0xFF for b in data[mid : mid + 16])
    path.write_bytes(bytes(data))


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-100])


def _delete(path: Path) -> None:
    path.unlink()


@pytest.mark.parametrize(
    ("damage", "reason"), [(_flip, "checksum"), (_truncate, "checksum"), (_delete, "missing")]
)
def test_damaged_part_is_detected_and_redone(tmp_path, reference, damage, reason):
    run_dir = tmp_path / "run"
    _run(run_dir, reference["tasks"])
    damage(part_path(run_dir, 2))
    with pytest.raises(RunDirError, match="part-00002|incomplete"):
        collect(run_dir)
    result = _run(run_dir, reference["tasks"])
    assert (result.n_run, dict(result.redone)) == (1, {2: reason})
    assert _final_sha(run_dir, tmp_path / "final.parquet") == reference["sha"]


def test_unreadable_part_with_matching_record_is_redone(tmp_path, reference):
    # Garbage whose checksum was (wrongly) recorded: the footer check must catch it.
    run_dir = tmp_path / "run"
    _run(run_dir, reference["tasks"])
    path = part_path(run_dir, 3)
    path.write_bytes(b"not parquet at all")
    manifest = _manifest(run_dir)
    manifest["parts"]["3"].update(sha256=sha256_file(path), size_bytes=path.stat().st_size)
    _write_manifest(run_dir, manifest)
    result = _run(run_dir, reference["tasks"])
    assert (result.n_run, dict(result.redone)) == (1, {3: "unreadable"})
    assert _final_sha(run_dir, tmp_path / "final.parquet") == reference["sha"]


@pytest.fixture
def foreign_run(tmp_path) -> Path:
    """The same tasks run with another seed (another fingerprint)."""
    d = tmp_path / "foreign"
    _run(d, rt.make_tasks(N_TASKS, SEED + 1), fingerprint={"seed": SEED + 1, "code": "test"})
    return d


def test_foreign_part_recorded_with_other_fingerprint_is_redone(tmp_path, reference, foreign_run):
    run_dir = tmp_path / "run"
    _run(run_dir, reference["tasks"])
    shutil.copyfile(part_path(foreign_run, 1), part_path(run_dir, 1))
    manifest = _manifest(run_dir)
    manifest["parts"]["1"] = _manifest(foreign_run)["parts"]["1"]
    _write_manifest(run_dir, manifest)
    result = _run(run_dir, reference["tasks"])
    assert (result.n_run, dict(result.redone)) == (1, {1: "foreign"})
    assert _final_sha(run_dir, tmp_path / "final.parquet") == reference["sha"]


def test_foreign_part_behind_a_matching_record_is_redone(tmp_path, reference, foreign_run):
    # The record's checksum is made to match the foreign file; only the part's own
    # provenance metadata can tell.
    run_dir = tmp_path / "run"
    _run(run_dir, reference["tasks"])
    path = part_path(run_dir, 4)
    shutil.copyfile(part_path(foreign_run, 4), path)
    manifest = _manifest(run_dir)
    manifest["parts"]["4"].update(sha256=sha256_file(path), size_bytes=path.stat().st_size)
    _write_manifest(run_dir, manifest)
    with pytest.raises(RunDirError, match="another run"):
        collect(run_dir)
    result = _run(run_dir, reference["tasks"])
    assert (result.n_run, dict(result.redone)) == (1, {4: "foreign"})
    assert _final_sha(run_dir, tmp_path / "final.parquet") == reference["sha"]


def test_unrecorded_part_is_redone(tmp_path, reference):
    # A part written by a worker whose driver died before recording it.
    run_dir = tmp_path / "run"
    _run(run_dir, reference["tasks"])
    manifest = _manifest(run_dir)
    del manifest["parts"]["5"]
    _write_manifest(run_dir, manifest)
    result = _run(run_dir, reference["tasks"])
    assert (result.n_run, dict(result.redone)) == (1, {5: "unrecorded"})
    assert _final_sha(run_dir, tmp_path / "final.parquet") == reference["sha"]


def test_other_fingerprint_is_refused_unless_overwrite(tmp_path, reference):
    run_dir = tmp_path / "run"
    _run(run_dir, reference["tasks"])
    other_tasks = rt.make_tasks(N_TASKS, SEED + 1)
    other_fp = {"seed": SEED + 1, "code": "test"}
    with pytest.raises(RunDirError, match="differs in: seed"):
        _run(run_dir, other_tasks, fingerprint=other_fp)
    result = _run(run_dir, other_tasks, fingerprint=other_fp, overwrite=True)
    assert result.n_run == N_TASKS
    assert dict(result.redone) == dict.fromkeys(range(N_TASKS), "foreign")
    pd.testing.assert_frame_equal(collect(run_dir), rt.reference_table(other_tasks))


def test_config_text_is_saved_and_part_of_the_fingerprint(tmp_path, reference):
    run_dir = tmp_path / "run"
    text = '[run]\nseed = 11\nname = "a"\n'
    _run(run_dir, reference["tasks"], config_text=text)
    assert (run_dir / "config.toml").read_text() == text
    assert _run(run_dir, reference["tasks"], rt.must_not_run, config_text=text).n_skipped == 6
    with pytest.raises(RunDirError, match="config_toml_sha256"):
        _run(run_dir, reference["tasks"], config_text=text.replace('"a"', '"b"'))


def test_changed_task_list_keeps_unchanged_parts(tmp_path, reference):
    run_dir = tmp_path / "run"
    _run(run_dir, reference["tasks"][:4])
    # Task 3 changes its parameters, 0 is dropped, 4 and 5 are new.
    tasks = [t for t in reference["tasks"] if t.task_id in (1, 2, 4, 5)]
    tasks.insert(2, TaskSpec(3, "test.seeded", {"seed": SEED, "n_rows": 7}))
    result = _run(run_dir, tasks)
    assert (result.n_skipped, result.n_run, dict(result.redone)) == (2, 3, {3: "task changed"})
    assert not part_path(run_dir, 0).exists()
    pd.testing.assert_frame_equal(collect(run_dir), rt.reference_table(tasks))


def test_failed_task_keeps_finished_parts_for_the_rerun(tmp_path, reference):
    run_dir = tmp_path / "run"
    tasks = [
        TaskSpec(t.task_id, "test.seeded", {**t.params, "fail_id": 3}) for t in reference["tasks"]
    ]
    with pytest.raises(TaskFailedError, match="planted failure") as info:
        _run(run_dir, tasks, rt.fails_at)
    assert info.value.task.task_id == 3
    assert sorted(_manifest(run_dir)["parts"]) == ["0", "1", "2"]
    with pytest.raises(RunDirError, match="incomplete"):
        collect(run_dir)
    result = _run(run_dir, tasks)
    assert (result.n_skipped, result.n_run) == (3, 3)
    pd.testing.assert_frame_equal(collect(run_dir), rt.reference_table(tasks))


def test_second_driver_on_the_same_dir_is_refused(tmp_path, reference):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with open(run_dir / ".runner.lock", "a+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(RunDirError, match="another run"):
            _run(run_dir, reference["tasks"])


def test_bad_inputs_are_rejected(tmp_path, reference):
    with pytest.raises(ValueError, match="duplicate task id 0"):
        _run(tmp_path / "a", [TaskSpec(0), TaskSpec(0)])
    with pytest.raises(TypeError, match="top-level function"):
        _run(tmp_path / "b", reference["tasks"], lambda task: pd.DataFrame())
    with pytest.raises(TypeError, match="JSON"):
        _run(tmp_path / "c", [TaskSpec(0, "x", {"a": {1, 2}})])
    with pytest.raises(ValueError, match="RangeIndex"):
        write_table(pd.DataFrame({"a": [1.0]}, index=[5]), tmp_path / "d.parquet")


def test_cluster_size_never_oversubscribes():
    assert cluster_size(None, None, n_cores=16) == (16, 1)
    assert cluster_size(None, 4, n_cores=16) == (4, 4)
    assert cluster_size(None, None, n_cores=16, n_tasks=3) == (3, 1)
    assert cluster_size(None, 5, n_cores=16) == (3, 5)
    with pytest.raises(ValueError, match="exceeds the 4 usable cores"):
        cluster_size(3, 2, n_cores=4)
    with pytest.raises(ValueError, match="threads_per_worker"):
        cluster_size(None, 0, n_cores=4)


# ---------------------------------------------------------------------------------------------
# Kill and resume


def _kill_part_way(run_dir: Path, scheduler: str, n_workers: int, n_tasks: int, at_least: int):
    """Start the driver as a subprocess, SIGKILL it once ``at_least`` parts are recorded."""
    env = _env()
    env[rt.SLEEP_ENV] = "0.15"
    cmd = [
        sys.executable,
        "-c",
        "from tests import runner_tasks; runner_tasks.main()",
        str(run_dir),
        str(n_tasks),
        str(SEED),
        scheduler,
        str(n_workers),
    ]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60.0
        n_done = 0
        while time.monotonic() < deadline and proc.poll() is None:
            if (run_dir / MANIFEST_NAME).exists():
                n_done = len(_manifest(run_dir)["parts"])
                if n_done >= at_least:
                    break
            time.sleep(0.02)
        assert proc.poll() is None, "driver finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        # Worker processes of the killed driver (its session) must not outlive the test.
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    return len(_manifest(run_dir)["parts"])


def test_killed_run_resumes_to_an_identical_table(tmp_path):
    n_tasks = 20
    tasks = rt.make_tasks(n_tasks, SEED)
    ref = tmp_path / "ref.parquet"
    write_table(rt.reference_table(tasks), ref)
    run_dir = tmp_path / "run"
    n_done = _kill_part_way(run_dir, "synchronous", 0, n_tasks, at_least=3)
    assert 3 <= n_done < n_tasks
    result = _run(run_dir, tasks)
    assert (result.n_skipped, result.n_run) == (n_done, n_tasks - n_done)
    assert _final_sha(run_dir, tmp_path / "final.parquet") == sha256_file(ref)


def test_killed_cluster_run_resumes_to_an_identical_table(tmp_path):
    n_tasks = 30
    tasks = rt.make_tasks(n_tasks, SEED)
    ref = tmp_path / "ref.parquet"
    write_table(rt.reference_table(tasks), ref)
    run_dir = tmp_path / "run"
    n_done = _kill_part_way(run_dir, "local", min(2, usable_cores()), n_tasks, at_least=4)
    assert 4 <= n_done < n_tasks
    result = _run(run_dir, tasks, scheduler=None, n_workers=min(2, usable_cores()))
    assert (result.n_skipped, result.n_run) == (n_done, n_tasks - n_done)
    assert _final_sha(run_dir, tmp_path / "final.parquet") == sha256_file(ref)


@pytest.mark.parametrize("damage", ["truncated", "removed", "emptied"])
def test_damaged_or_removed_manifest_resumes_to_an_identical_table(tmp_path, reference, damage):
    run_dir = tmp_path / "run"
    _run(run_dir, reference["tasks"])
    m = run_dir / MANIFEST_NAME
    if damage == "truncated":
        m.write_bytes(m.read_bytes()[: len(m.read_bytes()) // 2])
    elif damage == "removed":
        m.unlink()
    else:
        m.write_bytes(b"")
    result = _run(run_dir, reference["tasks"])
    # The parts are no longer vouched for by a record: every one is redone, none is lost.
    assert (result.n_skipped, result.n_run) == (0, N_TASKS)
    assert _final_sha(run_dir, tmp_path / "final.parquet") == reference["sha"]


def test_killed_worker_is_replaced_and_the_run_completes_identically(tmp_path, monkeypatch):
    import signal
    import threading

    n_tasks = 16
    tasks = rt.make_tasks(n_tasks, SEED)
    ref = tmp_path / "ref.parquet"
    write_table(rt.reference_table(tasks), ref)
    monkeypatch.setenv(rt.SLEEP_ENV, "0.3")  # inherited by the spawned workers
    n_workers = min(2, usable_cores())
    killed = []
    env_before = {v: os.environ.get(v) for v in runner.THREAD_ENV_VARS}
    with runner.open_client(None, n_workers=n_workers) as (client, _, _):

        def kill_one():
            time.sleep(1.5)  # a few tasks are running or done by then
            pid = next(iter(client.run(os.getpid).values()))
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

        killer = threading.Thread(target=kill_one)
        killer.start()
        result = _run(tmp_path / "run", tasks, scheduler=client)
        killer.join()
    assert killed and result.n_run == n_tasks
    assert _final_sha(tmp_path / "run", tmp_path / "final.parquet") == sha256_file(ref)
    # The nanny exported the workers' thread variables into this process when it restarted
    # the dead worker; they must not outlive the cluster (the next cluster would inherit them).
    assert {v: os.environ.get(v) for v in runner.THREAD_ENV_VARS} == env_before


# ---------------------------------------------------------------------------------------------
# Dask: embedded cluster, external cluster, security, threads


def _listening(pid: int) -> list:
    return [c.laddr for c in psutil.Process(pid).net_connections("inet") if c.status == "LISTEN"]


def test_embedded_cluster_is_loopback_only_without_dashboard(tmp_path, reference):
    n_workers = min(2, usable_cores())
    with runner.open_client(None, n_workers=n_workers) as (client, w, t):
        assert (w, t) == (n_workers, 1)
        info = client.scheduler_info()
        assert info["address"].startswith("tls://127.0.0.1:")
        assert sorted(ws["nthreads"] for ws in info["workers"].values()) == [1] * n_workers
        assert all(a.startswith("tls://127.0.0.1:") for a in info["workers"])
        # The quiet housekeeping reaches the worker processes (not only this one's config).
        import dask

        for key, value in runner.QUIET_CLUSTER.items():
            assert set(client.run(dask.config.get, key).values()) == {value}, key
        pids = [os.getpid(), *client.run(os.getpid).values()]
        addrs = [a for pid in pids for a in _listening(pid)]
        assert addrs and {a.ip for a in addrs} == {"127.0.0.1"}
        # The scheduler's HTTP endpoint serves nothing (tests/studies/test_security.py tries
        # more routes and a stranger's attach).
        http = f"http://127.0.0.1:{info['services']['dashboard']}"
        for route in ("/health", "/status"):
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(f"{http}{route}", timeout=10)
            assert err.value.code == 404
            err.value.close()

        # The same task set on the embedded cluster gives the same final file.
        result = _run(tmp_path / "run", reference["tasks"], scheduler=client)
        assert result.n_run == N_TASKS
        assert _final_sha(tmp_path / "run", tmp_path / "final.parquet") == reference["sha"]

        threads = _run(
            tmp_path / "threads",
            [TaskSpec(i, "test.threads") for i in range(2 * n_workers)],
            rt.thread_report,
            scheduler=client,
        )
        assert threads.n_run == 2 * n_workers
        report = collect(tmp_path / "threads")
        assert (report["torch_threads"] == 1).all()
        assert (report["omp_num_threads"] == "1").all()
        assert (report["omp_num_threads_at_start"] == "1").all()
        assert report["pid"].nunique() <= n_workers
        assert os.getpid() not in set(report["pid"])


@pytest.mark.skipif(usable_cores() < 2, reason="needs 2 cores for a 2-thread worker")
def test_run_tasks_cluster_sets_threads_per_worker(tmp_path, monkeypatch):
    """The thread limits (and a caller's worker_env) reach the workers' processes from their
    start, and leave this process's environment as it was."""
    omp_before = os.environ.get("OMP_NUM_THREADS")
    monkeypatch.delenv("SIMSIM_COMPILE_AFTER_S", raising=False)
    result = _run(
        tmp_path / "threads",
        [TaskSpec(i, "test.threads") for i in range(2)],
        rt.thread_report,
        scheduler=None,
        n_workers=1,
        threads_per_worker=2,
        worker_env={"SIMSIM_COMPILE_AFTER_S": "0"},
    )
    assert (result.n_workers, result.threads_per_worker) == (1, 2)
    assert result.n_workers * result.threads_per_worker <= usable_cores()
    report = collect(tmp_path / "threads")
    assert (report["torch_threads"] == 2).all()
    assert (report["omp_num_threads"] == "2").all()
    assert (report["mkl_num_threads"] == "2").all()
    assert (report["omp_num_threads_at_start"] == "2").all()
    assert (report["compile_after_s_at_start"] == "0").all()
    assert os.environ.get("OMP_NUM_THREADS") == omp_before
    assert "SIMSIM_COMPILE_AFTER_S" not in os.environ


def _control_faults(trim_threshold: str | None) -> float:
    """Faults per 2 MiB temporary in a plain subprocess, with or without Dask's variable."""
    env = _env()
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    if trim_threshold is not None:
        env["MALLOC_TRIM_THRESHOLD_"] = trim_threshold
    code = "from tests import runner_tasks as rt; print(rt.page_faults_per_allocation())"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return float(out.stdout.strip())


@pytest.fixture(scope="module")
def fault_scale() -> float:
    """The page faults one 2 MiB temporary costs when glibc's mmap threshold is frozen (~1 per
    4 KiB page; the assertions below allow a tenth of it).

    Measured, not assumed: a subprocess started the way Dask's nanny starts workers must show
    the cost, and one without the variable must not; otherwise this platform (another libc,
    huge pages) cannot tell the two apart and the allocator tests are skipped.
    """
    frozen = _control_faults("65536")
    dynamic = _control_faults(None)
    pages = rt.ALLOC_BYTES / 4096
    # Fault-around and huge pages make one fault cover several pages, hence the wide bands.
    if not (frozen > 0.25 * pages and dynamic < 0.05 * frozen):
        pytest.skip(f"page faults do not show the mmap threshold here ({frozen}, {dynamic})")
    return frozen


def _control_churn(tuned: bool, in_thread: bool = False) -> float:
    """Faults per heap-churn cycle in a plain subprocess, with or without tune_allocator(),
    measured in the main thread or in a thread of its own (its own arena)."""
    env = _env()
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    lines = ["import threading", "from tests import runner_tasks as rt", "out = []"]
    if tuned:
        lines += ["from studies.allocator import tune_allocator", "assert tune_allocator()"]
    if in_thread:
        lines += [
            "t = threading.Thread(target=lambda: out.append(rt.heap_churn_faults()))",
            "t.start()",
            "t.join()",
        ]
    else:
        lines.append("out.append(rt.heap_churn_faults())")
    lines.append("print(out[0])")
    out = subprocess.run(
        [sys.executable, "-c", "\n".join(lines)],
        env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    return float(out.stdout.strip())


@pytest.fixture(scope="module")
def churn_scale() -> float:
    """The page faults of one heap-churn cycle (tests.runner_tasks.heap_churn_faults) in a plain
    process: freed temporaries at the heap's top go back to the OS and fault in again.
    Measured; where the platform does not show it (another libc), the tests that need it skip."""
    plain = _control_churn(tuned=False)
    if plain < 200:
        pytest.skip(f"heap churn does not page-fault here ({plain} per cycle)")
    return plain


@pytest.mark.parametrize("in_thread", [False, True], ids=["main-thread", "other-thread"])
def test_tune_allocator_keeps_freed_temporaries_mapped(churn_scale, in_thread):
    # The main arena and a thread's own arena (where a Dask worker runs its tasks) both keep
    # the churn in mapped pages once the top pad is set; a plain process faults ~3000 per cycle.
    tuned = _control_churn(tuned=True, in_thread=in_thread)
    assert tuned < 0.02 * churn_scale, (tuned, churn_scale)


def test_tune_allocator_rejects_a_negative_pad():
    with pytest.raises(ValueError, match="top_pad_bytes = -1"):
        runner.tune_allocator(-1)


def test_embedded_workers_do_not_page_fault_on_large_temporaries(
    tmp_path, fault_scale, churn_scale
):
    _run(
        tmp_path / "faults", [TaskSpec(i, "test.faults") for i in range(2)], rt.page_fault_report,
        scheduler=None,
    )  # fmt: skip
    report = collect(tmp_path / "faults")
    # Our own workers are started without the variable at all.
    assert (report["malloc_trim_threshold"] == "").all()
    assert (report["faults_per_alloc"] < 0.1 * fault_scale).all(), report
    # ... and the plugin's top pad keeps their freed temporaries mapped.
    assert (report["churn_faults_per_cycle"] < 0.02 * churn_scale).all(), report


def test_oversubscribed_cluster_is_refused(tmp_path, reference):
    cores = usable_cores()
    with pytest.raises(ValueError, match="exceeds"):
        _run(
            tmp_path / "run",
            reference["tasks"],
            scheduler=None,
            n_workers=cores,
            threads_per_worker=2,
        )


def test_external_scheduler_gives_the_same_result(
    tmp_path, reference, external_scheduler, fault_scale, churn_scale
):
    assert external_scheduler.startswith("tcp://127.0.0.1:")
    result = _run(tmp_path / "run", reference["tasks"], scheduler=external_scheduler)
    assert (result.n_run, result.n_workers, result.threads_per_worker) == (N_TASKS, 1, 1)
    assert _final_sha(tmp_path / "run", tmp_path / "final.parquet") == reference["sha"]
    threads = _run(
        tmp_path / "threads",
        [TaskSpec(0, "test.threads")],
        rt.thread_report,
        scheduler=external_scheduler,
    )
    assert threads.n_run == 1
    assert collect(tmp_path / "threads")["torch_threads"].tolist() == [1]
    # `dask worker` starts its worker with MALLOC_TRIM_THRESHOLD_; the plugin undoes its cost.
    faults = _run(
        tmp_path / "faults", [TaskSpec(0, "test.faults")], rt.page_fault_report,
        scheduler=external_scheduler,
    )  # fmt: skip
    assert faults.n_run == 1
    report = collect(tmp_path / "faults")
    assert report["malloc_trim_threshold"].tolist() == ["65536"]
    assert report["faults_per_alloc"].iloc[0] < 0.1 * fault_scale, report
    assert report["churn_faults_per_cycle"].iloc[0] < 0.02 * churn_scale, report


def test_progress_bar_counts_skipped_and_run_tasks(tmp_path, reference, capsys):
    _run(tmp_path / "run", reference["tasks"][:2])
    _run(tmp_path / "run", reference["tasks"], progress=True, desc="tiles")
    err = capsys.readouterr().err
    # The bar starts at the 2 skipped tasks and ends at 6/6.
    assert "tiles:  33%" in err
    assert f"{N_TASKS}/{N_TASKS}" in err


def test_slow_manifest_rewrites_are_spaced_by_their_own_duration(tmp_path, monkeypatch):
    """A rewrite that takes d seconds is not followed by another within REWRITE_SPACING · d,
    whatever the configured interval; a forced save (the end of a run) is always written."""
    writes = []

    def slow_save(run_dir, manifest):
        writes.append(time.monotonic())
        time.sleep(0.02)

    monkeypatch.setattr(runner, "_save_manifest", slow_save)
    rec = runner._Recorder(tmp_path, {"parts": {}}, n_specs=10, fp_sha="x", interval_s=0.0)
    t_end = time.monotonic() + 0.5
    while time.monotonic() < t_end:
        rec.dirty = True
        rec.save(force=False)
        time.sleep(0.001)
    # 0.02 s per rewrite × 50 = at least 1 s between rewrites: one in half a second (with no
    # spacing there would be ~25).
    assert len(writes) == 1
    rec.dirty = True
    rec.save(force=True)
    assert len(writes) == 2
    # The manifest is compact JSON that round-trips.
    monkeypatch.undo()
    runner._save_manifest(tmp_path, {"b": [1, 2], "a": {"x": 1.5}})
    text = (tmp_path / MANIFEST_NAME).read_text()
    assert text == '{"a":{"x":1.5},"b":[1,2]}\n' and json.loads(text)["b"] == [1, 2]
