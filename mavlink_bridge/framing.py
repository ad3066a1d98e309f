"""MAVLink 2 framing: typed messages to signed packets and received bytes back.

:class:`PacketEncoder` frames typed messages (:mod:`mavlink_bridge.messages`) or pymavlink
message objects; :class:`PacketDecoder` frames, authenticates (:mod:`mavlink_bridge.signing`)
and validates received datagrams and counts every packet it does not accept in a
:class:`LinkStats`, never raising. Both work without a socket (the endpoint, ``.tlog``
replay, benchmarks, fuzzing).

Why our own framer rather than ``mavutil``: ``mavutil`` changes ``os.environ`` and keeps
the dialect in a module global, and its receive path is too slow for an L = 1000 round
(docs/results.md). Here header, CRC (pymavlink's ``mcrf4xx``) and signature are checked
per packet and custom payloads decoded in bulk with numpy; HEARTBEAT is still decoded by
pymavlink. Tests check byte-for-byte agreement with pymavlink both ways.

Loss accounting: per source ``(system id, component id)`` the 8-bit sequence number gives
``seq_lost`` (forward gaps), ``seq_late`` (at most 32 behind the newest; cancels one
counted loss) and ``seq_duplicate``; bursts of 256 or more count modulo 256. Memory stays
bounded under a flood: nothing is kept between datagrams, and sources (at most 1024) and
signing streams are created for authenticated packets only.
"""

from __future__ import annotations

import collections
import hashlib
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from typing import Any

from mavlink_bridge import codec, dialect, messages
from mavlink_bridge.keystore import PREVIOUS_KEYS_S, RELAY, KeyRing
from mavlink_bridge.signing import SignatureVerifier, check_key, signing_timestamp
from mavlink_bridge.wire import (
    HEADER_V1,
    HEADER_V2,
    IFLAG_SIGNED,
    MAGIC_V1,
    MAGIC_V2,
    SIGNATURE_LEN,
    pack_header_v2,
)
from swarmloc.errors import ConfigError, ProtocolError
from swarmloc.validate import check_int

__all__ = ["LinkStats", "PacketDecoder", "PacketEncoder"]

_MAX_SOURCES = 1024
# Sequence numbers up to this far behind the newest count as reordered, not as a wrap.
_SEQ_REORDER = 32


def _rx_offsets() -> dict[int, int]:
    """Payload offset of ``rx`` in the messages signed by their receiver's key (a key per UAV)."""
    return {
        i: codec.wire_dtype(i).fields["rx"][1]
        for i in (codec.ID_RANGE_REPORT, codec.ID_RANGE_COMPACT, codec.ID_RANGE_COMPACT_BASED,
                  codec.ID_RANGE_COMPACT_CLOCKED)
    }


# --------------------------------------------------------------------------- statistics


