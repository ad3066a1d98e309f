from __future__ import annotations

import collections
import json
import os
import select
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mavlink_bridge import framing, messages, tlog


def _packets(rng: np.random.Generator, key: bytes | None, L: int = 15) -> tuple[list[messages.Message], list[bytes]]:
    ranges = rng.uniform(1.0, 1200.0, (L, L))
    ranges[rng.random((L, L)) < 0.2] = np.inf
    reports = messages.encode_round(2, ranges, rng.normal(0, 200, (L, L)), rng.normal(18, 4, (L, L)))
    truth = messages.encode_truth(2, rng.normal(0, 50, (L, 3)), rng.normal(0, 2, (L, 3)), 7.25)
    msgs: list[messages.Message] = [messages.Heartbeat(), *reports, *truth, messages.round_end(2, L, reports, truth, sim_time_s=7.25)]
    return msgs, framing.PacketEncoder(system_id=3, component_id=1, key=key).encode(msgs)


def _write(path, packets, t0=1_700_000_000_000_000):
    with tlog.TlogWriter(path) as w:
        for i, p in enumerate(packets):
            w.write(p, timestamp_us=t0 + 1000 * i)
    return [t0 + 1000 * i for i in range(len(packets))]


def test_write_then_read_back(tmp_path, rng, key):
    _, packets = _packets(rng, key)
    path = tmp_path / "a.tlog"
    stamps = _write(path, packets)
    assert path.stat().st_size == sum(8 + len(p) for p in packets)
    st = tlog.TlogStats()
    got = list(tlog.iter_tlog(path, stats=st, chunk_size=97))  # chunk boundaries inside records
    assert [t for t, _ in got] == stamps and [p for _, p in got] == packets
    assert st == tlog.TlogStats(records=len(packets))
    with open(path, "rb") as f:
        assert int.from_bytes(f.read(8), "big") == stamps[0]  # big-endian microseconds


def test_truncated_tail_is_counted_not_raised(tmp_path, rng):
    _, packets = _packets(rng, None)
    path = tmp_path / "t.tlog"
    _write(path, packets)
    full = path.read_bytes()
    last = 8 + len(packets[-1])
    for cut in (1, 7, 8, 9, 11, last - 1):
        path.write_bytes(full[: len(full) - last + cut])
        st = tlog.TlogStats()
        got = list(tlog.iter_tlog(path, stats=st))
        assert len(got) == len(packets) - 1 and st.truncated_tail_bytes == cut and st.corrupt_bytes == 0


def test_corrupt_middle_is_skipped_by_resync(tmp_path, rng):
    _, packets = _packets(rng, None)
    path = tmp_path / "c.tlog"
    _write(path, packets)
    data = path.read_bytes()
    split = sum(8 + len(p) for p in packets[:5])
    garbage = bytes(rng.integers(0, 0xFC, 333, dtype=np.uint8))  # no 0xFD/0xFE: cannot look like a record
    path.write_bytes(data[:split] + garbage + data[split:])
    st = tlog.TlogStats()
    got = [p for _, p in tlog.iter_tlog(path, stats=st, chunk_size=64)]
    assert got == packets and st.corrupt_bytes == 333 and st.resyncs == 1


def test_empty_and_random_files_never_raise(tmp_path, rng):
    empty = tmp_path / "e.tlog"
    empty.write_bytes(b"")
    assert list(tlog.iter_tlog(empty)) == []
    for seed in range(20):
        junk = tmp_path / f"j{seed}.tlog"
        junk.write_bytes(np.random.default_rng(seed).integers(0, 256, 5000, dtype=np.uint8).tobytes())
        st = tlog.TlogStats()
        n = sum(1 for _ in tlog.iter_tlog(junk, stats=st, chunk_size=512))
        assert st.records == n
        replay = tlog.TlogReplay(junk)
        for _ in replay:
            pass
        assert replay.stats.datagrams == n


