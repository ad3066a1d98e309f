"""The relay's compact reports of clock residuals (issue 15, SWARM_RANGE_COMPACT_CLOCKED): the
relay removes the clocks' term predicted from the station's broadcast estimate, the station adds
the same prediction back, bit for bit, through the real codec, framing and assembler."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from localization.clocks import predicted_clock_bias_m
from mavlink_bridge import codec, framing, messages
from mavlink_bridge.assembler import RoundAssembler
from mavlink_bridge.tlog import iter_tlog
from otfs import SPEED_OF_LIGHT
from scenarios.air import frame_seconds, slot_times
from scenarios.model import load_scenario, packaged_scenarios, scenario_from_dict
from swarmapp.station.processor import RoundProcessor
from swarmapp.swarm.node import SwarmNode

TINY = load_scenario("tiny")
BUDGET = {"policy": "budget", "budget_bytes": 2_400, "k": 6}  # compact reports (message "auto")


def _scenario(clocks: str, sigma_m: float = 0.0):
    sc = scenario_from_dict({**TINY.to_dict(), "clocks": {"model": clocks}, "reporting": BUDGET})
    return dataclasses.replace(sc, ranging=dataclasses.replace(sc.ranging, model="gaussian", sigma_m=sigma_m))


def _wire(packets):
    enc = framing.PacketEncoder(system_id=1, component_id=191)
    sent = enc.encode(packets)
    asm = RoundAssembler(timeout_s=1.0)
    out = []
    for msg in framing.PacketDecoder().feed_many(sent):
        out += asm.add(msg, 0.0)
    return out, sent


def _uplink(msgs, node):
    """The station's clock estimate over the wire to the relay."""
    enc = framing.PacketEncoder(system_id=255, component_id=190)
    for msg in framing.PacketDecoder().feed_many(enc.encode(msgs)):
        if isinstance(msg, messages.ClockEstimate):
            node.clock_table.take(msg)


def _msgids(packets):
    return [p[7] | p[8] << 8 | p[9] << 16 for p in packets]


def test_the_station_restores_the_relays_pseudo_ranges_from_the_same_prediction():
    ideal, tcxo = SwarmNode(_scenario("ideal")), SwarmNode(_scenario("tcxo"))
    assert ideal.clock_table is None and tcxo.clock_table is not None
    sent_up: list = []
    proc = RoundProcessor(tcxo.scenario, on_uplink=sent_up.extend)
    n, ages, outs = tcxo.scenario.nodes, [], []
    for r in range(6):
        a, b = ideal.make_round(r), tcxo.make_round(r)
        (ra,), _ = _wire(a.packets)
        (rb,), packets = _wire(b.packets)
        reports = [p for p in b.packets if isinstance(p, messages.CompactReport)]
        ages.append({p.clock_age for p in reports})
        if rb.clock_age is not None:  # coded against an estimate: SWARM_RANGE_COMPACT_CLOCKED on the wire
            assert codec.ID_RANGE_COMPACT_CLOCKED in _msgids(packets)
            est_round = r - int(rb.clock_age.max())
            t_est, off, skew = proc._clocks_sent[est_round]
            relay = tcxo.clock_table.latest
            assert relay[0] == est_round and relay[1] == t_est
            # the same decoded numbers on both sides: the same floats, bit for bit
            assert np.array_equal(relay[2], off) and np.array_equal(relay[3], skew)
            slots = slot_times(r, n, frame_seconds(tcxo.scenario))
            t = r * tcxo.scenario.rounds.period_s
            assert np.array_equal(predicted_clock_bias_m(t, slots, *relay[1:]), predicted_clock_bias_m(t, slots, t_est, off, skew))
            restored = proc._clock_prediction_added(rb).ranges
            # restored = distance + c·(θ_rx − θ_tx + (s_rx − s_tx)·t_tx): the ideal twin's range + the clocks' term
            theta, s = tcxo.clocks.offsets_s, tcxo.clocks.skews
            term = SPEED_OF_LIGHT * (theta[:, None] - theta[None, :] + (s[:, None] - s[None, :]) * slots[None, :])
            both = np.isfinite(restored) & np.isfinite(ra.ranges) & ~np.eye(n, dtype=bool)
            assert both.sum() > 0.5 * np.isfinite(restored).sum()
            err = restored[both] - ra.ranges[both] - term[both]
            assert np.abs(err).max() <= messages.COMPACT_RANGE_STEP_M + 1e-6  # two 3-cm quantizations, no more
            # and, once the skews are known (round 0's estimate alone is 0.1-1 ppm off: 30-300 m a second),
            # the residuals on the wire are the distances to the estimate's error, where the pseudo-ranges
            # are hundreds of metres off
            if est_round >= 2:
                assert np.abs(rb.ranges[both] - ra.ranges[both]).max() < 3.0 < 30.0 < np.abs(term[both]).max()
        outs.append(proc.process(rb))
        _uplink([m for m in sent_up if isinstance(m, messages.ClockEstimate) and m.round == r], tcxo)
    assert ages[0] == {0}  # round 0: no estimate yet, the pseudo-ranges as measured
    assert all(len(a) == 1 and a.pop() >= 1 for a in ages[2:])  # then residuals of one estimate a round
    assert all(o.status == "ok" for o in outs)
    assert outs[-1].clock_offset_error_ns < 1.0
    assert not any("does not hold" in e for e in proc.summary.events)


