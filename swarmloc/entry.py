"""Process-wide settings an entry point makes once: the BLAS thread limit, the C
allocator's thresholds, default SIGINT, Rerun's log filter."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

__all__ = ["limit_blas_threads", "quiet_rerun_footer_notice", "restore_default_sigint", "tune_allocator"]

RERUN_LOG_FILTER = "warn,re_log_encoding::rrd::file_sink=error"
"""Rerun's warnings, less the file sink's notice that a stream has no footer yet."""

_applied: int | None = None
_tuned = False

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD_BYTES = 32 * 2**20
"""Blocks up to this size come from the heap, not a fresh mmap each."""
TRIM_THRESHOLD_BYTES = 128 * 2**20
"""Free memory the heap keeps before it gives some back."""


def limit_blas_threads(limits: int = 1) -> None:
    """Limit every loaded BLAS/OpenMP pool of this process to ``limits`` threads (idempotent).

    The numeric work here is many small dense problems run beside other processes
    (the station beside the swarm, trials beside trials); spinning BLAS threads slow
    those down by orders of magnitude (docs/results.md). numpy and scipy are imported
    first: each wheel brings its own OpenBLAS, and a limit misses one loaded later.
    """
    global _applied
    if _applied == limits:
        return
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=limits)
    _applied = limits


def tune_allocator() -> bool:
    """Keep the C heap's freed blocks for the next arrays (glibc only; idempotent).

    By default glibc gives each block above 128 kB its own ``mmap`` and returns heap
    memory above 128 kB at every ``free``; a numpy array of that size (a 600 × 600
    matrix: 2.9 MB) then costs its pages' faults each time it is made. The localizer
    makes such arrays by the thousand: the dense covariance of 200 UAVs took 17.6 ms
    instead of 10.0, ``localize`` on flat-knn-200 ~4 % more CPU (measured,
    docs/results.md). Blocks up to ``MMAP_THRESHOLD_BYTES`` now come from the heap,
    which keeps up to ``TRIM_THRESHOLD_BYTES`` free. Returns whether it was applied
    (False off glibc: nothing is changed).
    """
    global _tuned
    if _tuned:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):  # no libc by that name, or one without mallopt (musl)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _tuned = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    return _tuned


def restore_default_sigint() -> None:
    """Make Ctrl-C raise ``KeyboardInterrupt`` again.

    A background job of a non-interactive shell starts with SIGINT ignored, and Python
    keeps it so: such a process would never stop on Ctrl-C or on a forwarded SIGINT.
    """
    signal.signal(signal.SIGINT, signal.default_int_handler)


def quiet_rerun_footer_notice() -> None:
    """Silence the SDK's warning that an ``.rrd`` is streamed without a footer.

    The recorder streams without one on purpose and writes it at close
    (:mod:`viz.recording`); the SDK says so in a ``WARN`` line on every run. Rerun's
    Rust logger reads ``RUST_LOG`` once, when ``rerun`` is imported, so this must run
    before that; a ``RUST_LOG`` the user set is kept as it is.
    """
    os.environ.setdefault("RUST_LOG", RERUN_LOG_FILTER)
