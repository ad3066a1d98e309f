"""The relay → station link has a rate: rounds that do not fit their period are late or cut.

In-process: the real swarm loop (``run_swarm``) on the tiny scenario sends over real
loopback UDP to a station endpoint that feeds the real assembler.
"""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from mavlink_bridge import messages
from mavlink_bridge.assembler import RoundAssembler
from mavlink_bridge.endpoint import MavlinkEndpoint
from mavlink_bridge.pacing import LinkPacer
from scenarios.model import load_scenario, scenario_from_dict
from swarmapp.swarm.node import SwarmNode, run_swarm
from swarmloc.errors import ScenarioError

PERIOD_S = 0.05


def _round_bytes(scenario) -> int:
    """The tiny round's link bytes (reports, round end; signed frames), measured by sending it."""
    node = SwarmNode(scenario)
    sent = node.make_round(0)
    link = [p for p in sent.packets if not isinstance(p, messages.Truth)]
    from mavlink_bridge.framing import PacketEncoder

    return sum(len(p) for p in PacketEncoder(system_id=1, component_id=191, key=bytes(32)).encode(link))


class _Station:
    """A station endpoint on a thread: answers the swarm's heartbeat, assembles what arrives."""

    def __init__(self, key: bytes) -> None:
        self.ep = MavlinkEndpoint("udpin:127.0.0.1:0", key=key, system_id=255)
        self.assembler = RoundAssembler(timeout_s=5.0, max_uavs=64)
        self.rounds = []
        self.bytes: dict[int, tuple[int, int]] = {}
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        greeted = False
        while not self.done.is_set():
            for msg in self.ep.recv_many(0.02):
                if isinstance(msg, messages.Heartbeat):
                    if not greeted:
                        self.ep.heartbeat()
                        greeted = True
                    if msg.system_status == messages.MAV_STATE_POWEROFF:
                        self.done.set()
                    continue
                self._take(self.assembler.add(msg, time.monotonic()))
        self._take(self.assembler.flush())

    def _take(self, rounds) -> None:
        for r in rounds:
            self.rounds.append(r)
            self.bytes[r.round] = self.ep.take_round_bytes(r.round)

    def close(self) -> None:
        self.done.set()
        self.thread.join(10.0)
        self.ep.close()


def _run(key: bytes, overflow: str, *, rounds: int = 3, airtime_periods: float = 2.0):
    scenario = load_scenario("tiny").updated({"rounds.period_s": PERIOD_S, "network.overflow": overflow})
    rate = _round_bytes(scenario) * 8 / (airtime_periods * PERIOD_S)  # a round needs this many periods
    scenario = scenario.updated({"network.link_rate_bps": rate})
    station = _Station(key)
    links = []
    try:
        with MavlinkEndpoint(
            f"udpout:127.0.0.1:{station.ep.local_address[1]}", key=key, system_id=1, component_id=191,
            mav_type=18, pacer=LinkPacer(rate), mtu_bytes=scenario.network.mtu_bytes,
        ) as ep:
            reason = run_swarm(
                scenario, ep, rounds=rounds, poll=False, stop=threading.Event(), connect_timeout_s=5.0,
                on_round=lambda sent, link: links.append((sent, link, ep.pacer.free_at)),
            )
        station.done.wait(10.0)
    finally:
        station.close()
    return scenario, rate, reason, links, station


def test_late_rounds_arrive_whole_and_slip_behind_the_busy_link(key):
    _, rate, reason, links, station = _run(key, "late")
    assert reason == "3 rounds sent"
    assert [r.round for r in station.rounds] == [0, 1, 2]
    assert all(r.complete for r in station.rounds)  # late, never incomplete
    for sent, link, _ in links:
        assert link.cut_packets == 0 and link.packets == len([p for p in sent.packets if not isinstance(p, messages.Truth)])
        assert link.airtime_s == pytest.approx(link.bytes * 8 / rate, rel=1e-12)
        assert link.utilisation == pytest.approx(link.airtime_s / PERIOD_S, rel=1e-12)
        assert link.utilisation > 1.5  # the round does not fit its period
    # each round starts only once the link has finished the previous one: the rounds slip
    for (_, prev, _), (_, cur, _) in itertools.pairwise(links):
        assert cur.late_s > prev.late_s
    assert links[-1][1].late_s >= 2 * (links[-1][1].airtime_s - PERIOD_S) * 0.9
    # the station saw every byte sent, and counted it against the right round
    for _, link, _ in links:
        assert station.bytes[link.round] == (link.bytes, link.datagrams)


