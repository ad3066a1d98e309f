from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavlink_bridge import codec, framing, messages, signing
from swarmloc.errors import ProtocolError

PROPERTY = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
F32_MAX = float(np.finfo(np.float32).max)

uav_ids = st.integers(0, messages.MAX_UAV_ID)
any_float = st.floats(allow_nan=True, allow_infinity=True)
ranges = st.one_of(st.floats(0.0, messages.MAX_RANGE_M), st.just(np.inf), st.sampled_from([0.0, 1e-4, 5e-4, messages.MAX_RANGE_M]))


@st.composite
def range_reports(draw: st.DrawFn) -> messages.RangeReport:
    n = draw(st.integers(1, messages.LINKS_PER_REPORT))
    rx = draw(uav_ids)
    tx = draw(st.lists(uav_ids.filter(lambda t: t != rx), min_size=n, max_size=n, unique=True))
    return messages.RangeReport(
        round=draw(st.integers(0, 2**32 - 1)), rx=rx, tx=np.array(tx),
        range_m=np.array(draw(st.lists(ranges, min_size=n, max_size=n))),
        doppler_hz=np.array(draw(st.lists(any_float, min_size=n, max_size=n))),
        snr_db=np.array(draw(st.lists(any_float, min_size=n, max_size=n))),
        quality=np.array(draw(st.lists(st.integers(0, 255), min_size=n, max_size=n))),
        chunk=draw(st.integers(0, 65535)),
    )


f32_or_special = st.one_of(st.floats(-F32_MAX, F32_MAX), st.sampled_from([np.nan, np.inf, -np.inf]))


@st.composite
def truths(draw: st.DrawFn) -> messages.Truth:
    n = draw(st.integers(1, messages.UAVS_PER_TRUTH))
    ids = draw(st.lists(uav_ids, min_size=n, max_size=n, unique=True))
    return messages.Truth(
        round=draw(st.integers(0, 2**32 - 1)), ids=np.array(ids),
        positions=np.array(draw(st.lists(f32_or_special, min_size=3 * n, max_size=3 * n))).reshape(n, 3),
        velocities=np.array(draw(st.lists(f32_or_special, min_size=3 * n, max_size=3 * n))).reshape(n, 3),
        sim_time_s=draw(st.floats(0.0, 1.8e13)), chunk=draw(st.integers(0, 65535)),
    )


@st.composite
def baros(draw: st.DrawFn) -> messages.Baro:
    n = draw(st.integers(1, messages.UAVS_PER_BARO))
    ids = draw(st.lists(uav_ids, min_size=n, max_size=n, unique=True))
    return messages.Baro(
        round=draw(st.integers(0, 2**32 - 1)), ids=np.array(ids),
        altitude_m=np.array(draw(st.lists(f32_or_special, min_size=n, max_size=n))), chunk=draw(st.integers(0, 65535)),
    )


polls = st.builds(
    messages.Poll, round=st.integers(0, 2**32 - 1), num_uavs=st.integers(1, 65535),
    schedule_seed=st.integers(0, 2**32 - 1), M=st.integers(1, 65535), N=st.integers(1, 65535),
    delta_f_hz=st.floats(1e-30, F32_MAX), carrier_hz=st.floats(1e-300, 1e300),
    pilot_snr_db=st.floats(-F32_MAX, F32_MAX), data_to_pilot_db=st.floats(-F32_MAX, F32_MAX),
)
round_ends = st.builds(
    messages.RoundEnd, round=st.integers(0, 2**32 - 1), num_uavs=st.integers(1, 65535),
    reports_sent=st.integers(0, 2**32 - 1), links_sent=st.integers(0, 2**32 - 1),
    truth_sent=st.integers(0, 65535), sim_time_s=st.floats(0.0, 1.8e13),
)


def _wire_round_trip(msg: messages.Message, mavmod, key: bytes) -> tuple[messages.Message, messages.Message]:
    """Decode ``msg`` twice: pymavlink's parser + from_mavlink, and our PacketDecoder."""
    enc = framing.PacketEncoder(system_id=7, component_id=3, key=key)
    packet = enc.encode([msg])[0]
    parser = mavmod.MAVLink(None)
    via_pymavlink = codec.from_mavlink(parser.parse_buffer(packet)[0])
    via_ours = framing.PacketDecoder(key=key).feed(packet)
    assert len(via_ours) == 1
    return via_pymavlink, via_ours[0]


