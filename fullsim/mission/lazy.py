"""Lazy public surfaces: a package exports names that are imported on first use.

In: a package's module name and ``{name: module}``.  Out: the package's ``__getattr__`` and
``__dir__`` (PEP 562), so that ``import fullsim`` stays cheap and the mission layer never pulls
in torch until a simulator is asked for; and :func:`prefetch_imports`, which imports modules a
command needs only at its end in a background thread while it computes, and
:func:`prefetched_imports`, the same as a context that joins the thread on every way out.
"""

from __future__ import annotations

import contextlib
import importlib
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping

__all__ = ["lazy_exports", "prefetch_imports", "prefetched_imports"]


def prefetch_imports(modules: Iterable[str]) -> threading.Thread:
    """Import ``modules`` in a daemon thread and return it (started).

    For a command that writes its outputs at the end with heavy libraries (matplotlib,
    astropy: ~0.7 s each to import on the development machine): the import runs on the other
    core while the computation sits in BLAS and numpy's loops, which release the GIL.  An
    import that fails here is left for the real import to report; a module imported
    concurrently by the main thread waits on Python's per-module import lock, so either
    thread's import completes it exactly once.
    """

    def work() -> None:
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - the caller's own import raises it properly
                pass

    thread = threading.Thread(target=work, name="prefetch-imports", daemon=True)
    thread.start()
    return thread


@contextlib.contextmanager
def prefetched_imports(modules: Iterable[str]) -> Iterator[threading.Thread]:
    """:func:`prefetch_imports` for the body of a ``with`` block, joined when it ends.

    The join matters on the error paths: a process that exits (an input error raised inside
    the block, say) while the thread is still inside an extension module's initialisation
    can be aborted by that module's C++ runtime at interpreter shutdown ("terminate called
    without an active exception", exit status −6) instead of exiting with its own status.
    On the normal path the block's end needs the modules anyway, so the join costs nothing.
    """
    thread = prefetch_imports(modules)
    try:
        yield thread
    finally:
        thread.join()


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[Callable, Callable]:
    """``(__getattr__, __dir__)`` for ``package`` exporting ``exports`` (name → module)."""

    def __getattr__(name: str):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(exports[name]), name)

    def __dir__() -> list[str]:
        return sorted(exports)

    return __getattr__, __dir__
