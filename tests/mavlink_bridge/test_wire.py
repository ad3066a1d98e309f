"""The packet layout constants and header parsing agree with what the framer writes."""

from __future__ import annotations

from mavlink_bridge import codec, framing, messages, wire


def test_header_of_our_packets_signed_and_unsigned(key):
    end = messages.RoundEnd(round=7, num_uavs=12, reports_sent=3, links_sent=40, truth_sent=2, sim_time_s=1.5)
    for k, signed in ((key, True), (None, False)):
        (packet,) = framing.PacketEncoder(system_id=9, component_id=4, key=k).encode([end])
        h = wire.parse_header(packet)
        assert (h.version, h.signed, h.system_id, h.component_id, h.msgid) == (2, signed, 9, 4, codec.ID_ROUND_END)
        assert h.length == len(packet) == wire.packet_length(packet[:3])
        (back,) = codec.decode_payloads(codec.ID_ROUND_END, [h.payload(packet)])
        assert back.round == 7 and back.sim_time_s == 1.5


def test_what_cannot_start_a_packet_is_none():
    assert wire.parse_header(b"") is None
    assert wire.parse_header(b"\x00" * 20) is None
    assert wire.parse_header(b"\xfd\x05\x02" + bytes(20)) is None  # unknown incompat flag
    assert wire.parse_header(b"\xfd\x05\x00") is None  # too short for a header
    assert wire.packet_length(b"\xfd\x05\x02") is None
    assert wire.packet_length(b"\xfe\x05") is None
    assert wire.packet_length(b"\xfe\x05\x00") == 6 + 5 + 2
    assert wire.MAX_PACKET == 10 + 255 + 2 + 13
