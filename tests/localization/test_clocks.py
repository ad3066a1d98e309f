"""The station's clock estimator (issue 15): two-way pairs → offsets and skews → corrected ranges."""

from __future__ import annotations

import numpy as np
import pytest

from localization.clocks import (
    SPEED_OF_LIGHT,
    ClockTracker,
    correct_doppler,
    correct_ranges,
    gauge_free_rms,
)
from scenarios.air import poll_round, slot_times
from scenarios.clocks import PPM, ClockModel
from scenarios.model import scenario_from_dict
from swarmloc.errors import ConfigError

SIGMA = 0.37


def _two_way(d):
    both = np.isfinite(d) & np.isfinite(d.T)
    np.fill_diagonal(both, False)
    return ((d + d.T) / 2)[both]


def test_drift_survives_two_way_averaging_and_the_estimator_removes_it() -> None:
    n, frame = 20, 0.5e-3  # a 10 ms round: 1 ppm of relative skew leaves up to 1.5 m
    sc = scenario_from_dict({
        "swarm": {"size": n}, "ranging": {"model": "gaussian", "sigma_m": SIGMA},
        "clocks": {"model": "tcxo", "skew_std_ppm": 1.0},
    })
    rng = np.random.default_rng(5)
    p, v = rng.uniform(0, 500, (n, 3)), np.zeros((n, 3))
    clocks, tracker, air = ClockModel.from_scenario(sc), ClockTracker(), sc.rng("air")
    for r in range(10):
        clocks.advance(0.5 * r)
        slot = slot_times(r, n, frame)
        m = poll_round(sc, p, v, air, slot_s=slot, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
        est = tracker.update(0.5 * r, m.ranges, slot, SIGMA)
    truth = _two_way(m.true_distances_m + np.where(np.isfinite(m.ranges), 0.0, np.inf))
    plain = _two_way(m.ranges) - truth
    fixed = _two_way(correct_ranges(m.ranges, slot, est.offsets_s, est.skews)) - truth
    ideal = _two_way(m.ranges - m.clock_range_m) - truth  # the same noise, ideal clocks
    noise = np.sqrt(np.mean(ideal**2))
    assert noise == pytest.approx(SIGMA / np.sqrt(2), rel=0.2)
    assert np.sqrt(np.mean(plain**2)) > 1.5 * noise
    assert np.sqrt(np.mean(fixed**2)) < 1.02 * noise
    assert gauge_free_rms(est.offsets_s, clocks.offsets_s) < 1e-9
    assert gauge_free_rms(est.skews, clocks.skews) < 0.01 * PPM
    # the claimed uncertainty is of the size of the error
    err = gauge_free_rms(est.offsets_s, clocks.offsets_s)
    assert 0.5 < err / np.sqrt(np.mean(est.offset_std_s**2)) < 2.0
    assert abs(est.offsets_s.mean()) < 1e-15 and est.pairs == plain.size // 2 > 100


def test_a_liars_pairs_are_gated_out() -> None:
    n = 12
    rng = np.random.default_rng(1)
    d = rng.uniform(50, 400, (n, n))
    d = (d + d.T) / 2 + rng.normal(0, SIGMA, (n, n))
    np.fill_diagonal(d, 0.0)
    d[3, :] += rng.uniform(-300, 300, n)  # UAV 3 reports nonsense
    d[3, 3] = 0.0
    est = ClockTracker().update(0.0, d, np.arange(n) * 57.9e-6, SIGMA)
    assert est.rejected >= n - 2
    others = np.delete(np.arange(n), 3)
    assert np.sqrt(np.mean(est.offsets_s[others] ** 2)) < 1e-9


def test_corrections_and_their_sign() -> None:
    theta, s = np.array([10e-9, 0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0, 0.0]) * PPM
    slot = np.array([0.0, 1e-3, 2e-3, 3e-3])
    d = np.full((4, 4), 100.0)
    np.fill_diagonal(d, 0.0)
    out = correct_ranges(d, slot, theta, s)
    assert out[0, 2] == pytest.approx(100.0 - SPEED_OF_LIGHT * 10e-9)  # a late receiver clock reads long
    assert out[2, 0] == pytest.approx(100.0 + SPEED_OF_LIGHT * 10e-9)
    assert out[1, 3] == pytest.approx(100.0 - SPEED_OF_LIGHT * 1e-6 * 3e-3)  # θ_1 at tx 3's slot
    nu = correct_doppler(np.zeros((4, 4)), s, 5.1e9)
    assert nu[0, 1] == pytest.approx(-5100.0) and nu[1, 0] == pytest.approx(5100.0)


def test_tracker_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="ClockTracker gate_sigma must be a finite number > 0; got"):
        ClockTracker(gate_sigma=0)
    with pytest.raises(ConfigError, match="slot_s must be 4 finite times"):
        ClockTracker().update(0.0, np.zeros((4, 4)), np.zeros(3), SIGMA)