def test_dropped_rounds_are_cut_at_the_period_and_arrive_incomplete(key):
    scenario, rate, reason, links, station = _run(key, "drop")
    assert reason == "3 rounds sent"
    assert [r.round for r in station.rounds] == [0, 1, 2]
    for sent, link, _ in links:
        assert link.cut_packets > 0
        assert link.packets + link.cut_packets == len([p for p in sent.packets if not isinstance(p, messages.Truth)])
        assert link.bytes * 8 / rate <= PERIOD_S + 1e-12  # it held the link for at most one period
        assert 0.5 < link.utilisation <= 1.0
    for r in station.rounds:
        assert not r.complete  # the round end was cut
        assert r.reports_received < scenario.size
        assert r.truth_positions is not None  # the simulation-only truth travels beside the link
        got, _ = station.bytes[r.round]
        sent_bytes = next(x.bytes for _, x, _ in links if x.round == r.round)
        assert 0 < got <= sent_bytes


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"link_rate_bps": 0}, r"\[network\]\.link_rate_bps must be a finite number > 0; got 0"),
        ({"link_rate_bps": float("nan")}, r"\[network\]\.link_rate_bps must be a finite number > 0; got nan"),
        ({"link_rate_bps": -5e6}, r"\[network\]\.link_rate_bps must be a finite number > 0"),
        ({"mtu_bytes": 279}, r"\[network\]\.mtu_bytes must be an int in \[280, 65507\] \(at least one signed MAVLink 2 frame"),
        ({"mtu_bytes": 1e9}, r"\[network\]\.mtu_bytes must be an int in \[280, 65507\]"),
        ({"overflow": "queue"}, r"\[network\]\.overflow must be one of 'late', 'drop'; got 'queue'"),
        ({"datagram_overhead_bytes": -1}, r"\[network\]\.datagram_overhead_bytes must be an int >= 0"),
    ],
)
def test_bad_link_keys_are_one_line_scenario_errors(changes, match):
    with pytest.raises(ScenarioError, match=match) as info:
        scenario_from_dict({"network": changes})
    assert "\n" not in str(info.value)


def test_the_station_accounts_each_rounds_bytes_and_airtime_at_the_scenarios_rate(key, tmp_path):
    """serve() + the real processor: bytes received ≤ sent, airtime = (bytes + overhead) · 8 / rate."""
    from swarmapp.run.soak import link_totals
    from swarmapp.station.live import ServeOptions, serve
    from swarmapp.station.processor import RoundProcessor, max_uavs

    overhead = 28
    scenario = load_scenario("tiny").updated({
        "rounds.period_s": PERIOD_S, "network.overflow": "drop", "network.datagram_overhead_bytes": overhead,
    })
    rate = _round_bytes(scenario) * 8 / (1.5 * PERIOD_S)  # the round end is cut: rounds arrive incomplete
    scenario = scenario.updated({"network.link_rate_bps": rate})
    station = MavlinkEndpoint("udpin:127.0.0.1:0", key=key, system_id=255)
    processor = RoundProcessor(scenario)
    assembler = RoundAssembler(timeout_s=0.5, max_uavs=max_uavs(scenario))
    options = ServeOptions(
        exit_on_silence_s=10.0, link_rate_bps=rate, datagram_overhead_bytes=overhead,
    )
    stop = threading.Event()
    thread = threading.Thread(target=serve, args=(station, assembler, processor), kwargs={"options": options, "stop": stop})
    thread.start()
    links = {}
    try:
        with MavlinkEndpoint(
            f"udpout:127.0.0.1:{station.local_address[1]}", key=key, system_id=1, component_id=191, mav_type=18,
            pacer=LinkPacer(rate, overhead_bytes=overhead),
        ) as ep:
            run_swarm(scenario, ep, rounds=3, poll=False, stop=threading.Event(), connect_timeout_s=5.0,
                      on_round=lambda sent, link: links.__setitem__(link.round, link))
        thread.join(30.0)
    finally:
        stop.set()
        thread.join(10.0)
        station.close()
    outcomes = processor.summary.rounds
    assert [o.round for o in outcomes] == [0, 1, 2]
    for o in outcomes:
        sent = links[o.round]
        assert sent.cut_packets > 0 and not o.complete
        assert 0 < o.bytes_received <= sent.bytes
        assert 0 < o.datagrams_received <= sent.datagrams
        assert o.airtime_s == pytest.approx((o.bytes_received + overhead * o.datagrams_received) * 8 / rate, rel=1e-12)
        assert o.airtime_s <= sent.airtime_s + 1e-12 <= PERIOD_S + 1e-12
        assert o.link_utilisation == pytest.approx(o.airtime_s / PERIOD_S, rel=1e-12)
        assert o.rss_mb > 1.0 and np.isfinite(o.lag_s)
    totals = link_totals([o.to_json(with_positions=False) for o in outcomes], {"link_rate_bps": rate})
    assert totals["bytes_received"] == sum(o.bytes_received for o in outcomes)
    assert totals["airtime_total_s"] == pytest.approx(sum(o.airtime_s for o in outcomes), rel=1e-12)
    assert totals["rounds_over_period"] == 0  # drop: nothing held the link longer than a period
