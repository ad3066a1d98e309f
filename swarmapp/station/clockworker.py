"""The station's clock update off the round's critical path (issue 15, docs/clocks.md).

At L = 1000 one :meth:`localization.clocks.ClockTracker.update` costs ≈ 0.55 s of CPU
(0.8 s under load: two dense 2N × 2N Cholesky inversions), and the station also spends
≈ 0.4 s localizing a round, with one round a second. scipy's LAPACK holds the GIL, so a
thread would not overlap with the station: the filter runs in a **worker process**
(spawned once, like :mod:`swarmapp.station.bound`), which holds the tracker's state.
Each round's two-way ranges go to it over a pipe (the finite entries only); the round
itself is corrected with the **last finished estimate propagated to it**
(:func:`localization.clocks.propagate`: θ + s·Δt, σ grown by the skew's σ·Δt and the
random walks; ≈ 0.15 → 0.23 ns at the defaults and Δt = 1 s), and the worker's result
becomes the next round's start. Its results come back in round order (one pipe, one
worker, rounds solved one after the other).

The **first rounds** are solved in line, on the station's thread, as without a worker:
until the worker has started (spawning it imports the localization package: 1–5 s) and
the round's estimate, propagated by one period, has an offset σ (RMS over the nodes)
within :data:`PROPAGATED_MAX_OFFSET_STD_S` (round 1's skew σ of 0.03–0.5 ppm is tens
to hundreds of ns after one second; at L = 1000 the estimate qualifies from round 3 or
4). Then the tracker (its joint state) is handed over to the worker once, by pickle.

After that a round is **synchronous** (sent to the worker and waited for,
``kind = "sync"``) when:

* the last finished estimate, propagated to the round, has an offset σ above
  :data:`PROPAGATED_MAX_OFFSET_STD_S` (its result is too old);
* it follows a gap (rounds that never arrived, or more than 1.5 periods since the last
  round sent) or a late round;
* the worker is behind by more than one round (two rounds still being solved): at most
  two rounds are ever queued, so a slow worker slows the station down to its own pace
  instead of falling further behind.

No other round waits for the worker. A late round (before the last round sent) is not
filtered: it is corrected with the last finished estimate taken back to its time, as
the in-line tracker does. If the worker dies, does not start, or has not answered a
synchronous round within ``timeout_s``, it is stopped and the station continues **in
line** with a :class:`~localization.clocks.ClockTracker` restarted from the last
finished estimate (:meth:`~localization.clocks.ClockTracker.from_estimate`); no round is
lost, the reason is returned with the round, and the rounds the worker had not finished
are missing from the filter (their pairs are not sent again).
"""

from __future__ import annotations

import logging
import multiprocessing
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmloc.errors import SwarmlocError

__all__ = ["PROPAGATED_MAX_OFFSET_STD_S", "ClockSolution", "StationClocks"]

log = logging.getLogger(__name__)

PROPAGATED_MAX_OFFSET_STD_S = 0.3e-9
"""A round is corrected with a propagated estimate only if its offset σ (RMS over the
nodes) is at most this. 0.3 ns is c·√2·0.3 ns = 0.13 m of a one-way range's clock error,
a third of the default 0.37 m range σ (its variance +12 %, its σ +6 %), and nothing of
a two-way pair's average, where the offsets cancel. At the defaults a settled L = 1000
estimate propagated by one 1 s round is ≈ 0.23 ns; by two rounds ≈ 0.35 ns (synchronous);
round 1's is tens of ns (synchronous until its skews have converged, round 2 or 3)."""

MAX_IN_FLIGHT = 2
"""Rounds the worker may still be solving when a round arrives before that round waits:
the round sent last (normal: it ran beside this round's localization) and one more."""

GAP_PERIODS = 1.5
"""More than this many round periods since the last round sent is a gap (synchronous)."""


@dataclass(frozen=True)
class ClockSolution:
    """The clock estimate a round was corrected with, and why it was computed that way.

    Attributes
    ----------
    estimate : localization.clocks.ClockEstimate
        ``kind`` ``"sync"`` (this round's pairs solved) or ``"propagated"`` (an earlier
        round's estimate carried to this round, its σ grown).
    reason : str
        Why a background station solved this round synchronously ("" if it did not, or
        if the clocks run in line).
    late : bool
        A round before the last one sent: corrected, not filtered.
    """

    estimate: Any
    reason: str = ""
    late: bool = False


