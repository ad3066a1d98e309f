"""SWARM_RANGE_COMPACT_CLOCKED: compact reports of residuals after the clocks' predicted term (issue 15)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from mavlink_bridge import codec, framing, messages
from swarmloc.errors import ProtocolError

STEP, SPAN = messages.COMPACT_RANGE_STEP_M, messages.COMPACT_RANGE_SPAN_M


def _residuals(rng, L=60):
    r = rng.uniform(5.0, 450.0, (L, L))
    r[rng.random((L, L)) < 0.5] = np.inf
    np.fill_diagonal(r, 0.0)
    return r


def test_clocked_reports_round_trip_through_ours_and_pymavlink(rng, mavmod, key):
    r = _residuals(rng)
    reps = messages.encode_round(9, r, None, np.full(r.shape, 12.0), message="compact", clock_age=3)
    assert all(rep.clock_age == 3 for rep in reps)
    assert max(len(rep.tx) for rep in reps) <= messages.LINKS_PER_COMPACT_CLOCKED  # 48 a message, from 0: no split
    packets = framing.PacketEncoder(system_id=1, component_id=191, key=key).encode(reps)
    assert max(len(p) for p in packets) <= 10 + 251 + 2 + 13
    ours = framing.PacketDecoder(key=key).feed_many(packets)
    parser = mavmod.MAVLink(None)
    theirs = [codec.from_mavlink(m) for p in packets for m in parser.parse_buffer(p) or []]
    assert {m.get_msgId() for p in packets for m in mavmod.MAVLink(None).parse_buffer(p)} == {codec.ID_RANGE_COMPACT_CLOCKED}
    for back in (ours, theirs):
        assert len(back) == len(reps)
        for a, b in zip(back, reps, strict=True):
            assert a.clock_age == 3 and a.rx == b.rx and np.array_equal(a.tx, b.tx)
            assert np.abs(a.range_m - b.range_m).max() <= STEP / 2 + 1e-9
    # assembled: the ages per link, for the station to add back its prediction
    asm = messages.assemble(ours, r.shape[0])[0]
    from mavlink_bridge.assembler import _clock_ages

    age = _clock_ages(ours, r.shape[0])
    assert age is not None and np.array_equal(age > 0, np.isfinite(asm) & ~np.eye(r.shape[0], dtype=bool))


def _pairs(rng, L=40):
    """Residuals measured both ways, each pair sent one way with its reverse as a pair link."""
    r = _residuals(rng, L)
    r = np.where(np.isfinite(r) & np.isfinite(r.T), r, np.inf)
    upper = np.triu(np.isfinite(r), 1)
    back = np.full(r.shape, np.nan)
    diff = rng.uniform(-6.3, 6.3, r.shape)
    r.T[upper] = r[upper] + diff[upper]  # the reverse: within what a pair link carries
    back[upper] = diff[upper]
    sent = np.where(upper | np.eye(L, dtype=bool), r, np.inf)
    return r, sent, back


def test_pair_links_carry_the_reverse_in_the_snr_byte(rng, mavmod, key):
    full, sent, back = _pairs(rng)
    reps = messages.encode_round(9, sent, None, np.full(sent.shape, 12.0), message="compact", clock_age=2, back_m=back)
    for rep in reps:  # the pair links first
        has = ~np.isnan(rep.back_m)
        assert has.any() and not np.any(has[1:] & ~has[:-1])
    packets = framing.PacketEncoder(system_id=1, component_id=191, key=key).encode(reps)
    parser = mavmod.MAVLink(None)
    theirs = [codec.from_mavlink(m) for p in packets for m in parser.parse_buffer(p) or []]
    ours = framing.PacketDecoder(key=key).feed_many(packets)
    for back_msgs in (ours, theirs):
        L = sent.shape[0]
        ranges = messages.assemble(back_msgs, L)[0]
        fin = np.isfinite(full) & ~np.eye(L, dtype=bool)
        assert np.array_equal(np.isfinite(ranges) & ~np.eye(L, dtype=bool), fin)  # both directions arrived
        # the direct link to 1.5 cm, its reverse to 1.5 cm + 2.5 cm (the back's 5 cm step)
        assert np.abs(ranges[fin] - full[fin]).max() <= messages.COMPACT_RANGE_STEP_M / 2 + messages.PAIR_BACK_STEP_M / 2 + 1e-9
        assert all(np.isnan(m.snr_db[~np.isnan(m.back_m)]).all() for m in back_msgs if m.back_m is not None)
    with pytest.raises(ProtocolError, match="back_m"):
        messages.CompactReport(round=1, rx=0, tx=np.array([1, 2]), range_m=np.array([5.0, 6.0]), snr_db=np.zeros(2),
                               clock_age=1, back_m=np.array([np.nan, 1.0]))  # a pair link after a single one
    with pytest.raises(ProtocolError, match="back_m"):
        messages.CompactReport(round=1, rx=0, tx=np.array([1]), range_m=np.array([5.0]), snr_db=np.zeros(1),
                               clock_age=1, back_m=np.array([7.0]))  # beyond the int8's 6.35 m
    with pytest.raises(ProtocolError, match="back_m"):
        messages.encode_round(1, sent, message="compact", back_m=back)  # pair links need clock_age


def test_without_clock_age_the_compact_packets_are_unchanged(rng, key):
    r = _residuals(rng)
    plain = framing.PacketEncoder(system_id=1, component_id=191, key=key, clock=lambda: 1.0)
    again = framing.PacketEncoder(system_id=1, component_id=191, key=key, clock=lambda: 1.0)
    reps = messages.encode_round(9, r, message="compact")
    assert all(rep.clock_age == 0 for rep in reps)
    a = plain.encode(reps)
    b = again.encode(messages.encode_round(9, r, message="compact", clock_age=0))
    assert a == b
    assert {p[7] | p[8] << 8 | p[9] << 16 for p in a} == {codec.ID_RANGE_COMPACT}


@pytest.mark.parametrize(("value", "match"), [(-0.5, "residual"), (SPAN + 1.0, "residual")])
def test_a_residual_outside_the_span_is_one_protocol_error(value, match):
    r = np.full((3, 3), np.inf)
    r[0, 1] = value
    with pytest.raises(ProtocolError, match=match):
        messages.encode_round(1, r, message="compact", clock_age=1)
    with pytest.raises(ProtocolError, match="clock_age"):
        messages.CompactReport(round=1, rx=0, tx=np.array([1]), range_m=np.array([value]), snr_db=np.array([0.0]),
                               clock_age=1)


@pytest.mark.parametrize("age", [-1, 256])
def test_clock_age_out_of_range_is_one_protocol_error(age):
    with pytest.raises(ProtocolError, match="clock_age"):
        messages.encode_round(1, np.zeros((3, 3)), message="compact", clock_age=age)
    with pytest.raises(ProtocolError, match="clock_age"):
        messages.encode_round(1, np.zeros((3, 3)), message="full", clock_age=1)


def test_a_clock_age_of_zero_on_the_wire_is_rejected_and_counted(rng, mavmod):
    reps = messages.encode_round(4, _residuals(rng, 8), message="compact", clock_age=2)
    rec = np.frombuffer(codec.pack_payloads(reps[:1])[0][1], dtype=codec.wire_dtype(codec.ID_RANGE_COMPACT_CLOCKED)).copy()
    rec["clock_age"] = 0
    (err,) = codec.decode_payloads(codec.ID_RANGE_COMPACT_CLOCKED, [rec.tobytes()])
    assert isinstance(err, ProtocolError)
    assert str(err).startswith("SWARM_RANGE_COMPACT_CLOCKED.clock_age must be an int in [1, 255] (the clock estimate's age); got 0")
    # on a real stream: that packet is counted invalid and the rest of the stream decodes
    mav = mavmod.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = codec.to_mavlink(reps[0], mav)
    msg.clock_age = 0
    bad = msg.pack(mav)
    rest = framing.PacketEncoder(system_id=1, component_id=191).encode(reps[1:])
    dec = framing.PacketDecoder()
    good = dec.feed_many([bad, *rest])
    assert dec.stats.invalid == 1 and len(good) == len(reps) - 1


C_BODY = r"""
        if (msg.msgid == MAVLINK_MSG_ID_SWARM_RANGE_COMPACT_CLOCKED) {
            mavlink_swarm_range_compact_clocked_t c;
            mavlink_msg_swarm_range_compact_clocked_decode(&msg, &c);
            printf("K %u %u %u %u %u", c.rx, c.chunk, c.count, c.clock_age, c.pairs);
            for (int k = 0; k < c.count; k++) {
                const uint8_t *l = c.links + 5 * k;
                printf(" %u:%u:%d", l[0] | (l[1] << 8), l[2] | (l[3] << 8), (int)(int8_t)l[4]);
            }
            printf("\n");
            mavlink_msg_swarm_range_compact_clocked_encode(7, 3, &out, &c);
        }
