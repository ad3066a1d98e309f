"""Pseudo-ranges on the wire (issue 15): range_base, span packing, the clock messages."""

from __future__ import annotations

import itertools
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavlink_bridge import codec, dialect, framing, messages
from swarmloc.errors import ProtocolError

PROPERTY = settings(max_examples=100, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
C = 299_792_458.0
STEP, SPAN = messages.COMPACT_RANGE_STEP_M, messages.COMPACT_RANGE_SPAN_M
uav_ids = st.integers(0, messages.MAX_UAV_ID)
pseudo = st.one_of(
    st.floats(-messages.MAX_RANGE_M, messages.MAX_RANGE_M), st.floats(-3000.0, 3000.0), st.just(np.inf),
    st.sampled_from([-messages.MAX_RANGE_M, -1e-4, -5e-4, 0.0, messages.MAX_RANGE_M]),
)


def _round_trip(msg, mavmod, key):
    packet = framing.PacketEncoder(system_id=7, component_id=3, key=key).encode([msg])[0]
    via_pymavlink = codec.from_mavlink(mavmod.MAVLink(None).parse_buffer(packet)[0])
    (via_ours,) = framing.PacketDecoder(key=key).feed(packet)
    return packet, via_pymavlink, via_ours


@st.composite
def pseudo_reports(draw: st.DrawFn) -> messages.RangeReport:
    n = draw(st.integers(1, messages.LINKS_PER_REPORT))
    rx = draw(uav_ids)
    tx = draw(st.lists(uav_ids.filter(lambda t: t != rx), min_size=n, max_size=n, unique=True))
    return messages.RangeReport(
        round=draw(st.integers(0, 2**32 - 1)), rx=rx, tx=np.array(tx),
        range_m=np.array(draw(st.lists(pseudo, min_size=n, max_size=n))), doppler_hz=np.zeros(n),
        snr_db=np.full(n, 10.0), quality=np.full(n, 3), chunk=draw(st.integers(0, 65535)),
    )


@PROPERTY
@given(report=pseudo_reports())
def test_full_reports_carry_signed_pseudo_ranges_within_half_a_millimetre(report, mavmod, key):
    packet, *backs = _round_trip(report, mavmod, key)
    fin = np.isfinite(report.range_m)
    based = bool(fin.any() and report.range_m[fin].min() < 0.0)
    assert len(packet) <= 10 + codec.report_payload_bytes("full", len(report.tx), based=based) + 2 + 13
    for back in backs:
        assert np.array_equal(np.isinf(back.range_m), ~fin)
        assert np.all(np.abs(back.range_m[fin] - report.range_m[fin]) <= 5e-4 + 1e-9)


def test_ideal_clocks_give_the_packets_of_the_dialect_without_range_base(rng, mavmod, key):
    """Ranges >= 0: range_base is 0 and trimmed, so the packet is the one the dialect made
    before the extension: same bytes of the core fields, same length, same CRC_EXTRA."""
    cls = mavmod.mavlink_map[codec.ID_RANGE_REPORT]
    assert cls.crc_extra == 19  # as before: MAVLink 2 extensions do not enter CRC_EXTRA
    assert cls.ordered_fieldnames[-1] == "range_base" and codec.wire_dtype(codec.ID_RANGE_REPORT).itemsize == 253
    L = 30
    ranges = rng.uniform(0.0, 1500.0, (L, L))
    reps = messages.encode_round(3, ranges, rng.normal(0, 100, (L, L)), np.full((L, L), 20.0), np.full((L, L), 5))
    for rep, (msgid, payload) in zip(reps, codec.pack_payloads(reps), strict=True):
        assert msgid == codec.ID_RANGE_REPORT and payload[249:] == bytes(4)
        assert np.array_equal(rep.tx, np.sort(rep.tx))  # in transmitter order, as before
    packets = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reps)
    for rep, packet in zip(reps, packets, strict=True):
        assert len(packet) == 10 + codec.report_payload_bytes("full", len(rep.tx)) + 2 + 13


