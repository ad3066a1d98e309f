"""The score's CRLB of a large swarm, computed in a worker process beside the station.

Scoring against the simulation's truth is instrumentation, not the station's work: a
real station has no truth. At L = 1000 one bound (the banded Fisher route,
:func:`localization.crlb.localized_bound`) costs 0.2–0.3 s of CPU — 1.4 s on a loaded
machine — and on the station's thread it was a latency spike every few rounds. Here
it runs in one worker process (spawned once, the round's graph sent as an edge list):
one bound at a time, the round it belongs to filled in when it is done (its progress
line was printed before), the next rounds scored against the latest one, as before.
"""

from __future__ import annotations

import logging
import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

import numpy as np

from swarmapp.station.workers import exit_with_parent, yield_cores

__all__ = ["BoundWorker"]

log = logging.getLogger(__name__)


NICE = 19
"""The worker's niceness increment. It runs a bound whenever the last one is done (0.2–0.3 s
of CPU each at L = 1000), so at the station's priority it held a core for good, and a
round whose refit met the swarm's next round on the other core waited half its time
(wall 661 ms for 334 ms of CPU, measured). A score may be late; a round may not."""


def _lower_priority() -> None:
    """The worker's initializer: end with the station, then yield the cores to it."""
    exit_with_parent()
    yield_cores(NICE)


def _bound(
    truth: np.ndarray, i: np.ndarray, j: np.ndarray, sigma: np.ndarray, placed: np.ndarray, loc: np.ndarray
) -> float:
    """``localized_bound`` of the graph given as edges (in the worker process)."""
    from localization.crlb import localized_bound
    from swarmloc.errors import SwarmlocError

    n = len(truth)
    measured = np.zeros((n, n), dtype=bool)
    measured[i, j] = True
    s = np.full((n, n), np.inf)
    s[i, j] = s[j, i] = sigma
    positions = np.where(placed[:, None], 0.0, np.nan) * np.ones((1, 3))
    try:
        return localized_bound(truth, measured, positions, loc, s)
    except SwarmlocError:
        return float("inf")


class BoundWorker:
    """One CRLB at a time in a worker process; :meth:`harvest` collects the finished one."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._job: tuple[Future, Any, tuple[int, int, int]] | None = None
        self.failed = False  # the worker could not be started or broke: the caller scores inline

    @property
    def busy(self) -> bool:
        return self._job is not None

    def submit(
        self, out: Any, key: tuple[int, int, int], truth: np.ndarray, measured: np.ndarray,
        positions: np.ndarray, loc: np.ndarray, sigma: np.ndarray,
    ) -> bool:
        """Start the bound of one round (``out.crlb_m`` is set when it is harvested);
        False if one is still running. ``key`` = (round, L, localized count)."""
        if self._job is not None or self.failed:
            return False
        m = np.asarray(measured, dtype=bool)
        i, j = np.nonzero(np.triu(m | m.T, k=1))
        s = np.asarray(sigma, dtype=np.float64)
        s_ij = np.broadcast_to(s, m.shape)[i, j] if s.ndim == 2 else np.full(i.size, float(s))
        placed = np.isfinite(np.asarray(positions, dtype=np.float64)[:, 0])
        try:
            if self._pool is None:
                # spawn, not fork: the station has threads (the recorder's) a fork would copy mid-state
                self._pool = ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=_lower_priority
                )
            fut = self._pool.submit(
                _bound, np.asarray(truth, dtype=np.float64), i, j, s_ij, placed, np.asarray(loc, dtype=bool)
            )
        except Exception as exc:  # no worker (e.g. a script without a __main__ guard): the caller computes inline
            log.warning("no worker process for the score's CRLB (%s): computed on the station's thread", exc)
            self.failed = True
            return False
        self._job = (fut, out, key)
        return True

    def harvest(self, *, wait: bool = False) -> tuple[tuple[int, int, int], float] | None:
        """The finished bound as ((round, L, localized), value), written into its round's
        outcome; None while it runs (or with ``wait``, after waiting for it)."""
        if self._job is None:
            return None
        fut, out, key = self._job
        if not (wait or fut.done()):
            return None
        self._job = None
        try:
            value = float(fut.result())
        except Exception as exc:  # a broken worker loses a score, never the station
            log.warning("the CRLB of round %d could not be computed: %s", key[0], exc)
            value = float("nan")
            self.failed = True
        out.crlb_m = value
        return key, value

    def close(self) -> tuple[tuple[int, int, int], float] | None:
        """Wait for the running bound (if any), then stop the worker."""
        done = self.harvest(wait=True)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        return done
