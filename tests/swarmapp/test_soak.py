"""The soak report: windows of 10 % of the rounds, RSS growth, latency p50/p99, rounds lost."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from mavlink_bridge import messages
from swarmapp.run.runner import print_summary
from swarmapp.run.soak import soak_verdict, soak_windows
from swarmapp.station.processor import RoundOutcome


def _rounds(n: int, rng: np.random.Generator, *, missing=(), failed=(), slow_from: int | None = None) -> list[dict]:
    out = []
    for k in range(n):
        if k in missing:
            continue
        o = RoundOutcome(
            round=k, sim_time_s=0.1 * k, num_uavs=12, status="failed" if k in failed else "ok",
            links_received=132, links_expected=132, reports_received=12, reports_expected=12,
            complete=True, timed_out=False, packet_loss=0.0,
        )
        total = rng.uniform(0.02, 0.03) * (2.0 if slow_from is not None and k >= slow_from else 1.0)
        o.latency_s = {"total": total}
        o.rss_mb = 200.0 + 0.01 * k  # 1 MB per 100 rounds
        o.lag_s = 0.001
        o.account_link(3000, 3, rate_bps=1e6, overhead_bytes=0, period_s=0.1)
        out.append(o.to_json(with_positions=False))
    return out


def test_windows_count_lost_and_failed_rounds_where_they_happened(rng):
    rounds = _rounds(200, rng, missing={37, 38}, failed={150})
    w = soak_windows(rounds, expected=200)
    assert len(w) == 10 and [x["first"] for x in w] == list(range(0, 200, 20))
    assert [x["lost"] for x in w] == [0, 2, 0, 0, 0, 0, 0, 0, 0, 0]
    assert [x["failed"] for x in w] == [0, 0, 0, 0, 0, 0, 0, 1, 0, 0]
    assert w[0]["rss_mb"] == pytest.approx(200.19) and w[-1]["rss_mb"] == pytest.approx(201.99)
    lat = np.array([r["latency_s"]["total"] for r in rounds if r["round"] < 20])
    assert w[0]["p99_ms"] == pytest.approx(1e3 * np.percentile(lat, 99))
    v = soak_verdict(w, rounds)
    assert v["rss_growth_mb"] == pytest.approx(1.8)
    assert v["rss_growth_since_first_round_mb"] == pytest.approx(1.99)
    assert v["rounds_lost"] == 2 and v["rounds_failed"] == 1
    assert 0.5 < v["p99_last_over_first"] < 2.0


def test_rounds_that_never_arrived_at_the_end_are_lost_too(rng):
    w = soak_windows(_rounds(90, rng), expected=100)
    assert w[-1]["lost"] == 10 and math.isnan(w[-1]["p99_ms"])


def test_a_run_that_slows_down_shows_in_the_p99_ratio(rng):
    v = soak_verdict(soak_windows(rounds := _rounds(100, rng, slow_from=90)), rounds)
    assert v["p99_last_over_first"] > 1.5


def test_a_long_run_prints_the_soak_table_and_a_shortened_round_table(rng):
    rounds = _rounds(150, rng, missing={149})
    out = io.StringIO()
    head = print_summary(
        {"rounds": rounds, "network": {"link_rate_bps": 1e6, "period_s": 0.1}}, paths=None, out=out,
        expected_rounds=150,
    )
    text = out.getvalue()
    assert "soak: RSS 200.0 MB at the first round, growth 1.3 MB" in text
    assert "109 rounds" in text  # 149 rounds shown as the first 20, a gap, the last 20
    assert head["soak_rounds_lost"] == 1
    assert head["link_bytes_received"] == 149 * 3000
    assert head["link_airtime_total_s"] == pytest.approx(149 * 3000 * 8 / 1e6)
    assert head["link_utilisation_median"] == pytest.approx(3000 * 8 / 1e6 / 0.1)


class _BacklogEndpoint:
    """A fake endpoint: one batch holding several whole rounds (a backlog), then the swarm's goodbye."""

    def __init__(self, batch: list) -> None:
        from mavlink_bridge.framing import LinkStats

        self.stats = LinkStats()
        self.local_address = ("127.0.0.1", 0)
        self.peer = ("127.0.0.1", 1)
        self.batches = [batch, [messages.Heartbeat(system_id=1, component_id=191, system_status=messages.MAV_STATE_POWEROFF)]]
        self.heartbeats = 0

    def heartbeat(self, **_: object) -> bool:
        self.heartbeats += 1
        return True

    def recv_many(self, timeout_s: float) -> list:
        self.stats.datagrams += 1
        return self.batches.pop(0) if self.batches else []


def test_a_station_working_through_a_backlog_keeps_sending_heartbeats(rng):
    """The swarm stops when its station is silent for its peer timeout: a busy station must not look silent."""
    import threading

    from localization.synthetic import noisy_ranges, random_swarm
    from mavlink_bridge.assembler import RoundAssembler
    from scenarios.model import load_scenario
    from swarmapp.station.live import ServeOptions, serve
    from swarmapp.station.processor import RoundProcessor

    batch = []
    for k in range(4):
        truth = random_swarm(12, rng=rng)
        ranges = noisy_ranges(truth, sigma_m=0.5, retention=1.0, rng=rng)
        reports = messages.encode_round(k, ranges, np.zeros((12, 12)), np.full((12, 12), 20.0))
        tr = messages.encode_truth(k, truth, np.zeros((12, 3)), 0.2 * k)
        batch += [*reports, *tr, messages.round_end(k, 12, reports, tr, sim_time_s=0.2 * k)]
    endpoint = _BacklogEndpoint(batch)
    processor = RoundProcessor(load_scenario("tiny"))
    reason = serve(
        endpoint, RoundAssembler(timeout_s=1.0), processor,
        options=ServeOptions(heartbeat_period_s=1e-6), stop=threading.Event(),
    )
    assert reason == "the swarm ended its run"
    assert [o.round for o in processor.summary.rounds] == [0, 1, 2, 3]  # all four from one batch
    # one per loop turn (2) and one after each round of the backlog (4)
    assert endpoint.heartbeats >= 2 + 4
    assert all(o.rss_mb > 1.0 for o in processor.summary.rounds)


@pytest.mark.parametrize("period", [0.0, -0.5, math.nan, math.inf])
def test_run_period_must_be_a_positive_number(period):
    from swarmapp.run.runner import RunOptions
    from swarmloc.errors import ConfigError

    with pytest.raises(ConfigError, match="--period must be a finite number > 0"):
        RunOptions(period_s=period)
