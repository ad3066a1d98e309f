"""Hostile input: the datagrams the campaign sends to the station, and what they must count."""

from __future__ import annotations

import logging
import socket
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from mavlink_bridge import codec

log = logging.getLogger(__name__)


HOSTILE_SYSID = 66
"""MAVLink system id of the campaign's hostile frames (a stream apart from the swarm's)."""


_UDP_PAYLOAD = 1472


class Hostile:
    """Builds the campaign's hostile datagrams; each kind is a list of datagrams.

    Parameters
    ----------
    key : bytes
        The run's signing key (for frames that must pass the signature check).
    num_uavs : int
        The swarm's L (for out-of-range ids).
    rng : numpy.random.Generator
    """

    def __init__(self, key: bytes, num_uavs: int, *, rng: np.random.Generator) -> None:
        from mavlink_bridge.framing import PacketEncoder

        self.L = num_uavs
        self.rng = rng
        self.signed = PacketEncoder(system_id=HOSTILE_SYSID, component_id=1, key=key)
        self.unsigned_enc = PacketEncoder(system_id=HOSTILE_SYSID, component_id=2)
        self.forger = PacketEncoder(system_id=HOSTILE_SYSID, component_id=3, key=bytes(32))

    # ---- raw payloads (bypassing the typed messages' own validation)

    @staticmethod
    def _payload(msgid: int, **fields: Any) -> bytes:
        rec = np.zeros(1, dtype=codec.wire_dtype(msgid))
        for name, value in fields.items():
            target = rec[name]
            if target.ndim > 1:
                target[0, : len(value)] = value
            else:
                target[0] = value
        return rec.tobytes()

    def report(self, round_idx: int, rx: int, tx: Sequence[int], range_mm: Sequence[int], *, chunk: int = 50) -> bytes:
        """A raw SWARM_RANGE_REPORT payload (chunk 50: never one the swarm uses at L <= 1200)."""
        n = len(tx)
        return self._payload(
            codec.ID_RANGE_REPORT, round=round_idx, rx=rx, chunk=chunk, count=n, tx=list(tx),
            range=list(range_mm), doppler=[0] * n, snr=[40] * n, quality=[1] * n,
        )

    def _valid_reports(self, round_idx: int, n: int) -> list[bytes]:
        tx = [i for i in range(min(self.L, 24)) if i != 0]
        return [self.report(round_idx, 0, tx, [100_000] * len(tx), chunk=50 + k) for k in range(n)]

    # ---- the kinds

    def random(self, n: int) -> list[bytes]:
        sizes = self.rng.integers(1, _UDP_PAYLOAD + 1, n)
        return [self.rng.integers(0, 256, int(s), dtype=np.uint8).tobytes() for s in sizes]

    def truncated(self, n: int, round_idx: int) -> list[bytes]:
        out = []
        for payload in self._valid_reports(round_idx, n):
            p = self.signed.frame(codec.ID_RANGE_REPORT, payload)
            out.append(p[: int(self.rng.integers(1, len(p)))])
        return out

    def bitflipped(self, n: int, round_idx: int) -> list[bytes]:
        out = []
        for payload in self._valid_reports(round_idx, n):
            p = bytearray(self.signed.frame(codec.ID_RANGE_REPORT, payload))
            for b in self.rng.choice(8 * len(p), size=int(self.rng.integers(1, 4)), replace=False).tolist():
                p[b // 8] ^= 1 << (b % 8)
            out.append(bytes(p))
        return out

    def unsigned(self, n: int, round_idx: int) -> list[bytes]:
        return [self.unsigned_enc.frame(codec.ID_RANGE_REPORT, p) for p in self._valid_reports(round_idx, n)]

    def forged(self, n: int, round_idx: int) -> list[bytes]:
        return [self.forger.frame(codec.ID_RANGE_REPORT, p) for p in self._valid_reports(round_idx, n)]

    def bad_ids(self, round_idx: int) -> list[tuple[str, bytes]]:
        """Signed frames with ids the validation must catch: (what, datagram).

        Ids >= 2L exceed the station's ``max_uavs``; ids in [L, 2L) are a larger
        swarm's, kept in the (lone) round they claim.
        """
        L, f = self.L, self.signed.frame
        rid = codec.ID_RANGE_REPORT
        return [
            ("rx >= 2L", f(rid, self.report(round_idx, 2 * L + 3, [1, 2], [100_000, 100_000]))),
            ("tx >= 2L", f(rid, self.report(round_idx, 1, [2, 2 * L + 7], [100_000, 100_000]))),
            ("rx = L", f(rid, self.report(round_idx, L, [0], [100_000]))),
            ("rx = tx", f(rid, self.report(round_idx, 2, [2, 3], [100_000, 100_000]))),
            ("tx = 65535", f(rid, self.report(round_idx, 3, [65535], [100_000]))),
            ("repeated tx", f(rid, self.report(round_idx, 4, [5, 5], [100_000, 100_000]))),
            ("truth id >= 2L", f(codec.ID_TRUTH, self._payload(
                codec.ID_TRUTH, round=round_idx, chunk=60, count=1, ids=[2 * L + 1],
                position=[1.0, 2.0, 3.0], velocity=[0.0, 0.0, 0.0], sim_time=0,
            ))),
        ]

    def absurd(self, round_idx: int) -> list[tuple[str, bytes]]:
        """Signed frames with absurd values, in a round of their own."""
        f = self.signed.frame
        nan, big = float("nan"), 1e9
        return [
            ("range 4.3e6 m (> 1e6 m limit)", f(codec.ID_RANGE_REPORT, self.report(round_idx, 0, [1], [2**32 - 2]))),
            ("count 0", f(codec.ID_RANGE_REPORT, self._payload(codec.ID_RANGE_REPORT, round=round_idx, rx=1, count=0))),
            ("count 200", f(codec.ID_RANGE_REPORT, self._payload(codec.ID_RANGE_REPORT, round=round_idx, rx=1, count=200))),
            ("truth NaN / 1e9 m", f(codec.ID_TRUTH, self._payload(
                codec.ID_TRUTH, round=round_idx, chunk=0, count=2, ids=[0, 1],
                position=[nan, nan, nan, big, -big, big], velocity=[nan] * 6, sim_time=2**63,
            ))),
            ("round end: 65535 UAVs, sim time 1e13 s", f(codec.ID_ROUND_END, self._payload(
                codec.ID_ROUND_END, round=round_idx, num_uavs=65535, reports_sent=3, links_sent=10**9,
                truth_sent=1, sim_time=10**19,
            ))),
            ("poll: NaN OTFS parameters", f(codec.ID_POLL, self._payload(
                codec.ID_POLL, round=round_idx, num_uavs=self.L, otfs_m=32, otfs_n=32,
                delta_f=nan, carrier=nan, pilot_snr=nan, data_to_pilot=nan,
            ))),
        ]

    def odd_rounds(self, current: int) -> list[tuple[str, bytes]]:
        """Signed, valid reports whose round number is far from the current round."""
        f, rid = self.signed.frame, codec.ID_RANGE_REPORT
        tx = [1, 2, 3]
        return [
            ("round 0 (past)", f(rid, self.report(0, 0, tx, [100_000] * 3))),
            (f"round {current + 500} (500 ahead)", f(rid, self.report(current + 500, 0, tx, [100_000] * 3))),
            (f"round {current + 10**6} (1e6 ahead)", f(rid, self.report(current + 10**6, 0, tx, [100_000] * 3))),
            ("round 2^32-1", f(rid, self.report(2**32 - 1, 0, tx, [100_000] * 3))),
        ]


def expected_link_counts(datagrams: Iterable[bytes], key: bytes) -> dict[str, int]:
    """What a fresh signed decoder counts for these datagrams (the live station must agree)."""
    from mavlink_bridge.framing import PacketDecoder

    dec = PacketDecoder(key=key, require_signing=True)
    dec.feed_many(list(datagrams))
    return nonzero_rejections(dec.stats.as_dict())


def nonzero_rejections(link: dict[str, Any]) -> dict[str, int]:
    from mavlink_bridge.framing import LinkStats

    names = (*LinkStats._REJECTIONS, "datagrams_rejected")
    return {k: int(link.get(k, 0)) for k in names if link.get(k, 0)}


def send_all(datagrams: Iterable[bytes], port: int) -> int:
    n = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in datagrams:
            s.sendto(d, ("127.0.0.1", port))
            n += 1
    return n
