"""``swarmloc bench mavlink``: codec throughput, bytes on the wire, signing and fuzz checks.

For one full round (every ordered pair measured, Doppler, SNR and quality set) at
L = 50, 200 and 1000, in full reports (``SWARM_RANGE_REPORT``) and in compact ones
(``SWARM_RANGE_COMPACT``), and at L = 1000 also each receiver's 12 nearest links in
compact reports (``[reporting] policy = "nearest"``, :mod:`scenarios.reporting`), it
measures, signed:

- **encode**: :func:`~mavlink_bridge.messages.encode_round` + :class:`~mavlink_bridge.framing.PacketEncoder`
  (typed chunks -> signed packets; the link selection of a policy is not included);
- **decode**: :class:`~mavlink_bridge.framing.PacketDecoder` (framing, CRC, signature, replay
  window, validation, bulk payload decoding) + :func:`~mavlink_bridge.messages.assemble`
  (packets -> L x L matrices), the receive path of the ground station minus the socket;
- **pymavlink**: pymavlink's own ``MAVLink.parse_buffer`` + :func:`~mavlink_bridge.codec.from_mavlink`
  on the same packets, for comparison (L <= 200 in quick mode);
- bytes on the wire (packets incl. header, CRC and signature) and packets per round.

Times are the best of ``repeats`` runs, wall clock and process CPU time (the CPU time
is the steadier figure on a shared machine). Then **key handling**: the same decode
unsigned, under one shared key and under a key per UAV (:mod:`mavlink_bridge.keystore`:
the key chosen per report by its ``rx``), runs interleaved, best of several (issue 16's
target: a key per UAV adds <= 10 % to the decode at L = 1000). Then the
signing check (valid / unsigned / forged / replayed, 100 % each way expected; with a
key per UAV, a captured UAV's key forging the others and signing uplink) and the fuzz
of :mod:`swarmapp.proving.fuzz` (1 MB quick, 4 MB full, of random and corrupted bytes).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np

from mavlink_bridge import codec, dialect, framing, messages
from swarmapp.proving import fuzz

__all__ = ["run"]


def _best(fn: Callable[[], Any], repeats: int) -> tuple[float, float, Any]:
    """Best wall-clock and best CPU time over ``repeats`` runs, and the last result."""
    best_wall = best_cpu = float("inf")
    result = None
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        result = fn()
        best_wall = min(best_wall, time.perf_counter() - wall)
        best_cpu = min(best_cpu, time.process_time() - cpu)
    return best_wall, best_cpu, result


def _round(L: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    pos = rng.uniform(0.0, 1000.0, (L, 3))
    ranges = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + rng.normal(0.0, 0.4, (L, L))
    ranges = np.abs(ranges)
    doppler = rng.normal(0.0, 800.0, (L, L))
    snr = rng.normal(20.0, 6.0, (L, L))
    quality = rng.integers(1, 256, (L, L))
    return ranges, doppler, snr, quality


def _encode(
    key: bytes, ranges: np.ndarray, doppler: np.ndarray, snr: np.ndarray, quality: np.ndarray, message: str = "full"
) -> list[bytes]:
    reports = messages.encode_round(1, ranges, doppler, snr, quality, message=message)
    return framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reports)


def _decode(key: bytes | None, packets: list[bytes], L: int, keys: Any = None) -> np.ndarray:
    msgs = framing.PacketDecoder(key=key, keys=keys).feed_many(packets)
    return messages.assemble(msgs, L)[0]


def _key_handling(L: int, repeats: int, rng: np.random.Generator) -> dict[str, tuple[float, float]]:
    """Best (wall, cpu) decode seconds of one L-round unsigned, shared key, a key per UAV."""
    from mavlink_bridge.keystore import KeyStore

    store = KeyStore.generate(range(L))
    sign, verify = store.swarm_rings()[0], store.station_rings()[1]
    shared = store.relay
    reports = messages.encode_round(1, *_round(L, rng))
    packets = {
        "unsigned": framing.PacketEncoder(system_id=1, component_id=1).encode(reports),
        "shared key": framing.PacketEncoder(system_id=1, component_id=1, key=shared).encode(reports),
        "key per UAV": framing.PacketEncoder(system_id=1, component_id=1, keys=sign).encode(reports),
    }
    how = {"unsigned": {"key": None}, "shared key": {"key": shared}, "key per UAV": {"key": None, "keys": verify}}
    best = {name: (float("inf"), float("inf")) for name in packets}
    for _ in range(repeats):  # interleaved: a load change on the machine hits all three alike
        for name, pk in packets.items():
            wall, cpu, out = _best(functools.partial(_decode, packets=pk, L=L, **how[name]), 1)
            if not np.isfinite(out[~np.eye(L, dtype=bool)]).all():
                raise AssertionError(f"{name}: not every range of the L={L} round was accepted")
            best[name] = (min(best[name][0], wall), min(best[name][1], cpu))
    return best


def _peer_check(L: int = 12) -> dict[str, tuple[int, int]]:
    """With a key per UAV: what a captured UAV's key gets through (rejected or accepted, total)."""
    from mavlink_bridge.keystore import KeyStore

    store = KeyStore.generate(range(L))
    rng = np.random.default_rng(6)
    reports = messages.encode_round(1, *_round(L, rng))
    captured = 3
    stolen = framing.PacketEncoder(system_id=1, component_id=1, key=store.uav_key(captured))
    others = [r for r in reports if r.rx != captured]
    own = [r for r in reports if r.rx == captured]
    dec = framing.PacketDecoder(keys=store.station_rings()[1])
    dec.feed_many(stolen.encode(others))
    forged_rejected = dec.stats.wrong_uav_key
    own_accepted = len(dec.feed_many(stolen.encode(own)))
    uplink = [stolen.frame(codec.ID_POLL, bytes(8)) for _ in range(L)]
    uplink_rejected = sum(not store.verify_uplink(p, u) for p, u in zip(uplink, range(L), strict=True))
    return {
        "others' reports under UAV 3's key rejected": (forged_rejected, len(others)),
        "UAV 3's own reports accepted": (own_accepted, len(own)),
        "uplink under a UAV key rejected": (uplink_rejected, len(uplink)),
    }


