"""Clocks in a live run (issue 15): the swarm's pseudo-ranges and true clocks on the wire,
the station's score, the shared time on the uplink, and two real processes."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge import codec, framing, messages
from mavlink_bridge.assembler import RoundAssembler
from otfs import SPEED_OF_LIGHT
from scenarios.air import frame_seconds, poll_round, slot_times, world_state
from scenarios.model import load_scenario, packaged_scenarios, scenario_from_dict
from swarmapp.station.processor import RoundProcessor, clock_scores
from swarmapp.swarm.companion import SharedTime
from swarmapp.swarm.node import SwarmNode

TINY = load_scenario("tiny")


def _exact(scenario, clocks: str = "ideal"):
    """``scenario`` with noiseless Gaussian ranging (ranges = distances + the clocks' term)."""
    sc = scenario_from_dict({**scenario.to_dict(), "clocks": {"model": clocks}})
    return dataclasses.replace(sc, ranging=dataclasses.replace(sc.ranging, model="gaussian", sigma_m=0.0))


def _wire(packets, key=None):
    """The node's messages through the real encoder, decoder and assembler: the round."""
    enc = framing.PacketEncoder(system_id=1, component_id=191, key=key)
    dec = framing.PacketDecoder(key=key)
    asm = RoundAssembler(timeout_s=1.0)
    out = []
    for msg in dec.feed_many(enc.encode(packets)):
        out += asm.add(msg, 0.0)
    return out, enc.encode(packets)


def test_ideal_clocks_send_the_ranges_and_packets_of_before():
    node = SwarmNode(TINY)
    assert node.clocks is None
    sent = node.make_round(0)
    # the ranges poll_round gives without any clock argument, from the same streams
    fresh = SwarmNode(TINY)
    pos, vel = world_state(TINY, fresh.motion.positions, fresh.motion.velocities)
    meas = poll_round(TINY, pos, vel, TINY.rng("air"), slot_s=slot_times(0, len(pos), frame_seconds(TINY)))
    want = messages.encode_round(0, meas.ranges, meas.doppler_hz, meas.snr_db, meas.quality.astype(np.uint8))
    reports = [p for p in sent.packets if isinstance(p, messages.RangeReport)]
    assert len(reports) == len(want)
    for a, b in zip(reports, want, strict=True):
        assert np.array_equal(a.tx, b.tx) and np.array_equal(a.range_m, b.range_m)
    assert not any(isinstance(p, messages.ClockTruth) for p in sent.packets)
    for _, payload in codec.pack_payloads(reports):
        assert payload[249:] == bytes(4)  # range_base 0: trimmed, the packet of before
    end = sent.packets[-1]
    assert isinstance(end, messages.RoundEnd) and end.truth_sent == -(-TINY.nodes // messages.UAVS_PER_TRUTH)


def test_tcxo_clocks_send_pseudo_ranges_and_the_true_clocks(key):
    ideal, tcxo = SwarmNode(_exact(TINY)), SwarmNode(_exact(TINY, "tcxo"))
    for r in range(2):
        a, b = ideal.make_round(r), tcxo.make_round(r)
        (ra,), _ = _wire(a.packets, key)
        (rb,), packets = _wire(b.packets, key)
        theta, skew = tcxo.clocks.offsets_s, tcxo.clocks.skews
        slot = slot_times(r, TINY.nodes, frame_seconds(TINY))
        term = SPEED_OF_LIGHT * (theta[:, None] - theta[None, :] + (skew[:, None] - skew[None, :]) * slot[None, :])
        np.fill_diagonal(term, 0.0)
        fin = np.isfinite(ra.ranges)
        assert np.array_equal(fin, np.isfinite(rb.ranges))
        # pseudo-range = distance + c·(θ_rx − θ_tx + (s_rx − s_tx)·t_tx), through the wire to 1 mm
        assert np.abs(rb.ranges[fin] - ra.ranges[fin] - term[fin]).max() <= 1e-3
        assert (rb.ranges < 0).any() and (rb.ranges > 600.0).any()  # negative ones, and beyond the 520 m diagonal
        assert rb.complete and rb.truth_expected == rb.truth_received == ra.truth_received + 1
        np.testing.assert_allclose(rb.truth_clock_offsets_s, theta, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rb.truth_clock_skews, skew, rtol=1e-7, atol=0)
        assert ra.truth_clock_offsets_s is None
        assert all(len(p) <= 10 + 255 + 2 + 13 for p in packets)


def test_the_station_scores_its_clocks_and_the_swarm_shares_its_time():
    sc = dataclasses.replace(_exact(TINY, "tcxo"), ranging=dataclasses.replace(_exact(TINY).ranging, sigma_m=0.3))
    node = SwarmNode(sc)
    sent_up: list = []
    proc = RoundProcessor(sc, on_uplink=sent_up.extend)
    shared = SharedTime(sc.size)
    outs = []
    for r in range(6):
        (rnd,), _ = _wire(node.make_round(r).packets)
        outs.append(proc.process(rnd))
        est = [m for m in sent_up if isinstance(m, messages.ClockEstimate) and m.round == r]
        assert sum(len(m.ids) for m in est) == sc.nodes  # every node's clock, chunked
        enc = framing.PacketEncoder(system_id=255, component_id=190)
        for msg in framing.PacketDecoder().feed_many(enc.encode(est)):  # over the wire to the swarm
            now = r * sc.rounds.period_s + 0.1
            shared.take(msg, now, node.clocks.offsets_at(now - node.clocks.t_s))
    assert all(o.status == "ok" for o in outs)
    errs = [o.clock_offset_error_ns for o in outs]
    assert all(np.isfinite(errs)) and errs[-1] < 1.0 and errs[-1] < errs[0]
    assert outs[-1].clock_skew_error_ppm < 0.01
    assert f"clock {outs[-1].clock_offset_error_ns:6.3f} ns" in outs[-1].progress_line()
    scores = clock_scores([dataclasses.asdict(o) for o in outs], at_round=5)
    assert scores["rounds_scored"] == 6 and scores["offset_err_round5_ns"] == errs[4]
    rep = shared.report(at_round=5)
    # each UAV's shared time (its clock minus the estimate, run on by the skew) agrees with the
    # others' to about the estimate's error, 0.1 s after the round
    assert rep["rounds_scored"] == 6 and rep["error_last_ns"] < 1.0
    assert abs(rep["error_last_ns"] - errs[-1]) < 0.5


def test_a_round_whose_clock_truth_was_lost_is_estimated_but_not_scored():
    sc = _exact(TINY, "tcxo")
    node = SwarmNode(sc)
    asm = RoundAssembler(timeout_s=0.5)
    for msg in node.make_round(0).packets:
        if not isinstance(msg, messages.ClockTruth):
            assert asm.add(msg, 0.0) == []  # the round waits for the truth RoundEnd announced
    (rnd,) = asm.poll(1.0)
    assert rnd.truth_clock_offsets_s is None and rnd.truth_received == rnd.truth_expected - 1
    out = RoundProcessor(sc).process(rnd)
    assert out.status == "ok" and out.clock_pairs > 0 and np.isnan(out.clock_offset_error_ns)


def test_a_live_two_process_run_with_tcxo_clocks_localizes_at_its_bound(tmp_path: Path):
    src = packaged_scenarios()["tiny"].read_text()
    scenario = tmp_path / "tiny-clocks.toml"
    scenario.write_text(src + '\n[clocks]\nmodel = "tcxo"\n')
    summary = tmp_path / "s.json"
    proc = subprocess.run(
        # 0.5 s rounds: the swarm is still flying when the station's clock estimates come back
        [sys.executable, "-m", "swarmapp", "run", str(scenario), "--rounds", "5", "--period", "0.5", "--summary", str(summary),
         "--rrd", str(tmp_path / "r.rrd"), "--tlog", str(tmp_path / "r.tlog")],
        capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    data = json.loads(summary.read_text())
    rounds = data["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2, 3, 4]
    for r in rounds:
        assert r["status"] == "ok" and r["complete"] and r["links_received"] == 12 * 11
        assert r["rmse_raw_m"] < 2.0 * r["crlb_m"]  # the clocks removed: at the bound, as with ideal clocks
        assert r["clock_offset_error_ns"] < 1.0 and r["clock_pairs"] == 12 * 11 // 2
    assert data["clocks"]["rounds_scored"] == 5
    assert "shared time (SWARM_CLOCK_ESTIMATE" in proc.stdout and "clocks (gauge-free RMS" in proc.stdout


@pytest.mark.parametrize("name", ["clocks"])
def test_the_packaged_clock_scenario_is_the_default_swarm_on_tcxo(name):
    sc, default = load_scenario(name), load_scenario("default")
    assert sc.clocks.model == "tcxo" and default.clocks.model == "ideal"
    assert sc.seed == default.seed and sc.size == default.size and sc.rounds == default.rounds
    assert dataclasses.replace(sc, clocks=default.clocks, name=default.name, description=default.description,
                               source=default.source) == default


def test_a_corrected_range_s_sigma_grows_by_its_clock_correction():
    from swarmapp.station.processor import _with_clock_sigma

    std = np.array([1e-9, 2e-9, np.nan])
    out = _with_clock_sigma(0.5, std, 3)
    assert out.shape == (3, 3)
    np.testing.assert_allclose(out[0, 1], np.hypot(0.5, SPEED_OF_LIGHT * np.hypot(1e-9, 2e-9)))
    assert out[0, 2] == pytest.approx(np.hypot(0.5, SPEED_OF_LIGHT * 1e-9)) and out[2, 2] == 0.5  # unknown: no widening
    matrix = np.full((3, 3), 0.4)
    assert np.all(_with_clock_sigma(matrix, np.zeros(3), 3) == matrix)


def test_the_clock_uplink_s_payloads_fit_and_cost_what_the_encoder_sends():
    from swarmapp.station.uplink import clock_uplink_bytes_per_round

    for n, packets in ((50, 5), (1000, 100), (7, 1)):
        got, nbytes = clock_uplink_bytes_per_round(n)
        assert got == packets and nbytes <= packets * (10 + 235 + 2 + 13)
    assert codec.wire_dtype(codec.ID_CLOCK_ESTIMATE).itemsize == 235
    assert clock_uplink_bytes_per_round(50) == (5, 5 * (10 + 235 + 2 + 13))  # 10 nodes a message, nothing trimmed
