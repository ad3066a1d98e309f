"""Links measured at their transmitter's slot in the round, and the station's fix (issue 17)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from localization.ranges import ranges_at_epoch
from localization.synthetic import random_swarm
from mavlink_bridge.assembler import AssembledRound
from scenarios.air import frame_seconds, poll_round, slot_times, transmit_order
from scenarios.model import load_scenario, scenario_from_dict
from swarmapp.station.processor import RoundProcessor
from swarmloc.errors import ConfigError, ScenarioError

TINY = load_scenario("tiny")


def _exact(scenario, **otfs):
    ranging = dataclasses.replace(scenario.ranging, model="gaussian", sigma_m=0.0, retention=1.0, timing="timed")
    return dataclasses.replace(scenario, ranging=ranging, otfs=dataclasses.replace(scenario.otfs, **otfs))


def test_slots_follow_the_announced_order() -> None:
    order = transmit_order(7, 50)
    assert sorted(order.tolist()) == list(range(50))
    assert (transmit_order(7, 50) == order).all() and not (transmit_order(8, 50) == order).all()
    t = slot_times(7, 50, 57.9e-6)
    assert t[order[0]] == 0.0 and t[order[-1]] == pytest.approx(49 * 57.9e-6)
    assert frame_seconds(TINY) == pytest.approx(57.94e-6, rel=1e-3)


def test_a_closing_pair_is_measured_at_its_two_slots() -> None:
    # UAV 0 at the origin, UAV 1 1000 m north closing at 20 m/s; 1 transmits 1 ms after 0
    p = np.array([[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0]])
    v = np.array([[0.0, 0.0, 0.0], [-20.0, 0.0, 0.0]])
    slot = np.array([0.0, 1e-3])
    meas = poll_round(_exact(TINY), p, v, np.random.default_rng(0), slot_s=slot)
    assert meas.ranges[1, 0] == pytest.approx(1000.0)  # rx 1 <- tx 0, at t = 0
    assert meas.ranges[0, 1] == pytest.approx(1000.0 - 20.0 * 1e-3)  # rx 0 <- tx 1, at 1 ms
    assert meas.doppler_hz.shape == (2, 2)
    epoch, sigma = ranges_at_epoch(meas.ranges, slot, p, v, 0.3, velocity_std_mps=np.array([0.0, 0.5]))
    assert epoch[0, 1] == pytest.approx(1000.0) and epoch[1, 0] == pytest.approx(1000.0)
    # the velocity's uncertainty widens the late link's σ by 0.5 m/s x 1 ms
    assert sigma[0, 1] == pytest.approx(np.hypot(0.3, 0.5e-3)) and sigma[1, 0] == pytest.approx(0.3)


def test_snapshot_rounds_ignore_the_slots() -> None:
    p = np.array([[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0]])
    v = np.array([[0.0, 0.0, 0.0], [-20.0, 0.0, 0.0]])
    meas = poll_round(_exact(TINY), p, v, np.random.default_rng(0))
    assert meas.ranges[0, 1] == meas.ranges[1, 0] == pytest.approx(1000.0)


def test_bad_slots_and_shapes_are_one_clear_error() -> None:
    p = np.zeros((2, 3))
    p[1, 0] = 10.0
    with pytest.raises(ScenarioError, match="slot_s must be 2 finite times"):
        poll_round(_exact(TINY), p, np.zeros((2, 3)), np.random.default_rng(0), slot_s=np.array([0.0, -1.0]))
    with pytest.raises(ConfigError, match="ranges_at_epoch needs slot_s"):
        ranges_at_epoch(np.zeros((2, 2)), np.zeros(3), p, p, 1.0)
    with pytest.raises(ScenarioError, match="timing"):
        scenario_from_dict({"ranging": {"timing": "sometimes"}})


def _round(r: int, ranges: np.ndarray, truth: np.ndarray, vel: np.ndarray, period: float) -> AssembledRound:
    return AssembledRound.from_ranges(r, ranges, truth_positions=truth, truth_velocities=vel, sim_time_s=r * period)


@pytest.mark.parametrize("compensate", [True, False])
def test_the_station_brings_timed_links_to_the_round_start(compensate: bool) -> None:
    # slow slots (a 5 ms frame: a 12-UAV round lasts 60 ms) and 20 m/s: each link is up to
    # 2.4 m off the round's start, against a ranging σ of 5 cm
    scenario = _exact(TINY, delta_f_hz=6400.0)
    loc = dataclasses.replace(scenario.localization, motion_compensation=compensate, range_sigma_m=0.05)
    scenario = dataclasses.replace(scenario, localization=loc)
    rng = np.random.default_rng(3)
    n, period = 12, scenario.rounds.period_s
    start = random_swarm(n, side_m=300.0, rng=rng)
    heading = rng.uniform(0, 2 * np.pi, n)
    vel = 20.0 * np.column_stack([np.cos(heading), np.sin(heading), np.zeros(n)])
    proc = RoundProcessor(scenario)
    spec = dataclasses.replace(scenario.ranging, sigma_m=0.05)
    noisy = dataclasses.replace(scenario, ranging=spec)
    for r in range(6):
        truth = start + vel * r * period
        slots = slot_times(r, n, frame_seconds(scenario))
        meas = poll_round(noisy, truth, vel, rng, slot_s=slots)
        out = proc.process(_round(r, meas.ranges, truth, vel, period))
    if compensate:  # the tracks know the velocities: back at the bound
        assert out.rmse_raw_m < 2.0 * out.crlb_m
    else:  # as measured: the motion within the round breaks the fit, or the map is far off
        assert out.localized == 0 or out.rmse_raw_m > 5.0 * out.crlb_m


def test_motion_study_trial_compensation_recovers_the_snapshot(tmp_path) -> None:
    from scenarios.motion_study import VARIANTS, _motion_trial, motion_table
    from viz.figures import plot_motion

    rows = _motion_trial(0, 0, 0, 200, 20.0)
    by = {r["variant"]: r for r in rows}
    assert [r["variant"] for r in rows] == list(VARIANTS)
    assert all(r["coverage"] > 0.9 and np.isfinite(r["crlb_m"]) for r in rows)
    # the same noise draws: compensated within 10 % of the snapshot; the CRLB widens a little
    assert by["compensated"]["rmse_m"] <= 1.1 * by["snapshot"]["rmse_m"]
    assert by["compensated"]["crlb_m"] >= by["snapshot"]["crlb_m"]
    assert "| 200 |" in motion_table(rows)
    plot_motion(rows, tmp_path / "m.png")
    assert (tmp_path / "m.png").stat().st_size > 1000
