"""Fuzzing the receive path: random and corrupted bytes must be counted, never crash.

:func:`run_fuzz` builds datagrams from a corpus of valid signed packets of every message
kind, never delivering one intact:

- random bytes (half of them starting like a MAVLink 2 header);
- 1 to 8 distinct bit flips in a valid packet;
- a valid packet cut short;
- a valid packet with a random header byte (length, flags, sequence, ids, message id);
- two or three of the above spliced into one datagram;

and feeds them to a :class:`~mavlink_bridge.framing.PacketDecoder`. With signing on, every
datagram must be rejected and counted (``datagrams_rejected == datagrams``) and none may be
accepted; without signing, CRC-16 lets an occasional multi-bit corruption through, which
the content validation then mostly rejects — the counts are reported.

:func:`run_payload_fuzz` goes one layer down: random payloads, correctly framed and
signed, for each custom message, so the content validation of
:func:`mavlink_bridge.codec.decode_payloads` sees every kind of nonsense; each packet is
either accepted as a valid typed message or counted ``invalid``.

``python -m swarmapp.proving.fuzz [N_BYTES]`` runs both and prints the counts.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mavlink_bridge import codec, framing, messages

__all__ = ["FuzzResult", "corpus", "run_fuzz", "run_payload_fuzz"]

_MUTATIONS = ("random", "bitflip", "truncate", "header", "splice")


@dataclass(frozen=True)
class FuzzResult:
    """Outcome of a fuzz run.

    Attributes
    ----------
    bytes_fuzzed, datagrams : int
        Input size.
    accepted : int
        Typed messages the decoder delivered.
    datagrams_rejected : int
        Datagrams counted as rejected.
    crashes : int
        Exceptions that escaped the decoder (must be 0).
    seconds : float
        Wall time.
    stats : dict
        The decoder's :meth:`~mavlink_bridge.framing.LinkStats.as_dict`.
    """

    bytes_fuzzed: int
    datagrams: int
    accepted: int
    datagrams_rejected: int
    crashes: int
    seconds: float
    stats: dict[str, Any]


def corpus(*, key: bytes | None, rng: np.random.Generator, num_uavs: int = 40) -> list[bytes]:
    """Valid packets of every kind (one round in full and compact reports with truth, a poll, a heartbeat)."""
    L = num_uavs
    ranges = rng.uniform(0.0, 1800.0, (L, L))
    ranges[rng.random((L, L)) < 0.3] = np.inf
    doppler = rng.normal(0.0, 800.0, (L, L))
    snr = rng.normal(20.0, 8.0, (L, L))
    quality = rng.integers(0, 256, (L, L))
    reports = messages.encode_round(3, ranges, doppler, snr, quality)
    compact = messages.encode_round(3, ranges, doppler, snr, quality, message="compact")
    truth = messages.encode_truth(3, rng.normal(0.0, 300.0, (L, 3)), rng.normal(0.0, 10.0, (L, 3)), 12.0)
    poll = messages.Poll(
        round=4, num_uavs=L, schedule_seed=7, M=32, N=32, delta_f_hz=552.3e3, carrier_hz=5.1e9,
        pilot_snr_db=25.0, data_to_pilot_db=-10.0,
    )
    end = messages.round_end(3, L, [*reports, *compact], truth, sim_time_s=12.0)
    msgs: list[Any] = [messages.Heartbeat(), poll, *reports, *compact, *truth, end]
    return framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(msgs)


def _mutate(kind: str, base: list[bytes], rng: np.random.Generator) -> bytes:
    p = base[int(rng.integers(len(base)))]
    if kind == "random":
        data = bytearray(rng.integers(0, 256, int(rng.integers(1, 600)), dtype=np.uint8).tobytes())
        if rng.random() < 0.5:
            data[0] = 0xFD
            if len(data) > 2:
                data[2] = int(rng.integers(0, 2))
        return bytes(data)
    if kind == "bitflip":
        bits = rng.choice(8 * len(p), size=int(rng.integers(1, 9)), replace=False)
        arr = bytearray(p)
        for b in bits.tolist():
            arr[b // 8] ^= 1 << (b % 8)
        return bytes(arr)
    if kind == "truncate":
        return p[: int(rng.integers(0, len(p)))]
    if kind == "header":
        arr = bytearray(p)
        i = int(rng.integers(1, 10))
        arr[i] = (arr[i] + int(rng.integers(1, 256))) % 256  # always a different value
        return bytes(arr)
    parts = [_mutate(str(rng.choice(_MUTATIONS[:4])), base, rng) for _ in range(int(rng.integers(2, 4)))]
    return b"".join(parts)


def run_fuzz(
    *,
    n_bytes: int = 1_000_000,
    key: bytes | None,
    rng: np.random.Generator,
    batch: int = 512,
) -> FuzzResult:
    """Feed at least ``n_bytes`` of fuzzed datagrams to a fresh decoder.

    Parameters
    ----------
    n_bytes : int
        Minimum total bytes to generate.
    key : bytes of length 32 or None
        Signing on (the decoder requires signatures) or off.
    rng : numpy.random.Generator
        Source of all randomness.
    batch : int
        Datagrams per ``feed_many`` call.
    """
    base = corpus(key=key, rng=rng)
    decoder = framing.PacketDecoder(key=key, require_signing=key is not None)
    return _drive(decoder, lambda: _mutate(str(rng.choice(_MUTATIONS)), base, rng), n_bytes, batch)


def run_payload_fuzz(*, n_packets: int, key: bytes | None, rng: np.random.Generator) -> FuzzResult:
    """Random payloads of the custom messages, framed and signed correctly.

    Every delivered message is re-validated by constructing its dataclass anew; a
    failure there counts as a crash.
    """
    encoder = framing.PacketEncoder(system_id=1, component_id=1, key=key)
    decoder = framing.PacketDecoder(key=key)
    ids = sorted(codec.CUSTOM_IDS)
    sizes = {i: codec.wire_dtype(i).itemsize for i in ids}

    def make() -> bytes:
        msgid = ids[int(rng.integers(len(ids)))]
        payload = rng.integers(0, 256, sizes[msgid], dtype=np.uint8).tobytes()
        if msgid == codec.ID_RANGE_REPORT and rng.random() < 0.5:
            # Mostly plausible counts so that the later checks are reached too.
            rec = np.frombuffer(payload, dtype=codec.wire_dtype(msgid)).copy()
            rec["count"] = rng.integers(1, messages.LINKS_PER_REPORT + 1)
            rec["tx"] = rng.permutation(messages.LINKS_PER_REPORT * 3)[: messages.LINKS_PER_REPORT] + 100
            payload = rec.tobytes()
        elif msgid == codec.ID_RANGE_COMPACT and rng.random() < 0.5:
            rec = np.frombuffer(payload, dtype=codec.wire_dtype(msgid)).copy()
            n = messages.LINKS_PER_COMPACT
            rec["count"] = rng.integers(1, n + 1)
            links = rec["links"].view(codec.COMPACT_LINK)
            links["tx"] = rng.permutation(n * 3)[:n] + 100  # distinct: the range and SNR codes get decoded
            payload = rec.tobytes()
        return encoder.frame(msgid, payload)

    result = _drive(decoder, make, n_packets * 200, 512, limit=n_packets, revalidate=True)
    return result


def _revalidate(msg: messages.Message) -> None:
    """Construct the message anew through its validating ``__post_init__``."""
    cls = type(msg)
    cls(**{name: getattr(msg, name) for name in cls.__dataclass_fields__})


def _drive(
    decoder: framing.PacketDecoder,
    make: Callable[[], bytes],
    n_bytes: int,
    batch: int,
    *,
    limit: int | None = None,
    revalidate: bool = False,
) -> FuzzResult:
    start = time.perf_counter()
    total = count = accepted = crashes = 0
    while total < n_bytes and (limit is None or count < limit):
        datagrams = [make() for _ in range(batch if limit is None else min(batch, limit - count))]
        total += sum(len(d) for d in datagrams)
        count += len(datagrams)
        try:
            out = decoder.feed_many(datagrams)
        except Exception:  # the point of fuzzing: count what escapes
            crashes += 1
            continue
        accepted += len(out)
        if revalidate:
            for msg in out:
                try:
                    _revalidate(msg)
                except Exception:
                    crashes += 1
    return FuzzResult(
        bytes_fuzzed=total, datagrams=count, accepted=accepted,
        datagrams_rejected=decoder.stats.datagrams_rejected, crashes=crashes,
        seconds=time.perf_counter() - start, stats=decoder.stats.as_dict(),
    )


def main(argv: list[str]) -> int:
    n_bytes = int(argv[0]) if argv else 1_000_000
    key = bytes(range(32))
    for label, k in (("signed", key), ("unsigned", None)):
        res = run_fuzz(n_bytes=n_bytes, key=k, rng=np.random.default_rng(1))
        print(
            f"{label:8s} fuzz: {res.bytes_fuzzed} bytes, {res.datagrams} datagrams, "
            f"{res.accepted} accepted, {res.datagrams_rejected} rejected, {res.crashes} crashes, "
            f"{res.seconds:.1f} s"
        )
    res = run_payload_fuzz(n_packets=20_000, key=key, rng=np.random.default_rng(2))
    print(
        f"payload fuzz: {res.datagrams} packets, {res.accepted} valid, {res.stats['invalid']} invalid, "
        f"{res.crashes} crashes"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
