"""Provenance and atomic table output shared by every stage (DESIGN decision 4).

In: a resolved configuration, a seed, the command that ran.  Out: a JSON-able provenance dict,
Parquet files carrying it in their schema metadata (key ``simsim``), written atomically
(temporary file in the same folder, fsync, rename), and readers that return it.

Table metadata deliberately holds no wall-clock time, so that the same inputs and seed give
byte-identical files; creation times go into ``summary.json``.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import sys
import uuid
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any, BinaryIO

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from fullsim.mission.config import Config, dump_config

__all__ = [
    "OUTPUT_MARKERS",
    "output_kind",
    "check_out_dir",
    "MODEL_VERSION",
    "code_version",
    "provenance",
    "write_parquet",
    "read_parquet",
    "read_provenance",
    "write_text_atomic",
    "atomic_write",
    "temp_path",
    "replace_durably",
    "fsync_dir",
    "TMP_SUFFIX",
    "write_json_atomic",
]

_META_KEY = b"simsim"


#: The version of the numbers: bump it whenever the delays, solutions or study figures that a
#: given configuration and seed produce would change (a new model, a different random stream,
#: a changed algorithm).  Resumable runs are keyed by it, not by the commit, so a commit that
#: changes no number (docs, refactoring) leaves a long run resumable.
#: ``tests/architecture/test_model_version.py`` fails when the test configuration's delays
#: change while this stays the same.
MODEL_VERSION = "2026.12.7"


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Package version plus the git commit of the source tree when it is a checkout.

    The commit is read from the checkout's files (``.git/HEAD``, the ref it names or
    ``packed-refs``): no ``git`` process runs, so nothing is written to the checkout (``git
    status`` would take its index lock).  Uncommitted changes are not detected; what decides
    whether a run resumes is :data:`MODEL_VERSION`.
    """
    try:
        version = metadata.version("simsim")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    commit = _git_commit(Path(__file__).resolve().parents[2] / ".git")
    return version + (f"+g{commit[:12]}" if commit else "")


def _git_commit(git_dir: Path) -> str:
    """The commit a checkout's HEAD names, from its files ("" if not a plain checkout)."""
    try:
        if git_dir.is_file():  # a worktree: ".git" holds "gitdir: PATH"
            git_dir = Path(git_dir.read_text().split(":", 1)[1].strip())
        head = (git_dir / "HEAD").read_text().strip()
        if not head.startswith("ref:"):
            return head
        ref = head.split(":", 1)[1].strip()
        common = git_dir
        if (git_dir / "commondir").is_file():
            common = (git_dir / (git_dir / "commondir").read_text().strip()).resolve()
        for base in (git_dir, common):
            if (base / ref).is_file():
                return (base / ref).read_text().strip()
        packed = common / "packed-refs"
        if packed.is_file():
            for line in packed.read_text().splitlines():
                if line.endswith(" " + ref):
                    return line.split()[0]
    except (OSError, IndexError):
        pass
    return ""


def provenance(cfg: Config, seed: int, stage: str, **extra: Any) -> dict[str, Any]:
    """The provenance record stored with every table of a run.

    Parameters
    ----------
    cfg : Config
        Resolved configuration (stored in full as TOML text).
    seed : int
        Run seed.
    stage : str
        Which stage wrote the table (``"schedule"``, ``"fullsim"``...).
    **extra
        Further JSON-able items (e.g. ``t_ref_s``).
    """
    rec: dict[str, Any] = {
        "stage": stage,
        "seed": int(seed),
        "code_version": code_version(),
        "model_version": MODEL_VERSION,
        "config_toml": dump_config(cfg),
    }
    rec.update(extra)
    return rec


#: Suffix of the temporary files of :func:`atomic_write` (``.<name>.<random>.tmp`` beside the
#: target), so that a folder's leftovers of an interrupted write can be found and removed.
TMP_SUFFIX = ".tmp"


def temp_path(path: str | Path) -> Path:
    """A fresh temporary name beside ``path`` (same folder, so a rename is atomic)."""
    path = Path(path)
    return path.parent / f".{path.name}.{uuid.uuid4().hex}{TMP_SUFFIX}"


def fsync_dir(path: str | Path) -> None:
    """Flush a folder's entries to disk (a rename is durable only once its folder is)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace_durably(tmp: str | Path, path: str | Path) -> None:
    """Rename a finished temporary file onto ``path`` and flush the folder."""
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], Any]) -> Path:
    """Write ``path`` atomically: the one writer of every SIMsim output file.

    ``write(f)`` fills a temporary file in the same folder (opened ``xb``, so permissions follow
    the umask); it is flushed and fsynced, renamed onto ``path`` and the folder is fsynced.
    On any error the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        with open(tmp, "xb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        replace_durably(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return path


def write_parquet(df: pd.DataFrame, path: str | Path, meta: dict[str, Any]) -> Path:
    """Write ``df`` to Parquet atomically with ``meta`` as JSON under the ``simsim`` key."""
    table = pa.Table.from_pandas(df, preserve_index=False)
    schema_meta = dict(table.schema.metadata or {})
    schema_meta[_META_KEY] = json.dumps(meta, sort_keys=True).encode("utf-8")
    table = table.replace_schema_metadata(schema_meta)
    return atomic_write(path, lambda f: pq.write_table(table, f, compression="zstd"))


def read_provenance(path: str | Path) -> dict[str, Any]:
    """The provenance dict stored in a Parquet file by :func:`write_parquet`."""
    md = pq.read_schema(path).metadata or {}
    if _META_KEY not in md:
        raise ValueError(f"{path}: no SIMsim provenance in the Parquet metadata")
    return json.loads(md[_META_KEY].decode("utf-8"))


def read_parquet(path: str | Path, columns: list[str] | None = None) -> pd.DataFrame:
    """Read a SIMsim Parquet table (plain pandas, no pickle)."""
    return pq.read_table(path, columns=columns).to_pandas()


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a UTF-8 text file atomically."""
    data = text.encode("utf-8")
    return atomic_write(path, lambda f: f.write(data))


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    """Write JSON (sorted keys, indented) atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def command_line() -> str:
    """The command line of this process, for summaries."""
    return " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])


#: What marks a folder as holding each command's outputs (a file or folder it always writes).
OUTPUT_MARKERS: dict[str, tuple[str, ...]] = {
    "schedule": ("schedule_true.parquet", "schedule_apriori.parquet"),
    "run": ("delays.parquet", "run"),
    "gridfit": ("catalog_estimated.parquet", "tiles_estimated.parquet"),
    "study": ("results.parquet",),
    "demo": ("fastsim", "feedforward"),
}


def output_kind(path: str | Path) -> tuple[str, str] | None:
    """Which command's outputs a folder holds, and the file that says so (None: none)."""
    p = Path(path)
    for kind, markers in OUTPUT_MARKERS.items():
        for m in markers:
            if (p / m).exists():
                return kind, m
    return None


def check_out_dir(out: str | Path, kind: str, force: bool = False) -> None:
    """Refuse an output folder that is a file, or that holds another command's outputs.

    A folder of the same kind is accepted (a run resumes in its own folder; a grid fit replaces
    its earlier outputs); another kind's folder only with ``force`` (``--force``).
    """
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise ValueError(f"--out {str(p)!r} is a file, not a folder")
    found = output_kind(p) if p.is_dir() else None
    if found is not None and found[0] != kind and not force:
        raise ValueError(
            f"--out {str(p)!r} holds the outputs of a {found[0]} ({found[1]}); choose another "
            "folder, or pass --force to write into it"
        )
