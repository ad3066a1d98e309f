"""RoundProcessor and the station's options under the fault campaign's findings."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from localization.synthetic import noisy_ranges, random_swarm
from mavlink_bridge import messages
from mavlink_bridge.assembler import AssembledRound, RoundAssembler
from mavlink_bridge.framing import LinkStats, PacketEncoder
from mavlink_bridge.tlog import TlogWriter
from scenarios.model import load_scenario
from swarmapp.station.live import ServeOptions, serve
from swarmapp.station.outputs import ViewerOptions, check_writable
from swarmapp.station.processor import RoundProcessor, max_uavs
from swarmapp.station.replay import ReplayOptions, replay, run_replay
from swarmloc.errors import ConfigError

SCENARIO = load_scenario("tiny")  # 12 UAVs, period 0.2 s, tracking on
PERIOD = SCENARIO.rounds.period_s


def _rounds(n: int, rng: np.random.Generator, *, L: int = 12) -> list[tuple[np.ndarray, np.ndarray]]:
    """(ranges, truth) of a slowly drifting swarm, one per round."""
    p = random_swarm(L, side_m=300.0, rng=rng)
    v = rng.normal(0.0, 3.0, (L, 3))
    return [(noisy_ranges(p + k * PERIOD * v, sigma_m=0.3, retention=1.0, rng=rng), p + k * PERIOD * v)
            for k in range(n)]


def _assembled(r: int, ranges: np.ndarray, truth: np.ndarray | None, *, sim_time: float | None) -> AssembledRound:
    L = ranges.shape[0]
    return AssembledRound.from_ranges(r, ranges, truth_positions=truth, sim_time_s=sim_time, links=L * (L - 1))


def _lone(r: int, L: int = 12) -> AssembledRound:
    """What one hostile report for round r becomes: a round with one link."""
    ranges = np.full((L, L), np.inf)
    np.fill_diagonal(ranges, 0.0)
    ranges[0, 1] = 100.0
    return _assembled(r, ranges, None, sim_time=None)


def test_a_lone_hostile_round_far_ahead_changes_no_track(rng):
    data = _rounds(6, rng)
    clean, attacked = RoundProcessor(SCENARIO), RoundProcessor(SCENARIO)
    for k, (ranges, truth) in enumerate(data):
        a = clean.process(_assembled(k, ranges, truth, sim_time=k * PERIOD))
        if k == 2:
            bogus = attacked.process(_lone(500))
            assert bogus.status == "failed" and "no rigid group" in bogus.error
        b = attacked.process(_assembled(k, ranges, truth, sim_time=k * PERIOD))
        np.testing.assert_array_equal(b.tracks, a.tracks)
        assert b.status == "ok"
    assert math.isfinite(clean.summary.rounds[-1].rmse_track_m)


def test_a_round_without_its_time_is_placed_at_the_scenario_period(rng):
    data = _rounds(4, rng)
    proc = RoundProcessor(SCENARIO)
    proc.process(_assembled(0, *data[0], sim_time=0.0))
    proc.process(_assembled(1, *data[1], sim_time=PERIOD))
    out = proc.process(_assembled(3, *data[3], sim_time=None))  # end and truth lost, round 2 lost whole
    assert out.sim_time_s == pytest.approx(3 * PERIOD)
    assert out.status == "ok" and np.isfinite(out.tracks).all()
    assert any("1 round(s) never arrived" in e for e in proc.summary.events)


def test_time_going_backwards_restarts_the_tracks_instead_of_failing_every_round(rng):
    data = _rounds(6, rng)
    proc = RoundProcessor(SCENARIO)
    proc.process(_assembled(0, *data[0], sim_time=1e6))  # a bad timestamp (or a new run)
    outs = [proc.process(_assembled(k, *data[k], sim_time=k * PERIOD)) for k in range(1, 6)]
    assert all(o.tracks is not None and np.isfinite(o.tracks).all() for o in outs)
    assert sum("tracks restarted" in e for e in proc.summary.events) == 1
    assert not any("tracker:" in e for e in proc.summary.events)


def test_a_late_round_is_localized_but_not_tracked(rng):
    data = _rounds(3, rng)
    proc = RoundProcessor(SCENARIO)
    proc.process(_assembled(0, *data[0], sim_time=0.0))
    proc.process(_assembled(2, *data[2], sim_time=2 * PERIOD))
    late = proc.process(_assembled(1, *data[1], sim_time=PERIOD))
    assert late.status == "ok" and late.tracks is None and math.isfinite(late.rmse_raw_m)
    assert any("localized, not tracked" in e for e in proc.summary.events)


def test_hostile_truth_cannot_stop_scoring(rng):
    (ranges, truth), = _rounds(1, rng)
    bad = truth.copy()
    bad[:10] = np.nan  # two UAVs of truth left: too few to align on
    out = RoundProcessor(SCENARIO).process(_assembled(0, ranges, bad, sim_time=0.0))
    assert out.status == "ok"


def test_station_caps_the_swarm_size_a_peer_can_announce():
    assert max_uavs(SCENARIO) == 24 and max_uavs(load_scenario("default")) == 100
    asm = RoundAssembler(timeout_s=1.0, max_uavs=max_uavs(SCENARIO))
    end = messages.RoundEnd(round=0, num_uavs=65535, reports_sent=1, links_sent=1, truth_sent=0, sim_time_s=0.0)
    assert asm.add(end, 0.0) == [] and asm.rejected["uav_id_out_of_range"] == 1


def _file_as_parent(d: Path) -> Path:
    (d / "f").write_text("")
    return d / "f" / "x.rrd"


@pytest.mark.parametrize(
    "make",
    [lambda d: d, _file_as_parent, lambda d: Path("/proc/swarmloc-test/x.rrd")],  # /proc: even for root
    ids=["directory", "file-as-parent", "uncreatable-parent"],
)
def test_unwritable_outputs_fail_early_with_the_option_named(tmp_path, make):
    with pytest.raises(ConfigError, match=r"^--rrd "):
        check_writable(make(tmp_path), what="--rrd")


def test_check_writable_leaves_no_file_behind(tmp_path):
    target = tmp_path / "sub" / "x.rrd"
    assert check_writable(target, what="--rrd") == target
    assert not target.exists() and target.parent.is_dir()


def test_replay_of_a_truncated_tlog_reports_the_damage(tmp_path, rng):
    enc = PacketEncoder(system_id=1, component_id=1)
    ranges = rng.uniform(10.0, 300.0, (12, 12))
    reports = messages.encode_round(0, ranges, None, None, None)
    packets = enc.encode([*reports, messages.round_end(0, 12, reports, [], sim_time_s=0.0)])
    path = tmp_path / "cut.tlog"
    with TlogWriter(path) as w:
        w.write_many(packets, timestamp_us=1_700_000_000_000_000)
    path.write_bytes(path.read_bytes()[:-5])  # the round end is cut short
    summary = replay(path, SCENARIO)
    assert [r.round for r in summary.rounds] == [0]
    assert any("damaged .tlog: last record truncated" in e for e in summary.events)
    opts = ReplayOptions(tlog=str(path), scenario="tiny", viewer=ViewerOptions(rrd="/proc/x/y.rrd"))
    with pytest.raises(ConfigError, match="--rrd"):
        run_replay(opts)


class _FloodedEndpoint:
    """A fake endpoint: the swarm is heard once, then only garbage arrives for a while."""

    def __init__(self, garbage_batches: int) -> None:
        self.stats = LinkStats()
        self.local_address = ("127.0.0.1", 0)
        self.peer = None
        self.garbage_left = garbage_batches
        self.calls = 0

    def heartbeat(self, **_: object) -> bool:
        return False

    def recv_many(self, timeout_s: float) -> list:
        self.calls += 1
        if self.calls == 1:
            self.stats.datagrams += 1
            return [messages.Heartbeat(system_id=1, component_id=191)]
        time.sleep(0.01)
        if self.garbage_left > 0:  # 4096 datagrams, all rejected
            self.garbage_left -= 1
            self.stats.datagrams += 4096
            self.stats.datagrams_rejected += 4096
        return []


def test_a_flood_is_not_silence():
    endpoint = _FloodedEndpoint(garbage_batches=40)  # >= 0.4 s of flood
    reason = serve(
        endpoint, RoundAssembler(timeout_s=1.0), RoundProcessor(SCENARIO),
        options=ServeOptions(exit_on_silence_s=0.1), stop=threading.Event(),
    )
    assert "went silent" in reason
    assert endpoint.garbage_left == 0  # it outlasted the flood, then noticed the silence


def test_a_silent_uav_is_reported_when_it_goes_and_when_it_comes_back(rng):
    proc = RoundProcessor(SCENARIO)
    for k, (ranges, truth) in enumerate(_rounds(8, rng)):
        if 2 <= k <= 5:  # UAV 7's radio is off: it hears nobody and nobody hears it
            ranges = ranges.copy()
            ranges[7, :] = ranges[:, 7] = np.inf
            ranges[7, 7] = 0.0
        out = proc.process(_assembled(k, ranges, truth, sim_time=k * PERIOD))
        assert out.status == "ok"
    silent = [e for e in proc.summary.events if "silent" in e or "heard again" in e]
    assert silent == [
        "round 2: UAV(s) went silent (heard nobody, heard by nobody): [7]",
        "round 6: UAV(s) heard again: [7]",
    ]