@dataclass
class LinkStats:
    """Counters of one decoder/endpoint. Every received packet lands in exactly one of
    ``accepted``, ``ignored`` or a rejection counter. A corrupt stretch of a datagram —
    garbage, a cut or damaged packet, up to the next packet with a valid CRC or the
    datagram's end — counts once, under its first failure (``bad_prefix`` for bytes
    that are not a packet start), however many false starts it holds.

    Attributes (all ints unless stated)
    -----------------------------------
    datagrams, bytes : received UDP datagrams (or tlog records) and their bytes.
    packets : packets that framed with a valid CRC.
    accepted : typed messages delivered. ``ignored`` : valid standard messages we do not use.
    bad_prefix : corrupt stretches that start with bytes that are not a packet start
        (the stretch counters below likewise count a stretch by its first failure).
        bad_header : impossible header
        (unknown incompat flags, payload longer than the message). truncated : packet cut
        off by the end of a datagram. bad_crc : CRC mismatch. unknown_msgid : message id not
        in the dialect. decode_error : pymavlink could not decode a standard message.
    unsigned, bad_signature, replayed, stale : signing rejections (module docstring).
    wrong_uav_key : range reports signed with another UAV's key than the one they name
        (``wrong_key_signers`` (dict) counts them by the UAV whose key signed them);
        no_key : signed packets naming a UAV the key store has no key for.
        previous_key : packets accepted under the previous key generation (a rotation).
    signed_unverified : signed packets accepted without a key to check them.
    invalid : authenticated packets whose content failed validation; ``invalid_fields``
        (dict) counts them by ``MESSAGE.field``; ``last_error`` keeps the latest message.
    datagrams_rejected : datagrams from which nothing was accepted.
    seq_lost, seq_late, seq_duplicate : per-source sequence accounting; ``sources`` (dict)
        maps ``(system id, component id)`` to ``[received, lost, last seq]``.
    sent_packets, sent_datagrams, sent_bytes, send_no_peer, send_errors : transmit side.
    """

    datagrams: int = 0
    bytes: int = 0
    packets: int = 0
    accepted: int = 0
    ignored: int = 0
    bad_prefix: int = 0
    bad_header: int = 0
    truncated: int = 0
    bad_crc: int = 0
    unknown_msgid: int = 0
    decode_error: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    stale: int = 0
    wrong_uav_key: int = 0
    no_key: int = 0
    previous_key: int = 0
    signed_unverified: int = 0
    invalid: int = 0
    datagrams_rejected: int = 0
    seq_lost: int = 0
    seq_late: int = 0
    seq_duplicate: int = 0
    sent_packets: int = 0
    sent_datagrams: int = 0
    sent_bytes: int = 0
    send_no_peer: int = 0
    send_errors: int = 0
    invalid_fields: dict[str, int] = field(default_factory=dict)
    wrong_key_signers: dict[int, int] = field(default_factory=dict)
    sources: dict[tuple[int, int], list[int]] = field(default_factory=dict)
    last_error: str = ""

    _REJECTIONS = (
        "bad_prefix", "bad_header", "truncated", "bad_crc", "unknown_msgid", "decode_error",
        "unsigned", "bad_signature", "replayed", "stale", "wrong_uav_key", "no_key", "invalid",
    )

    @property
    def rejected(self) -> int:
        """Sum of every rejection counter."""
        return sum(getattr(self, name) for name in self._REJECTIONS)

    def as_dict(self) -> dict[str, Any]:
        """All counters as a plain dict (``sources`` keys become ``"sys:comp"``)."""
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        out["invalid_fields"] = dict(self.invalid_fields)
        out["wrong_key_signers"] = {str(k): v for k, v in self.wrong_key_signers.items()}
        out["sources"] = {f"{s}:{c}": list(v) for (s, c), v in self.sources.items()}
        out["rejected"] = self.rejected
        return out


# --------------------------------------------------------------------------- framing


def _crc_function(module: Any) -> Callable[[bytes], int]:
    fast = getattr(module, "mcrf4xx", None)
    if fast is not None:
        return lambda data: fast(data, 0xFFFF)
    x25 = module.x25crc
    return lambda data: x25(data).crc


