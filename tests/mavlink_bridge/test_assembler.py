from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavlink_bridge import messages
from mavlink_bridge.assembler import RoundAssembler
from swarmloc.errors import ConfigError


def _round_messages(r: int, L: int, rng: np.random.Generator, *, missing: float = 0.2, truth: bool = True):
    ranges = rng.uniform(0.0, 1800.0, (L, L))
    ranges[rng.random((L, L)) < missing] = np.inf
    doppler = rng.normal(0.0, 500.0, (L, L))
    reports = messages.encode_round(r, ranges, doppler, None, None)
    pos = rng.normal(0.0, 100.0, (L, 3))
    vel = rng.normal(0.0, 5.0, (L, 3))
    tr = messages.encode_truth(r, pos, vel, 0.5 * r) if truth else []
    end = messages.round_end(r, L, reports, tr, sim_time_s=0.5 * r)
    return ranges, doppler, pos, vel, reports, tr, end


def _expected(ranges: np.ndarray) -> np.ndarray:
    want = ranges.copy()
    np.fill_diagonal(want, 0.0)
    return want


def test_full_round_completes_once_in_any_order(rng):
    L = 300
    ranges, _doppler, pos, vel, reports, tr, end = _round_messages(9, L, rng)
    msgs = [*reports, *tr, end]
    order = rng.permutation(len(msgs))
    asm = RoundAssembler(timeout_s=1.0)
    closed = []
    for k, i in enumerate(order):
        closed += asm.add(msgs[i], now_s=0.001 * k)
    assert len(closed) == 1
    rnd = closed[0]
    assert rnd.complete and not rnd.timed_out and rnd.num_uavs == L and rnd.round == 9
    assert rnd.reports_received == rnd.reports_expected == len(reports)
    assert rnd.links_received == rnd.links_expected == int(np.isfinite(ranges).sum() - np.isfinite(np.diag(ranges)).sum())
    want = _expected(ranges)
    assert np.array_equal(np.isinf(rnd.ranges), np.isinf(want))
    np.testing.assert_allclose(rnd.ranges[np.isfinite(want)], want[np.isfinite(want)], atol=0)
    np.testing.assert_array_equal(rnd.truth_positions, pos)
    np.testing.assert_array_equal(rnd.truth_velocities, vel)
    assert rnd.sim_time_s == 4.5 and rnd.truth_received == rnd.truth_expected == len(tr)
    assert asm.rounds_completed == 1 and asm.poll(100.0) == []