def _reference(packets: list[bytes]) -> int:
    parser = dialect.load().MAVLink(None)
    return sum(1 for p in packets for m in parser.parse_buffer(p) if codec.from_mavlink(m) is not None)


def _signing_check(key: bytes, n: int) -> dict[str, tuple[int, int]]:
    """(rejected or accepted, total) for each kind of packet."""
    rng = np.random.default_rng(5)
    ranges, doppler, snr, quality = _round(30, rng)
    reports = messages.encode_round(1, ranges, doppler, snr, quality)[:n]
    valid = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reports)
    unsigned = framing.PacketEncoder(system_id=2, component_id=1).encode(reports)
    forged = framing.PacketEncoder(system_id=3, component_id=1, key=bytes(32)).encode(reports)
    dec = framing.PacketDecoder(key=key)
    accepted = len(dec.feed_many(valid))
    dec.feed_many(unsigned)
    dec.feed_many(forged)
    replay_out = dec.feed_many(valid)
    s = dec.stats
    return {
        "valid accepted": (accepted, len(valid)),
        "unsigned rejected": (s.unsigned, len(unsigned)),
        "forged rejected": (s.bad_signature, len(forged)),
        "replayed rejected": (s.replayed if not replay_out else 0, len(valid)),
    }


def run(*, quick: bool, out: TextIO) -> None:
    """Print the benchmark tables to ``out`` (quick: well under a minute)."""
    dialect.load()
    key = bytes(range(32))
    rng = np.random.default_rng(0)
    repeats = 1 if quick else 3
    out.write("MAVLink bridge benchmark (signed MAVLink 2, swarm_ranging dialect)\n")
    out.write(f"{messages.LINKS_PER_REPORT} links per SWARM_RANGE_REPORT (1 mm), {messages.LINKS_PER_COMPACT} per "
              f"SWARM_RANGE_COMPACT ({100 * messages.COMPACT_RANGE_STEP_M:g} cm), "
              f"{messages.UAVS_PER_TRUTH} UAVs per truth message\n\n")
    header = (
        f"{'L':>5} {'message':>12} {'ranges':>9} {'packets':>8} {'MB/round':>9} {'B/range':>8} "
        f"{'enc s':>7} {'enc cpu':>8} {'dec s':>7} {'dec cpu':>8} {'dec Mr/s':>9} {'pymav s':>8}\n"
    )
    out.write(header)
    for L, message, k in ((50, "full", 0), (50, "compact", 0), (200, "full", 0), (200, "compact", 0),
                          (1000, "full", 0), (1000, "compact", 0), (1000, "compact", 12)):
        ranges, doppler, snr, quality = _round(L, rng)
        if k:
            from scenarios.reporting import select_nearest

            ranges = np.where(select_nearest(ranges, snr, k=k), ranges, np.inf)
        sent = np.isfinite(ranges) & ~np.eye(L, dtype=bool)
        n_ranges = int(sent.sum())
        t_enc, c_enc, packets = _best(functools.partial(_encode, key, ranges, doppler, snr, quality, message), repeats)
        t_dec, c_dec, assembled = _best(functools.partial(_decode, key, packets, L), repeats)
        err = float(np.max(np.abs(assembled[sent] - ranges[sent])))
        tol = 5e-4 if message == "full" else messages.COMPACT_RANGE_STEP_M / 2
        if err > tol + 1e-9 or not np.array_equal(np.isfinite(assembled) & sent, sent):
            raise AssertionError(f"decoded ranges differ from the input by {err} m at L={L} ({message})")
        t_py = float("nan") if quick and L > 200 else _best(functools.partial(_reference, packets), 1)[0]
        wire = sum(len(p) for p in packets)
        label = message if not k else f"{message} k={k}"
        out.write(
            f"{L:>5} {label:>12} {n_ranges:>9} {len(packets):>8} {wire / 1e6:>9.3f} {wire / n_ranges:>8.2f} "
            f"{t_enc:>7.3f} {c_enc:>8.3f} {t_dec:>7.3f} {c_dec:>8.3f} {n_ranges / t_dec / 1e6:>9.3f} "
            f"{t_py:>8.3f}\n"
        )
    out.write("\n(s = best wall-clock seconds, cpu = best process CPU seconds, Mr/s = million ranges/s of wall time;\n")
    out.write(" encode = encode_round + signed framing; decode = framing + CRC + signature + replay check\n")
    out.write(" + validation + assemble; pymav = pymavlink parse_buffer + from_mavlink, no assemble;\n")
    out.write(" compact k=12: each receiver's 12 nearest links, [reporting] policy = \"nearest\")\n\n")

    out.write("Key handling: decode + assemble of one round (interleaved, best of "
              f"{max(3, repeats)}; cpu ms, wall ms in brackets)\n")
    out.write(f"{'L':>5} {'unsigned':>17} {'shared key':>17} {'key per UAV':>17} {'per-UAV/shared':>15} {'signed/unsigned':>16}\n")
    for L in (50, 1000) if quick else (50, 200, 1000):
        kh = _key_handling(L, max(3, repeats), rng)
        cells = " ".join(f"{1e3 * c:>7.1f} ({1e3 * w:>6.1f})" for w, c in kh.values())
        out.write(f"{L:>5} {cells} {kh['key per UAV'][1] / kh['shared key'][1]:>15.3f} "
                  f"{kh['shared key'][1] / kh['unsigned'][1]:>16.3f}\n")
    out.write("(per-UAV/shared: the cost of a key per UAV over one shared key, CPU time; target <= 1.10 at L = 1000)\n\n")
    from swarmapp.station.uplink import uplink_bytes_per_round

    out.write(f"Uplink per round (SWARM_NAV_ESTIMATE, {messages.UAVS_PER_NAV} UAVs per message, signed)\n")
    out.write(f"{'L':>5} {'packets':>8} {'bytes':>8} {'B/UAV':>6}\n")
    for L in (50, 1000):
        n_pk, n_bytes = uplink_bytes_per_round(L)
        out.write(f"{L:>5} {n_pk:>8} {n_bytes:>8} {n_bytes / L:>6.1f}\n")
    out.write("\n")

    out.write("Signing (fresh decoder requiring signatures)\n")
    for name, (got, total) in _signing_check(key, 60).items():
        out.write(f"  {name:<18} {got}/{total} ({100.0 * got / total:.1f} %)\n")
    for name, (got, total) in _peer_check().items():
        out.write(f"  {name:<44} {got}/{total} ({100.0 * got / total:.1f} %)\n")
    out.write("\n")

    n_bytes = 1_000_000 if quick else 4_000_000
    out.write(f"Fuzz ({n_bytes} bytes of random and corrupted datagrams each)\n")
    for label, k in (("signing on", key), ("signing off", None)):
        res = fuzz.run_fuzz(n_bytes=n_bytes, key=k, rng=np.random.default_rng(11))
        out.write(
            f"  {label:<12} {res.bytes_fuzzed} bytes, {res.datagrams} datagrams: {res.accepted} accepted, "
            f"{res.datagrams_rejected} rejected and counted, {res.crashes} crashes ({res.seconds:.1f} s)\n"
        )
    res = fuzz.run_payload_fuzz(n_packets=5_000 if quick else 50_000, key=key, rng=np.random.default_rng(12))
    out.write(
        f"  payloads     {res.datagrams} random payloads, framed and signed: {res.accepted} valid, "
        f"{res.stats['invalid']} invalid (counted), {res.crashes} crashes\n"
    )