def test_links_naming_an_estimate_the_station_does_not_hold_are_dropped_with_an_event():
    node = SwarmNode(_scenario("tcxo", sigma_m=0.3))
    sent_up: list = []
    proc = RoundProcessor(node.scenario, on_uplink=sent_up.extend)
    for r in range(2):
        (rnd,), _ = _wire(node.make_round(r).packets)
        proc.process(rnd)
        _uplink([m for m in sent_up if isinstance(m, messages.ClockEstimate) and m.round == r], node)
    (rnd,), _ = _wire(node.make_round(2).packets)
    assert rnd.clock_age is not None
    fresh = RoundProcessor(node.scenario)  # a restarted station: it never sent those estimates
    fresh.process(rnd)
    dropped = fresh._clock_prediction_added(rnd)
    assert not np.isfinite(dropped.ranges[rnd.clock_age > 0]).any()
    assert any("does not hold" in e for e in fresh.summary.events)


def test_a_live_polled_run_with_drifting_clocks_sends_residuals_and_localizes(tmp_path: Path):
    src = packaged_scenarios()["tiny"].read_text()
    scenario = tmp_path / "tiny-budget-clocks.toml"
    scenario.write_text(src + '\n[clocks]\nmodel = "tcxo"\n\n[reporting]\npolicy = "budget"\nbudget_bytes = 2400\nk = 6\n')
    summary, tlog = tmp_path / "s.json", tmp_path / "r.tlog"
    proc = subprocess.run(
        [sys.executable, "-m", "swarmapp", "run", str(scenario), "--rounds", "6", "--poll", "--peer-timeout", "60",
         "--summary", str(summary), "--rrd", str(tmp_path / "r.rrd"), "--tlog", str(tlog)],
        capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rounds = json.loads(summary.read_text())["rounds"]
    assert [r["round"] for r in rounds] == list(range(6))
    assert all(r["status"] == "ok" and r["complete"] for r in rounds)
    assert rounds[-1]["clock_offset_error_ns"] < 1.0
    assert all(r["bytes_received"] <= 2_400 for r in rounds)
    ids = _msgids([p for _, p in iter_tlog(tlog)])
    assert ids.count(codec.ID_RANGE_COMPACT_CLOCKED) > 0
    assert "does not hold" not in proc.stdout + proc.stderr
    # the replay rebuilds the estimates the station sent from the log, so it adds back the same predictions
    replayed = tmp_path / "replay.json"
    again = subprocess.run([sys.executable, "-m", "swarmapp", "replay", str(tlog), "--summary", str(replayed)],
                           capture_output=True, text=True, timeout=240)
    assert again.returncode == 0, again.stderr
    for a, b in zip(rounds, json.loads(replayed.read_text())["rounds"], strict=True):
        np.testing.assert_allclose(np.array(b["positions"]), np.array(a["positions"]), atol=1e-9)
        assert b["clock_offset_error_ns"] == a["clock_offset_error_ns"]


def test_pair_links_carry_the_reverses_within_their_reach_and_count_the_rest():
    from swarmapp.swarm.node import _pair_backs

    r = np.array([[0.0, 100.0, 50.0], [103.0, 0.0, np.inf], [80.0, 20.0, 0.0]])
    chosen = np.array([[False, True, True], [False, False, False], [False, True, False]])
    back, too_far = _pair_backs(r, chosen)
    assert back[0, 1] == pytest.approx(3.0)  # 1 <- 0 rides in 0 <- 1
    assert np.isnan(back[0, 2]) and too_far == 1  # 2 <- 0 is 30 m off 0 <- 2: beyond the int8's 6.35 m
    assert np.isnan(back[2, 1])  # 1 <- 2 was not measured
    assert np.isnan(back[1]).all() and np.isnan(np.diag(back)).all()