def _check_saturating(decoded: np.ndarray, original: np.ndarray, step: float, limit: float) -> None:
    nan = np.isnan(original)
    assert np.array_equal(np.isnan(decoded), nan)
    big = ~nan & (np.abs(original) >= limit)
    assert np.array_equal(decoded[big], np.sign(original[big]) * np.inf)
    small = ~nan & ~big
    assert np.all(np.abs(decoded[small] - original[small]) <= step / 2 + 1e-9)


@PROPERTY
@given(report=range_reports())
def test_range_report_round_trip(report, mavmod, key):
    for back in _wire_round_trip(report, mavmod, key):
        assert isinstance(back, messages.RangeReport)
        assert (back.round, back.rx, back.chunk) == (report.round, report.rx, report.chunk)
        assert np.array_equal(back.tx, report.tx) and back.tx.dtype == np.uint16
        assert np.array_equal(back.quality, report.quality)
        finite = np.isfinite(report.range_m)
        assert np.array_equal(np.isinf(back.range_m), ~finite)  # missing stays missing
        assert np.all(np.abs(back.range_m[finite] - report.range_m[finite]) <= 5e-4 + 1e-9)
        _check_saturating(back.doppler_hz, report.doppler_hz, 1.0, 32766.5)
        _check_saturating(back.snr_db, report.snr_db, 0.5, 63.25)


@PROPERTY
@given(truth=truths())
def test_truth_round_trip_is_exact_in_float32(truth, mavmod, key):
    for back in _wire_round_trip(truth, mavmod, key):
        assert isinstance(back, messages.Truth)
        assert (back.round, back.chunk) == (truth.round, truth.chunk)
        assert np.array_equal(back.ids, truth.ids)
        with np.errstate(over="ignore"):
            np.testing.assert_array_equal(back.positions, truth.positions.astype(np.float32))
            np.testing.assert_array_equal(back.velocities, truth.velocities.astype(np.float32))
        assert back.sim_time_s == pytest.approx(truth.sim_time_s, abs=5e-7, rel=1e-15)


@PROPERTY
@given(baro=baros())
def test_baro_round_trip_is_exact_in_float32(baro, mavmod, key):
    for back in _wire_round_trip(baro, mavmod, key):
        assert isinstance(back, messages.Baro)
        assert (back.round, back.chunk) == (baro.round, baro.chunk)
        assert np.array_equal(back.ids, baro.ids)
        with np.errstate(over="ignore"):
            np.testing.assert_array_equal(back.altitude_m, baro.altitude_m.astype(np.float32))


def test_encode_baro_chunks_and_skips_missing():
    alt = np.arange(100.0)
    alt[7] = np.nan
    chunks = messages.encode_baro(3, alt)
    assert [len(c.ids) for c in chunks] == [40, 40, 19] and [c.chunk for c in chunks] == [0, 1, 2]
    assert 7 not in np.concatenate([c.ids for c in chunks])
    with pytest.raises(ProtocolError, match=r"Baro.ids must"):
        messages.Baro(round=0, ids=np.arange(41), altitude_m=np.zeros(41))


@PROPERTY
@given(poll=polls)
def test_poll_round_trip(poll, mavmod, key):
    for back in _wire_round_trip(poll, mavmod, key):
        assert (back.round, back.num_uavs, back.schedule_seed, back.M, back.N) == (
            poll.round, poll.num_uavs, poll.schedule_seed, poll.M, poll.N,
        )
        assert back.carrier_hz == poll.carrier_hz  # float64 on the wire
        for name in ("delta_f_hz", "pilot_snr_db", "data_to_pilot_db"):
            assert getattr(back, name) == float(np.float32(getattr(poll, name)))


@PROPERTY
@given(end=round_ends)
def test_round_end_round_trip(end, mavmod, key):
    for back in _wire_round_trip(end, mavmod, key):
        assert (back.round, back.num_uavs, back.reports_sent, back.links_sent, back.truth_sent) == (
            end.round, end.num_uavs, end.reports_sent, end.links_sent, end.truth_sent,
        )
        assert back.sim_time_s == pytest.approx(end.sim_time_s, abs=5e-7, rel=1e-15)


def test_heartbeat_round_trip(mavmod, key):
    for back in _wire_round_trip(messages.Heartbeat(mav_type=18, autopilot=8, system_status=3), mavmod, key):
        assert back == messages.Heartbeat(system_id=7, component_id=3, mav_type=18, autopilot=8, system_status=3)


@PROPERTY
@given(msgs=st.lists(st.one_of(range_reports(), truths(), polls, round_ends), min_size=1, max_size=8),
       signed=st.booleans())
