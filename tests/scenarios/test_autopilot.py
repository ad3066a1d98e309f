"""The simulated autopilots and the closed-loop flight (scenarios.autopilot)."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.autopilot import AutopilotBank, FlightSim
from scenarios.model import load_scenario
from scenarios.motion import SwarmMotion
from swarmloc.errors import ScenarioError


def _anchored(**autopilot):
    s = load_scenario("anchored")
    return s.updated({f"autopilot.{k}": v for k, v in autopilot.items()}) if autopilot else s


def test_truth_guidance_flies_the_swarms_own_motion_bit_for_bit():
    s = _anchored()
    flight, motion = FlightSim(s), SwarmMotion.from_scenario(s)
    for r in range(1, 81):
        motion.advance(r * s.rounds.period_s - motion.t_s)  # as the swarm node advances it
        flight.advance(r * s.rounds.period_s)
        np.testing.assert_array_equal(flight.p_true, s.frame.to_ned(motion.positions))
        assert np.abs(flight.errors()[1]).max() < 1e-6  # flight error: none


def test_a_delayed_measurement_is_fused_at_its_own_time():
    """Fusing a 0.5-s-old position at its time beats treating it as current by ~v × latency."""
    dt, L = 0.02, 2
    v = np.array([[10.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    bank = AutopilotBank(np.zeros((L, 3)), v.copy(), dt_s=dt, accel_std_mps2=0.05, bias_std_mps2=0.0)
    bank.P[:, :3, :3] = np.eye(3) * 100.0  # no idea where it is
    for _ in range(50):  # 1 s at 10 m/s, no acceleration
        bank.predict(np.zeros((L, 3)))
    truth_then = v[0] * 0.5  # where UAV 0 was at t = 0.5 s (the filters' prior is 0 ± 10 m)
    offset = np.array([3.0, -2.0, 1.0])
    bank.x[:, :3] += offset  # both filters are 3.7 m off
    assert bank.fuse(0, 0.5, truth_then, np.eye(3) * 0.01)
    assert bank.fuse(1, 1.0, truth_then, np.eye(3) * 0.01)  # the same reading taken as current
    now = v[0] * 1.0
    err_delayed = np.linalg.norm(bank.x[0, :3] - now)
    err_as_current = np.linalg.norm(bank.x[1, :3] - now)
    assert err_delayed < 0.2 and err_as_current > 4.0


def test_too_old_or_unusable_measurements_are_refused():
    bank = AutopilotBank(np.zeros((1, 3)), np.zeros((1, 3)), dt_s=0.02, accel_std_mps2=0.05, bias_std_mps2=0.02)
    for _ in range(400):  # 8 s
        bank.predict(np.zeros((1, 3)))
    assert not bank.fuse(0, 1.0, np.zeros(3), np.eye(3))  # older than the 5-s history
    assert not bank.fuse(0, 7.5, np.full(3, np.nan), np.eye(3))
    assert bank.rejected[0] == 2


def test_onboard_guidance_on_good_estimates_stays_on_the_plan():
    s = _anchored(guidance="onboard")
    flight = FlightSim(s)
    rng = np.random.default_rng(0)
    for r in range(1, 61):
        t = r * s.rounds.period_s
        flight.advance(t)
        # the station's estimate of the round, 0.2 m per axis, arriving 0.3 s later
        est = flight.p_true + rng.normal(scale=0.2, size=flight.p_true.shape)
        flight.advance(t + 0.3)
        for i in range(s.size):
            flight.fuse(i, t, est[i], np.eye(3) * 0.04)
    onboard, off_plan = flight.errors()
    assert np.median(onboard) < 0.3 and onboard.max() < 1.5
    assert np.median(off_plan) < 0.5 and off_plan.max() < 3.0


def test_imu_rate_must_divide_the_round_period():
    with pytest.raises(ScenarioError, match="whole number of IMU samples"):
        FlightSim(_anchored(imu_rate_hz=33.0))