def test_replay_goes_through_the_live_validation_path(tmp_path, rng, key):
    msgs, packets = _packets(rng, key)
    path = tmp_path / "r.tlog"
    unsigned = framing.PacketEncoder(system_id=3, component_id=1).encode(msgs[1:3])
    forged = framing.PacketEncoder(system_id=3, component_id=1, key=bytes(32)).encode(msgs[1:2])
    stream = packets[:10] + unsigned + forged + packets[5:6] + packets[10:]  # one replay of packet 5
    stamps = _write(path, stream)
    live = framing.PacketDecoder(key=key).feed_many(stream)
    replay = tlog.TlogReplay(path, key=key, batch=7)
    got = list(replay)
    assert [type(m) for _, m in got] == [type(m) for m in live] == [type(m) for m in msgs]
    assert (replay.stats.unsigned, replay.stats.bad_signature, replay.stats.replayed) == (2, 1, 1)
    kept = [i for i in range(len(stream)) if i not in (10, 11, 12, 13)]
    assert [t for t, _ in got] == [stamps[i] for i in kept]
    reports = [m for _, m in got if isinstance(m, messages.RangeReport)]
    originals = [m for m in msgs if isinstance(m, messages.RangeReport)]
    for a, b in zip(reports, originals, strict=True):
        assert np.array_equal(a.tx, b.tx) and np.allclose(a.range_m, b.range_m, atol=5e-4, rtol=0)


def _mavlogdump(path) -> list[dict]:
    out = subprocess.run(
        [sys.executable, "-m", "mavlink_bridge.dialect", "mavlogdump.py", "--dialect", "swarm_ranging",
         "--format", "json", str(path)],
        capture_output=True, text=True, check=True, timeout=120,
    )
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def test_pymavlink_mavlogdump_reads_our_signed_tlog(tmp_path, rng, key):
    msgs, packets = _packets(rng, key)
    path = tmp_path / "m.tlog"
    stamps = _write(path, packets)
    records = _mavlogdump(path)
    types = collections.Counter(r["meta"]["type"] for r in records)
    assert types == {
        "HEARTBEAT": 1,
        "SWARM_RANGE_REPORT": sum(isinstance(m, messages.RangeReport) for m in msgs),
        "SWARM_TRUTH_SIM_ONLY": sum(isinstance(m, messages.Truth) for m in msgs),
        "SWARM_ROUND_END": 1,
    }
    assert [round(r["meta"]["timestamp"] * 1e6) for r in records] == stamps
    first = msgs[1]
    dumped = records[1]["data"]
    assert isinstance(first, messages.RangeReport)
    assert dumped["rx"] == first.rx and dumped["tx"][: dumped["count"]] == first.tx.tolist()
    want_mm = np.where(np.isinf(first.range_m), 2**32 - 1, np.rint(first.range_m * 1000)).astype(np.int64)
    assert dumped["range"][: dumped["count"]] == want_mm.tolist()
    end = records[-1]["data"]
    assert end["num_uavs"] == 15 and end["sim_time"] == 7_250_000


def test_a_killed_writer_loses_nothing_it_wrote(tmp_path, rng):
    _, packets = _packets(rng, None)
    path = tmp_path / "k.tlog"
    blob = tmp_path / "packets.bin"
    blob.write_bytes(b"".join(len(p).to_bytes(2, "big") + p for p in packets))
    script = textwrap.dedent(
        """
        import sys, time
        from mavlink_bridge.tlog import TlogWriter
        data = open(sys.argv[2], "rb").read()
        w = TlogWriter(sys.argv[1])
        i = 0
        while i < len(data):
            n = int.from_bytes(data[i:i + 2], "big")
            w.write(data[i + 2:i + 2 + n], timestamp_us=1)
            i += 2 + n
        print("written", flush=True)
        time.sleep(60)
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script, str(path), str(blob)], stdout=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([child.stdout], [], [], 60)
        assert ready and child.stdout.readline().strip() == "written"
    finally:
        child.kill()
        child.wait()
    assert child.returncode != 0
    assert [p for _, p in tlog.iter_tlog(path)] == packets


def test_writer_errors_are_config_errors(tmp_path):
    from swarmloc.errors import ConfigError

    with pytest.raises(ConfigError, match="cannot write tlog"):
        tlog.TlogWriter(tmp_path / "no" / "dir" / "x.tlog")
    w = tlog.TlogWriter(tmp_path / "x.tlog")
    w.close()
    w.close()
    with pytest.raises(ConfigError, match="closed"):
        w.write(b"\xfe\x00")
    with pytest.raises(ConfigError, match="cannot read tlog"):
        list(tlog.iter_tlog(tmp_path / "missing.tlog"))
    assert os.path.getsize(tmp_path / "x.tlog") == 0
