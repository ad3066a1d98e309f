"""BLAS thread limits, set once per process at its entry point."""

from __future__ import annotations

__all__ = ["limit_blas_threads"]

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
