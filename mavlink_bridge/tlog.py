"""``.tlog`` files: record and replay the raw MAVLink stream.

Format (the one QGroundControl, MAVProxy and pymavlink's ``mavlogdump.py`` use): a
sequence of records, each an 8-byte **big-endian** Unix timestamp in microseconds followed
by one complete MAVLink packet (its length follows from its own header). No file header.

- :class:`TlogWriter` appends records with one unbuffered ``write`` per batch, so a killed
  process loses nothing it already wrote (at worst the very last record is cut short).
- :func:`iter_tlog` yields ``(timestamp_us, packet)``; a truncated tail is counted in
  :class:`TlogStats` (``truncated_tail_bytes``), never raised, and a corrupt stretch in the
  middle is skipped by resynchronizing on the next plausible record (``corrupt_bytes``).
- :class:`TlogReplay` feeds a file back through :class:`mavlink_bridge.framing.PacketDecoder`,
  the same framing, signature, replay-protection and validation path as live reception,
  with only MAVLink's 60-s freshness rule for new streams switched off (recorded packets
  are old by nature). Packets rejected live (forged, replayed, ...) are in the file and
  are rejected again. It yields ``(timestamp_us, typed message)``.

Reading our files with pymavlink's own tool (the dialect must be registered first, see
:mod:`mavlink_bridge.dialect`)::

    python -m mavlink_bridge.dialect mavlogdump.py --dialect swarm_ranging FILE.tlog

Note that pymavlink's mmap ``.tlog`` reader reports bogus loss; count sequence numbers
with :class:`~mavlink_bridge.framing.LinkStats` instead.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mavlink_bridge.framing import LinkStats, PacketDecoder
from mavlink_bridge.messages import Message
from mavlink_bridge.wire import MAGIC_V1, MAGIC_V2, MAX_PACKET, packet_length
from swarmloc.errors import ConfigError

__all__ = ["TlogReplay", "TlogStats", "TlogWriter", "check_usable", "iter_tlog"]

_TS_LEN = 8
_MAX_RECORD = _TS_LEN + MAX_PACKET
# A timestamp further than this from the previous record marks a false resync.
_RESYNC_SPAN_US = 86_400 * 10**6


class TlogWriter:
    """Append ``(timestamp, packet)`` records to a ``.tlog``.

    Parameters
    ----------
    path : path-like
        File to create (truncated) or, with ``append=True``, extend.
    append : bool
        Keep existing records.
    """

    def __init__(self, path: str | os.PathLike[str], *, append: bool = False) -> None:
        self.path = Path(path)
        try:
            self._f: BinaryIO | None = open(self.path, "ab" if append else "wb", buffering=0)
        except OSError as exc:
            raise ConfigError(f"cannot write tlog {self.path}: {exc.strerror}") from None
        self.records = 0

    def write(self, packet: bytes, *, timestamp_us: int | None = None) -> None:
        """Write one packet stamped ``timestamp_us`` (default: now)."""
        self.write_many((packet,), timestamp_us=timestamp_us)

    def write_many(self, packets: Iterable[bytes], *, timestamp_us: int | None = None) -> None:
        """Write packets with one system call, all stamped ``timestamp_us`` (default: now)."""
        if self._f is None:
            raise ConfigError(f"tlog {self.path} is closed")
        ts = (time.time_ns() // 1000 if timestamp_us is None else int(timestamp_us)).to_bytes(8, "big")
        packets = list(packets)
        if packets:
            self._f.write(b"".join(ts + bytes(p) for p in packets))
            self.records += len(packets)

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class TlogStats:
    """What :func:`iter_tlog` met: ``records`` read, ``truncated_tail_bytes`` in a cut-off
    last record, ``corrupt_bytes`` skipped in ``resyncs`` resynchronizations."""

    records: int = 0
    truncated_tail_bytes: int = 0
    corrupt_bytes: int = 0
    resyncs: int = 0


def _resync(buf: bytes | bytearray, start: int, last_ts: int | None) -> int | None:
    """Offset of the next plausible record at or after ``start``, or ``None``."""
    pos = start
    while True:
        candidates = [x for x in (buf.find(MAGIC_V2, pos + _TS_LEN), buf.find(MAGIC_V1, pos + _TS_LEN)) if x >= 0]
        if not candidates:
            return None
        rec = min(candidates) - _TS_LEN
        ts = int.from_bytes(buf[rec : rec + _TS_LEN], "big")
        plausible = abs(ts - last_ts) < _RESYNC_SPAN_US if last_ts is not None else 946_684_800 * 10**6 < ts < 4_102_444_800 * 10**6
        if plausible and packet_length(buf[rec + _TS_LEN : rec + _TS_LEN + 3]) is not None:
            return rec
        pos = rec + 1


def iter_tlog(
    path: str | os.PathLike[str], *, stats: TlogStats | None = None, chunk_size: int = 1 << 20
) -> Iterator[tuple[int, bytes]]:
    """Yield ``(timestamp_us, packet)`` for every record of a ``.tlog``.

    Parameters
    ----------
    path : path-like
        The file (read in chunks, so any size works).
    stats : TlogStats, optional
        Filled in as the file is read (truncated tail, corrupt stretches).
    chunk_size : int
        Bytes read at a time.

    Yields
    ------
    (int, bytes)
        Timestamp in microseconds since the Unix epoch and the raw packet.
    """
    st = stats if stats is not None else TlogStats()
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise ConfigError(f"cannot read tlog {path}: {exc.strerror}") from None
    with f:
        buf = bytearray()
        pos = 0
        eof = need_more = False
        last_ts: int | None = None
        while True:
            if not eof and (need_more or len(buf) - pos < _MAX_RECORD):
                chunk = f.read(chunk_size)
                need_more = False
                if chunk:
                    del buf[:pos]
                    pos = 0
                    buf += chunk
                    continue
                eof = True
            remaining = len(buf) - pos
            if remaining == 0:
                return
            length = packet_length(buf[pos + _TS_LEN : pos + _TS_LEN + 3])
            short = remaining < _TS_LEN + 3 or (length is not None and remaining < _TS_LEN + length)
            if short:
                if eof:
                    st.truncated_tail_bytes += remaining
                    return
                need_more = True
                continue
            if length is None:
                nxt = _resync(buf, pos, last_ts)
                if nxt is None:
                    if eof:
                        st.corrupt_bytes += remaining
                        st.resyncs += 1
                        return
                    # Keep one record's worth: it may hold the start of the next record.
                    skip = max(0, remaining - _MAX_RECORD)
                    st.corrupt_bytes += skip
                    pos += skip
                    need_more = True
                    continue
                st.corrupt_bytes += nxt - pos
                st.resyncs += 1
                pos = nxt
                continue
            ts = int.from_bytes(buf[pos : pos + _TS_LEN], "big")
            packet = bytes(buf[pos + _TS_LEN : pos + _TS_LEN + length])
            pos += _TS_LEN + length
            last_ts = ts
            st.records += 1
            yield ts, packet


def check_usable(path: str | os.PathLike[str], decoder: PacketDecoder) -> None:
    """Raise :class:`ConfigError` unless some record of ``path`` is accepted by ``decoder``.

    Reads until the first accepted packet (at once for a real log; the whole file for
    garbage). A file with no record holding a packet whose CRC checks is not a ``.tlog``
    (``/etc/passwd``); one whose packets are all rejected is named with the reason, e.g.
    every signature failing under the key given. Use a fresh decoder configured as the
    replay's: its counters are what the message reports.
    """
    stats = TlogStats()
    for _, packet in iter_tlog(path, stats=stats):
        if decoder.feed(packet):
            return
    link = decoder.stats
    size = Path(path).stat().st_size
    if link.packets == 0:
        raise ConfigError(
            f"{path} is not a .tlog: none of its {size} bytes is a record holding a MAVLink "
            f"packet with a valid CRC ({stats.records} records framed)"
        )
    reasons = ", ".join(
        f"{name.replace('_', ' ')} {getattr(link, name)}" for name in LinkStats._REJECTIONS if getattr(link, name)
    )
    hint = " (is the key the one the run was signed with?)" if link.bad_signature or link.wrong_uav_key else ""
    raise ConfigError(f"{path}: none of its {link.packets} MAVLink packets is accepted: {reasons or 'none usable'}{hint}")


class TlogReplay:
    """Iterate a ``.tlog`` through the live decoding path.

    Parameters
    ----------
    path : path-like
        The recording.
    key : bytes of length 32, optional
        Key the stream was signed with (signatures and replays are checked).
    keys : KeyRing, optional
        Instead of ``key``: the station's verification ring of a key store (a key per UAV).
    require_signing : bool, optional
        Reject unsigned packets; default ``True`` when a key is given.
    replay_window : int
        As :class:`mavlink_bridge.framing.PacketDecoder`.
    batch : int
        Records decoded together (bulk payload decoding).

    Attributes
    ----------
    stats : LinkStats
        Decoder counters (unsigned, bad_signature, replayed, invalid, seq_lost, ...).
    tlog_stats : TlogStats
        File-level counters (records, truncated tail, corrupt bytes).

    Yields
    ------
    (int, Message)
        Record timestamp [us since the Unix epoch] and the typed message; feed the
        assembler ``now_s = timestamp_us / 1e6`` to replay its timeouts faithfully.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        key: bytes | None = None,
        keys: Any = None,
        require_signing: bool | None = None,
        replay_window: int = 256,
        batch: int = 4096,
    ) -> None:
        self.path = Path(path)
        self.decoder = PacketDecoder(
            key=key, keys=keys, require_signing=require_signing, replay_window=replay_window, check_freshness=False
        )
        self.tlog_stats = TlogStats()
        self._batch = batch

    @property
    def stats(self) -> LinkStats:
        return self.decoder.stats

    def __iter__(self) -> Iterator[tuple[int, Message]]:
        stamps: list[int] = []
        packets: list[bytes] = []
        for ts, packet in iter_tlog(self.path, stats=self.tlog_stats):
            stamps.append(ts)
            packets.append(packet)
            if len(packets) >= self._batch:
                yield from self._flush(stamps, packets)
        yield from self._flush(stamps, packets)

    def _flush(self, stamps: list[int], packets: list[bytes]) -> Iterator[tuple[int, Any]]:
        messages, owners = self.decoder.feed_indexed(packets)
        out = [(stamps[k], m) for k, m in zip(owners, messages, strict=True)]
        stamps.clear()
        packets.clear()
        yield from out