def test_l2000_round_shuffled_duplicated_with_drops(rng):
    L = 2000
    ranges, _, _, _, reports, _, end = _round_messages(1, L, rng, missing=0.7, truth=False)
    n = len(reports)
    dropped = set(rng.choice(n, size=n // 20, replace=False).tolist())
    kept = [i for i in range(n) if i not in dropped]
    dups = rng.choice(kept, size=n // 10, replace=True).tolist()
    stream = [reports[i] for i in kept + dups] + [end]
    order = rng.permutation(len(stream))
    asm = RoundAssembler(timeout_s=2.0, max_uavs=L)
    closed = []
    for i in order:
        closed += asm.add(stream[i], now_s=0.0)
    assert closed == []  # incomplete: waits for the timeout
    assert asm.poll(1.9) == []
    (rnd,) = asm.poll(2.0)
    assert rnd.timed_out and not rnd.complete
    assert rnd.reports_expected == n and rnd.reports_received == len(kept) and rnd.reports_lost == len(dropped)
    assert rnd.duplicates == len(dups) == asm.duplicates
    want = _expected(ranges)
    for i in dropped:
        want[reports[i].rx, reports[i].tx] = np.inf
    assert np.array_equal(rnd.ranges, want)  # exactly the kept links, each once; dropped stay missing
    assert rnd.links_received == sum(len(reports[i].tx) for i in kept) == int(np.isfinite(want).sum()) - L


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31), L=st.integers(2, 40), dup=st.floats(0.0, 1.0))
def test_interleaved_rounds_with_duplicates_all_complete_exactly(seed, L, dup):
    rng = np.random.default_rng(seed)
    rounds = {r: _round_messages(r, L, rng) for r in (3, 4, 5)}
    stream = []
    for _, _, _, _, reports, tr, end in rounds.values():
        msgs = [*reports, *tr, end]
        stream += msgs + [m for m in msgs if rng.random() < dup]
    asm = RoundAssembler(timeout_s=1.0)
    closed = {}
    for i in rng.permutation(len(stream)):
        for rnd in asm.add(stream[i], now_s=0.0):
            assert rnd.round not in closed
            closed[rnd.round] = rnd
    assert sorted(closed) == [3, 4, 5]
    for r, (ranges, _, pos, _, _, _, _) in rounds.items():
        assert closed[r].complete
        assert np.array_equal(closed[r].ranges, np.where(np.eye(L, dtype=bool), 0.0, ranges))
        np.testing.assert_array_equal(closed[r].truth_positions, pos)
    late = sum(asm.rejected.values())
    assert asm.duplicates + late == len(stream) - sum(len(m[4]) + len(m[5]) + 1 for m in rounds.values())


def test_rejections_are_counted_by_reason(rng):
    asm = RoundAssembler(timeout_s=1.0, max_uavs=10, history=5, max_round_jump=50)
    *_, reports, _tr, end = _round_messages(100, 10, rng, truth=False)
    for m in [*reports, end]:
        asm.add(m, 0.0)
    assert asm.rounds_completed == 1
    assert asm.add(reports[0], 0.1) == []
    assert asm.rejected["round_already_done"] == 1
    assert asm.add(messages.RoundEnd(round=94, num_uavs=10, reports_sent=1, links_sent=1, truth_sent=0, sim_time_s=0), 0.1) == []
    assert asm.rejected["round_too_old"] == 1
    assert asm.add(messages.RoundEnd(round=151, num_uavs=10, reports_sent=1, links_sent=1, truth_sent=0, sim_time_s=0), 0.1) == []
    assert asm.rejected["round_too_far_ahead"] == 1
    far = messages.RangeReport(round=101, rx=10, tx=[1], range_m=[1.0], doppler_hz=[0.0], snr_db=[0.0], quality=[0])
    assert asm.add(far, 0.1) == []
    assert asm.rejected["uav_id_out_of_range"] == 1
    assert asm.flush() == []  # nothing rejected opened a round


def test_ids_beyond_the_announced_num_uavs_are_dropped_at_close():
    asm = RoundAssembler(timeout_s=1.0)
    good = messages.RangeReport(round=1, rx=0, tx=[1], range_m=[5.0], doppler_hz=[0.0], snr_db=[0.0], quality=[0])
    bad = messages.RangeReport(round=1, rx=1, tx=[7], range_m=[6.0], doppler_hz=[0.0], snr_db=[0.0], quality=[0])
    asm.add(good, 0.0)
    asm.add(bad, 0.0)
    (rnd,) = asm.add(messages.RoundEnd(round=1, num_uavs=3, reports_sent=2, links_sent=2, truth_sent=0, sim_time_s=1.0), 0.0)
    assert rnd.num_uavs == 3 and rnd.ranges[0, 1] == 5.0 and rnd.links_received == 1
    assert not rnd.complete  # one announced report was unusable
    assert asm.rejected["uav_id_out_of_range"] == 1


def test_round_end_conflict_and_duplicate():
    asm = RoundAssembler(timeout_s=1.0)
    end = messages.RoundEnd(round=1, num_uavs=3, reports_sent=5, links_sent=9, truth_sent=0, sim_time_s=1.0)
    asm.add(end, 0.0)
    asm.add(end, 0.0)
    asm.add(messages.RoundEnd(round=1, num_uavs=4, reports_sent=5, links_sent=9, truth_sent=0, sim_time_s=1.0), 0.0)
    assert asm.duplicates == 1 and asm.rejected["round_end_conflict"] == 1
    (rnd,) = asm.flush()
    assert rnd.num_uavs == 3 and not rnd.complete and not rnd.timed_out and asm.rounds_flushed == 1


def test_eviction_bounds_open_rounds():
    asm = RoundAssembler(timeout_s=100.0, max_open_rounds=2)
    rep = lambda r: messages.RangeReport(round=r, rx=0, tx=[1], range_m=[1.0], doppler_hz=[0.0], snr_db=[0.0], quality=[0])  # noqa: E731
    assert asm.add(rep(1), 0.0) == [] and asm.add(rep(2), 0.0) == []
    (evicted,) = asm.add(rep(3), 0.0)
    assert evicted.round == 1 and evicted.timed_out and [r.round for r in asm.flush()] == [2, 3]


def test_num_uavs_fallbacks():
    asm = RoundAssembler(timeout_s=1.0)
    rep = lambda r, rx, tx: messages.RangeReport(round=r, rx=rx, tx=[tx], range_m=[1.0], doppler_hz=[0.0], snr_db=[0.0], quality=[0])  # noqa: E731
    poll = messages.Poll(round=1, num_uavs=12, schedule_seed=0, M=32, N=32, delta_f_hz=5e5, carrier_hz=5e9,
                      pilot_snr_db=25.0, data_to_pilot_db=-10.0)
    asm.add(poll, 0.0)
    asm.add(rep(1, 0, 1), 0.0)
    assert asm.poll(5.0)[0].num_uavs == 12  # from the poll
    asm.add(rep(2, 0, 3), 5.0)
    assert asm.poll(10.0)[0].num_uavs == 12  # from the previous round
    asm.add(rep(3, 0, 20), 10.0)
    assert asm.poll(20.0)[0].num_uavs == 21  # largest id + 1


def test_missing_truth_rows_are_nan(rng):
    asm = RoundAssembler(timeout_s=1.0)
    _, _, pos, _, reports, tr, end = _round_messages(1, 20, rng)
    for m in [*reports, tr[0], tr[2], end]:
        asm.add(m, 0.0)
    (rnd,) = asm.poll(2.0)
    assert rnd.truth_received == 2 and rnd.truth_expected == 3 and not rnd.complete
    np.testing.assert_array_equal(rnd.truth_positions[:9], pos[:9])
    assert np.all(np.isnan(rnd.truth_positions[9:18]))


def test_heartbeats_are_ignored_and_options_validated():
    asm = RoundAssembler(timeout_s=1.0)
    assert asm.add(messages.Heartbeat(), 0.0) == [] and asm.flush() == []
    with pytest.raises(ConfigError, match="timeout_s"):
        RoundAssembler(timeout_s=0.0)
    with pytest.raises(ConfigError, match="max_uavs"):
        RoundAssembler(timeout_s=1.0, max_uavs=0)


def test_baro_altitudes_join_their_round_and_a_lost_chunk_leaves_nan(rng):
    L = 90
    *_, reports, tr, end = _round_messages(5, L, rng)
    alt = rng.uniform(100.0, 400.0, L)
    baro = messages.encode_baro(5, alt)
    asm = RoundAssembler(timeout_s=1.0, max_uavs=128)
    out = []
    # the middle chunk is lost; the round end comes last, as the relay sends it
    for m in [*reports, *tr, baro[0], baro[2], end]:
        out += asm.add(m, 0.0)
    assert len(out) == 1 and out[0].complete
    got = out[0].baro_altitude_m
    np.testing.assert_array_equal(got[:40], alt[:40])
    assert np.isnan(got[40:80]).all()
    np.testing.assert_array_equal(got[80:], alt[80:])


def test_a_round_without_baro_has_none(rng):
    asm = RoundAssembler(timeout_s=1.0, max_uavs=64)
    out = []
    *_, reports, tr, end = _round_messages(1, 20, rng)
    for m in [*reports, *tr, end]:
        out += asm.add(m, 0.0)
    assert out[0].baro_altitude_m is None