def test_negative_pseudo_ranges_send_the_base_and_count_its_bytes(mavmod, key):
    rep = messages.RangeReport(round=1, rx=0, tx=np.array([1, 2, 3]), range_m=np.array([-412.3456, 20.0, 2600.5]),
                               doppler_hz=np.zeros(3), snr_db=np.full(3, 10.0), quality=np.full(3, 1))
    rec = np.frombuffer(codec.pack_payloads([rep])[0][1], dtype=codec.wire_dtype(codec.ID_RANGE_REPORT))
    assert int(rec["range_base"][0]) == -412346  # the floor of the smallest, in mm
    assert rec["range"][0][:3].tolist() == [0, 432346, 3012846]
    packet, *backs = _round_trip(rep, mavmod, key)
    assert len(packet) == 10 + codec.report_payload_bytes("full", 3, based=True) + 2 + 13 == 10 + 253 + 15
    for back in backs:
        np.testing.assert_allclose(back.range_m, [-412.346, 20.0, 2600.5], atol=5e-4 + 1e-9, rtol=0)


@pytest.mark.parametrize("message", ["full", "compact"])
def test_encode_round_packs_pseudo_ranges_so_every_message_fits(message, rng, key):
    L = 80
    theta = rng.normal(0.0, 2e-6, L)  # 2 µs: clock terms of +-1.8 km, spans of several km per receiver
    ranges = rng.uniform(0.0, 1500.0, (L, L)) + C * (theta[:, None] - theta[None, :])
    ranges[rng.random((L, L)) < 0.3] = np.inf
    reps = messages.encode_round(4, ranges, None, np.full((L, L), 20.0), message=message)
    width = messages.LINKS_PER_COMPACT_BASED if message == "compact" else messages.LINKS_PER_REPORT
    ids = [msgid for msgid, _ in codec.pack_payloads(reps)]
    for rep, msgid in zip(reps, ids, strict=True):
        assert 1 <= len(rep.tx) <= width
        if message == "compact":  # every range within the span above the message's own base
            base = messages.compact_base_mm(rep.range_m) / 1e3
            assert np.all(rep.range_m - base < SPAN) and np.all(rep.range_m >= base)
            assert msgid == (codec.ID_RANGE_COMPACT_BASED if base != 0 else codec.ID_RANGE_COMPACT)
    if message == "compact":
        assert codec.ID_RANGE_COMPACT_BASED in ids
    assert len({(r.rx, r.chunk) for r in reps}) == len(reps)
    rows = [r.rx for r in reps]
    assert rows == sorted(rows)
    if message == "compact":  # some receiver's links fit one message by count but not by span: split
        links = {rx: sum(len(r.tx) for r in reps if r.rx == rx) for rx in set(rows)}
        assert any(rows.count(rx) > 1 and n <= width for rx, n in links.items())
    packets = framing.PacketEncoder(system_id=1, component_id=191, key=key).encode(reps)
    assert all(len(p) <= 10 + 255 + 2 + 13 for p in packets)
    got, *_ = messages.assemble(framing.PacketDecoder(key=key).feed_many(packets), L)
    want = ranges.copy()
    np.fill_diagonal(want, 0.0)
    fin = np.isfinite(want)
    assert np.array_equal(np.isfinite(got), fin)  # no link lost to the code range (none saturated)
    tol = STEP / 2 if message == "compact" else 5e-4
    assert np.abs(got[fin] - want[fin]).max() <= tol + 1e-6


