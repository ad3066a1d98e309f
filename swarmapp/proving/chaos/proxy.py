"""The campaign's fault-injecting UDP proxy between swarm and station."""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmloc.validate import check_int, check_real

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProxyFaults:
    """What :class:`FaultProxy` does to the swarm → station datagrams.

    Attributes
    ----------
    loss : float
        Long-run fraction of datagrams dropped, in [0, 1).
    burst_length : float
        1 = independent drops; else the mean run of consecutive drops
        (:class:`scenarios.air.PacketLossModel`, which needs >= 1/(1 − loss)).
    reorder : float
        Fraction of datagrams held back and delivered after the next
        ``reorder_depth`` ones (or after 20 ms of quiet).
    reorder_depth : int
        How many datagrams overtake a held one (>= 1).
    duplicate : float
        Fraction of datagrams delivered twice.
    """

    loss: float = 0.0
    burst_length: float = 1.0
    reorder: float = 0.0
    reorder_depth: int = 3
    duplicate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss", "reorder", "duplicate"):
            check_real(f"ProxyFaults.{name}", getattr(self, name), lo=0, hi=1, hi_open=True, what="a number")
        check_int("ProxyFaults.reorder_depth", self.reorder_depth, lo=1)

    def describe(self) -> str:
        parts = []
        if self.loss:
            kind = "random" if self.burst_length == 1.0 else f"bursts of ~{self.burst_length:g}"
            parts.append(f"{100 * self.loss:g} % datagram loss ({kind})")
        if self.reorder:
            parts.append(f"{100 * self.reorder:g} % reordered (by {self.reorder_depth})")
        if self.duplicate:
            parts.append(f"{100 * self.duplicate:g} % duplicated")
        return ", ".join(parts) or "proxy, no faults"


class FaultProxy:
    """A UDP relay between swarm and station that injects :class:`ProxyFaults`.

    The swarm sends to ``port``; datagrams go on to the station at
    ``127.0.0.1:station_port`` through a second socket, faults applied; the
    station's answers (heartbeats, polls) come back through that socket and are
    passed to the swarm unchanged. Runs in a daemon thread between :meth:`start`
    and :meth:`stop`. Datagrams shorter than ``CONTROL_BYTES`` (the swarm's
    heartbeats) draw their fate from a stream of their own, so the loss pattern of
    a round's data does not depend on how many heartbeats happened to interleave.

    Parameters
    ----------
    station_port : int
    faults : ProxyFaults
    rng : numpy.random.Generator
    capture : int
        Keep a copy of the first this many forwarded datagrams (``captured``),
        for a replay attack.
    on_forward : callable, optional
        Called (in the proxy's thread) with every datagram forwarded to the station:
        an attacker listening on the air, reacting to what passes.

    Attributes
    ----------
    counts : dict[str, int]
        ``received``, ``forwarded`` (datagrams sent on, copies included),
        ``dropped``, ``duplicated``, ``reordered``, ``replies``.
    """

    CONTROL_BYTES = 64

    def __init__(
        self, station_port: int, faults: ProxyFaults, *, rng: np.random.Generator, capture: int = 0,
        on_forward: Any = None,
    ) -> None:
        from scenarios.air import PacketLossModel

        self.faults = faults
        self._rng = rng
        self._loss = PacketLossModel(loss=faults.loss, burst_length=faults.burst_length, rng=rng)
        self._control_loss = PacketLossModel(
            loss=faults.loss, burst_length=faults.burst_length, rng=np.random.default_rng(rng.integers(2**63))
        )
        self._station = ("127.0.0.1", station_port)
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind(("127.0.0.1", 0))
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back.bind(("127.0.0.1", 0))
        for s in (self._front, self._back):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.port = self._front.getsockname()[1]
        self._swarm: tuple[str, int] | None = None
        self._held: list[list[Any]] = []  # [datagrams still to overtake it, release time, data]
        self._capture = capture
        self._on_forward = on_forward
        self.captured: list[bytes] = []
        self.counts = dict.fromkeys(
            ("received", "forwarded", "dropped", "duplicated", "reordered", "replies"), 0
        )
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-proxy", daemon=True)

    def start(self) -> FaultProxy:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._flush_held(force=True)
        self._front.close()
        self._back.close()

    def _send(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # the station may be down (restart case)
            self._back.sendto(data, self._station)
        self.counts["forwarded"] += 1
        if len(self.captured) < self._capture:
            self.captured.append(data)
        if self._on_forward is not None:
            self._on_forward(data)

    def _flush_held(self, *, force: bool = False) -> None:
        now = time.monotonic()
        keep = []
        for item in self._held:
            if force or item[0] <= 0 or now >= item[1]:
                self._send(item[2])
            else:
                keep.append(item)
        self._held = keep

    def _forward(self, data: bytes) -> None:
        self.counts["received"] += 1
        loss = self._control_loss if len(data) < self.CONTROL_BYTES else self._loss
        if loss.drops(1)[0]:
            self.counts["dropped"] += 1
            return
        f = self.faults
        copies = 2 if f.duplicate and self._rng.random() < f.duplicate else 1
        self.counts["duplicated"] += copies - 1
        for item in self._held:
            item[0] -= 1
        if f.reorder and self._rng.random() < f.reorder:
            self.counts["reordered"] += 1
            self._held.append([f.reorder_depth, time.monotonic() + 0.02, data])
            copies -= 1
        for _ in range(copies):
            self._send(data)
        self._flush_held()

    def _run(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self._front, self._back], [], [], 0.01)
            for sock in readable:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self._front:
                    self._swarm = addr
                    self._forward(data)
                elif self._swarm is not None:
                    self.counts["replies"] += 1
                    with contextlib.suppress(OSError):
                        self._front.sendto(data, self._swarm)
            self._flush_held()
