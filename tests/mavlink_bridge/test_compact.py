"""SWARM_RANGE_COMPACT: round trips, quantization bounds, codes, size, signing, assembly."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavlink_bridge import codec, framing, messages, signing
from mavlink_bridge.assembler import RoundAssembler
from mavlink_bridge.keystore import KeyStore
from swarmloc.errors import ProtocolError

PROPERTY = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
STEP = messages.COMPACT_RANGE_STEP_M
SPAN = messages.COMPACT_RANGE_SPAN_M
uav_ids = st.integers(0, messages.MAX_UAV_ID)
ranges = st.one_of(
    st.floats(-messages.MAX_RANGE_M, messages.MAX_RANGE_M), st.floats(0.0, 2000.0), st.floats(-1500.0, 1500.0),
    st.just(np.inf),
    st.sampled_from([0.0, STEP / 2, SPAN - 1e-6, SPAN, 65533 * STEP, messages.MAX_RANGE_M, -messages.MAX_RANGE_M]),
)


@st.composite
def compact_reports(draw: st.DrawFn) -> messages.CompactReport:
    n = draw(st.integers(1, messages.LINKS_PER_COMPACT))
    rx = draw(uav_ids)
    tx = draw(st.lists(uav_ids.filter(lambda t: t != rx), min_size=n, max_size=n, unique=True))
    range_m = np.array(draw(st.lists(ranges, min_size=n, max_size=n)))
    if messages.compact_base_mm(range_m) != 0:  # a based (pseudo-range) report holds 48 links
        n = min(n, messages.LINKS_PER_COMPACT_BASED)
        tx, range_m = tx[:n], range_m[:n]
    return messages.CompactReport(
        round=draw(st.integers(0, 2**32 - 1)), rx=rx, tx=np.array(tx),
        range_m=range_m,
        snr_db=np.array(draw(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=n, max_size=n))),
        chunk=draw(st.integers(0, 65535)),
    )


def _round_trips(msg, mavmod, key):
    """Decoded by pymavlink's parser + from_mavlink, and by our PacketDecoder."""
    packet = framing.PacketEncoder(system_id=7, component_id=3, key=key).encode([msg])[0]
    via_pymavlink = codec.from_mavlink(mavmod.MAVLink(None).parse_buffer(packet)[0])
    via_ours = framing.PacketDecoder(key=key).feed(packet)
    assert len(via_ours) == 1
    return via_pymavlink, via_ours[0]


@PROPERTY
@given(report=compact_reports())
def test_compact_round_trip_within_half_a_step(report, mavmod, key):
    for back in _round_trips(report, mavmod, key):
        assert isinstance(back, messages.CompactReport)
        assert (back.round, back.rx, back.chunk) == (report.round, report.rx, report.chunk)
        assert np.array_equal(back.tx, report.tx) and back.tx.dtype == np.uint16
        base_m = messages.compact_base_mm(report.range_m) / 1e3
        inside = np.isfinite(report.range_m) & (report.range_m - base_m < SPAN)
        # in the span above the message's base: within half a step; beyond it or missing: inf
        assert np.all(np.abs(back.range_m[inside] - report.range_m[inside]) <= STEP / 2 + 1e-6)
        assert np.all(np.isinf(back.range_m[~inside]))
        nan = np.isnan(report.snr_db)
        assert np.array_equal(np.isnan(back.snr_db), nan)
        big = ~nan & (np.abs(report.snr_db) >= 63.25)
        assert np.array_equal(back.snr_db[big], np.sign(report.snr_db[big]) * np.inf)
        assert np.all(np.abs(back.snr_db[~nan & ~big] - report.snr_db[~nan & ~big]) <= 0.25 + 1e-9)