class PacketEncoder:
    """Frames typed messages into MAVLink 2 packets, signed when a key is given.

    Parameters
    ----------
    system_id, component_id : int
        MAVLink source ids written into every header (1..255, 0..255).
    key : bytes of length 32, optional
        Signing key; ``None`` sends unsigned packets.
    keys : KeyRing, optional
        Instead of ``key``: a range report (full or compact) is signed with the key of its ``rx`` UAV,
        everything else with the ring's default key (:mod:`mavlink_bridge.keystore`).
    link_id : int
        Signing link id (0..255).
    clock : callable
        Unix time in seconds (``time.time``); signing timestamps never fall behind it.

    Notes
    -----
    Custom messages are packed in bulk (:func:`mavlink_bridge.codec.pack_payloads`) and
    framed here; any other message (HEARTBEAT, or a pymavlink message object) is packed by
    pymavlink's own ``pack`` with this encoder's sequence number and signing state, so
    both paths share one sequence and one timestamp counter.
    """

    def __init__(
        self,
        *,
        system_id: int,
        component_id: int,
        key: bytes | None = None,
        keys: KeyRing | None = None,
        link_id: int = 0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if key is not None and keys is not None:
            raise ConfigError("PacketEncoder takes key or keys, not both")
        for name, value, lo in (("system_id", system_id, 1), ("component_id", component_id, 0), ("link_id", link_id, 0)):
            check_int(f"PacketEncoder.{name}", value, lo=lo, hi=255)
        self._mod = dialect.load()
        self._rx_offset = _rx_offsets()
        self.system_id = system_id
        self.component_id = component_id
        self.link_id = link_id
        self._clock = clock
        self._crc = _crc_function(self._mod)
        self._crc_extra = {i: self._mod.mavlink_map[i].crc_extra for i in codec.CUSTOM_IDS}
        self._timestamp = 0
        self.seq = 0
        self._mav = self._mod.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.set_keys(keys if keys is not None else KeyRing.shared(check_key(key)))

    def set_keys(self, keys: KeyRing | None) -> None:
        """Sign with ``keys`` from the next packet on (a key rotation); ``None`` = unsigned."""
        if keys is not None:
            for _, k in keys.signers():
                check_key(k)
        self._ring = keys
        self._sign_bases = {s: hashlib.sha256(k) for s, k in keys.signers()} if keys is not None else {}
        self._per_uav = keys is not None and keys.per_uav
        self._key = keys.default if keys is not None else None
        signed = keys is not None and keys.default is not None
        self._mav.signing.secret_key = keys.default if signed else None
        self._mav.signing.sign_outgoing = signed
        self._mav.signing.link_id = self.link_id

    @property
    def mav(self) -> Any:
        """The pymavlink ``MAVLink`` object (message factory; do not send through it)."""
        return self._mav

    def _next_timestamp(self) -> int:
        self._timestamp = max(self._timestamp + 1, signing_timestamp(self._clock()))
        return self._timestamp

    def frame(self, msgid: int, payload: bytes) -> bytes:
        """One packet (signed if we have a key) around a raw custom-message payload."""
        plen = len(payload)
        # MAVLink 2 trims trailing zero bytes but keeps at least one.
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        if self._ring is None:
            base = None
        else:
            signer = RELAY
            rx_at = self._rx_offset.get(msgid) if self._per_uav else None
            if rx_at is not None:
                rx = payload[rx_at : rx_at + 2]
                signer = int.from_bytes(rx.ljust(2, b"\0"), "little")
            base = self._sign_bases.get(signer)
            if base is None:
                who = f"UAV {signer}" if signer >= 0 else "the relay"
                raise ProtocolError(f"PacketEncoder: no signing key for {who}")
        iflags = IFLAG_SIGNED if base is not None else 0
        header = pack_header_v2(plen, iflags, self.seq, self.system_id, self.component_id, msgid)
        body = header + payload[:plen]
        crc = self._crc(body[1:] + bytes((self._crc_extra[msgid],)))
        packet = body + crc.to_bytes(2, "little")
        self.seq = (self.seq + 1) & 0xFF
        if base is None:
            return packet
        # sha256(key + packet + link id + timestamp)[:6], the key's state hashed once
        packet += bytes((self.link_id,)) + self._next_timestamp().to_bytes(6, "little")
        h = base.copy()
        h.update(packet)
        return packet + h.digest()[:6]

    def _pack_pymavlink(self, msg: Any) -> bytes:
        self._mav.seq = self.seq
        if self._key is not None:
            self._mav.signing.timestamp = self._next_timestamp()
        packet = msg.pack(self._mav)
        self.seq = (self.seq + 1) & 0xFF
        if self._key is not None:
            self._timestamp = self._mav.signing.timestamp - 1
        return bytes(packet)

    def encode(self, objs: Iterable[messages.Message | Any]) -> list[bytes]:
        """Packets (bytes) for typed messages or pymavlink message objects, in order."""
        objs = list(objs)
        custom = [o for o in objs if isinstance(o, messages.CUSTOM_TYPES)]
        payloads = iter(codec.pack_payloads(custom)) if custom else iter(())
        out: list[bytes] = []
        for o in objs:
            if isinstance(o, messages.CUSTOM_TYPES):
                msgid, payload = next(payloads)
                out.append(self.frame(msgid, payload))
            elif isinstance(o, messages.Heartbeat):
                out.append(self._pack_pymavlink(codec.to_mavlink(o, self._mav)))
            elif hasattr(o, "pack") and hasattr(o, "get_msgId"):
                out.append(self._pack_pymavlink(o))
            else:
                raise ProtocolError(f"PacketEncoder.encode: cannot send a {type(o).__name__}")
        return out


class PacketDecoder:
    """Frames, authenticates and validates received bytes; counts everything it rejects.

    Parameters
    ----------
    key : bytes of length 32, optional
        Signing key to verify signatures with.
    keys : KeyRing, optional
        Instead of ``key``: a range report (full or compact) is verified under the key of the UAV in its
        ``rx`` field (the authoritative id, :mod:`mavlink_bridge.keystore`), everything
        else under the ring's default key.
    require_signing : bool, optional
        Reject unsigned packets. Default: ``True`` when a key is given. Requires a key.
    replay_window : int
        Per-stream window of accepted signing timestamps (module docstring); 0 = strict.
    check_freshness : bool
        Apply MAVLink's 60-s rule to new streams (off for ``.tlog`` replay).
    clock : callable
        Unix time in seconds, for the freshness rule.
    on_packet : callable, optional
        Called with the bytes of every packet that framed with a valid CRC (accepted or
        not), in arrival order; the endpoint uses it to write the ``.tlog``.
    """

    def __init__(
        self,
        *,
        key: bytes | None = None,
        keys: KeyRing | None = None,
        require_signing: bool | None = None,
        replay_window: int = 256,
        check_freshness: bool = True,
        clock: Callable[[], float] = time.time,
        on_packet: Callable[[bytes], None] | None = None,
    ) -> None:
        if key is not None and keys is not None:
            raise ConfigError("PacketDecoder takes key or keys, not both")
        if keys is None:
            keys = KeyRing.shared(check_key(key))
        else:
            for _, k in keys.signers():
                check_key(k)
        self._key = keys.default if keys is not None else None
        self._per_uav = keys is not None and keys.per_uav
        self.require_signing = self._key is not None if require_signing is None else bool(require_signing)
        if self.require_signing and self._key is None:
            raise ConfigError("PacketDecoder.require_signing=True needs a signing key; got key=None")
        check_int("PacketDecoder.replay_window", replay_window, lo=0)
        self.replay_window = replay_window
        self.check_freshness = check_freshness
        self._clock = clock
        self._on_packet = on_packet
        self._mod = dialect.load()
        self._mav = self._mod.MAVLink(None)  # no key: signatures are checked here, not there
        self._crc = _crc_function(self._mod)
        self._msg_info = {
            msgid: (bytes((cls.crc_extra,)), cls.unpacker.size)
            for msgid, cls in self._mod.mavlink_map.items()
        }
        self._rx_offset = _rx_offsets()
        self._verifier = (
            SignatureVerifier(keys=dict(keys.signers()), replay_window=replay_window,
                              check_freshness=check_freshness, clock=clock)
            if keys is not None
            else None
        )
        self.stats = LinkStats()
        if self._verifier is not None:
            self.stats.wrong_key_signers = self._verifier.attributed

    def rotate(self, keys: KeyRing, *, previous_for_s: float = PREVIOUS_KEYS_S) -> int:
        """Verify under ``keys`` from now on (a key rotation; the previous keys stay valid
        until a packet verifies under a changed new key, or ``previous_for_s``). Returns
        how many keys changed."""
        if self._verifier is None or keys.per_uav != self._per_uav:
            raise ConfigError("PacketDecoder.rotate: the new keys must be of the kind the decoder started with")
        for _, k in keys.signers():
            check_key(k)
        return self._verifier.rotate(dict(keys.signers()), previous_for_s=previous_for_s)

    def _account_seq(self, sysid: int, compid: int, seq: int) -> None:
        src = self.stats.sources.get((sysid, compid))
        if src is None:
            if len(self.stats.sources) < _MAX_SOURCES:
                self.stats.sources[(sysid, compid)] = [1, 0, seq]
            return
        src[0] += 1
        gap = (seq - src[2] - 1) & 0xFF
        if gap == 255:
            self.stats.seq_duplicate += 1
        elif gap >= 256 - _SEQ_REORDER:
            # A little behind the newest: reordered, and counted lost when the gap opened.
            self.stats.seq_late += 1
            if src[1] > 0:
                src[1] -= 1
                self.stats.seq_lost -= 1
        else:
            src[1] += gap
            self.stats.seq_lost += gap
            src[2] = seq

    # ---- framing

    def _reject(self, counter: str) -> None:
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)

    def _frame(self, data: bytes, sink: list[tuple[int, bytes, bytes | None]]) -> bool:
        """Split one datagram into authenticated packets ``(msgid, packet, payload)``.

        ``payload`` is set for the custom messages (decoded later in bulk), else ``None``.
        Returns whether anything in the datagram was rejected. A corrupt stretch (from
        a framing failure up to the next packet with a valid CRC, or the end) counts
        once, under its first failure: resynchronizing through it byte by byte finds
        more false starts, which are the same bad input.
        """
        n = len(data)
        stats = self.stats
        if n == 0:
            stats.truncated += 1
            return True
        pos = 0
        rejected = False
        failure: str | None = None  # first failure of the corrupt stretch being skipped
        # Hoisted: the messages whose payload names its signer (a key per UAV), and where.
        keyed = self._rx_offset if self._per_uav else {}
        check = self._verifier.check if self._verifier is not None else None
        while pos < n:
            magic = data[pos]
            if magic == MAGIC_V2:
                if n - pos < HEADER_V2 + 2:
                    failure = failure or "truncated"
                    break
                plen, iflags = data[pos + 1], data[pos + 2]
                if iflags & ~IFLAG_SIGNED:
                    failure = failure or "bad_header"
                    pos += 1
                    continue
                signed = iflags & IFLAG_SIGNED
                hlen, total = HEADER_V2, HEADER_V2 + 2 + plen + (SIGNATURE_LEN if signed else 0)
                seq, sysid, compid = data[pos + 4], data[pos + 5], data[pos + 6]
                msgid = data[pos + 7] | (data[pos + 8] << 8) | (data[pos + 9] << 16)
            elif magic == MAGIC_V1:
                if n - pos < HEADER_V1 + 2:
                    failure = failure or "truncated"
                    break
                plen, signed = data[pos + 1], 0
                hlen, total = HEADER_V1, HEADER_V1 + 2 + plen
                seq, sysid, compid, msgid = data[pos + 2], data[pos + 3], data[pos + 4], data[pos + 5]
            else:
                found = [x for x in (data.find(MAGIC_V2, pos), data.find(MAGIC_V1, pos)) if x >= 0]
                failure = failure or "bad_prefix"
                pos = min(found) if found else n
                continue
            if n - pos < total:
                failure = failure or "truncated"
                pos += 1
                continue
            info = self._msg_info.get(msgid)
            if info is None:
                failure = failure or "unknown_msgid"
                pos += 1
                continue
            crc_extra, size = info
            end = pos + hlen + plen
            if self._crc(data[pos + 1 : end] + crc_extra) != int.from_bytes(data[end : end + 2], "little"):
                failure = failure or "bad_crc"
                pos += 1
                continue
            if failure is not None:  # the stretch before this packet ends here
                self._reject(failure)
                rejected, failure = True, None
            packet = data[pos : pos + total]
            pos += total
            stats.packets += 1
            if self._on_packet is not None:
                self._on_packet(packet)
            custom = msgid in codec.CUSTOM_IDS
            if custom and plen > size:
                stats.bad_header += 1
                rejected = True
                continue
            if signed:
                if self._verifier is None:
                    stats.signed_unverified += 1
                else:
                    signer = RELAY
                    rx_at = keyed.get(msgid)
                    if rx_at is not None:
                        off = hlen + rx_at  # in the packet; trimmed zeros are zeros
                        if plen > rx_at + 1:
                            signer = packet[off] | (packet[off + 1] << 8)
                        else:
                            signer = packet[off] if plen > rx_at else 0
                    verdict = check(packet, sysid, compid, signer)
                    if verdict is not None:
                        self._reject(verdict)
                        rejected = True
                        continue
            elif self.require_signing:
                stats.unsigned += 1
                rejected = True
                continue
            self._account_seq(sysid, compid, seq)
            sink.append((msgid, packet, packet[hlen : hlen + plen] if custom else None))
        if failure is not None:
            self._reject(failure)
            rejected = True
        return rejected

    def feed(self, data: bytes) -> list[messages.Message]:
        """Decode one datagram; return its accepted typed messages."""
        return self.feed_indexed((data,))[0]

    def feed_many(self, datagrams: Iterable[bytes]) -> list[messages.Message]:
        """Decode many datagrams at once (payloads are decoded in bulk); keep order."""
        return self.feed_indexed(datagrams)[0]

    def feed_indexed(self, datagrams: Iterable[bytes]) -> tuple[list[messages.Message], list[int]]:
        """Messages of ``datagrams`` and, for each, the index of its datagram."""
        stats = self.stats
        framed: list[tuple[int, bytes, bytes | None]] = []
        owners: list[int] = []
        failed: set[int] = set()
        for k, data in enumerate(datagrams):
            data = bytes(data)
            stats.datagrams += 1
            stats.bytes += len(data)
            start = len(framed)
            if self._frame(data, framed):
                failed.add(k)
            owners.extend([k] * (len(framed) - start))
        results: list[Any] = [None] * len(framed)
        by_id: dict[int, list[int]] = collections.defaultdict(list)
        for i, (msgid, packet, payload) in enumerate(framed):
            if payload is not None:
                by_id[msgid].append(i)
            elif msgid == codec.ID_HEARTBEAT:
                try:
                    results[i] = codec.from_mavlink(self._mav.decode(bytearray(packet)))
                except (self._mod.MAVError, ProtocolError, struct.error) as exc:
                    results[i] = exc
            else:
                stats.ignored += 1
        for msgid, idx in by_id.items():
            decoded = codec.decode_payloads(msgid, [framed[i][2] for i in idx])  # type: ignore[misc]
            for i, d in zip(idx, decoded, strict=True):
                results[i] = d
        out: list[messages.Message] = []
        out_owners: list[int] = []
        for i, r in enumerate(results):
            if r is None:
                continue
            if not isinstance(r, Exception):
                out.append(r)
                out_owners.append(owners[i])
                continue
            failed.add(owners[i])
            stats.last_error = str(r)
            if isinstance(r, ProtocolError):
                stats.invalid += 1
                where = stats.last_error.split(" ", 1)[0].rstrip(":")
                if len(stats.invalid_fields) < 64 or where in stats.invalid_fields:
                    stats.invalid_fields[where] = stats.invalid_fields.get(where, 0) + 1
            else:
                stats.decode_error += 1
        stats.accepted += len(out)
        if self._verifier is not None:
            stats.previous_key = self._verifier.previous_accepted
        stats.datagrams_rejected += len(failed - set(out_owners))
        return out, out_owners


