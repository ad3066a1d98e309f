"""The relay's data link as a rate: a token bucket that paces datagrams to it.

:class:`LinkPacer` is a token bucket in its virtual-scheduling form (the GCRA of
ITU-T I.371): it keeps the time ``free_at`` at which the link has finished
transmitting everything handed to it. A datagram of ``n`` bytes occupies the link for
``(n + overhead_bytes) · 8 / rate_bps`` seconds from ``max(now, free_at)``; the sender
may run ahead of the link by at most ``lead_s`` (the bucket's depth, in seconds of
link time) and sleeps otherwise. So a burst of ``B`` bytes handed to an idle link
finishes at ``B · 8 / rate_bps`` after it started, which is the burst's airtime —
whether or not the sender slept in between.

A sender can also give the link a budget: :meth:`LinkPacer.fits` says whether a
datagram would still be off the link by a deadline (the relay's ``[network].overflow
= "drop"``: the rest of a round that does not fit its period is never sent).

The clock and the sleep are injectable (a test drives them with a fake clock); the
defaults are ``time.monotonic`` and ``time.sleep``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from swarmloc.errors import ConfigError

__all__ = ["LEAD_S", "LinkPacer"]

LEAD_S = 0.005
"""How far (s of link time) the sender may run ahead of the link before it sleeps:
shorter sleeps overshoot by more than they last."""


class LinkPacer:
    """Paces datagrams to a link of ``rate_bps`` bits per second.

    Parameters
    ----------
    rate_bps : float
        The link's rate in bits per second (> 0, finite).
    overhead_bytes : int
        Bytes each datagram adds on the link beyond its payload (>= 0; e.g. 28 for
        IPv4 + UDP headers, 0 for a radio carrying MAVLink frames only).
    lead_s : float
        The bucket's depth: how far ahead of the link the sender may be (>= 0).
    clock, sleep : callable
        Monotonic seconds, and a sleep of that many seconds.

    Attributes
    ----------
    free_at : float
        Clock time at which the link has sent everything handed to it (-inf: never used).
    """

    def __init__(
        self,
        rate_bps: float,
        *,
        overhead_bytes: int = 0,
        lead_s: float = LEAD_S,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if isinstance(rate_bps, bool) or not isinstance(rate_bps, int | float) or not (
            math.isfinite(rate_bps) and rate_bps > 0
        ):
            raise ConfigError(f"LinkPacer.rate_bps must be a finite number > 0 bits/s; got {rate_bps!r}")
        if isinstance(overhead_bytes, bool) or not isinstance(overhead_bytes, int) or overhead_bytes < 0:
            raise ConfigError(f"LinkPacer.overhead_bytes must be an int >= 0; got {overhead_bytes!r}")
        if not (isinstance(lead_s, int | float) and math.isfinite(lead_s) and lead_s >= 0):
            raise ConfigError(f"LinkPacer.lead_s must be a finite number >= 0 s; got {lead_s!r}")
        self.rate_bps = float(rate_bps)
        self.overhead_bytes = overhead_bytes
        self.lead_s = float(lead_s)
        self.clock = clock
        self.sleep = sleep
        self.free_at = -math.inf

    def airtime_s(self, nbytes: int, datagrams: int = 1) -> float:
        """Link time of ``nbytes`` of payload in ``datagrams`` datagrams: (bytes + overhead) · 8 / rate."""
        return (nbytes + datagrams * self.overhead_bytes) * 8.0 / self.rate_bps

    def start(self) -> float:
        """When a datagram handed over now would start on the link: ``max(now, free_at)``."""
        return max(self.clock(), self.free_at)

    def fits(self, nbytes: int, deadline: float) -> bool:
        """Whether a datagram of ``nbytes`` handed over now is off the link by ``deadline``."""
        return self.start() + self.airtime_s(nbytes) <= deadline + 1e-12

    def take(self, nbytes: int) -> float:
        """Hand one datagram of ``nbytes`` to the link (sleeping while the sender is too far
        ahead); return the time it is off the link."""
        self.free_at = self.start() + self.airtime_s(nbytes)
        ahead = self.free_at - self.clock()
        if ahead > self.lead_s:
            self.sleep(ahead - self.lead_s)
        return self.free_at
