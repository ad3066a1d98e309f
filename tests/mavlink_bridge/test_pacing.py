"""The link rate: the token bucket on a fake clock, and the endpoint's paced sends over real UDP."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavlink_bridge import messages
from mavlink_bridge.endpoint import MavlinkEndpoint
from mavlink_bridge.framing import PacketEncoder
from mavlink_bridge.pacing import LEAD_S, LinkPacer
from swarmloc.errors import ConfigError


class FakeClock:
    """Monotonic seconds that move only when someone sleeps."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t
        self.slept = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        assert dt >= 0
        self.t += dt
        self.slept += dt


def _round(rng: np.random.Generator, L: int = 30, message: str = "full") -> list[messages.Message]:
    """A seeded round's link messages: the reports and the round end (no truth)."""
    ranges = rng.uniform(1.0, 1500.0, (L, L))
    ranges[rng.random((L, L)) < 0.2] = np.inf
    reports = messages.encode_round(
        0, ranges, rng.normal(0, 300, (L, L)), rng.normal(20, 3, (L, L)), message=message
    )
    truth = messages.encode_truth(0, rng.normal(0, 100, (L, 3)), np.zeros((L, 3)), 1.0)
    return [*reports, messages.round_end(0, L, reports, truth, sim_time_s=1.0)]


@pytest.fixture
def pair(key):
    """A station (udpin) and a relay (udpout) endpoint on loopback; the relay's pacer on a fake clock."""
    clock = FakeClock()
    station = MavlinkEndpoint("udpin:127.0.0.1:0", key=key, system_id=255)
    port = station.local_address[1]

    def relay(rate_bps: float, *, overhead: int = 0, mtu: int = 1472) -> MavlinkEndpoint:
        pacer = LinkPacer(rate_bps, overhead_bytes=overhead, clock=clock, sleep=clock.sleep)
        return MavlinkEndpoint(f"udpout:127.0.0.1:{port}", key=key, system_id=1, pacer=pacer, mtu_bytes=mtu)

    yield station, relay, clock
    station.close()


def _receive_all(station: MavlinkEndpoint, n: int) -> list[messages.Message]:
    got: list[messages.Message] = []
    for _ in range(200):
        got += station.recv_many(0.05)
        if len(got) >= n:
            break
    return got


@pytest.mark.parametrize("rate_bps, overhead, message", [(1e6, 0, "full"), (250e3, 28, "full"), (1e6, 0, "compact")])
def test_a_seeded_round_takes_the_airtime_its_bytes_need(pair, rng, key, rate_bps, overhead, message):
    station, relay, clock = pair
    msgs = _round(rng, message=message)
    wire = PacketEncoder(system_id=1, component_id=1, key=key).encode(msgs)  # the same frames, signed: lengths as sent
    with relay(rate_bps, overhead=overhead) as ep:
        t0 = clock()
        report = ep.send_paced(msgs)
    assert report.packets == len(msgs) == len(wire)
    assert report.bytes == sum(len(p) for p in wire)  # whole frames: header, payload, CRC, signature
    assert all(len(p) == 10 + p[1] + 2 + 13 for p in wire)
    airtime = (report.bytes + overhead * report.datagrams) * 8 / rate_bps
    assert report.airtime_s == pytest.approx(airtime, rel=1e-12)
    # the link was idle: the round is off it exactly one airtime after it started
    assert report.link_start == t0
    assert report.link_end - report.link_start == pytest.approx(airtime, rel=1e-9)
    # the sender slept until it was at most one bucket depth ahead of the link
    assert clock() == pytest.approx(report.link_end - LEAD_S, abs=1e-9)
    assert clock.slept == pytest.approx(airtime - LEAD_S, abs=1e-9)
    # datagrams of at most the MTU, and the station counts the same bytes for the round
    # packets coalesced: every datagram but the last is more than MTU − one frame full
    assert math.ceil(report.bytes / 1472) <= report.datagrams <= math.ceil(report.bytes / (1472 - 280)) + 1
    got = _receive_all(station, len(msgs))
    assert len(got) == len(msgs)
    assert station.take_round_bytes(0) == (report.bytes, report.datagrams)
    assert station.take_round_bytes(0) == (0, 0)  # taken once


def test_a_busy_link_delays_the_next_batch_by_the_backlog(pair, rng):
    _, relay, _ = pair
    msgs = _round(rng)
    with relay(2e6) as ep:
        first = ep.send_paced(msgs)
        second = ep.send_paced(msgs)
    assert second.link_start == pytest.approx(first.link_end, abs=1e-12)
    assert second.link_end - first.link_start == pytest.approx(first.airtime_s + second.airtime_s, rel=1e-9)


@pytest.mark.parametrize("mtu", [280, 600, 1472])
def test_a_deadline_cuts_what_does_not_fit_and_nothing_else(pair, rng, mtu):
    station, relay, clock = pair
    msgs = _round(rng)
    rate = 1e6
    with relay(rate, mtu=mtu) as ep:
        whole = ep.pacer.airtime_s(sum(len(p) for p in ep.encoder.encode(msgs)))
        budget = 0.4 * whole
        report = ep.send_paced(msgs, deadline=clock() + budget)
    assert 0 < report.packets < len(msgs)
    assert report.packets + report.cut_packets == len(msgs)
    assert report.bytes * 8 / rate <= budget + 1e-12  # what was sent fits the budget
    assert report.link_end <= report.link_start + budget + 1e-12
    # the first cut datagram would not have fitted: at most one datagram of budget was left
    assert (report.bytes + mtu) * 8 / rate > budget
    got = _receive_all(station, report.packets)
    assert len(got) == report.packets
    assert not any(isinstance(m, messages.RoundEnd) for m in got)  # the round end was cut: incomplete
    assert station.take_round_bytes(0)[0] == report.bytes


def test_unpaced_sends_leave_the_link_alone(pair, rng):
    _, relay, clock = pair
    with relay(1e5) as ep:
        report = ep.send_paced(_round(rng), paced=False)
        assert report.airtime_s == 0.0 and math.isnan(report.link_start)
        assert ep.pacer.free_at == -math.inf and clock.slept == 0.0


@pytest.mark.parametrize("rate", [0, -1.0, math.nan, math.inf, True, "1e6"])
def test_pacer_rejects_a_rate_that_is_not_a_positive_number(rate):
    with pytest.raises(ConfigError, match="rate_bps must be a finite number > 0"):
        LinkPacer(rate)


def test_pacer_rejects_a_negative_overhead():
    with pytest.raises(ConfigError, match="overhead_bytes must be an int >= 0; got -1"):
        LinkPacer(1e6, overhead_bytes=-1)


@pytest.mark.parametrize("mtu", [279, 65508, 1472.0])
def test_endpoint_rejects_an_mtu_that_cannot_hold_one_frame(mtu):
    with pytest.raises(ConfigError, match=r"mtu_bytes must be an int in \[280, 65507\]"):
        MavlinkEndpoint("udpout:127.0.0.1:9", mtu_bytes=mtu)
