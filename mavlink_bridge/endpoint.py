"""The UDP endpoint: one socket speaking the signed swarm_ranging dialect.

For example the ground station ``MavlinkEndpoint("udpin:127.0.0.1:14550", key=k,
require_signing=True, system_id=255, tlog_path="gs.tlog")`` and the swarm relay
``MavlinkEndpoint("udpout:127.0.0.1:14550", key=k, system_id=1)``. ``send`` / ``send_many``
take typed messages or pymavlink message objects; ``recv`` / ``recv_many`` return validated
typed messages; what is not accepted is counted in ``stats``, never raised.

Sending can be paced to a link rate (``pacer``, :class:`mavlink_bridge.pacing.LinkPacer`):
:meth:`MavlinkEndpoint.send_paced` reports a batch's bytes and airtime and, given a
deadline, sends only the datagrams that are off the link by then. Receiving counts the
bytes of the datagrams that carried each round's link messages (reports, baro, round
end; the simulation-only truth is not on the simulated link): :meth:`MavlinkEndpoint.take_round_bytes`.

Addresses follow pymavlink: ``udpin:HOST:PORT`` binds and answers whoever last sent an
authenticated packet; ``udpout:HOST:PORT`` sends there (from an ephemeral port bound at
once) and receives the answers. Port 0 with ``udpin`` picks a free port
(``endpoint.local_address`` tells which).
"""

from __future__ import annotations

import collections
import ipaddress
import math
import os
import select
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from mavlink_bridge import messages
from mavlink_bridge.framing import PacketDecoder, PacketEncoder
from mavlink_bridge.keystore import KeyRing
from mavlink_bridge.pacing import LinkPacer
from mavlink_bridge.tlog import TlogWriter
from mavlink_bridge.wire import MAX_PACKET, UDP_MAX
from swarmloc.errors import ConfigError

__all__ = ["DEFAULT_MTU", "MavlinkEndpoint", "SendReport", "is_loopback", "parse_address"]

DEFAULT_MTU = 1472
"""Datagram payload the sender coalesces packets into: a 1500-byte Ethernet MTU less the
IPv4 and UDP headers."""

MAX_UDP_PAYLOAD = 65507
"""The largest UDP payload over IPv4."""

ROUND_BYTES_KEPT = 64
"""Rounds whose received bytes the endpoint holds until :meth:`MavlinkEndpoint.take_round_bytes`."""

_LINK_MESSAGES = (messages.RangeReport, messages.CompactReport, messages.Baro, messages.RoundEnd)
"""What a round puts on the link (the simulation-only truth travels beside it)."""


@dataclass(frozen=True)
class SendReport:
    """What one :meth:`MavlinkEndpoint.send_paced` put on the link.

    Attributes
    ----------
    packets, datagrams, bytes : int
        Sent: MAVLink packets, datagrams, and their bytes as on the wire (whole
        frames: header, payload, CRC, signature).
    cut_packets, cut_bytes : int
        Not sent because they would not have been off the link by the deadline.
    airtime_s : float
        Link time of what was sent: (bytes + overhead per datagram) · 8 / rate;
        0 without a pacer.
    link_start, link_end : float
        Pacer clock when the first datagram started on the link and when the last
        was off it (NaN without a pacer or when nothing was sent).
    """

    packets: int = 0
    datagrams: int = 0
    bytes: int = 0
    cut_packets: int = 0
    cut_bytes: int = 0
    airtime_s: float = 0.0
    link_start: float = float("nan")
    link_end: float = float("nan")


def _datagrams(packets: list[bytes], mtu: int) -> list[list[bytes]]:
    """Consecutive packets grouped into datagrams of at most ``mtu`` bytes (0: one packet each)."""
    groups: list[list[bytes]] = []
    size = mtu + 1
    for p in packets:
        if size + len(p) > mtu:
            groups.append([])
            size = 0
        groups[-1].append(p)
        size += len(p)
    return groups


