"""Every bad input counted once — by corrupt stretch, not by false start inside it."""

from __future__ import annotations

import numpy as np

from mavlink_bridge import framing, messages


def _packets(key: bytes, n: int) -> list[bytes]:
    ranges = np.random.default_rng(0).uniform(10.0, 900.0, (n + 1, n + 1))
    reports = messages.encode_round(2, ranges, None, None, None)[:n]
    return framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reports)


def _rejections(stats: framing.LinkStats) -> dict[str, int]:
    return {k: getattr(stats, k) for k in framing.LinkStats._REJECTIONS if getattr(stats, k)}


def test_a_random_datagram_is_one_rejection(key):
    rng = np.random.default_rng(1)
    dec = framing.PacketDecoder(key=key)
    blobs = [rng.integers(0, 256, 1472, dtype=np.uint8).tobytes() for _ in range(200)]
    blobs = [b"\xfd" + b[1:] if k % 2 else b for k, b in enumerate(blobs)]  # half start like a packet
    assert dec.feed_many(blobs) == []
    assert dec.stats.rejected == dec.stats.datagrams_rejected == 200


def test_cut_and_flipped_packets_count_once_between_good_ones(key):
    good = _packets(key, 4)
    cut = good[1][: len(good[1]) // 2]
    flipped = bytearray(good[2])
    flipped[20] ^= 0x10  # inside the payload: the CRC fails
    dec = framing.PacketDecoder(key=key)
    msgs = dec.feed(good[0] + bytes(flipped) + good[3])
    assert len(msgs) == 2 and _rejections(dec.stats) == {"bad_crc": 1}
    dec = framing.PacketDecoder(key=key)
    assert dec.feed(cut) == [] and _rejections(dec.stats) == {"truncated": 1}
    dec = framing.PacketDecoder(key=key)
    assert len(dec.feed(b"garbage\xfd\x00" + good[0])) == 1 and _rejections(dec.stats) == {"bad_prefix": 1}
