from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mavlink_bridge import dialect, endpoint, framing, messages, signing
from mavlink_bridge.assembler import RoundAssembler
from swarmloc.errors import ConfigError

# ----------------------------------------------------------------------------- key files


def test_key_file_round_trip_and_mode(tmp_path):
    path = tmp_path / "swarm.key"
    key = signing.write_key_file(path)
    assert len(key) == 32 and isinstance(key, bytes)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert len(text.strip()) == 64 and text.endswith("\n")
    assert signing.read_key_file(path) == key
    with pytest.raises(ConfigError, match="already exists"):
        signing.write_key_file(path)
    assert signing.write_key_file(path, overwrite=True) != key  # 2^-256 chance of a false failure
    assert [p.name for p in tmp_path.iterdir()] == ["swarm.key"]  # no temporary left over


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "must hold 64 hex characters; got 0"),
        (b"ab" * 31, "got 62"),
        (b"ab" * 33, "got 66"),
        (b"ab" * 31 + b"zz", "'z' at position 62"),
        (("é" * 32).encode(), "non-ASCII"),
    ],
)
def test_bad_key_files_are_named_precisely(tmp_path, content, match):
    path = tmp_path / "k"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=match):
        signing.read_key_file(path)


def test_missing_or_odd_key_paths(tmp_path):
    with pytest.raises(ConfigError, match=r"does not exist.*swarmloc keygen"):
        signing.read_key_file(tmp_path / "nope")
    with pytest.raises(ConfigError, match="not a regular file"):
        signing.read_key_file(tmp_path)
    with pytest.raises(ConfigError, match="directory"):
        signing.write_key_file(tmp_path / "no" / "such" / "k")


def test_keys_must_be_32_bytes():
    with pytest.raises(ConfigError, match="bytes of length 32; got 31 bytes"):
        framing.PacketDecoder(key=bytes(31))
    with pytest.raises(ConfigError, match="got str"):
        framing.PacketEncoder(system_id=1, component_id=1, key="00" * 32)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="needs a signing key"):
        framing.PacketDecoder(require_signing=True)


# ----------------------------------------------------------------------------- signing


def _reports(rng: np.random.Generator, n_uavs: int = 12) -> list[messages.RangeReport]:
    return messages.encode_round(1, rng.uniform(1.0, 900.0, (n_uavs, n_uavs)))


def test_signing_accepts_all_valid_and_rejects_each_bad_kind(rng, key):
    reports = _reports(rng)
    n = len(reports)
    valid = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reports)
    unsigned = framing.PacketEncoder(system_id=1, component_id=1).encode(reports)
    wrong_key = framing.PacketEncoder(system_id=1, component_id=1, key=bytes(32)).encode(reports)
    # Forged differently: payload altered and CRC recomputed, old signature kept.
    tampered = []
    for p in framing.PacketEncoder(system_id=2, component_id=1, key=key).encode(reports):
        body = bytearray(p[:-15])
        body[12] ^= 0x01
        crc = framing._crc_function(dialect.load())(bytes(body[1:]) + bytes((dialect.load().mavlink_map[61001].crc_extra,)))
        tampered.append(bytes(body) + crc.to_bytes(2, "little") + p[-13:])
    dec = framing.PacketDecoder(key=key)
    assert len(dec.feed_many(valid)) == n
    assert dec.feed_many(unsigned) == [] and dec.stats.unsigned == n
    assert dec.feed_many(wrong_key) == [] and dec.feed_many(tampered) == []
    assert dec.stats.bad_signature == 2 * n
    assert dec.feed_many(valid) == [] and dec.stats.replayed == n
    assert dec.stats.accepted == n and dec.stats.datagrams_rejected == 4 * n
    assert dec.stats.rejected == 4 * n


def test_a_forged_far_future_timestamp_does_not_block_the_real_stream(rng, key):
    reports = _reports(rng)
    future = framing.PacketEncoder(system_id=1, component_id=1, key=bytes(32), clock=lambda: 4e9).encode(reports[:1])
    dec = framing.PacketDecoder(key=key)
    assert dec.feed(future[0]) == [] and dec.stats.bad_signature == 1
    real = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reports)
    assert len(dec.feed_many(real)) == len(reports)


def test_stale_new_streams_are_rejected_unless_freshness_is_off(rng, key):
    reports = _reports(rng)
    old = framing.PacketEncoder(system_id=1, component_id=1, key=key, clock=lambda: 1.7e9).encode(reports)
    live = framing.PacketDecoder(key=key, clock=lambda: 1.7e9 + 61.0)
    assert live.feed_many(old) == [] and live.stats.stale == len(reports)  # the stream never opens
    replay = framing.PacketDecoder(key=key, check_freshness=False)
    assert len(replay.feed_many(old)) == len(reports)