def test_our_packets_are_byte_identical_to_pymavlink(msgs, signed, mavmod, key):
    enc = framing.PacketEncoder(system_id=9, component_id=4, key=key if signed else None, clock=lambda: 1.8e9)
    mav = mavmod.MAVLink(None, srcSystem=9, srcComponent=4)
    if signed:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = signing.signing_timestamp(1.8e9)
    ours = enc.encode(msgs)
    for i, msg in enumerate(msgs):
        mav.seq = i
        assert ours[i] == bytes(codec.to_mavlink(msg, mav).pack(mav))


@PROPERTY
@given(msgid=st.sampled_from(sorted(codec.CUSTOM_IDS)), data=st.data())
def test_decode_payloads_never_raises_and_delivers_only_valid_messages(msgid, data):
    size = codec.wire_dtype(msgid).itemsize
    payloads = data.draw(st.lists(st.binary(min_size=1, max_size=size), min_size=1, max_size=5))
    for result in codec.decode_payloads(msgid, payloads):
        if isinstance(result, ProtocolError):
            assert "." in str(result).split(" ", 1)[0] or str(result).startswith("SWARM_")
            continue
        cls = type(result)
        cls(**{name: getattr(result, name) for name in cls.__dataclass_fields__})  # re-validates


def _report_msg(mavmod, **overrides):
    fields = dict(round=1, rx=3, chunk=0, count=2, tx=[1, 2] + [0] * 22, range=[1000, 2000] + [0] * 22,
                  doppler=[0] * 24, snr=[0] * 24, quality=[0] * 24)
    fields.update(overrides)
    return mavmod.MAVLink_swarm_range_report_message(**fields)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"count": 0}, "SWARM_RANGE_REPORT.count"),
        ({"count": 25}, "SWARM_RANGE_REPORT.count"),
        ({"rx": 65535}, "SWARM_RANGE_REPORT.rx"),
        ({"tx": [1, 65535] + [0] * 22}, "SWARM_RANGE_REPORT.tx"),
        ({"tx": [1, 3] + [0] * 22}, "SWARM_RANGE_REPORT.tx must not contain rx=3"),
        ({"tx": [2, 2] + [0] * 22}, "SWARM_RANGE_REPORT.tx must not repeat"),
        ({"range": [1000, 10**9 + 1] + [0] * 22}, "SWARM_RANGE_REPORT.range"),
    ],
)
def test_from_mavlink_rejects_bad_reports_naming_the_field(mavmod, overrides, field):
    with pytest.raises(ProtocolError, match=field.replace(".", r"\.")):
        codec.from_mavlink(_report_msg(mavmod, **overrides))


def test_from_mavlink_accepts_the_valid_baseline_and_ignores_unused_slots(mavmod):
    rep = codec.from_mavlink(_report_msg(mavmod, tx=[1, 2] + [3] * 22))  # junk beyond count
    assert np.array_equal(rep.tx, [1, 2]) and np.allclose(rep.range_m, [1.0, 2.0])
    assert codec.from_mavlink(mavmod.MAVLink_system_time_message(0, 0)) is None


def test_from_mavlink_rejects_bad_truth(mavmod):
    base = dict(round=1, chunk=0, count=2, sim_time=0, ids=[4, 4] + [0] * 7, position=[0.0] * 27, velocity=[0.0] * 27)
    with pytest.raises(ProtocolError, match=r"SWARM_TRUTH_SIM_ONLY\.ids must not repeat"):
        codec.from_mavlink(mavmod.MAVLink_swarm_truth_sim_only_message(**base))
    with pytest.raises(ProtocolError, match=r"SWARM_TRUTH_SIM_ONLY\.count"):
        codec.from_mavlink(mavmod.MAVLink_swarm_truth_sim_only_message(**{**base, "count": 10}))


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"range_m": [np.nan]}, r"RangeReport\.range_m"),
        ({"range_m": [-2e6]}, r"RangeReport\.range_m"),
        ({"range_m": [2e6]}, r"RangeReport\.range_m"),
        ({"tx": [5]}, r"RangeReport\.tx must not contain rx=5"),
        ({"tx": [1.0]}, r"RangeReport\.tx must hold integer"),
        ({"tx": [65535]}, r"RangeReport\.tx must hold ids"),
        ({"rx": -1}, r"RangeReport\.rx"),
        ({"quality": [256]}, r"RangeReport\.quality"),
        ({"doppler_hz": [1.0, 2.0]}, r"RangeReport\.doppler_hz must have shape \(1,\)"),
    ],
)
def test_range_report_constructor_validates(changes, match):
    fields = dict(round=0, rx=5, tx=[1], range_m=[10.0], doppler_hz=[0.0], snr_db=[0.0], quality=[0])
    fields.update(changes)
    with pytest.raises(ProtocolError, match=match):
        messages.RangeReport(**fields)