"""


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_the_c_library_reads_and_writes_clocked_reports(c_echo, rng, key):
    echo = c_echo(C_BODY)
    _, sent, back = _pairs(rng)
    reps = messages.encode_round(5, sent, message="compact", clock_age=7, back_m=back)[:4]
    lines, back = echo(framing.PacketEncoder(system_id=1, component_id=191, key=key).encode(reps))
    fields = [ln.split() for ln in lines if ln.startswith("K ")]
    assert len(fields) == len(back) == len(reps)
    for f, rep in zip(fields, reps, strict=True):
        pairs = int(np.count_nonzero(~np.isnan(rep.back_m)))
        assert (int(f[1]), int(f[2]), int(f[3]), int(f[4]), int(f[5])) == (rep.rx, rep.chunk, len(rep.tx), 7, pairs)
        links = np.array([[int(v) for v in x.split(":")] for x in f[6:]])
        assert links[:, 0].tolist() == rep.tx.tolist()
        np.testing.assert_allclose(links[:, 1] * STEP, rep.range_m, atol=STEP / 2 + 1e-9, rtol=0)
        np.testing.assert_allclose(links[:pairs, 2] * messages.PAIR_BACK_STEP_M, rep.back_m[:pairs],
                                   atol=messages.PAIR_BACK_STEP_M / 2 + 1e-9, rtol=0)
    ours = framing.PacketDecoder().feed_many(back)
    for a, b in zip(ours, reps, strict=True):
        assert a.clock_age == 7 and np.array_equal(a.tx, b.tx)
        assert np.abs(a.range_m - b.range_m).max() <= STEP / 2 + 1e-9
        assert np.array_equal(np.isnan(a.back_m), np.isnan(b.back_m))