def test_pack_links_splits_by_span_and_capacity():
    r = np.sort(np.concatenate([np.linspace(-900.0, 1065.0, 30), np.linspace(1066.0, 2500.0, 30), [np.inf, np.inf]]))
    b = messages.pack_links(r, "compact")
    assert b[0] == 0 and b[-1] == r.size and np.all(np.diff(b) >= 1) and np.all(np.diff(b) <= 48)
    for lo, hi in itertools.pairwise(b.tolist()):
        seg = r[lo:hi]
        fin = seg[np.isfinite(seg)]
        assert fin.size == 0 or fin.max() - np.floor(fin.min() * 1e3) / 1e3 < SPAN
    assert messages.pack_links(r, "full").tolist() == [0, 24, 48, 62]


def _report_msg(mavmod, **overrides):
    fields = dict(round=1, rx=3, chunk=0, count=2, tx=[1, 2] + [0] * 22, range=[100, 200] + [0] * 22,
                  doppler=[0] * 24, snr=[0] * 24, quality=[0] * 24, range_base=0)
    fields.update(overrides)
    return mavmod.MAVLink_swarm_range_report_message(**fields)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"range_base": -(10**9) - 1}, r"SWARM_RANGE_REPORT\.range_base must be within \+-1000000000 mm; got -1000000001"),
        ({"range_base": 10**9, "range": [1, 0] + [0] * 22},
         r"SWARM_RANGE_REPORT\.range must give range_base \+ range within \+-1000000000 mm, or be 4294967295 "
         r"\(missing\); got range_base 1000000000 and \[1, 0\]"),
        ({"range": [10**9 + 1, 0] + [0] * 22}, r"SWARM_RANGE_REPORT\.range must give range_base \+ range"),
    ],
)
def test_a_base_or_a_range_out_of_range_is_a_protocol_error(mavmod, overrides, match):
    with pytest.raises(ProtocolError, match=match):
        codec.from_mavlink(_report_msg(mavmod, **overrides))
    payload = bytes(_report_msg(mavmod, **overrides).pack(mavmod.MAVLink(None))[10:-2])
    (err,) = codec.decode_payloads(codec.ID_RANGE_REPORT, [payload])
    assert isinstance(err, ProtocolError) and "\n" not in str(err)


def test_the_largest_negative_base_and_missing_links_decode(mavmod):
    rep = codec.from_mavlink(_report_msg(mavmod, range_base=-(10**9), range=[0, 2**32 - 1] + [0] * 22))
    assert rep.range_m[0] == -1e6 and np.isinf(rep.range_m[1])


# --------------------------------------------------------------------------- clock messages


def test_clock_truth_round_trips_to_the_picosecond(rng, mavmod, key):
    n = 40
    offsets = rng.normal(0.0, 1e-3, n)
    skews = rng.normal(0.0, 2e-6, n)
    chunks = messages.encode_clock_truth(12, offsets, skews, ids=np.arange(100, 100 + n))
    assert [len(c.ids) for c in chunks] == [17, 17, 6] and [c.chunk for c in chunks] == [0, 1, 2]
    for chunk in chunks:
        packet, *backs = _round_trip(chunk, mavmod, key)
        assert len(packet) <= 10 + 245 + 2 + 13
        for back in backs:
            assert isinstance(back, messages.ClockTruth) and np.array_equal(back.ids, chunk.ids)
            assert np.abs(back.offsets_s - chunk.offsets_s).max() <= 0.5e-12 + 1e-18
            np.testing.assert_allclose(back.skews, chunk.skews, rtol=1e-7, atol=0)
    assert codec.wire_dtype(codec.ID_CLOCK_TRUTH).itemsize == 245 <= dialect.MAX_PAYLOAD_LEN