def test_quantization_error_is_bounded_by_half_the_step_and_reaches_it():
    r = np.linspace(0.0, SPAN - 1e-6, 200_001)
    back = codec.decode_payloads(codec.ID_RANGE_COMPACT, [
        p for _, p in codec.pack_payloads([
            messages.CompactReport(round=0, rx=60000, tx=np.arange(len(chunk)), range_m=chunk, snr_db=np.zeros(len(chunk)))
            for chunk in np.array_split(r, -(-r.size // messages.LINKS_PER_COMPACT))
        ])
    ])
    err = np.abs(np.concatenate([b.range_m for b in back]) - r)
    assert err.max() <= STEP / 2 + 1e-9
    assert err.max() > 0.49 * STEP  # the bound is tight: the step really is 3 cm
    assert STEP / 2 < 0.5 / 10  # well below the ranging sigma (0.5 m), as the issue asks


def test_beyond_span_and_missing_have_their_own_codes():
    rep = messages.CompactReport(
        round=1, rx=0, tx=np.array([1, 2, 3, 4, 5]), range_m=np.array([0.0, 65533 * STEP, SPAN, 5000.0, np.inf]),
        snr_db=np.array([np.nan, 63.25, -70.0, 10.0, 0.0]),
    )
    rec = np.frombuffer(codec.pack_payloads([rep])[0][1], dtype=codec.wire_dtype(codec.ID_RANGE_COMPACT))
    links = rec["links"][0][: 5 * 5].copy().view(codec.COMPACT_LINK)
    assert links["range"].tolist() == [0, 65533, 65534, 65534, 65535]
    assert links["snr"].tolist() == [-128, 127, -127, 20, 0]
    back = codec.decode_payloads(codec.ID_RANGE_COMPACT, [codec.pack_payloads([rep])[0][1]])[0]
    assert back.range_m[1] == pytest.approx(65533 * STEP) and np.all(np.isinf(back.range_m[2:]))


def test_the_compact_message_fits_and_holds_the_most_links_that_fit(mavmod, key):
    dt = codec.wire_dtype(codec.ID_RANGE_COMPACT)
    per_link = codec.COMPACT_LINK.itemsize
    fixed = dt.itemsize - per_link * messages.LINKS_PER_COMPACT
    assert dt.itemsize <= 255 and mavmod.mavlink_map[codec.ID_RANGE_COMPACT].unpacker.size == dt.itemsize
    assert fixed + messages.LINKS_PER_COMPACT * per_link <= 255 < fixed + (messages.LINKS_PER_COMPACT + 1) * per_link
    n = messages.LINKS_PER_COMPACT
    full = messages.CompactReport(round=2**32 - 1, rx=65534, tx=np.arange(1, n + 1), range_m=np.full(n, 1000.0),
                                  snr_db=np.full(n, 20.0), chunk=65535)
    packet = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode([full])[0]
    assert len(packet) == 10 + dt.itemsize + 2 + 13 <= 280


@pytest.mark.parametrize("message", ["full", "compact"])
@pytest.mark.parametrize("n", [1, 2, 7, 24])
def test_report_payload_bytes_is_the_packet_size_bound(message, n, rng, key):
    range_m = rng.uniform(1.0, 900.0, n)
    tx = np.arange(1, n + 1)
    if message == "full":
        rep = messages.RangeReport(round=3, rx=0, tx=tx, range_m=range_m, doppler_hz=np.ones(n),
                                   snr_db=np.full(n, 20.0), quality=np.full(n, 7))
    else:
        rep = messages.CompactReport(round=3, rx=0, tx=tx, range_m=range_m, snr_db=np.full(n, 20.0))
    packet = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode([rep])[0]
    # nonzero last bytes: nothing but the unused slots is trimmed, so the bound is exact
    assert len(packet) == 10 + codec.report_payload_bytes(message, n) + 2 + 13
    with pytest.raises(ProtocolError, match="report_payload_bytes"):
        codec.report_payload_bytes(message, 0)


@settings(PROPERTY, max_examples=40)
@given(reps=st.lists(compact_reports(), min_size=1, max_size=4), signed=st.booleans())
def test_compact_packets_are_byte_identical_to_pymavlink(reps, signed, mavmod, key):
    enc = framing.PacketEncoder(system_id=9, component_id=4, key=key if signed else None, clock=lambda: 1.8e9)
    mav = mavmod.MAVLink(None, srcSystem=9, srcComponent=4)
    if signed:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = signing.signing_timestamp(1.8e9)
    ours = enc.encode(reps)
    for i, msg in enumerate(reps):
        mav.seq = i
        assert ours[i] == bytes(codec.to_mavlink(msg, mav).pack(mav))


def _compact_msg(mavmod, links, **overrides):
    packed = np.zeros(messages.LINKS_PER_COMPACT, dtype=codec.COMPACT_LINK)
    for k, (tx, code) in enumerate(links):
        packed[k] = (tx, code, 0)
    fields = dict(round=1, rx=3, chunk=0, count=len(links), links=list(packed.view(np.uint8)))
    fields.update(overrides)
    return mavmod.MAVLink_swarm_range_compact_message(**fields)


@pytest.mark.parametrize(
    ("links", "overrides", "match"),
    [
        ([(1, 100), (2, 200)], {"count": 0}, r"SWARM_RANGE_COMPACT\.count must be in \[1, 49\]; got 0"),
        ([(1, 100), (2, 200)], {"count": 50}, r"SWARM_RANGE_COMPACT\.count must be in \[1, 49\]; got 50"),
        ([(1, 100), (2, 200)], {"rx": 65535}, r"SWARM_RANGE_COMPACT\.rx must be a UAV id"),
        ([(1, 100), (65535, 200)], {}, r"SWARM_RANGE_COMPACT\.tx must hold UAV ids in \[0, 65534\]"),
        ([(1, 100), (3, 200)], {}, r"SWARM_RANGE_COMPACT\.tx must not contain rx=3"),
        ([(2, 100), (2, 200)], {}, r"SWARM_RANGE_COMPACT\.tx must not repeat an id"),
    ],
)
def test_bad_compact_reports_are_rejected_naming_the_field(mavmod, links, overrides, match):
    with pytest.raises(ProtocolError, match=match):
        codec.from_mavlink(_compact_msg(mavmod, links, **overrides))


def test_a_valid_compact_report_ignores_junk_beyond_count(mavmod):
    rep = codec.from_mavlink(_compact_msg(mavmod, [(1, 100), (2, 200), (2, 300)], count=2))
    assert rep.tx.tolist() == [1, 2] and np.allclose(rep.range_m, [3.0, 6.0])


def test_the_constructor_validates():
    ok = dict(round=0, rx=1, tx=np.array([2]), range_m=np.array([3.0]), snr_db=np.array([0.0]))
    messages.CompactReport(**ok)
    for change, match in (
        ({"tx": np.arange(2, 52), "range_m": np.ones(50), "snr_db": np.ones(50)}, r"CompactReport\.tx must be a 1-D array of 1\.\.49"),
        ({"tx": np.array([1])}, r"CompactReport\.tx must not contain rx=1"),
        ({"range_m": np.array([np.nan])}, r"CompactReport\.range_m must hold \(pseudo-\)ranges"),
        ({"range_m": np.array([-1.1e6])}, r"CompactReport\.range_m must hold \(pseudo-\)ranges"),
        ({"snr_db": np.zeros(2)}, r"CompactReport\.snr_db must have shape \(1,\)"),
    ):
        with pytest.raises(ProtocolError, match=match):
            messages.CompactReport(**{**ok, **change})
    with pytest.raises(ProtocolError, match="encode_round: message must be one of full, compact; got 'tiny'"):
        messages.encode_round(0, np.zeros((3, 3)), message="tiny")


def test_compact_reports_are_signed_by_their_receivers_key(rng):
    L = 8
    store = KeyStore.generate(range(L))
    reps = messages.encode_round(1, rng.uniform(1.0, 900.0, (L, L)), message="compact")
    packets = framing.PacketEncoder(system_id=1, component_id=191, keys=store.swarm_rings()[0]).encode(reps)
    station = framing.PacketDecoder(keys=store.station_rings()[1])
    assert len(station.feed_many(packets)) == L
    # UAV 5's key signing UAV 2's report: rejected and attributed to UAV 5
    ring = store.swarm_rings()[0]
    forged_ring = dataclasses.replace(ring, reports={**ring.reports, 2: store.uav_key(5)})
    forged = framing.PacketEncoder(system_id=1, component_id=191, keys=forged_ring).encode(
        messages.encode_round(2, rng.uniform(1.0, 900.0, (L, L)), message="compact"))
    assert len(station.feed_many(forged)) == L - 1
    assert station.stats.wrong_uav_key == 1 and station.stats.wrong_key_signers == {5: 1}


def test_compact_and_full_reports_merge_into_one_round_counted_by_round_end(rng):
    L = 30
    ranges = rng.uniform(1.0, 1500.0, (L, L))
    ranges[rng.random((L, L)) < 0.2] = np.inf
    snr = rng.normal(20.0, 5.0, (L, L))
    doppler = rng.normal(0.0, 100.0, (L, L))
    first, second = ranges.copy(), ranges.copy()
    first[L // 2 :] = np.inf  # receivers 0 .. 14 report in full, the others compactly
    second[: L // 2] = np.inf
    reps = [*messages.encode_round(4, first, doppler, snr), *messages.encode_round(4, second, doppler, snr, message="compact")]
    end = messages.round_end(4, L, reps, sim_time_s=2.0)
    assert end.reports_sent == len(reps) and end.links_sent == int((np.isfinite(ranges) & ~np.eye(L, dtype=bool)).sum())
    asm = RoundAssembler(timeout_s=1.0)
    order = rng.permutation(len(reps))
    out = []
    for i in order:
        out += asm.add(reps[i], 0.0)
        out += asm.add(reps[i], 0.0)  # a copy of every report: counted, not merged twice
    assert out == []
    (rnd,) = asm.add(end, 0.0)
    assert rnd.complete and rnd.reports_received == len(reps) and rnd.links_received == end.links_sent
    assert rnd.duplicates == len(reps)
    want = ranges.copy()
    np.fill_diagonal(want, 0.0)
    assert np.array_equal(np.isinf(rnd.ranges), np.isinf(want))
    fin = np.isfinite(want)
    assert np.abs(rnd.ranges[fin] - want[fin]).max() <= STEP / 2 + 1e-9
    assert np.allclose(rnd.ranges[: L // 2][fin[: L // 2]], want[: L // 2][fin[: L // 2]], atol=5e-4)
    # Doppler travels in the full reports only
    assert np.all(np.isnan(rnd.doppler_hz[L // 2 :])) and np.isfinite(rnd.doppler_hz[0, 1:]).any()


def test_a_lost_compact_report_leaves_the_round_incomplete(rng):
    L = 12
    reps = messages.encode_round(7, rng.uniform(1.0, 900.0, (L, L)), message="compact")
    end = messages.round_end(7, L, reps)
    asm = RoundAssembler(timeout_s=1.0)
    for r in reps[1:]:
        assert asm.add(r, 0.0) == []
    assert asm.add(end, 0.0) == []
    (rnd,) = asm.poll(5.0)
    assert not rnd.complete and rnd.reports_lost == 1 and np.all(np.isinf(rnd.ranges[0, 1:]))


C_BODY = r"""
        /* SWARM_RANGE_COMPACT: links are tx u16, range u16, snr i8, little-endian */
        if (msg.msgid == MAVLINK_MSG_ID_SWARM_RANGE_COMPACT) {
            mavlink_swarm_range_compact_t c;
            mavlink_msg_swarm_range_compact_decode(&msg, &c);
            printf("R %u %u %u %u", c.round, c.rx, c.chunk, c.count);
            for (int k = 0; k < c.count; k++) {
                const uint8_t *l = c.links + 5 * k;
                printf(" %u:%u:%d", l[0] | (l[1] << 8), l[2] | (l[3] << 8), (int8_t)l[4]);
            }
            printf("\n");
            mavlink_msg_swarm_range_compact_encode(7, 3, &out, &c);
        }
"""


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_the_c_library_mavgen_makes_from_our_xml_reads_and_writes_compact_reports(c_echo, rng, key):
    echo = c_echo(C_BODY)
    L = 60
    ranges = rng.uniform(0.0, 1900.0, (L, L))
    ranges[rng.random((L, L)) < 0.3] = np.inf
    snr = rng.normal(20.0, 8.0, (L, L))
    reps = [r for r in messages.encode_round(9, ranges, None, snr, message="compact") if r.rx in (0, 1, 7)]
    # missing, the span's last code, an ordinary range; SNR unknown, saturated, ordinary
    reps.append(messages.CompactReport(round=9, rx=3, tx=np.array([4, 5, 6]), range_m=np.array([np.inf, 65533 * STEP, 12.34]),
                                       snr_db=np.array([np.nan, 70.0, -3.0])))
    lines, back = echo(framing.PacketEncoder(system_id=1, component_id=191, key=key).encode(reps))
    decoded = [ln.split() for ln in lines if ln.startswith("R ")]
    assert len(decoded) == len(back) == len(reps)
    for fields, rep in zip(decoded, reps, strict=True):
        assert [int(x) for x in fields[1:5]] == [rep.round, rep.rx, rep.chunk, len(rep.tx)]
        links = np.array([[int(v) for v in f.split(":")] for f in fields[5:]])
        assert links[:, 0].tolist() == rep.tx.tolist()
        want = np.where(np.isinf(rep.range_m), 65535, np.rint(np.where(np.isfinite(rep.range_m), rep.range_m, 0) / STEP))
        assert links[:, 1].tolist() == want.astype(int).tolist()
        snr_code = np.where(np.isnan(rep.snr_db), -128, np.clip(np.rint(np.nan_to_num(rep.snr_db) * 2), -127, 127))
        assert links[:, 2].tolist() == snr_code.astype(int).tolist()
    # what the C library wrote, our decoder reads as the same messages
    ours = framing.PacketDecoder().feed_many(back)
    assert len(ours) == len(reps)
    for a, b in zip(ours, reps, strict=True):
        assert (a.round, a.rx, a.chunk) == (b.round, b.rx, b.chunk) and np.array_equal(a.tx, b.tx)
        inside = np.isfinite(b.range_m)
        assert np.all(np.abs(a.range_m[inside] - b.range_m[inside]) <= STEP / 2 + 1e-9)
        assert np.all(np.isinf(a.range_m[~inside]))
    assert decoded[-1][5:] == ["4:65535:-128", "5:65533:127", "6:411:-6"]  # the special codes, in C