def _serve(conn: Any, options: dict[str, float], delay_s: float) -> None:
    """The worker: one tracker, one update per message, results in the order received.

    ``("ready", -1, None)`` once imported; then ``("load", tracker)`` replaces the tracker
    (the station's, handed over), ``("update", round, t_s, n, rows, cols, ranges, sigmas,
    slots)`` → ``("ok", round, ClockEstimate)`` or ``("error", round, exception)``;
    ``("stop",)`` or a closed pipe ends it. ``delay_s`` slows every update (tests: a slow worker).
    """
    from localization.clocks import ClockTracker
    from swarmloc.entry import limit_blas_threads

    limit_blas_threads(1)
    tracker = ClockTracker(**options)
    conn.send(("ready", -1, None))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg[0] == "stop":
            return
        if msg[0] == "load":
            tracker = msg[1]
            continue
        _, rnd, t_s, n, rows, cols, vals, sig, slots = msg
        ranges = np.full((n, n), np.inf)
        ranges[rows, cols] = vals
        sigma = np.ones((n, n))
        sigma[rows, cols] = sig
        if delay_s > 0:
            time.sleep(delay_s)
        try:
            conn.send(("ok", rnd, tracker.update(t_s, ranges, slots, sigma)))
        except SwarmlocError as exc:
            conn.send(("error", rnd, exc))


class WorkerGone(RuntimeError):
    """The clock worker died, could not start, or did not answer in time."""


