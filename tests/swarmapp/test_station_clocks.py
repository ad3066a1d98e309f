"""The station's clock update in a worker process beside it (issue 15, swarmapp.station.clockworker)."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from localization.clocks import SPEED_OF_LIGHT, correct_ranges, gauge_free_rms
from mavlink_bridge.assembler import AssembledRound
from scenarios.air import frame_seconds, poll_round, slot_times
from scenarios.clocks import ClockModel
from scenarios.model import load_scenario, scenario_from_dict
from swarmapp.station.clockworker import StationClocks
from swarmapp.station.processor import RoundProcessor
from swarmloc.errors import ScenarioError

SIGMA, N, FRAME, PERIOD = 0.37, 24, 0.5e-3, 1.0
OPTIONS = {"offset_walk_s_per_sqrt_s": 1e-10, "skew_walk_ppm_per_sqrt_s": 1e-4}


def _rounds(count: int, seed: int = 3, frame: float = FRAME) -> list[tuple[int, float, np.ndarray, np.ndarray, Any]]:
    """A seeded still swarm of N with TCXO clocks: (round, t, ranges, slots, (θ, s)) per round."""
    sc = scenario_from_dict({
        "swarm": {"size": N}, "ranging": {"model": "gaussian", "sigma_m": SIGMA}, "clocks": {"model": "tcxo"},
        "seed": seed,
    })
    rng = np.random.default_rng(seed)
    p, v = rng.uniform(0, 500, (N, 3)), np.zeros((N, 3))
    clocks, air = ClockModel.from_scenario(sc), sc.rng("air")
    out = []
    for r in range(count):
        clocks.advance(PERIOD * r)
        slot = slot_times(r, N, frame)
        m = poll_round(sc, p, v, air, slot_s=slot, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
        out.append((r, PERIOD * r, m.ranges, slot, (clocks.offsets_s.copy(), clocks.skews.copy())))
    return out


def _two_way(d: np.ndarray) -> np.ndarray:
    both = np.isfinite(d) & np.isfinite(d.T)
    np.fill_diagonal(both, False)
    return ((d + d.T) / 2)[both]


def test_background_knob_bad_value_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "x.toml"
    path.write_text('[clocks]\nbackground = "yes"\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert "\n" not in msg and "[clocks].background must be true, false or 'auto'; got 'yes'" in msg
    with pytest.raises(ScenarioError, match=r"\[clocks\]\.background must be true, false or 'auto'; got 1"):
        scenario_from_dict({"clocks": {"background": 1}})
    assert scenario_from_dict({"clocks": {"background": False}}).clocks.background is False
    assert load_scenario("default").clocks.background == "auto"


def test_background_corrections_are_the_sync_paths_within_the_propagated_sigma() -> None:
    """Forced on at N = 24: the worker's filter is the in-line one to 1e-6 ns, and a
    propagated correction differs from the same round's synchronous one by less than 4
    of its σ per node (gauge-free), the two-way averages by less than 1 mm."""
    inline = StationClocks(OPTIONS, background=False, period_s=PERIOD)
    bg = StationClocks(OPTIONS, background=True, period_s=PERIOD, max_offset_std_s=0.5e-9)
    try:
        assert bg.wait_ready(60.0) and not inline.background
        kinds, finished = [], {}
        for r, t, d, slot, (theta, _) in _rounds(12):
            sync = inline.solve(r, t, d, slot, SIGMA).estimate
            sol = bg.solve(r, t, d, slot, SIGMA)
            used = sol.estimate
            kinds.append(used.kind)
            assert (used.kind == "sync") == bool(sol.reason) and used.t_s == t
            if bg.finished is not None:
                finished[bg.finished.t_s] = bg.finished
            if used.kind == "sync":
                np.testing.assert_allclose(used.offsets_s, sync.offsets_s, rtol=0, atol=1e-15)
                continue
            diff = used.offsets_s - sync.offsets_s
            assert np.all(np.abs(diff - diff.mean()) < 4 * used.offset_std_s)
            assert gauge_free_rms(used.offsets_s, theta) < 1e-9  # the target, with the propagated one
            a = _two_way(correct_ranges(d, slot, used.offsets_s, used.skews))
            b = _two_way(correct_ranges(d, slot, sync.offsets_s, sync.skews))
            # offsets cancel in the average; the skews' part is c·δs·Δt/2 over the round's 12 ms
            assert np.max(np.abs(a - b)) < SPEED_OF_LIGHT * 4 * np.sqrt(2) * used.skew_std.max() * N * FRAME / 2
            assert np.max(np.abs(a - b)) < 0.01
            ok = np.isfinite(d)
            one_way = (correct_ranges(d, slot, used.offsets_s, used.skews)[ok]
                       - correct_ranges(d, slot, sync.offsets_s, sync.skews)[ok])
            assert np.max(np.abs(one_way)) < SPEED_OF_LIGHT * 4 * np.sqrt(2) * used.offset_std_s.max()
        assert kinds[0] == "sync" and kinds.count("propagated") >= 6, kinds
        bg.close()
        # every round's update reached the worker's filter, in order: it is the in-line one
        inline_last = inline.estimate
        np.testing.assert_allclose(bg.finished.offsets_s, inline_last.offsets_s, rtol=0, atol=1e-15)
        np.testing.assert_allclose(bg.finished.skews, inline_last.skews, rtol=0, atol=1e-15)
        assert bg.finished.t_s == 11 * PERIOD and sorted(finished) == list(finished)
    finally:
        bg.close()


def test_a_worker_that_dies_loses_no_round() -> None:
    bg = StationClocks(OPTIONS, background=True, period_s=PERIOD, max_offset_std_s=0.5e-9)
    try:
        assert bg.wait_ready(60.0)
        rounds = _rounds(8)
        for r, t, d, slot, _ in rounds[:5]:
            bg.solve(r, t, d, slot, SIGMA)
        assert bg.background and bg.worker is not None
        os.kill(bg.worker.pid, signal.SIGKILL)
        bg.worker.process.join(5.0)
        for r, t, d, slot, (theta, skew) in rounds[5:]:
            sol = bg.solve(r, t, d, slot, SIGMA)
            assert sol.estimate is not None and sol.estimate.t_s == t
            assert gauge_free_rms(sol.estimate.offsets_s, theta) < 1e-9
            assert gauge_free_rms(sol.estimate.skews, skew) < 0.01e-6
            if r == 5:
                assert sol.estimate.kind == "sync" and "clock worker died" in sol.reason
                assert any("died" in e for e in bg.take_events())
        assert not bg.background  # in line from then on
    finally:
        bg.close()


def test_a_slow_worker_makes_the_third_round_wait() -> None:
    rounds = _rounds(7)
    # 0.25 s an update, rounds handed over at once: two in flight, the third round waits
    slow = StationClocks(OPTIONS, background=True, period_s=PERIOD, max_offset_std_s=0.5e-9, worker_delay_s=0.25)
    try:
        assert slow.wait_ready(60.0)
        reasons = [slow.solve(r, t, d, slot, SIGMA).reason for r, t, d, slot, _ in rounds]
        assert any(x.startswith("worker behind by 2 rounds") for x in reasons), reasons
        assert len(slow.in_flight) <= 2 and slow.background
    finally:
        slow.close()


def test_a_hung_worker_is_given_up_after_the_timeout_and_no_round_is_lost() -> None:
    rounds = _rounds(7)
    hung = StationClocks(OPTIONS, background=True, period_s=PERIOD, max_offset_std_s=0.5e-9, timeout_s=0.3,
                         worker_delay_s=30.0)
    try:
        assert hung.wait_ready(60.0)
        sols = [hung.solve(r, t, d, slot, SIGMA) for r, t, d, slot, _ in rounds]
        gave_up = [s for s in sols if "gave no answer" in s.reason]
        # handed over, two rounds propagated beside the hung worker, the third waits 0.3 s: in line since
        assert len(gave_up) == 1 and gave_up[0].estimate.kind == "sync" and not hung.background
        theta = rounds[-1][4][0]
        assert sols[-1].estimate.kind == "sync" and gauge_free_rms(sols[-1].estimate.offsets_s, theta) < 1e-9
        assert [s.estimate.t_s for s in sols] == [r[1] for r in rounds]
    finally:
        hung.close()


def test_the_station_reports_the_estimate_it_used_and_scores_it() -> None:
    sc = scenario_from_dict({
        "swarm": {"size": N}, "ranging": {"model": "gaussian", "sigma_m": SIGMA},
        "clocks": {"model": "tcxo", "background": True}, "rounds": {"period_s": PERIOD}, "seed": 3,
    })
    station = RoundProcessor(sc)
    station.clocks.max_std_s = 0.5e-9
    assert station.clocks.wait_ready(60.0)
    truth = {}
    station.clock_truth = lambda rnd: truth[rnd.round]
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 500, (N, 3))
    try:
        for r, t, d, _, clocks in _rounds(10, frame=frame_seconds(sc)):
            truth[r] = clocks
            rnd = AssembledRound.from_ranges(r, d, truth_positions=p, truth_velocities=np.zeros((N, 3)), sim_time_s=t)
            if r == 8:  # the worker dies between two rounds: round 8 is solved in line, said as an event
                assert station.clocks.background
                os.kill(station.clocks.worker.pid, signal.SIGKILL)
                station.clocks.worker.process.join(5.0)
            station.process(rnd)
    finally:
        station.finish()
    outs = station.summary.rounds
    assert [o.status for o in outs] == ["ok"] * 10
    kinds = [o.clocks.kind for o in outs]
    assert kinds[0] == "sync" and "propagated" in kinds[:8] and kinds[8:] == ["sync", "sync"]
    assert "clock worker died" in outs[8].clock_reason and outs[9].clock_reason == ""
    assert any(e.startswith("round 8: clock worker died") for e in station.summary.events)
    assert all(bool(o.clock_reason) == (o.clocks.kind == "sync") for o in outs[:8])
    assert all(o.clock_offset_error_ns < 1.0 for o in outs[3:]), [(o.clocks.kind, o.clock_offset_error_ns, o.clock_reason) for o in outs]
    assert station.clocks.worker is None  # finish() stopped it
