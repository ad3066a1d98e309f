"""SWARM_NAV_ESTIMATE (the uplink): quantization, both decode paths, bytes identical to pymavlink."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavlink_bridge import codec, framing, messages, signing
from swarmloc.errors import ProtocolError

PROPERTY = settings(max_examples=100, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def navs(draw: st.DrawFn) -> messages.NavEstimate:
    n = draw(st.integers(1, messages.UAVS_PER_NAV))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 3, 3)) * draw(st.sampled_from([0.01, 0.3, 5.0]))
    cov = a @ a.transpose(0, 2, 1)
    pos = rng.uniform(-2e6, 2e6, size=(n, 3))
    vel = rng.normal(size=(n, 3)) * 20
    if draw(st.booleans()):
        pos[0] = np.nan
        cov[0] = np.nan
        vel[0] = np.nan
    return messages.NavEstimate(
        round=draw(st.integers(0, 2**32 - 1)), time_s=draw(st.floats(0.0, 1.8e13)),
        ids=np.array(draw(st.lists(st.integers(0, messages.MAX_UAV_ID), min_size=n, max_size=n, unique=True))),
        positions=pos, velocities=vel, position_cov=cov, velocity_std=rng.uniform(0, 3, n),
        status=rng.integers(0, 4, n), epoch=draw(st.integers(0, 255)), chunk=draw(st.integers(0, 65535)),
    )


def _both_paths(msg, mavmod, key):
    packet = framing.PacketEncoder(system_id=255, component_id=190, key=key).encode([msg])[0]
    via_pymavlink = codec.from_mavlink(mavmod.MAVLink(None).parse_buffer(packet)[0])
    via_ours = framing.PacketDecoder(key=key).feed(packet)
    assert len(via_ours) == 1
    return via_pymavlink, via_ours[0]


@PROPERTY
@given(nav=navs())
def test_nav_round_trip_within_quantization(nav, mavmod, key):
    std = np.sqrt(np.diagonal(nav.position_cov, axis1=1, axis2=2))
    for back in _both_paths(nav, mavmod, key):
        assert isinstance(back, messages.NavEstimate)
        assert (back.round, back.chunk, back.epoch) == (nav.round, nav.chunk, nav.epoch)
        assert back.time_s == pytest.approx(nav.time_s, abs=5e-7, rel=1e-15)
        assert np.array_equal(back.ids, nav.ids) and np.array_equal(back.status, nav.status)
        assert np.array_equal(np.isnan(back.positions), np.isnan(nav.positions))
        np.testing.assert_allclose(back.positions, nav.positions, atol=5e-4 + 1e-9, rtol=0)
        np.testing.assert_allclose(back.velocities, nav.velocities, atol=5e-3 + 1e-9, rtol=0)
        bstd = np.sqrt(np.diagonal(back.position_cov, axis1=1, axis2=2))
        small = std < 65.0
        # standard deviations are rounded up (never claim more certainty), by < 1 mm
        assert np.all(bstd[small] >= std[small] - 1e-12) and np.all(bstd[small] - std[small] < 1e-3 + 1e-12)
        assert np.all(np.isnan(bstd[~small]))
        corr = nav.position_cov[:, [0, 0, 1], [1, 2, 2]] / (std[:, [0, 0, 1]] * std[:, [1, 2, 2]])
        bcorr = back.position_cov[:, [0, 0, 1], [1, 2, 2]] / (bstd[:, [0, 0, 1]] * bstd[:, [1, 2, 2]])
        ok = np.isfinite(corr) & np.isfinite(bcorr)
        assert np.all(np.abs(bcorr[ok] - corr[ok]) <= 0.5 / 127 + 1e-9)
        np.testing.assert_allclose(back.velocity_std, np.ceil(nav.velocity_std * 1e3) / 1e3, atol=1e-12)


@PROPERTY
@given(msgs=st.lists(navs(), min_size=1, max_size=6), signed=st.booleans())
def test_nav_packets_are_byte_identical_to_pymavlink(msgs, signed, mavmod, key):
    enc = framing.PacketEncoder(system_id=255, component_id=190, key=key if signed else None, clock=lambda: 1.8e9)
    mav = mavmod.MAVLink(None, srcSystem=255, srcComponent=190)
    if signed:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = signing.signing_timestamp(1.8e9)
    ours = enc.encode(msgs)
    for i, msg in enumerate(msgs):
        mav.seq = i
        assert ours[i] == bytes(codec.to_mavlink(msg, mav).pack(mav))


def test_uavs_per_nav_is_the_most_that_fits_and_the_packet_fits():
    dt = codec.wire_dtype(codec.ID_NAV)
    per_uav = 2 + 12 + 6 + 6 + 3 + 2 + 1
    fixed = dt.itemsize - per_uav * messages.UAVS_PER_NAV
    assert dt.itemsize <= 249  # signed packet <= 274 bytes, as the XML promises
    assert fixed + messages.UAVS_PER_NAV * per_uav <= 249 < fixed + (messages.UAVS_PER_NAV + 1) * per_uav


def test_encode_nav_chunks_many_uavs_beyond_255_system_ids(key):
    n = 1000
    msgs = messages.encode_nav(
        3, 1.5, np.zeros((n, 3)), np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)), np.ones(n),
        np.zeros(n, dtype=int), ids=np.arange(n) + 300,
    )
    assert len(msgs) == -(-n // messages.UAVS_PER_NAV)
    back = framing.PacketDecoder(key=key).feed_many(framing.PacketEncoder(system_id=255, component_id=190, key=key).encode(msgs))
    ids = np.concatenate([m.ids for m in back])
    assert np.array_equal(ids, np.arange(n) + 300)


def test_nav_decoder_rejects_bad_status_naming_the_field(mavmod, key):
    nav = messages.encode_nav(0, 0.0, np.zeros((2, 3)), np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)),
                              np.ones(2), np.zeros(2, dtype=int))[0]
    msg = codec.to_mavlink(nav, mavmod.MAVLink(None))
    msg.status[1] = 9
    with pytest.raises(ProtocolError, match=r"SWARM_NAV_ESTIMATE\.status"):
        codec.from_mavlink(msg)
    with pytest.raises(ProtocolError, match=r"NavEstimate\.status"):
        messages.NavEstimate(round=0, time_s=0.0, ids=np.arange(1), positions=np.zeros((1, 3)),
                             velocities=np.zeros((1, 3)), position_cov=np.zeros((1, 3, 3)),
                             velocity_std=np.zeros(1), status=np.array([4]))