def test_reordering_within_the_window_is_accepted_but_every_replay_is_not(rng, key):
    reports = _reports(rng, 30)  # 60 packets
    packets = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reports)
    order = np.arange(len(packets))
    order[10:20] = order[10:20][::-1]
    dec = framing.PacketDecoder(key=key, replay_window=16)
    assert len(dec.feed_many([packets[i] for i in order])) == len(packets)
    assert dec.feed_many(packets) == [] and dec.stats.replayed == len(packets)
    strict = framing.PacketDecoder(key=key, replay_window=0)
    assert len(strict.feed_many([packets[i] for i in order])) == len(packets) - 9
    assert strict.stats.replayed == 9


def test_unsigned_link_counts_sequence_gaps_and_duplicates(rng):
    reports = _reports(rng, 30)
    packets = framing.PacketEncoder(system_id=4, component_id=2).encode(reports)
    keep = [p for i, p in enumerate(packets) if i % 7 != 3 or i == len(packets) - 1]  # a lost tail is invisible
    dec = framing.PacketDecoder()
    got = dec.feed_many(keep + keep[-1:])
    assert len(got) == len(keep) + 1  # the duplicate is delivered (the assembler drops it)
    assert dec.stats.seq_lost == len(packets) - len(keep)
    assert dec.stats.seq_duplicate == 1
    assert dec.stats.sources[(4, 2)][:2] == [len(keep) + 1, len(packets) - len(keep)]


def test_invalid_content_is_counted_by_field(mavmod, key):
    enc = framing.PacketEncoder(system_id=1, component_id=1, key=key)
    bad = mavmod.MAVLink_swarm_range_report_message(1, 3, 0, 1, [3] + [0] * 23, [10] + [0] * 23, [0] * 24, [0] * 24, [0] * 24)
    dec = framing.PacketDecoder(key=key)
    assert dec.feed(enc.encode([bad])[0]) == []
    assert dec.stats.invalid == 1 and dec.stats.invalid_fields == {"SWARM_RANGE_REPORT.tx": 1}
    assert "rx=3" in dec.stats.last_error


def test_standard_messages_are_decoded_by_pymavlink_or_ignored(mavmod, key):
    enc = framing.PacketEncoder(system_id=5, component_id=6, key=key)
    packets = enc.encode([messages.Heartbeat(mav_type=18), mavmod.MAVLink_system_time_message(1, 2)])
    dec = framing.PacketDecoder(key=key)
    assert dec.feed_many(packets) == [messages.Heartbeat(system_id=5, component_id=6, mav_type=18)]
    assert dec.stats.ignored == 1 and dec.stats.rejected == 0


def test_addresses_are_validated():
    assert endpoint.parse_address("udpin:127.0.0.1:14550") == ("udpin", "127.0.0.1", 14550)
    assert endpoint.parse_address("udpout:localhost:9") == ("udpout", "localhost", 9)
    for bad in ("tcp:1.2.3.4:5", "udpin:14550", "udpout:h:x", "udpout:h:0", "udpin:h:70000"):
        with pytest.raises(ConfigError, match="address"):
            endpoint.parse_address(bad)


# ----------------------------------------------------------------------------- real UDP

