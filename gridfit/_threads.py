"""Limit the BLAS thread pools for the duration of a solve (support for gridfit.solver).

Why: the reduced system is factorised block by block (blocks of a few hundred to ~1500
unknowns).  On a small machine shared with other jobs, OpenBLAS threads that spin-wait for
each other make such calls many times slower (measured on the 2-core development machine:
the nominal solve took 93 s with the default two threads under load, 22 s with one).

Uses ``threadpoolctl`` when it is installed; otherwise calls the thread-count functions of the
OpenBLAS libraries loaded in the process (numpy's and scipy's wheels each bundle one), found
through ``/proc/self/maps`` (Linux).  Anywhere else it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Iterator

__all__ = ["blas_threads"]

_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)


def _openblas_handles() -> list[tuple]:
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln and "/" in ln})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _SETTERS:
            setter = getattr(lib, name, None)
            getter = getattr(lib, name.replace("set_num", "get_num"), None)
            if setter is not None and getter is not None:
                setter.argtypes = [ctypes.c_int]
                getter.restype = ctypes.c_int
                out.append((setter, getter))
                break
    return out


@contextlib.contextmanager
def blas_threads(n: int | None) -> Iterator[None]:
    """Run the body with at most ``n`` BLAS threads (``None``: leave them alone)."""
    if n is None:
        yield
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=int(n), user_api="blas"):
            yield
        return
    handles = _openblas_handles()
    before = [get() for _, get in handles]
    for set_, _ in handles:
        set_(int(n))
    try:
        yield
    finally:
        for (set_, _), old in zip(handles, before, strict=True):
            set_(int(old))