class _Worker:
    """The process and its pipe; :meth:`send`, :meth:`take` (results, in round order)."""

    def __init__(self, options: dict[str, float], *, delay_s: float = 0.0) -> None:
        ctx = multiprocessing.get_context("spawn")  # not fork: the station has threads (the recorder's)
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(
            target=_serve, args=(child, options, float(delay_s)), name="swarmloc-clocks", daemon=True
        )
        self.process.start()
        child.close()
        self.ready = False  # its imports done (the localization package: seconds under load)

    @property
    def pid(self) -> int | None:
        return self.process.pid

    def send(self, rnd: int, t_s: float, ranges: np.ndarray, slots: np.ndarray, sigma: Any) -> None:
        d = np.asarray(ranges, dtype=np.float64)
        rows, cols = np.nonzero(np.isfinite(d))
        sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), d.shape)[rows, cols]
        try:
            self.conn.send(("update", rnd, float(t_s), d.shape[0], rows, cols, d[rows, cols], sig,
                            np.asarray(slots, dtype=np.float64)))
        except (OSError, ValueError) as exc:
            raise WorkerGone(f"clock worker died (send: {exc})") from exc

    def load(self, tracker: Any) -> None:
        """Hand the station's tracker (its joint state) over to the worker."""
        try:
            self.conn.send(("load", tracker))
        except (OSError, ValueError) as exc:
            raise WorkerGone(f"clock worker died (load: {exc})") from exc

    def take(self, timeout_s: float, *, ready: bool = False) -> tuple[str, int, Any] | None:
        """The next result, waiting up to ``timeout_s`` (0 = only if there is one); None if none.
        The worker's "ready" is noted (:attr:`ready`), not returned; with ``ready`` it ends the wait."""
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                if not self.conn.poll(max(0.0, deadline - time.monotonic())):
                    if not self.process.is_alive():
                        raise WorkerGone(f"clock worker died (exit code {self.process.exitcode})")
                    return None
                msg = self.conn.recv()
                if msg[0] != "ready":
                    return msg
                self.ready = True
                if ready:
                    return None
        except (EOFError, OSError) as exc:
            raise WorkerGone(f"clock worker died (exit code {self.process.exitcode})") from exc

    def stop(self, *, wait_s: float = 5.0) -> None:
        try:
            self.conn.send(("stop",))
        except (OSError, ValueError):
            pass
        self.process.join(wait_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(wait_s)
        self.conn.close()


class StationClocks:
    """The station's clock estimate of each round: in line, or updated in a worker beside it.

    Parameters
    ----------
    tracker_options : dict
        :class:`~localization.clocks.ClockTracker`'s keyword arguments (the worker's
        and the in-line tracker's; the random walks also propagate the estimate).
    background : bool
        Update the filter in a worker process (see the module docstring); False = the
        in-line :meth:`~localization.clocks.ClockTracker.update` every round, as before.
    period_s : float
        The scenario's round period (what counts as a gap).
    timeout_s : float
        How long a synchronous round waits for the worker before it is given up (> 0).
    max_offset_std_s : float
        :data:`PROPAGATED_MAX_OFFSET_STD_S` unless given.
    worker_delay_s : float
        Tests only: the worker sleeps this long before every update (a slow worker).
    """

    def __init__(
        self,
        tracker_options: dict[str, float],
        *,
        background: bool,
        period_s: float,
        timeout_s: float = 30.0,
        max_offset_std_s: float = PROPAGATED_MAX_OFFSET_STD_S,
        worker_delay_s: float = 0.0,
    ) -> None:
        from localization.clocks import ClockTracker

        self.options = dict(tracker_options)
        self.period_s = float(period_s)
        self.timeout_s = float(timeout_s)
        self.max_std_s = float(max_offset_std_s)
        # in line until the worker is ready and the estimate may be propagated: then handed over
        self.tracker: ClockTracker | None = ClockTracker(**self.options)
        self.worker: _Worker | None = None
        self.finished: Any = None  # the worker's last finished estimate (ClockEstimate)
        self.in_flight: list[int] = []  # rounds sent, not yet answered, in order
        self.errors: list[tuple[int, str]] = []  # (round, why) of background updates that failed
        self.events: list[str] = []  # what the station should say (the worker gone, a failed update)
        self._last_sent: tuple[int, float] | None = None  # (round, t_s)
        self._resync = False  # a late round came: the next one is synchronous
        if background:
            try:
                self.worker = _Worker(self.options, delay_s=worker_delay_s)
            except Exception as exc:  # e.g. a script without a __main__ guard (spawn re-imports it)
                self._fall_back(f"clock worker could not start ({exc})")

    @property
    def background(self) -> bool:
        """True while the updates run in the worker (the tracker handed over to it)."""
        return self.worker is not None and self.tracker is None

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the worker to be started (before it has the tracker)."""
        if self.worker is None or self.tracker is None:
            return self.worker is not None
        try:
            if not self.worker.ready:
                self.worker.take(timeout_s, ready=True)
        except WorkerGone as exc:
            self._fall_back(str(exc))
            return False
        return self.worker.ready

    @property
    def estimate(self) -> Any:
        """The last estimate the filter finished (None before any)."""
        return self.tracker.estimate if self.tracker is not None else self.finished

    # ------------------------------------------------------------------ one round

    def solve(self, rnd: int, t_s: float, ranges: np.ndarray, slots: np.ndarray, sigma: Any) -> ClockSolution:
        """The estimate to correct round ``rnd`` (at ``t_s``) with; see the module docstring.

        Raises the filter's :class:`~swarmloc.errors.SwarmlocError` of a synchronous round
        (a background round's is kept in :attr:`errors` and said in :attr:`events`).
        """
        from localization.clocks import propagate

        last = self.estimate
        if last is not None and t_s < (self._last_sent[1] if self._last_sent is not None else last.t_s):
            self._resync = True
            return ClockSolution(self._propagated(last, t_s), "late round: corrected, not filtered", late=True)
        if self.tracker is not None:
            return self._inline(rnd, t_s, ranges, slots, sigma, self._inline_reason(t_s))
        try:
            self._harvest(0.0)
            reason = self._sync_reason(rnd, t_s)
            if reason:
                self._send(rnd, t_s, ranges, slots, sigma)
                self._harvest(self.timeout_s, until=rnd)
                est = self.finished
                if est is None or est.t_s != t_s:
                    raise WorkerGone(f"clock worker returned no estimate for round {rnd}")
                return ClockSolution(est, reason)
            used = propagate(self.finished, t_s, **self._walks())
            self._send(rnd, t_s, ranges, slots, sigma)
            return ClockSolution(used)
        except WorkerGone as exc:
            self._fall_back(str(exc))
            return self._inline(rnd, t_s, ranges, slots, sigma, f"{exc}: in line from now on")

    def _inline_reason(self, t_s: float) -> str:
        """Why a round is solved on the station's thread ("" without a worker)."""
        if self.worker is None:
            return ""
        if not self.worker.ready:
            return "first rounds: the clock worker is starting"
        last = self.tracker.estimate if self.tracker is not None else None
        if last is None:
            return "first round: no estimate yet"
        std = float(np.sqrt(np.mean(self._propagated(last, t_s).offset_std_s ** 2)))
        return f"first rounds: propagated offset σ {std * 1e9:.3g} ns > {self.max_std_s * 1e9:.3g} ns"

    def _hand_over(self, rnd: int, t_s: float) -> None:
        """After an in-line round: give the tracker to the worker if it is ready and this
        estimate, propagated by one period, is good enough to correct the next round with."""
        assert self.worker is not None and self.tracker is not None
        try:
            if not self.worker.ready:
                self.worker.take(0.0, ready=True)
            est = self.tracker.estimate
            if not self.worker.ready or est is None or est.t_s != t_s:
                return
            nxt = self._propagated(est, t_s + self.period_s)
            if not float(np.sqrt(np.mean(nxt.offset_std_s**2))) <= self.max_std_s:
                return
            self.worker.load(self.tracker)
        except WorkerGone as exc:
            self._fall_back(str(exc))
            return
        self.finished, self.tracker = est, None
        self._last_sent, self._resync = (rnd, float(t_s)), False

    def _sync_reason(self, rnd: int, t_s: float) -> str:
        """Why this round must wait for its own update ("" = it need not)."""
        from localization.clocks import propagate

        if self.finished is None:
            return "first round: no estimate yet"
        if self._resync:
            return "after a late round"
        if self._last_sent is not None:
            r0, t0 = self._last_sent
            if rnd > r0 + 1 or t_s - t0 > GAP_PERIODS * self.period_s:
                return f"after a gap ({rnd - r0 - 1} round(s) missing, {t_s - t0:.3g} s since round {r0})"
        if len(self.in_flight) >= MAX_IN_FLIGHT:
            return f"worker behind by {len(self.in_flight)} rounds"
        p = propagate(self.finished, t_s, **self._walks())
        std = float(np.sqrt(np.mean(p.offset_std_s**2)))
        if not std <= self.max_std_s:
            return f"propagated offset σ {std * 1e9:.3g} ns > {self.max_std_s * 1e9:.3g} ns"
        return ""

    def _walks(self) -> dict[str, float]:
        keys = ("offset_walk_s_per_sqrt_s", "skew_walk_ppm_per_sqrt_s")
        return {k: self.options[k] for k in keys if k in self.options}

    def _propagated(self, est: Any, t_s: float) -> Any:
        from localization.clocks import propagate

        return propagate(est, t_s, **self._walks())

    def _send(self, rnd: int, t_s: float, ranges: np.ndarray, slots: np.ndarray, sigma: Any) -> None:
        assert self.worker is not None
        self.worker.send(rnd, t_s, ranges, slots, sigma)
        self.in_flight.append(rnd)
        self._last_sent = (rnd, float(t_s))
        self._resync = False

    def _harvest(self, timeout_s: float, *, until: int | None = None) -> None:
        """Take the worker's finished results (in round order); with ``until``, wait up to
        ``timeout_s`` in all for that round's. A synchronous round's error is raised."""
        assert self.worker is not None
        deadline = time.monotonic() + timeout_s
        while self.in_flight:
            wait = max(0.0, deadline - time.monotonic()) if until is not None else 0.0
            msg = self.worker.take(wait)
            if msg is None:
                if until is not None:
                    raise WorkerGone(f"clock worker gave no answer for round {until} in {timeout_s:.3g} s")
                return
            kind, rnd, value = msg
            expected = self.in_flight.pop(0)
            if rnd != expected:  # one pipe, one worker: cannot happen unless the worker is broken
                raise WorkerGone(f"clock worker answered round {rnd}, expected {expected}")
            if kind == "ok":
                self.finished = value
            elif rnd == until:
                raise value
            else:
                self.errors.append((rnd, str(value)))
                self.events.append(f"background clock update of round {rnd} failed: {value}")
            if rnd == until:
                return

    def _inline(self, rnd: int, t_s: float, ranges: np.ndarray, slots: np.ndarray, sigma: Any,
                reason: str) -> ClockSolution:
        assert self.tracker is not None
        sol = ClockSolution(self.tracker.update(t_s, ranges, slots, sigma), reason)
        if self.worker is not None:
            self._hand_over(rnd, t_s)
        return sol

    def _fall_back(self, why: str) -> None:
        """The worker is given up: stop it, continue in line from its last finished estimate."""
        from localization.clocks import ClockTracker

        log.warning("%s: the clocks are updated in line from now on", why)
        self.events.append(f"{why}: the clocks are updated on the station's thread from now on")
        if self.worker is not None:
            self.worker.stop(wait_s=1.0)
            self.worker = None
        self.in_flight.clear()
        if self.tracker is None:  # it had the tracker: restart from its last finished estimate
            last = self.finished
            self.tracker = ClockTracker.from_estimate(last, **self.options) if last is not None else ClockTracker(
                **self.options
            )

    def close(self) -> None:
        """Wait (up to ``timeout_s``) for the rounds still being solved, then stop the worker."""
        if self.worker is None:
            return
        try:
            if self.in_flight and self.tracker is None:
                self._harvest(self.timeout_s, until=self.in_flight[-1])
        except (WorkerGone, SwarmlocError) as exc:
            log.warning("clock worker at the end of the run: %s", exc)
        self.worker.stop()
        self.worker = None

    def take_events(self) -> list[str]:
        out, self.events = self.events, []
        return out