_SWARM_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from mavlink_bridge import codec, dialect, endpoint, framing, messages, signing
    port, key_file = int(sys.argv[1]), sys.argv[2]
    key = signing.read_key_file(key_file)
    rng = np.random.default_rng(7)
    L = 40
    ranges = rng.uniform(1.0, 1500.0, (L, L))
    ranges[rng.random((L, L)) < 0.3] = np.inf
    np.save(sys.argv[3], ranges)
    reports = messages.encode_round(0, ranges, rng.normal(0, 300, (L, L)), rng.normal(20, 3, (L, L)))
    truth = messages.encode_truth(0, rng.normal(0, 100, (L, 3)), np.zeros((L, 3)), 1.0)
    end = messages.round_end(0, L, reports, truth, sim_time_s=1.0)
    with endpoint.MavlinkEndpoint(f"udpout:127.0.0.1:{port}", key=key, system_id=1, mav_type=18) as ep:
        ep.heartbeat()
        ep.send_many([*reports, *truth, end])
        # Attacks: unsigned, wrong key, and a replay of what we just sent.
        ep._sock.sendto(framing.PacketEncoder(system_id=1, component_id=1).encode(reports[:3])[0], ep.peer)
        forged = framing.PacketEncoder(system_id=1, component_id=1, key=bytes(32)).encode(reports[:2])
        for p in forged:
            ep._sock.sendto(p, ep.peer)
        replay = framing.PacketEncoder(system_id=1, component_id=2, key=key)
        packet = replay.encode(reports[:1])[0]
        ep._sock.sendto(packet, ep.peer)
        ep._sock.sendto(packet, ep.peer)
        poll = ep.recv(20.0)
        print(json.dumps({"poll_round": getattr(poll, "round", None), "sent": ep.stats.sent_packets}), flush=True)
    """
)


def test_real_udp_exchange_between_two_processes(tmp_path, key):
    key_file = tmp_path / "k"
    key = signing.write_key_file(key_file)
    tlog_path = tmp_path / "gs.tlog"
    with endpoint.MavlinkEndpoint("udpin:127.0.0.1:0", key=key, system_id=255, tlog_path=tlog_path) as gs:
        port = gs.local_address[1]
        env = dict(os.environ)
        child = subprocess.Popen(
            [sys.executable, "-c", _SWARM_SCRIPT, str(port), str(key_file), str(tmp_path / "ranges.npy")],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            asm = RoundAssembler(timeout_s=30.0)
            rounds, heartbeats = [], []
            while not rounds:
                msg = gs.recv(30.0)
                assert msg is not None, child.stderr.read() if child.poll() is not None else "timeout"
                if isinstance(msg, messages.Heartbeat):
                    heartbeats.append(msg)
                rounds += asm.add(msg, now_s=0.0)
            # Let the attack packets arrive, then answer the swarm with a poll.
            gs.recv_many(0.5)
            poll = messages.Poll(round=1, num_uavs=40, schedule_seed=3, M=32, N=32, delta_f_hz=552.3e3,
                              carrier_hz=5.1e9, pilot_snr_db=25.0, data_to_pilot_db=-10.0)
            assert gs.send(poll)
            out, err = child.communicate(timeout=60)
        finally:
            if child.poll() is None:
                child.kill()
        assert child.returncode == 0, err
        reply = json.loads(out)
        stats = gs.stats
    assert reply["poll_round"] == 1
    assert heartbeats == [messages.Heartbeat(system_id=1, component_id=1, mav_type=18, autopilot=8, system_status=4)]
    (rnd,) = rounds
    assert rnd.complete and rnd.num_uavs == 40
    ranges = np.load(tmp_path / "ranges.npy")
    want = np.where(np.eye(40, dtype=bool), 0.0, ranges)
    assert np.array_equal(np.isinf(rnd.ranges), np.isinf(want))
    np.testing.assert_allclose(rnd.ranges[np.isfinite(want)], want[np.isfinite(want)], atol=5e-4 + 1e-9)
    assert rnd.truth_positions is not None and not np.any(np.isnan(rnd.truth_positions))
    assert (stats.unsigned, stats.bad_signature, stats.replayed) == (1, 2, 1)
    assert stats.accepted == reply["sent"] + 1  # every valid packet (+1: first copy of the replay)
    assert stats.seq_lost == 0
    # The ground station recorded everything that framed, attacks included.
    from mavlink_bridge.tlog import TlogReplay

    replay = TlogReplay(tlog_path, key=key)
    assert sum(1 for _ in replay) == stats.accepted
    assert (replay.stats.unsigned, replay.stats.bad_signature, replay.stats.replayed) == (1, 2, 1)


def test_udpin_without_peer_cannot_send_and_counts_it():
    with endpoint.MavlinkEndpoint("udpin:127.0.0.1:0") as gs:
        assert gs.heartbeat() is False and gs.stats.send_no_peer == 1
        assert gs.recv(0.01) is None


def test_garbage_datagrams_do_not_change_the_peer_and_are_counted(key):
    with endpoint.MavlinkEndpoint("udpin:127.0.0.1:0", key=key) as gs:
        port = gs.local_address[1]
        with endpoint.MavlinkEndpoint(f"udpout:127.0.0.1:{port}") as attacker:
            attacker._sock.sendto(b"\xfd\x05garbage", attacker.peer)
            assert attacker.heartbeat()  # unsigned
            assert gs.recv(0.5) is None
        assert gs.peer is None
        assert gs.stats.datagrams == 2 and gs.stats.datagrams_rejected == 2 and gs.stats.unsigned == 1