def test_clock_estimate_round_trips_and_fits(rng, mavmod, key):
    n = 23
    est = messages.encode_clock_estimate(
        5, 2.5, rng.normal(0.0, 1e-6, n), np.full(n, 1.5e-10), rng.normal(0.0, 1e-6, n), np.full(n, 1e-10),
    )
    assert [len(c.ids) for c in est] == [10, 10, 3]
    est[0] = messages.ClockEstimate(**{**est[0].__dict__, "offset_std_s": np.r_[np.nan, est[0].offset_std_s[1:]]})
    for chunk in est:
        _, *backs = _round_trip(chunk, mavmod, key)
        for back in backs:
            assert isinstance(back, messages.ClockEstimate) and back.time_s == 2.5 and back.round == 5
            assert np.abs(back.offsets_s - chunk.offsets_s).max() <= 0.5e-12 + 1e-18
            np.testing.assert_allclose(back.offset_std_s, chunk.offset_std_s, rtol=1e-7, equal_nan=True)
            np.testing.assert_allclose(back.skews, chunk.skews, rtol=1e-7)
            np.testing.assert_allclose(back.skew_std, chunk.skew_std, rtol=1e-7)
    dt = codec.wire_dtype(codec.ID_CLOCK_ESTIMATE)
    per = 2 + 8 + 4 + 4 + 4
    fixed = dt.itemsize - per * messages.UAVS_PER_CLOCK_ESTIMATE
    assert dt.itemsize <= 255 < fixed + per * (messages.UAVS_PER_CLOCK_ESTIMATE + 1)
    tdt = codec.wire_dtype(codec.ID_CLOCK_TRUTH)
    tper = 2 + 8 + 4
    assert tdt.itemsize <= 255 < tdt.itemsize + tper


@pytest.mark.parametrize(
    ("cls", "fields", "match"),
    [
        (messages.ClockTruth, {"offsets_s": [2.0]}, r"ClockTruth\.offsets_s must hold finite clock offsets within \+-1 s"),
        (messages.ClockTruth, {"skews": [np.nan]}, r"ClockTruth\.skews must hold finite skews"),
        (messages.ClockTruth, {"ids": [1, 1], "offsets_s": [0.0, 0.0], "skews": [0.0, 0.0]}, r"ClockTruth\.ids must not repeat"),
    ],
)
def test_clock_messages_validate(cls, fields, match):
    ok = {"round": 0, "ids": [1], "offsets_s": [1e-6], "skews": [1e-7]}
    with pytest.raises(ProtocolError, match=match):
        cls(**{**ok, **fields})


def test_a_clock_offset_beyond_a_second_on_the_wire_is_rejected(mavmod):
    msg = mavmod.MAVLink_swarm_clock_truth_sim_only_message(
        round=1, chunk=0, count=1, ids=[4] + [0] * 16, offset=[10**12 + 1] + [0] * 16, skew=[0.0] * 17,
    )
    with pytest.raises(ProtocolError, match=r"SWARM_CLOCK_TRUTH_SIM_ONLY\.offset must be within \+-1000000000000 ps"):
        codec.from_mavlink(msg)


