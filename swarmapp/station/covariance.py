"""The warm rounds' covariance recompute of a large swarm, in a worker process beside the station.

A warm round reuses its cached per-UAV covariance (rotated into its map's frame) for
``localization.warm.COV_MAX_AGE`` rounds; then it is recomputed at the round's map by the
banded Fisher route, 0.3–0.6 s of CPU at L = 1000 — the rounds over the station's p99
target. Here the recompute runs in one worker process (spawned once, the round's graph
sent as an edge list) while the rounds go on with the cached one
(:class:`localization.warm.WarmCache`, ``background``): one at a time, harvested by the
first round after it is done, at a lower priority than the station (``NICE``). It
implements :class:`localization.warm.CovarianceService`.
"""

from __future__ import annotations

import logging
import multiprocessing
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor

import numpy as np

from swarmapp.station.workers import exit_with_parent, yield_cores

__all__ = ["CovarianceWorker"]

log = logging.getLogger(__name__)


NICE = 5
"""The worker's niceness increment: its recompute may wait (the rounds use the cached
covariance meanwhile), the station's round and, on this 2-core machine, the swarm's may not.
Not more: under other load a worker at +10 (a tenth of a busy core) delivered after the
cached covariance's ``COV_STALE_AGE`` and the round computed it inline (measured)."""


def _lower_priority() -> None:
    """The worker's initializer: import what a recompute needs (seconds of CPU, at the
    station's priority, while its first rounds are cold), then yield the cores to the
    station (POSIX ``nice``). It ends with the station (:func:`exit_with_parent`)."""
    exit_with_parent()
    import localization.warm  # noqa: F401

    yield_cores(NICE)


def _ready() -> bool:
    """Import what a recompute needs (the worker's first job, so that it is ready)."""
    import localization.warm  # noqa: F401

    return True


def _covariance(
    positions: np.ndarray, i: np.ndarray, j: np.ndarray, s: np.ndarray, gauge: np.ndarray
) -> np.ndarray:
    """:func:`localization.warm.link_covariance` (in the worker process)."""
    from localization.warm import link_covariance

    return link_covariance(positions, i, j, s, gauge)


class CovarianceWorker:
    """One covariance at a time in a worker process (see the module docstring)."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._job: Future | None = None
        self._failed = False  # the worker could not be started or broke: the caller computes inline

    @property
    def busy(self) -> bool:
        return self._job is not None

    @property
    def failed(self) -> bool:
        return self._failed

    @property
    def ready(self) -> bool:
        """A finished covariance waits to be harvested."""
        return self._job is not None and self._job.done()

    def start(self) -> None:
        """Spawn the worker now and let it import its modules (seconds on a loaded machine)
        while the first rounds are localized cold: a first recompute then does not wait."""
        if self._pool is None and not self._failed:
            self._run(_ready)

    def submit(self, positions: np.ndarray, i: np.ndarray, j: np.ndarray, s: np.ndarray, gauge: np.ndarray) -> bool:
        """Start :func:`localization.warm.link_covariance` of one round; False while one runs."""
        if self._job is not None or self._failed:
            return False
        fut = self._run(
            _covariance, np.asarray(positions, dtype=np.float64), np.asarray(i, dtype=np.intp),
            np.asarray(j, dtype=np.intp), np.asarray(s, dtype=np.float64), np.asarray(gauge, dtype=bool),
        )
        self._job = fut
        return fut is not None

    def _run(self, fn: Callable[..., object], *args: object) -> Future | None:
        try:
            if self._pool is None:
                # spawn, not fork: the station has threads (the recorder's) a fork would copy mid-state
                self._pool = ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=_lower_priority
                )
            return self._pool.submit(fn, *args)
        except Exception as exc:  # no worker (e.g. a script without a __main__ guard): the caller computes inline
            log.warning("no worker process for the warm covariance (%s): computed on the station's thread", exc)
            self._failed = True
            return None

    def harvest(self) -> np.ndarray | None:
        """The finished (L, 3, 3) covariance, once; None while it runs, or if it failed
        (then :attr:`failed` is set and the rounds compute it inline)."""
        if self._job is None or not self._job.done():
            return None
        fut, self._job = self._job, None
        try:
            value = fut.result()
        except Exception as exc:  # a broken worker costs a recompute inline, never the station
            log.warning("the warm covariance could not be computed beside the station: %s", exc)
            self._failed = True
            return None
        return value if isinstance(value, np.ndarray) else None

    def close(self) -> None:
        """Stop the worker (a recompute still running is dropped: its round is over)."""
        self._job = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
