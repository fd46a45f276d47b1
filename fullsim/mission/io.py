"""Provenance and atomic table output shared by every stage (DESIGN decision 4).

In: a resolved configuration, a seed, the command that ran.  Out: a JSON-able provenance dict,
Parquet files carrying it in their schema metadata (key ``simsim``), written atomically
(temporary file in the same folder, fsync, rename), and readers that return it.

Table metadata deliberately holds no wall-clock time, so that the same inputs and seed give
byte-identical files; creation times go into ``summary.json``.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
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


def code_version() -> str:
    """Package version plus the git commit of the source tree when it is a checkout."""
    try:
        version = metadata.version("simsim")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    root = Path(__file__).resolve().parents[2]

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5,
            check=False,
        ).stdout.strip()  # fmt: skip

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "", ""
    if commit:
        version += f"+g{commit}" + (".dirty" if dirty else "")
    return version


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
