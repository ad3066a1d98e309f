"""Every node's own clock in the simulation (issue 15): offsets, drift, frequency offset."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from otfs import SPEED_OF_LIGHT
from scenarios.air import poll_round, slot_times
from scenarios.clocks import PPM, ClockModel
from scenarios.model import load_scenario, scenario_from_dict
from swarmloc.errors import ScenarioError

TINY = load_scenario("tiny")


def _gaussian(scenario, sigma_m=0.0):
    ranging = dataclasses.replace(scenario.ranging, model="gaussian", sigma_m=sigma_m, retention=1.0)
    return dataclasses.replace(scenario, ranging=ranging)


def _swarm(n=6, seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 300, (n, 3)), rng.normal(0, 5, (n, 3))


def test_clock_options_are_validated_with_one_line_errors(tmp_path: Path) -> None:
    for body, needle in (
        ('model = "gps"', "[clocks].model must be one of"),
        ("skew_std_ppm = 5", "[clocks].skew_std_ppm must be"),
        ("offset_std_s = -1e-6", "[clocks].offset_std_s must be"),
        ("skew_walk_ppm_per_sqrt_s = 1", "[clocks].skew_walk_ppm_per_sqrt_s must be"),
        ("drift = 1", "drift"),
    ):
        path = tmp_path / "c.toml"
        path.write_text(f"[clocks]\n{body}\n")
        with pytest.raises(ScenarioError) as exc:
            load_scenario(path)
        msg = str(exc.value)
        assert needle in msg and "\n" not in msg, msg
    with pytest.raises(ScenarioError, match="got 'gps'"):
        scenario_from_dict({"clocks": {"model": "gps"}})


def test_ideal_clocks_are_no_model_and_leave_the_ranges_bit_for_bit() -> None:
    assert TINY.clocks.model == "ideal" and ClockModel.from_scenario(TINY) is None
    for model in ("gaussian", "otfs"):
        sc = dataclasses.replace(TINY, ranging=dataclasses.replace(TINY.ranging, model=model))
        p, v = _swarm(5)
        slot = slot_times(3, 5, 57.9e-6)
        a = poll_round(sc, p, v, np.random.default_rng(4), slot_s=slot)
        b = poll_round(sc, p, v, np.random.default_rng(4), slot_s=slot,
                       clock_offsets_s=np.zeros(5), clock_skews=np.zeros(5))
        for name in ("ranges", "doppler_hz", "snr_db", "quality"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{model} {name}")


def test_tcxo_clocks_draw_from_their_own_stream() -> None:
    sc = scenario_from_dict({**_gaussian(TINY, 0.3).to_dict(), "clocks": {"model": "tcxo"}})
    clocks = ClockModel.from_scenario(sc)
    assert clocks is not None and clocks.offsets_s.shape == (sc.nodes,)
    assert np.std(clocks.offsets_s) > 0 and np.abs(clocks.skews).max() < 3 * 0.5 * PPM * 3
    p, v = _swarm(sc.nodes)
    a_rng, b_rng = sc.rng("air"), sc.rng("air")
    a = poll_round(sc, p, v, a_rng)
    b = poll_round(sc, p, v, b_rng, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
    # the same air draws: the clocks add exactly their own term and nothing else
    np.testing.assert_allclose(b.ranges - a.ranges, b.clock_range_m, atol=1e-6)
    assert a_rng.random() == b_rng.random()


def test_a_constant_offset_cancels_in_the_two_way_average() -> None:
    p, v = _swarm(6)
    slot = slot_times(9, 6, 1e-3)
    theta = np.array([3e-6, -2e-6, 0.5e-6, 7e-6, 0.0, -4e-6])  # microseconds: kilometres one way
    sc = _gaussian(TINY)
    ideal = poll_round(sc, p, v, np.random.default_rng(0), slot_s=slot)
    off = poll_round(sc, p, v, np.random.default_rng(0), slot_s=slot, clock_offsets_s=theta)
    one_way = off.ranges - ideal.ranges
    np.testing.assert_allclose(one_way, SPEED_OF_LIGHT * (theta[:, None] - theta[None, :]), atol=1e-6)
    assert np.abs(one_way).max() > 1000
    np.testing.assert_allclose(off.ranges + off.ranges.T, ideal.ranges + ideal.ranges.T, atol=1e-6)


def test_drift_does_not_cancel_half_the_skew_difference_times_the_gap() -> None:
    p, v = _swarm(6)
    slot = slot_times(9, 6, 1e-3)
    skew = np.array([1.0, -1.0, 0.5, 0.0, 0.8, -0.3]) * PPM
    sc = _gaussian(TINY)
    ideal = poll_round(sc, p, v, np.random.default_rng(0), slot_s=slot)
    drift = poll_round(sc, p, v, np.random.default_rng(0), slot_s=slot, clock_skews=skew)
    residual = (drift.ranges + drift.ranges.T) / 2 - (ideal.ranges + ideal.ranges.T) / 2
    # i <- j is sent at t_j, j <- i at t_i: c (s_i - s_j)(t_j - t_i) / 2
    expect = SPEED_OF_LIGHT * (skew[:, None] - skew[None, :]) * (slot[None, :] - slot[:, None]) / 2
    np.testing.assert_allclose(residual, expect, atol=1e-6)
    assert np.abs(residual).max() > 0.5  # metres: above the ranging sigma


def test_the_frequency_offset_appears_in_the_measured_doppler() -> None:
    # two UAVs at rest 200 m apart; UAV 1's clock runs 1 ppm fast: at 5.1 GHz its
    # carrier is 5.1 kHz high at UAV 0 (as if approaching), and UAV 1 hears 0 5.1 kHz low
    sc = dataclasses.replace(TINY, ranging=dataclasses.replace(TINY.ranging, model="otfs", retention=1.0))
    p = np.array([[0.0, 0.0, 0.0], [200.0, 0.0, 0.0]])
    v = np.zeros((2, 3))
    skew = np.array([0.0, 1.0]) * PPM
    fc = sc.otfs.carrier_hz
    rng = np.random.default_rng(2)
    rounds = [poll_round(sc, p, v, rng, clock_skews=skew) for _ in range(40)]
    assert all(m.detected[0, 1] and m.detected[1, 0] for m in rounds)
    # one link's Doppler estimate has a std of ~470 Hz: the mean of 40 is good to ~75 Hz
    at_0 = np.mean([m.doppler_hz[0, 1] for m in rounds])
    at_1 = np.mean([m.doppler_hz[1, 0] for m in rounds])
    assert at_0 == pytest.approx(+fc * 1e-6, abs=300)
    assert at_1 == pytest.approx(-fc * 1e-6, abs=300)
    ideal = np.mean([poll_round(sc, p, v, rng).doppler_hz[0, 1] for _ in range(40)])
    assert abs(ideal) < 300


def test_clock_model_advances_offset_by_skew_and_never_backwards() -> None:
    clocks = ClockModel(4, offset_std_s=1e-6, skew_std_ppm=1.0, rng=np.random.default_rng(0))
    theta, s = clocks.offsets_s.copy(), clocks.skews.copy()
    clocks.advance(2.0)
    np.testing.assert_allclose(clocks.offsets_s, theta + 2.0 * s, rtol=0, atol=1e-18)
    with pytest.raises(ScenarioError, match=r"ClockModel\.advance t_s must be"):
        clocks.advance(1.0)
    with pytest.raises(ScenarioError, match="clock_skews must be 3 finite numbers"):
        poll_round(_gaussian(TINY), *_swarm(3), np.random.default_rng(0), clock_skews=np.zeros(2))


def test_the_station_removes_the_clocks_before_localizing() -> None:
    from localization.clocks import gauge_free_rms
    from localization.synthetic import random_swarm
    from mavlink_bridge.assembler import AssembledRound
    from swarmapp.station.processor import RoundProcessor

    base = dataclasses.replace(_gaussian(TINY, 0.05), localization=dataclasses.replace(
        TINY.localization, range_sigma_m=0.05))
    sc = scenario_from_dict({**base.to_dict(), "clocks": {"model": "tcxo", "skew_std_ppm": 1.0}})
    n, period = sc.size, sc.rounds.period_s
    truth = random_swarm(n, side_m=300.0, rng=np.random.default_rng(3))
    vel = np.zeros_like(truth)
    clocks, air = ClockModel.from_scenario(sc), sc.rng("air")
    station, unaware = RoundProcessor(sc), RoundProcessor(base)
    for r in range(6):
        clocks.advance(r * period)
        slot = slot_times(r, n, 57.9e-6)
        m = poll_round(sc, truth, vel, air, slot_s=slot, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
        links = int(np.isfinite(m.ranges).sum() - n)

        def rnd(r=r, m=m, links=links):
            return AssembledRound.from_ranges(
                r, m.ranges, truth_positions=truth, truth_velocities=vel, sim_time_s=r * period, links=links
            )

        out, blind = station.process(rnd()), unaware.process(rnd())
    assert out.status == "ok" and out.rmse_raw_m < 2.0 * out.crlb_m
    assert out.clock_pairs == n * (n - 1) // 2 and out.clock_offset_std_ns < 0.2
    assert gauge_free_rms(out.clocks.offsets_s, clocks.offsets_s) < 3 * out.clock_offset_std_ns * 1e-9
    assert "clocks" in out.to_json(with_positions=True) and "clocks" not in out.to_json(with_positions=False)
    # a station that assumes common time: the pseudo-ranges break the map (or it is far off)
    assert blind.status == "failed" or blind.rmse_raw_m > 5.0 * blind.crlb_m


def test_the_station_takes_the_clocks_out_of_the_doppler(tmp_path: Path) -> None:
    """The reported Doppler is mostly clock (1 ppm = 5.1 kHz = 294 m/s at 5.1 GHz): the
    station's range-rates, corrected with its skews, are the truth's to the Doppler noise.
    Its clock estimate, scored against the simulation's clocks, goes to the recording."""
    from mavlink_bridge.assembler import AssembledRound
    from swarmapp.station.processor import RoundProcessor
    from viz import SwarmRecorder
    from viz.rrd import summarize_rrd

    sc = scenario_from_dict({
        **TINY.to_dict(), "ranging": {**TINY.to_dict()["ranging"], "model": "otfs-abstract", "retention": 1.0},
        "clocks": {"model": "tcxo", "skew_std_ppm": 1.0},
    })
    n, period = sc.size, sc.rounds.period_s
    rng = np.random.default_rng(4)
    truth, vel = rng.uniform(0, 300, (n, 3)), rng.normal(0, 8, (n, 3))
    clocks, air = ClockModel.from_scenario(sc), sc.rng("air")
    recorder = SwarmRecorder(rrd_path=tmp_path / "clocks.rrd", num_uavs=n, clocks=True)
    station = RoundProcessor(sc, recorder=recorder)
    station.clock_truth = lambda rnd: (clocks.offsets_s, clocks.skews)
    for r in range(4):
        clocks.advance(r * period)
        p = truth + vel * r * period
        slot = slot_times(r, n, 57.9e-6)
        m = poll_round(sc, p, vel, air, slot_s=slot, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
        rnd = dataclasses.replace(
            AssembledRound.from_ranges(r, m.ranges, truth_positions=p, truth_velocities=vel, sim_time_s=r * period),
            doppler_hz=m.doppler_hz,
        )
        out = station.process(rnd)
    heard = np.isfinite(m.doppler_hz)
    assert out.range_rate_links == heard.sum() > n
    assert np.isfinite(out.range_rate_mps[heard]).all() and not np.isfinite(out.range_rate_mps[~heard]).any()
    # as reported: the relative skews' carrier offset, hundreds of m/s; corrected: Doppler noise
    assert out.range_rate_rmse_raw_mps > 150.0
    assert out.range_rate_rmse_mps < 0.25 * out.range_rate_rmse_raw_mps and out.range_rate_rmse_mps < 60.0
    assert "range_rate_mps" in out.to_json(with_positions=True)
    assert "range_rate_mps" not in out.to_json(with_positions=False)
    assert out.clock_offset_error_ns < 1.0 and out.clock_skew_error_ppm < 0.01
    recorder.close()
    rows = summarize_rrd(tmp_path / "clocks.rrd").rows
    assert rows["clocks/offset_ns/error"] == rows["clocks/skew_ppm/std"] == 1 + 4  # style + 4 rounds
    assert rows["clocks/uavs/offset_ns"] == 4


def test_the_recorded_clock_run_verifies(tmp_path: Path) -> None:
    from swarmapp.proving.clock_run import record_clock_run
    from viz.rrd import summarize_rrd, verify_rrd

    outs = record_clock_run(tmp_path / "clocks.rrd", rounds=3)
    assert [o.status for o in outs] == ["ok"] * 3 and outs[-1].clock_offset_error_ns < 1.0
    assert outs[-1].range_rate_rmse_mps < 0.5 * outs[-1].range_rate_rmse_raw_mps
    verify_rrd(tmp_path / "clocks.rrd")
    assert summarize_rrd(tmp_path / "clocks.rrd").rows["clocks/uavs/skew_ppm"] == 3


def test_a_clock_truth_of_the_wrong_shape_is_not_scored_and_the_round_goes_on() -> None:
    from mavlink_bridge.assembler import AssembledRound
    from swarmapp.station.processor import RoundProcessor

    sc = scenario_from_dict({**_gaussian(TINY, 0.05).to_dict(), "clocks": {"model": "tcxo"}})
    n = sc.size
    truth, vel = _swarm(n, seed=5)
    clocks = ClockModel.from_scenario(sc)
    clocks.advance(0.0)
    m = poll_round(sc, truth, np.zeros_like(vel), sc.rng("air"), slot_s=slot_times(0, n, 57.9e-6),
                   clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
    station = RoundProcessor(sc)
    station.clock_truth = lambda rnd: (np.zeros(n), np.zeros(2))  # a broken hook: 2 skews
    out = station.process(AssembledRound.from_ranges(0, m.ranges, truth_positions=truth, sim_time_s=0.0))
    assert out.status == "ok" and out.clock_pairs > 0 and np.isnan(out.clock_offset_error_ns)
    assert any("clocks not scored" in e for e in station.summary.events)