def parse_address(address: str) -> tuple[str, str, int]:
    """Split ``'udpin:HOST:PORT'`` / ``'udpout:HOST:PORT'`` into (mode, host, port)."""
    mode, sep, rest = address.partition(":")
    host, sep2, port_text = rest.rpartition(":")
    if mode not in ("udpin", "udpout") or not sep or not sep2 or not host:
        raise ConfigError(f"address must look like 'udpin:HOST:PORT' or 'udpout:HOST:PORT'; got {address!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"address port must be an integer; got {port_text!r} in {address!r}") from None
    if not (0 if mode == "udpin" else 1) <= port <= 65535:
        raise ConfigError(f"address port must be in [{0 if mode == 'udpin' else 1}, 65535]; got {port}")
    return mode, host, port


def is_loopback(address: str) -> bool:
    """Whether every address ``'udpin:HOST:PORT'`` / ``'udpout:HOST:PORT'`` resolves to is loopback.

    A name that does not resolve counts as not loopback (the caller then asks for a key).
    """
    _, host, port = parse_address(address)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError):
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


class MavlinkEndpoint:
    """One UDP socket speaking the signed swarm_ranging dialect.

    Parameters
    ----------
    address : str
        ``'udpin:HOST:PORT'`` (bind; reply to the last authenticated sender) or
        ``'udpout:HOST:PORT'`` (send there).
    key : bytes of length 32, optional
        Signing key: outgoing packets are signed, incoming signatures verified.
    sign_keys, verify_keys : KeyRing, optional
        Instead of ``key``: the ring outgoing packets are signed with and the one
        incoming packets are verified under (a key per UAV, :mod:`mavlink_bridge.keystore`).
    require_signing : bool, optional
        Reject unsigned packets; default ``True`` when a key is given.
    system_id, component_id : int
        Our MAVLink source ids.
    tlog_path : path-like, optional
        Record every received packet that framed with a valid CRC (accepted or rejected,
        so a replay reproduces the counts) to this ``.tlog``; flushed per datagram batch.
    tlog_sent : bool
        Also record every packet we send (both directions in one ``.tlog``).
    replay_window : int
        See :class:`PacketDecoder`.
    mav_type : int
        ``MAV_TYPE`` announced by :meth:`heartbeat` (6 = GCS, 18 = onboard controller).
    rcvbuf_bytes : int
        Requested socket receive buffer (Linux caps it at ``net.core.rmem_max``).
    pacer : LinkPacer, optional
        Pace sending to a link rate (``send_many`` sleeps); also keeps a large round from
        overflowing the receiver's socket buffer.
    mtu_bytes : int
        Largest datagram payload packets are coalesced into, in [``MAX_PACKET`` (280, one
        MAVLink 2 frame), 65507].
    clock : callable
        Unix time in seconds (signing timestamps and ``.tlog`` stamps).

    Attributes
    ----------
    stats : LinkStats
        Receive and transmit counters.
    local_address : (host, port)
        Where our socket is bound.
    peer : (host, port) or None
        Where :meth:`send` goes.
    """

    def __init__(
        self,
        address: str,
        *,
        key: bytes | None = None,
        sign_keys: KeyRing | None = None,
        verify_keys: KeyRing | None = None,
        require_signing: bool | None = None,
        system_id: int = 1,
        component_id: int = 1,
        tlog_path: str | os.PathLike[str] | None = None,
        tlog_sent: bool = False,
        replay_window: int = 256,
        mav_type: int = 6,
        rcvbuf_bytes: int = 4 << 20,
        pacer: LinkPacer | None = None,
        mtu_bytes: int = DEFAULT_MTU,
        clock: Callable[[], float] = time.time,
    ) -> None:
        mode, host, port = parse_address(address)
        if isinstance(mtu_bytes, bool) or not isinstance(mtu_bytes, int) or not MAX_PACKET <= mtu_bytes <= MAX_UDP_PAYLOAD:
            raise ConfigError(
                f"MavlinkEndpoint.mtu_bytes must be an int in [{MAX_PACKET}, {MAX_UDP_PAYLOAD}] "
                f"(one MAVLink 2 frame .. one UDP payload); got {mtu_bytes!r}"
            )
        self.pacer = pacer
        self.mtu_bytes = mtu_bytes
        self.round_bytes: dict[int, list[int]] = {}
        self.address = address
        self.mode = mode
        self.mav_type = mav_type
        self._clock = clock
        self._tlog = TlogWriter(tlog_path) if tlog_path is not None else None
        self._tlog_batch: list[bytes] = []
        self.tlog_sent = tlog_sent
        if key is not None and (sign_keys is not None or verify_keys is not None):
            raise ConfigError("MavlinkEndpoint takes key or sign_keys/verify_keys, not both")
        self.encoder = PacketEncoder(
            system_id=system_id, component_id=component_id, key=key, keys=sign_keys, clock=clock,
        )
        self.decoder = PacketDecoder(
            key=key, keys=verify_keys, require_signing=require_signing, replay_window=replay_window, clock=clock,
            on_packet=self._tlog_batch.append if self._tlog is not None else None,
        )
        self.stats = self.decoder.stats
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        family, _, _, _, sockaddr = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            if mode == "udpin":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._sock.bind(sockaddr)
                self.peer: tuple[Any, ...] | None = None
            else:
                self._sock.bind(("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0))
                self.peer = sockaddr
        except OSError as exc:
            self._sock.close()
            raise ConfigError(f"cannot open {address}: {exc.strerror}") from None
        self._sock.setblocking(False)
        self.rcvbuf_bytes = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.local_address = self._sock.getsockname()[:2]
        self._pending: collections.deque[messages.Message] = collections.deque()

    # ---- sending

    def send(self, obj: messages.Message | Any) -> bool:
        """Send one typed message (or pymavlink message); ``False`` if there is no peer yet."""
        return self.send_many((obj,), coalesce=False) == 1

    def send_many(self, objs: Iterable[messages.Message | Any], *, coalesce: bool = True) -> int:
        """Send messages in order (paced if there is a pacer); return how many packets left the socket.

        With ``coalesce`` consecutive packets share datagrams of at most ``mtu_bytes``
        (fewer system calls and far less receive-buffer overhead; pymavlink and
        MAVLink routers parse several packets per datagram).
        """
        return self.send_paced(objs, coalesce=coalesce).packets

    def send_paced(
        self, objs: Iterable[messages.Message | Any], *, coalesce: bool = True, deadline: float | None = None,
        paced: bool = True,
    ) -> SendReport:
        """Send messages in order through the pacer; report what went on the link.

        ``deadline`` (pacer clock): a datagram that would not be off the link by then is
        not sent, nor is anything after it (``cut_*``). Without a pacer nothing is cut.
        ``paced=False`` sends beside the link (not paced, not charged: the simulation-only truth).
        """
        packets = self.encoder.encode(objs)
        if self._tlog is not None and self.tlog_sent and packets:
            self._tlog.write_many(packets, timestamp_us=int(self._clock() * 1e6))
        if self.peer is None:
            self.stats.send_no_peer += len(packets)
            return SendReport()
        groups = _datagrams(packets, self.mtu_bytes if coalesce else 0)
        pacer = self.pacer if paced else None
        sent = datagrams = nbytes = 0
        start = end = math.nan
        for k, g in enumerate(groups):
            data = b"".join(g)
            if pacer is not None:
                if deadline is not None and not pacer.fits(len(data), deadline):
                    rest = groups[k:]
                    cut = SendReport(cut_packets=sum(map(len, rest)), cut_bytes=sum(len(p) for r in rest for p in r))
                    return self._sent(sent, datagrams, nbytes, start, end, cut, pacer)
                if datagrams == 0:
                    start = pacer.start()
                end = pacer.take(len(data))
            if not self._sendto(data, len(g)):
                continue
            sent += len(g)
            datagrams += 1
            nbytes += len(data)
        return self._sent(sent, datagrams, nbytes, start, end, SendReport(), pacer)

    def _sendto(self, data: bytes, npackets: int) -> bool:
        try:
            self._sock.sendto(data, self.peer)
        except BlockingIOError:
            select.select([], [self._sock], [], 1.0)
            try:
                self._sock.sendto(data, self.peer)
            except OSError:
                self.stats.send_errors += npackets
                return False
        except OSError:
            self.stats.send_errors += npackets
            return False
        self.stats.sent_datagrams += 1
        self.stats.sent_bytes += len(data)
        return True

    def _sent(
        self, packets: int, datagrams: int, nbytes: int, start: float, end: float, cut: SendReport,
        pacer: LinkPacer | None,
    ) -> SendReport:
        self.stats.sent_packets += packets
        airtime = pacer.airtime_s(nbytes, datagrams) if pacer is not None else 0.0
        return SendReport(
            packets=packets, datagrams=datagrams, bytes=nbytes, cut_packets=cut.cut_packets, cut_bytes=cut.cut_bytes,
            airtime_s=airtime, link_start=start, link_end=end,
        )

    def heartbeat(self, *, system_status: int = messages.MAV_STATE_ACTIVE) -> bool:
        """Send a standard HEARTBEAT (``MAV_AUTOPILOT_INVALID``, our ``mav_type``)."""
        return self.send(messages.Heartbeat(mav_type=self.mav_type, autopilot=8, system_status=system_status))

    # ---- receiving

    def _drain(self, max_datagrams: int) -> None:
        datagrams: list[bytes] = []
        senders: list[Any] = []
        while len(datagrams) < max_datagrams:
            try:
                data, addr = self._sock.recvfrom(UDP_MAX)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable surfacing on a UDP socket
                self.stats.send_errors += 1
                break
            datagrams.append(data)
            senders.append(addr)
        if not datagrams:
            return
        msgs, owners = self.decoder.feed_indexed(datagrams)
        if self.mode == "udpin" and owners:
            self.peer = senders[owners[-1]]
        self._count_round_bytes(datagrams, msgs, owners)
        self._pending.extend(msgs)
        if self._tlog is not None and self._tlog_batch:
            self._tlog.write_many(self._tlog_batch, timestamp_us=int(self._clock() * 1e6))
            self._tlog_batch.clear()

    def _count_round_bytes(self, datagrams: list[bytes], msgs: list[messages.Message], owners: list[int]) -> None:
        """Each datagram's bytes to the round of its first link message (the relay sends a
        round's link messages in datagrams of their own)."""
        counted: set[int] = set()
        for msg, k in zip(msgs, owners, strict=True):
            if k in counted or not isinstance(msg, _LINK_MESSAGES):
                continue
            counted.add(k)
            entry = self.round_bytes.get(msg.round)
            if entry is None:
                if len(self.round_bytes) >= ROUND_BYTES_KEPT:  # rounds nobody took: the oldest goes
                    del self.round_bytes[next(iter(self.round_bytes))]
                entry = self.round_bytes[msg.round] = [0, 0]
            entry[0] += len(datagrams[k])
            entry[1] += 1

    def take_round_bytes(self, round_idx: int) -> tuple[int, int]:
        """``(bytes, datagrams)`` received so far carrying round ``round_idx``'s link messages;
        forgets them (a later copy counts afresh)."""
        entry = self.round_bytes.pop(round_idx, None)
        return (entry[0], entry[1]) if entry is not None else (0, 0)

    def recv_many(self, timeout_s: float, *, max_datagrams: int = 4096) -> list[messages.Message]:
        """All typed messages available, waiting up to ``timeout_s`` for the first."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while not self._pending:
            remaining = deadline - time.monotonic()
            readable, _, _ = select.select([self._sock], [], [], max(0.0, remaining))
            if readable:
                self._drain(max_datagrams)
            if remaining <= 0:
                break
        out = list(self._pending)
        self._pending.clear()
        return out

    def recv(self, timeout_s: float) -> messages.Message | None:
        """The next typed message, or ``None`` if none arrives within ``timeout_s``."""
        if not self._pending:
            self._pending.extend(self.recv_many(timeout_s))
        return self._pending.popleft() if self._pending else None

    def close(self) -> None:
        """Close the socket and the ``.tlog`` (idempotent)."""
        self._sock.close()
        if self._tlog is not None:
            self._tlog.close()

    def __enter__(self) -> MavlinkEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

