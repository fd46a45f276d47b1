"""glibc's allocator settings for the simulators' processes (runtime support, no stage).

In: nothing but this process's C library.  Out: :func:`tune_allocator`, called by the runner in
its worker processes and by ``simsim`` in its own, so that the simulators' large temporaries
stay in pages already mapped; :func:`_restore_malloc_thresholds`, the earlier fix (the
thresholds only, undoing Dask's ``MALLOC_TRIM_THRESHOLD_``), kept for the comparison of
``benchmarks/bench_allocator.py``.  Both do nothing off Linux/glibc.  Imports nothing heavy:
the command line calls it before any subcommand loads its packages.
"""

from __future__ import annotations

import os
import sys

__all__ = ["TOP_PAD_BYTES", "tune_allocator"]

#: glibc mallopt parameter numbers (malloc.h) and the values of its dynamic steady state on 64-bit.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MMAP_THRESHOLD_MAX_BYTES = 32 << 20  # DEFAULT_MMAP_THRESHOLD_MAX
_TRIM_THRESHOLD_BYTES = 2 * _MMAP_THRESHOLD_MAX_BYTES  # what glibc sets with it
#: Freed memory the heap keeps at its top (see :func:`tune_allocator`).
TOP_PAD_BYTES = 256 << 20


def tune_allocator(top_pad_bytes: int = TOP_PAD_BYTES) -> bool:
    """Make glibc's allocator keep the simulators' freed temporaries instead of faulting them in
    again; this process only, for its lifetime.

    A simulator batch allocates and frees temporaries of 1–30 MB thousands of times.  With
    glibc's defaults, freed memory at the top of the heap above the trim threshold (64 MiB in
    its dynamic steady state) goes back to the OS, and the next temporary page-faults it in
    again, 4 KiB at a time: measured on the 2-core VM, ~56 000 minor faults per 512-observation
    surrogate task (~220 MB of fresh pages), 7 % of a task's CPU time in the kernel in one
    process and 10 % on two workers, whose faults cost more (benchmarks/README.md, "The heap's
    top pad").  This sets

    - the mmap threshold to 32 MiB and the trim threshold to 64 MiB, glibc's dynamic steady
      state (setting any tunable freezes the dynamic rule, at 128 KiB if nothing large was
      freed yet, which maps and faults every large temporary afresh: the cost of Dask's
      ``MALLOC_TRIM_THRESHOLD_``, see :func:`_restore_malloc_thresholds`);
    - the top pad to ``top_pad_bytes``: a trim keeps that much freed memory at the heap's top
      (in every arena), so the churn of temporaries stays in pages already mapped.

    The process then holds up to ``top_pad_bytes`` + 64 MiB of freed memory beyond its live
    data; arrays above 32 MiB are mapped and returned as before.  The runner calls this in
    its worker processes and ``simsim`` in its own; a study script that runs tasks in-process
    may call it once at its start.

    Parameters
    ----------
    top_pad_bytes : int
        Freed memory kept at the top of each heap, bytes (>= 0).

    Returns
    -------
    bool
        True if the settings were made (Linux with glibc); False elsewhere, where nothing is
        changed.
    """
    if top_pad_bytes < 0:
        raise ValueError(f"top_pad_bytes = {top_pad_bytes}: must be >= 0")
    mallopt = _glibc_mallopt()
    if mallopt is None:
        return False
    return all(
        mallopt(param, value) == 1
        for param, value in (
            (_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX_BYTES),
            (_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES),
            (_M_TOP_PAD, int(top_pad_bytes)),
        )
    )


def _glibc_mallopt():
    """glibc's ``mallopt``, or None on another platform or C library."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        return ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # musl or another C library
        return None


def _restore_malloc_thresholds() -> bool:
    """Undo the effect of ``MALLOC_TRIM_THRESHOLD_`` on glibc's allocator in this process.

    Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536`` so that freed memory goes
    back to the OS.  Setting any glibc malloc tunable also switches off the *dynamic* mmap
    threshold, so every array above 128 KiB is then mmap'ed and unmapped afresh and each use of
    it page-faults its memory in again.  The simulators allocate thousands of such temporaries
    per simulated second: measured on the 2-core VM, a 512-observation surrogate batch took
    140x the page faults and 1.45x the time under that variable in one process, and two workers
    together ran at half speed (benchmarks/README.md).  Setting the thresholds to the
    values the dynamic rule settles at (32 MiB mmap, 64 MiB trim) gives back the speed of a
    plain process; memory above 64 MiB at the heap top is still returned to the OS.
    (:func:`tune_allocator` sets the same thresholds and a top pad, whatever the environment.)

    Returns
    -------
    bool
        True if the thresholds were set (the variable was present and the C library is glibc).
    """
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return False
    mallopt = _glibc_mallopt()
    if mallopt is None:
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX_BYTES) == 1
    return bool(ok and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES) == 1)
