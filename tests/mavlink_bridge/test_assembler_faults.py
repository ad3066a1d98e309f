"""The assembler under the fault campaign's findings: lost round ends, hostile rounds, huge L."""

from __future__ import annotations

import numpy as np

from mavlink_bridge import messages
from mavlink_bridge.assembler import RoundAssembler


def _round(r: int, L: int, rng: np.random.Generator) -> list:
    ranges = rng.uniform(10.0, 900.0, (L, L))
    reports = messages.encode_round(r, ranges, None, None, None)
    truth = messages.encode_truth(r, rng.normal(0.0, 100.0, (L, 3)), np.zeros((L, 3)), 0.5 * r)
    return [*reports, *truth, messages.round_end(r, L, reports, truth, sim_time_s=0.5 * r)]


def _report(r: int, rx: int, tx: list[int]) -> messages.RangeReport:
    n = len(tx)
    return messages.RangeReport(round=r, rx=rx, tx=tx, range_m=[5.0] * n, doppler_hz=[0.0] * n,
                             snr_db=[0.0] * n, quality=[1] * n)


def test_a_lost_round_end_costs_the_grace_not_the_timeout(rng):
    """Round 0 loses its RoundEnd; it closes as soon as round 1 completes, not 5 s later."""
    asm = RoundAssembler(timeout_s=5.0, superseded_after_s=0.05)
    r0, r1 = _round(0, 8, rng), _round(1, 8, rng)
    out = []
    for m in r0[:-1]:
        out += asm.add(m, 0.0)
    for m in r1:
        out += asm.add(m, 0.5)
    assert [r.round for r in out] == [0, 1]
    assert out[0].superseded and not out[0].complete and not out[0].timed_out
    assert out[0].reports_expected is None and out[0].reports_received == len(r0) - 1 - 1  # minus end, truth
    assert out[1].complete and not out[1].superseded
    assert asm.rounds_superseded == 1 and asm.rounds_completed == 1 and asm.rounds_timed_out == 0


def test_rounds_come_out_in_order_under_loss_and_reordering(rng):
    """30 % of messages lost, neighbours swapped: every round handed out once, increasing."""
    L, stream, t = 6, [], 0.0
    for r in range(12):
        for m in _round(r, L, rng):
            if rng.random() >= 0.3:
                stream.append((m, t))
            t += 0.001
        t += 0.5
    for k in range(0, len(stream) - 1, 7):  # local reordering
        stream[k], stream[k + 1] = stream[k + 1], stream[k]
    asm = RoundAssembler(timeout_s=1.0)
    out = []
    for m, now in stream:
        out += asm.poll(now)
        out += asm.add(m, now)
    out += asm.flush()
    numbers = [r.round for r in out]
    assert numbers == sorted(set(numbers))
    assert set(numbers) == {m.round for m, _ in stream}


def test_a_complete_round_waits_for_an_older_round_still_arriving(rng):
    asm = RoundAssembler(timeout_s=5.0, superseded_after_s=0.05)
    r0, r1 = _round(0, 6, rng), _round(1, 6, rng)
    assert asm.add(r0[0], 0.0) == []
    for m in r1:  # round 1 completes while round 0 is still active (same instant)
        assert asm.add(m, 0.0) == []
    out = []
    for m in r0[1:]:
        out += asm.add(m, 0.0)
    assert [(r.round, r.complete) for r in out] == [(0, True), (1, True)]


def test_a_lone_round_far_ahead_does_not_block_the_genuine_ones(rng):
    asm = RoundAssembler(timeout_s=1.0)
    out = asm.add(_report(600, 0, [1, 2]), 0.0)  # hostile, but within max_round_jump
    for r in range(3):
        for m in _round(r, 6, rng):
            out += asm.add(m, 0.1 + r)
        out += asm.poll(0.2 + r)
    out += asm.flush()
    genuine = [r for r in out if r.round < 600]
    assert [r.round for r in genuine] == [0, 1, 2] and all(r.complete for r in genuine)
    assert [r.round for r in out].count(600) == 1  # handed out once, on its own timeout


def test_ids_beyond_a_known_round_end_are_rejected_on_arrival(rng):
    asm = RoundAssembler(timeout_s=1.0)
    end = messages.RoundEnd(round=4, num_uavs=5, reports_sent=2, links_sent=2, truth_sent=0, sim_time_s=2.0)
    assert asm.add(end, 0.0) == []
    assert asm.add(_report(4, 7, [1]), 0.0) == []  # rx >= 5: would count towards completion
    assert asm.rejected["uav_id_out_of_range"] == 1
    asm.add(_report(4, 0, [1]), 0.0)
    (rnd,) = asm.add(_report(4, 1, [0]), 0.0)
    assert rnd.complete and rnd.links_received == 2


def test_a_round_end_announcing_65535_uavs_allocates_nothing():
    asm = RoundAssembler(timeout_s=1.0, max_uavs=100)
    huge = messages.RoundEnd(round=1, num_uavs=65535, reports_sent=1, links_sent=1, truth_sent=0, sim_time_s=1.0)
    assert asm.add(huge, 0.0) == [] and asm.rejected["uav_id_out_of_range"] == 1
    assert asm.flush() == []


def test_non_finite_truth_rows_become_nan():
    asm = RoundAssembler(timeout_s=1.0)
    pos = np.array([[1.0, 2.0, 3.0], [np.inf, 0.0, 0.0], [np.nan, 1.0, 1.0], [4.0, 5.0, 6.0]])
    truth = messages.Truth(round=2, ids=[0, 1, 2, 3], positions=pos, velocities=np.zeros((4, 3)), sim_time_s=1.0)
    asm.add(truth, 0.0)
    asm.add(_report(2, 0, [1, 2, 3]), 0.0)
    (rnd,) = asm.flush()
    assert np.isnan(rnd.truth_positions[1:3]).all() and np.isnan(rnd.truth_velocities[1:3]).all()
    np.testing.assert_array_equal(rnd.truth_positions[[0, 3]], pos[[0, 3]])


def test_a_lone_message_of_a_newer_round_supersedes_nothing(rng):
    asm = RoundAssembler(timeout_s=5.0, superseded_after_s=0.05)
    r0 = _round(0, 6, rng)
    asm.add(r0[0], 0.0)
    assert asm.add(_report(1, 0, [1]), 1.0) == []  # one message: round 1 has not started
    assert asm.poll(1.0) == []
    assert asm.add(_report(1, 1, [0]), 1.0)[0].round == 0  # the second one starts it
    assert [r.round for r in asm.flush()] == [1]


def test_every_round_of_a_lossy_stream_waits_only_the_grace(rng):
    """At 30 % loss no 6-UAV round completes; each still closes right after the next starts."""
    asm = RoundAssembler(timeout_s=5.0, superseded_after_s=0.05)
    closed_at: dict[int, float] = {}
    t = 0.0
    for r in range(10):
        for m in _round(r, 6, rng)[1:]:  # the first report of every round is lost
            for rnd in asm.add(m, t):
                closed_at[rnd.round] = t
            t += 0.001
        t += 0.5
        for rnd in asm.poll(t):
            closed_at[rnd.round] = t
    assert sorted(closed_at) == list(range(9))  # the last waits for its timeout or a flush
    assert asm.rounds_superseded == 9 and asm.rounds_timed_out == 0