C_BODY = r"""
        if (msg.msgid == MAVLINK_MSG_ID_SWARM_RANGE_REPORT) {
            mavlink_swarm_range_report_t r;
            mavlink_msg_swarm_range_report_decode(&msg, &r);
            printf("R %u %u %u %d", r.rx, r.chunk, r.count, r.range_base);
            for (int k = 0; k < r.count; k++) printf(" %u:%u", r.tx[k], r.range[k]);
            printf("\n");
            mavlink_msg_swarm_range_report_encode(7, 3, &out, &r);
        } else if (msg.msgid == MAVLINK_MSG_ID_SWARM_RANGE_COMPACT_BASED) {
            mavlink_swarm_range_compact_based_t c;
            mavlink_msg_swarm_range_compact_based_decode(&msg, &c);
            printf("C %u %u %u %d", c.rx, c.chunk, c.count, c.range_base);
            for (int k = 0; k < c.count; k++) {
                const uint8_t *l = c.links + 5 * k;
                printf(" %u:%u", l[0] | (l[1] << 8), l[2] | (l[3] << 8));
            }
            printf("\n");
            mavlink_msg_swarm_range_compact_based_encode(7, 3, &out, &c);
        } else if (msg.msgid == MAVLINK_MSG_ID_SWARM_CLOCK_TRUTH_SIM_ONLY) {
            mavlink_swarm_clock_truth_sim_only_t c;
            mavlink_msg_swarm_clock_truth_sim_only_decode(&msg, &c);
            printf("T %u %u", c.chunk, c.count);
            for (int k = 0; k < c.count; k++) printf(" %u:%" PRId64, c.ids[k], c.offset[k]);
            printf("\n");
            mavlink_msg_swarm_clock_truth_sim_only_encode(7, 3, &out, &c);
        }
"""


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_the_c_library_reads_and_writes_range_bases_and_clock_truth(c_echo, rng, key):
    echo = c_echo(C_BODY)
    L = 30
    theta = rng.normal(0.0, 1e-6, L)
    pseudo = rng.uniform(0.0, 900.0, (L, L)) + C * (theta[:, None] - theta[None, :])
    reps = [r for r in messages.encode_round(2, pseudo, None, np.full((L, L), 9.0)) if r.rx in (0, 5)]
    reps.append(messages.encode_round(2, np.abs(pseudo))[1])  # ranges >= 0: base 0, the extension trimmed
    truth = messages.encode_clock_truth(2, theta, np.zeros(L))[:1]
    compact = [r for r in messages.encode_round(2, pseudo, None, None, message="compact") if r.rx == 3]
    lines, back = echo(framing.PacketEncoder(system_id=1, component_id=191, key=key).encode([*reps, *truth, *compact]))
    decoded = [ln.split() for ln in lines if ln[0] in "RT"]
    based = [ln.split() for ln in lines if ln[0] == "C"]
    assert len(decoded) == len(reps) + 1 and len(based) == len(compact) and len(back) == len(decoded) + len(based)
    for fields, rep in zip(based, compact, strict=True):  # the based compact report, in C
        base = messages.compact_base_mm(rep.range_m)
        assert int(fields[4]) == base != 0 and int(fields[3]) == len(rep.tx)
        codes = np.array([int(f.split(":")[1]) for f in fields[5:]])
        np.testing.assert_allclose(base / 1e3 + codes * STEP, rep.range_m, atol=STEP / 2 + 1e-6, rtol=0)
    for fields, rep in zip(decoded[: len(reps)], reps, strict=True):
        base = int(fields[4])
        fin = rep.range_m[np.isfinite(rep.range_m)]
        assert base == (int(np.floor(fin.min() * 1e3)) if fin.min() < 0 else 0)
        links = np.array([[int(v) for v in f.split(":")] for f in fields[5:]])
        assert links[:, 0].tolist() == rep.tx.tolist()
        np.testing.assert_allclose((base + links[:, 1]) / 1e3, rep.range_m, atol=5e-4 + 1e-9, rtol=0)
    assert [f.split(":")[1] for f in decoded[-1][3:]] == [str(round(t * 1e12)) for t in truth[0].offsets_s]
    # what the C library wrote, our decoder reads as the same messages (and the trimmed one as trimmed)
    ours = framing.PacketDecoder().feed_many(back)
    assert len(ours) == len(reps) + 1 + len(compact)
    for a, b in zip(ours[len(reps) + 1 :], compact, strict=True):
        assert np.array_equal(a.tx, b.tx) and np.abs(a.range_m - b.range_m).max() <= STEP / 2 + 1e-6
    for a, b in zip(ours[: len(reps)], reps, strict=True):
        assert np.array_equal(a.tx, b.tx) and np.abs(a.range_m - b.range_m).max() <= 5e-4 + 1e-9
    assert len(back[len(reps) - 1]) <= 10 + codec.report_payload_bytes("full", len(reps[-1].tx)) + 2  # no base sent
    assert np.abs(ours[len(reps)].offsets_s - truth[0].offsets_s).max() <= 0.5e-12 + 1e-18