def test_other_constructors_validate():
    with pytest.raises(ProtocolError, match=r"Poll\.delta_f_hz"):
        messages.Poll(round=0, num_uavs=5, schedule_seed=0, M=32, N=32, delta_f_hz=0.0, carrier_hz=5e9,
                   pilot_snr_db=25.0, data_to_pilot_db=-10.0)
    with pytest.raises(ProtocolError, match=r"RoundEnd\.num_uavs"):
        messages.RoundEnd(round=0, num_uavs=0, reports_sent=0, links_sent=0, truth_sent=0, sim_time_s=0.0)
    with pytest.raises(ProtocolError, match=r"Truth\.positions"):
        messages.Truth(round=0, ids=[1], positions=[[1e39, 0.0, 0.0]], velocities=[[0.0, 0.0, 0.0]], sim_time_s=0.0)
    with pytest.raises(ProtocolError, match=r"RoundEnd\.sim_time_s"):
        messages.RoundEnd(round=0, num_uavs=1, reports_sent=0, links_sent=0, truth_sent=0, sim_time_s=-1.0)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(L=st.integers(1, 70), missing=st.floats(0.0, 1.0), seed=st.integers(0, 2**31))
def test_encode_round_then_assemble_recovers_the_matrices(L, missing, seed):
    rng = np.random.default_rng(seed)
    ranges = rng.uniform(0.0, 2000.0, (L, L))
    ranges[rng.random((L, L)) < missing] = np.inf
    doppler = rng.normal(0.0, 1000.0, (L, L))
    snr = rng.normal(15.0, 10.0, (L, L))
    quality = rng.integers(0, 256, (L, L))
    reports = messages.encode_round(5, ranges, doppler, snr, quality)
    assert all(1 <= len(r.tx) <= messages.LINKS_PER_REPORT for r in reports)
    assert len({(r.rx, r.chunk) for r in reports}) == len(reports)
    # Through the wire (bulk path) and back.
    packets = framing.PacketEncoder(system_id=1, component_id=1).encode(reports)
    got_r, got_d, got_s, got_q = messages.assemble(framing.PacketDecoder().feed_many(packets), L)
    want = ranges.copy()
    np.fill_diagonal(want, 0.0)
    measured = np.isfinite(want)
    assert np.array_equal(np.isfinite(got_r), measured)
    np.testing.assert_allclose(got_r[measured], want[measured], atol=5e-4 + 1e-9, rtol=0)
    off = measured & ~np.eye(L, dtype=bool)
    np.testing.assert_allclose(got_d[off], doppler[off], atol=0.5 + 1e-9, rtol=0)
    np.testing.assert_allclose(got_s[off], snr[off], atol=0.25 + 1e-9, rtol=0)
    assert np.array_equal(got_q[off], quality[off]) and np.all(got_q[~off] == 0)
    assert np.all(np.isnan(got_d[~off]))


def test_encode_round_rejects_bad_matrices():
    with pytest.raises(ProtocolError, match=r"ranges\[0, 1\]"):
        messages.encode_round(0, np.array([[0.0, np.nan], [1.0, 0.0]]))
    with pytest.raises(ProtocolError, match="square"):
        messages.encode_round(0, np.zeros((2, 3)))
    with pytest.raises(ProtocolError, match="doppler_hz"):
        messages.encode_round(0, np.zeros((2, 2)), np.zeros((3, 3)))
    # The diagonal is ignored whatever it holds.
    assert messages.encode_round(0, np.array([[np.nan, np.inf], [np.inf, -1.0]])) == []


def test_assemble_rejects_ids_beyond_num_uavs():
    rep = messages.RangeReport(round=0, rx=0, tx=[7], range_m=[1.0], doppler_hz=[0.0], snr_db=[0.0], quality=[0])
    with pytest.raises(ProtocolError, match="num_uavs=5"):
        messages.assemble([rep], 5)


def test_encode_truth_chunks_and_round_end_counts(rng):
    pos, vel = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    truth = messages.encode_truth(2, pos, vel, 3.5)
    assert [len(t.ids) for t in truth] == [9, 9, 2] and [t.chunk for t in truth] == [0, 1, 2]
    np.testing.assert_array_equal(np.concatenate([t.positions for t in truth]), pos)
    reports = messages.encode_round(2, rng.uniform(1, 10, (20, 20)))
    end = messages.round_end(2, 20, reports, truth, sim_time_s=3.5)
    assert (end.reports_sent, end.links_sent, end.truth_sent) == (len(reports), 380, 3)
