"""A key per UAV: the store, its files, per-report verification, rotation, the uplink helper."""

from __future__ import annotations

import json
import stat

import numpy as np
import pytest

from mavlink_bridge import codec, framing, messages
from mavlink_bridge.keystore import KeyRing, KeyStore, StoreWatcher, verify_signature
from mavlink_bridge.signing import read_key_file
from swarmloc.errors import ConfigError

L = 12


@pytest.fixture
def store() -> KeyStore:
    return KeyStore.generate(range(L))


def _reports(rng: np.random.Generator, round_idx: int = 1) -> list[messages.RangeReport]:
    return messages.encode_round(round_idx, rng.uniform(1.0, 900.0, (L, L)))


def _swarm(store: KeyStore) -> framing.PacketEncoder:
    return framing.PacketEncoder(system_id=1, component_id=191, keys=store.swarm_rings()[0])


def _station(store: KeyStore) -> framing.PacketDecoder:
    return framing.PacketDecoder(keys=store.station_rings()[1])


def test_keygen_files_are_private_and_the_store_reads_back(tmp_path, store):
    path = store.write(tmp_path / "keys")
    names = sorted(p.name for p in (tmp_path / "keys").iterdir())
    assert "uav-0000.key" in names and "uav-0011.uplink.key" in names
    assert {"keys.json", "station.key", "relay.key"} <= set(names) and len(names) == 3 + 2 * L
    for p in (tmp_path / "keys").iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    back = KeyStore.load(path)
    assert back == store
    assert read_key_file(tmp_path / "keys" / "uav-0007.key") == store.uav_key(7)
    assert read_key_file(tmp_path / "keys" / "station.key") == store.station_key
    with pytest.raises(ConfigError, match="already exists"):
        store.write(tmp_path / "keys")
    assert len({store.uav_key(u) for u in range(L)} | {store.station, store.relay}) == L + 2


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("root:x:0:0\n", "must be JSON"),
        ("[1, 2]", "format must be 'swarmloc-keys'"),
        ('{"format": "swarmloc-keys", "version": 2}', "version must be 1; got 2"),
        ('{"format": "swarmloc-keys", "version": 1, "generation": 0}', "generation must be an int >= 1; got 0"),
        ('{"format": "swarmloc-keys", "version": 1, "generation": 1, "uavs": {}}', "uavs must be a non-empty"),
    ],
)
def test_a_store_that_cannot_be_used_is_named_precisely(tmp_path, content, match):
    p = tmp_path / "keys.json"
    p.write_text(content)
    with pytest.raises(ConfigError, match=match):
        KeyStore.load(p)


def test_a_bad_key_in_the_store_names_the_uav_and_field(tmp_path, store):
    data = json.loads(store.to_json())
    data["uavs"]["5"]["key"] = "00" * 31
    p = tmp_path / "keys.json"
    p.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"uavs\.5\.key must be 64 hex characters; got 62"):
        KeyStore.load(p)
    with pytest.raises(ConfigError, match=r"does not exist.*keygen --swarm"):
        KeyStore.load(tmp_path / "missing.json")
    with pytest.raises(ConfigError, match="no key for UAV 99"):
        store.uav_key(99)


def test_each_report_verifies_under_its_own_uav_key_only(rng, store):
    reports = _reports(rng)
    packets = _swarm(store).encode(reports)
    dec = _station(store)
    assert len(dec.feed_many(packets)) == len(reports)
    # Each packet verifies under the key of the UAV it names, and no other.
    for r, p in zip(reports, packets, strict=True):
        assert verify_signature(p, store.uav_key(r.rx))
        assert not verify_signature(p, store.uav_key((r.rx + 1) % L))
    # A shared-key station rejects them all: per-UAV keys are not the shared key.
    shared = framing.PacketDecoder(key=store.relay)
    assert shared.feed_many(packets) == [] and shared.stats.bad_signature == len(packets)


def test_a_captured_uav_key_cannot_sign_for_another_uav_and_is_named(rng, store):
    captured = 3
    reports = [r for r in _reports(rng, 2) if r.rx != captured]
    forger = framing.PacketEncoder(system_id=1, component_id=191, key=store.uav_key(captured))
    forged = forger.encode(reports)
    dec = _station(store)
    assert dec.feed_many(forged) == []
    assert dec.stats.wrong_uav_key == len(forged) and dec.stats.bad_signature == 0
    assert dec.stats.wrong_key_signers == {captured: len(forged)}
    # A key from nowhere is a plain forgery; a UAV the store does not know has no key.
    stranger = framing.PacketEncoder(system_id=1, component_id=191, key=bytes(32)).encode(reports[:2])
    assert dec.feed_many(stranger) == [] and dec.stats.bad_signature == 2
    unknown = messages.RangeReport(round=2, rx=40, tx=np.array([1]), range_m=np.array([10.0]),
                                   doppler_hz=np.zeros(1), snr_db=np.zeros(1), quality=np.ones(1, np.uint8))
    with pytest.raises(Exception, match="no signing key for UAV 40"):
        _swarm(store).encode([unknown])
    assert dec.feed_many(forger.encode([unknown])) == [] and dec.stats.no_key == 1
    # Its own reports it can sign, and they are accepted (what the robust fit is for).
    own = [r for r in _reports(rng, 3) if r.rx == captured]
    assert len(dec.feed_many(forger.encode(own))) == len(own)


