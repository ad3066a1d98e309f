"""MAVLink packet layout: the header constants, defined once.

A MAVLink 2 packet is ``FD len iflags cflags seq sysid compid msgid(3) payload crc(2)
[signature(13)]``; a MAVLink 1 packet is ``FE len seq sysid compid msgid payload crc(2)``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

__all__ = [
    "HEADER_V1",
    "HEADER_V2",
    "IFLAG_SIGNED",
    "MAGIC_V1",
    "MAGIC_V2",
    "MAX_PACKET",
    "SIGNATURE_LEN",
    "UDP_MAX",
    "Header",
    "pack_header_v2",
    "packet_length",
    "parse_header",
]

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
IFLAG_SIGNED = 0x01
#: Header bytes before the payload (magic included).
HEADER_V2 = 10
HEADER_V1 = 6
CRC_LEN = 2
#: Link id (1) + timestamp (6) + signature (6).
SIGNATURE_LEN = 13
MAX_PACKET = HEADER_V2 + 255 + CRC_LEN + SIGNATURE_LEN
UDP_MAX = 65535

_HDR_V2 = struct.Struct("<BBBBBBBHB")


def pack_header_v2(plen: int, iflags: int, seq: int, sysid: int, compid: int, msgid: int) -> bytes:
    """The 10 header bytes of a MAVLink 2 packet."""
    return _HDR_V2.pack(MAGIC_V2, plen, iflags, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)


def packet_length(head: bytes | memoryview) -> int | None:
    """Length of the packet whose first 3 bytes are ``head``; ``None`` if not a packet start."""
    if len(head) < 3:
        return None
    if head[0] == MAGIC_V2:
        if head[2] & ~IFLAG_SIGNED:
            return None
        return HEADER_V2 + head[1] + CRC_LEN + (SIGNATURE_LEN if head[2] & IFLAG_SIGNED else 0)
    if head[0] == MAGIC_V1:
        return HEADER_V1 + head[1] + CRC_LEN
    return None


@dataclass(frozen=True)
class Header:
    """The fields of a packet's header and where its payload lies."""

    version: int
    payload_len: int
    signed: bool
    seq: int
    system_id: int
    component_id: int
    msgid: int
    header_len: int

    @property
    def length(self) -> int:
        """Length of the whole packet."""
        return self.header_len + self.payload_len + CRC_LEN + (SIGNATURE_LEN if self.signed else 0)

    def payload(self, packet: bytes) -> bytes:
        """The payload bytes of ``packet`` (as sent: MAVLink 2 trims trailing zeros)."""
        return packet[self.header_len : self.header_len + self.payload_len]


def parse_header(data: bytes, pos: int = 0) -> Header | None:
    """The header at ``data[pos:]``; ``None`` if the bytes there cannot start a packet."""
    magic = data[pos] if pos < len(data) else None
    if magic == MAGIC_V2 and len(data) - pos >= HEADER_V2:
        iflags = data[pos + 2]
        if iflags & ~IFLAG_SIGNED:
            return None
        msgid = data[pos + 7] | (data[pos + 8] << 8) | (data[pos + 9] << 16)
        return Header(2, data[pos + 1], bool(iflags & IFLAG_SIGNED), data[pos + 4], data[pos + 5],
                      data[pos + 6], msgid, HEADER_V2)
    if magic == MAGIC_V1 and len(data) - pos >= HEADER_V1:
        return Header(1, data[pos + 1], False, data[pos + 2], data[pos + 3], data[pos + 4],
                      data[pos + 5], HEADER_V1)
    return None
