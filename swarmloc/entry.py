"""Process-wide settings an entry point makes once: the BLAS thread limit, default SIGINT,
Rerun's log filter."""

from __future__ import annotations

import os
import signal

__all__ = ["limit_blas_threads", "quiet_rerun_footer_notice", "restore_default_sigint"]

RERUN_LOG_FILTER = "warn,re_log_encoding::rrd::file_sink=error"
"""Rerun's warnings, less the file sink's notice that a stream has no footer yet."""

_applied: int | None = None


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