def test_the_attribution_budget_bounds_the_work_of_a_flood(rng, store):
    captured = 3
    reports = [r for r in _reports(rng, 2) if r.rx != captured]
    t = [1.7e9]
    forger = framing.PacketEncoder(system_id=1, component_id=191, key=store.uav_key(captured))
    dec = framing.PacketDecoder(keys=store.station_rings()[1], clock=lambda: t[0])
    dec._verifier.attribution_budget = dec._verifier._tokens = 3 * (L + 1)  # three attributions
    packets = forger.encode(reports * 3)
    dec.feed_many(packets)
    assert dec.stats.wrong_uav_key == 3 and dec.stats.bad_signature == len(packets) - 3
    assert dec.stats.rejected == len(packets)


def test_relay_messages_and_heartbeats_use_the_relay_and_station_keys(store):
    end = messages.RoundEnd(round=0, num_uavs=L, reports_sent=0, links_sent=0, truth_sent=0, sim_time_s=0.0)
    hb = messages.Heartbeat(mav_type=18, autopilot=8, system_status=4)
    dec = _station(store)
    assert len(dec.feed_many(_swarm(store).encode([end, hb]))) == 2
    # The station's own heartbeat is signed with the station key: the swarm's decoder takes it,
    # the station's does not (a station key is not a relay key).
    gs_sign, _ = store.station_rings()
    gs = framing.PacketEncoder(system_id=255, component_id=190, keys=gs_sign).encode([hb])
    swarm_dec = framing.PacketDecoder(keys=store.swarm_rings()[1])
    assert len(swarm_dec.feed_many(gs)) == 1
    assert dec.feed_many(gs) == [] and dec.stats.bad_signature == 1


def test_uplink_is_accepted_only_under_the_uplink_key_of_that_uav(store):
    payload = bytes(10)
    for signer_key, ok in (
        (store.uplink_key(4), True),
        (store.uplink_key(5), False),  # another UAV's uplink key
        (store.uav_key(4), False),  # the UAV's own report key
        (store.uav_key(5), False),
        (store.relay, False),
    ):
        enc = framing.PacketEncoder(system_id=255, component_id=190, key=signer_key)
        packet = enc.frame(codec.ID_POLL, payload)
        assert store.verify_uplink(packet, 4) is ok
    unsigned = framing.PacketEncoder(system_id=255, component_id=190).frame(codec.ID_POLL, payload)
    assert not store.verify_uplink(unsigned, 4)
    # Through a companion's decoder: the same rule, plus replay protection.
    poll = messages.Poll(round=1, num_uavs=L, schedule_seed=1, M=32, N=32, delta_f_hz=552.3e3,
                         carrier_hz=5.1e9, pilot_snr_db=25.0, data_to_pilot_db=-10.0)
    companion = framing.PacketDecoder(keys=store.uplink_ring(4))
    good = framing.PacketEncoder(system_id=255, component_id=190, keys=store.uplink_ring(4)).encode([poll])
    bad = [framing.PacketEncoder(system_id=255, component_id=190, key=k).encode([poll])[0]
           for k in (store.uav_key(4), store.uplink_key(5), store.station_key)]
    assert len(companion.feed_many(good)) == 1 and companion.feed_many(good) == []
    assert companion.feed_many(bad) == [] and companion.stats.bad_signature == 3
    assert companion.stats.replayed == 1 and companion.stats.accepted == 1


def test_rotation_switches_at_the_first_packet_under_the_new_keys(rng, store):
    new = store.rotated()
    assert new.generation == store.generation + 1 and new.uav_key(0) != store.uav_key(0)
    old_enc, new_enc = _swarm(store), _swarm(store)
    new_enc.set_keys(new.swarm_rings()[0])
    dec = _station(store)
    assert len(dec.feed_many(old_enc.encode(_reports(rng, 1)))) == L
    assert dec.rotate(new.station_rings()[1]) == L + 1  # every UAV key and the relay's
    # In flight under the old keys: still accepted (round boundary not crossed yet).
    late = old_enc.encode(_reports(rng, 2))
    assert len(dec.feed_many(late[: L // 2])) == L // 2 and dec.stats.previous_key == L // 2
    # The swarm switched: the first new-key packet retires the old generation.
    assert len(dec.feed_many(new_enc.encode(_reports(rng, 3)))) == L
    assert dec.feed_many(late[L // 2 :]) == []
    assert dec.stats.bad_signature + dec.stats.wrong_uav_key == L - L // 2


def test_rotation_without_the_new_set_ends_after_the_grace_period(rng, store):
    t = [1.7e9]
    old_enc = framing.PacketEncoder(system_id=1, component_id=191, keys=store.swarm_rings()[0], clock=lambda: t[0])
    dec = framing.PacketDecoder(keys=store.station_rings()[1], clock=lambda: t[0])
    dec.rotate(store.rotated().station_rings()[1], previous_for_s=5.0)
    assert len(dec.feed_many(old_enc.encode(_reports(rng, 1)))) == L
    t[0] += 6.0
    assert dec.feed_many(old_enc.encode(_reports(rng, 2))) == []


def test_the_store_watcher_sees_a_newer_generation_and_refuses_an_older(tmp_path, store):
    path = store.write(tmp_path)
    w = StoreWatcher(path, store)
    assert w.poll() is None
    new = store.rotated()
    new.write(tmp_path, overwrite=True)
    assert w.poll() == new and w.poll() is None
    store.write(tmp_path, overwrite=True)  # generation 1 again
    with pytest.raises(ConfigError, match="generation must be > 2"):
        w.poll()
    assert w.store == new


def test_a_shared_key_ring_behaves_as_one_key(rng, key):
    reports = _reports(rng)
    a = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reports)
    dec = framing.PacketDecoder(keys=KeyRing.shared(key))
    assert len(dec.feed_many(a)) == len(reports)
