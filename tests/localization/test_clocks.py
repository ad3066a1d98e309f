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


def test_a_round_the_gate_empties_keeps_the_prediction() -> None:
    n = 8
    rng = np.random.default_rng(2)
    d = rng.uniform(50, 400, (n, n))
    d = (d + d.T) / 2 + rng.normal(0, SIGMA, (n, n))
    np.fill_diagonal(d, 0.0)
    tracker = ClockTracker(gate_sigma=1e-9)  # every residual is beyond it
    est = tracker.update(0.0, d, np.arange(n) * 57.9e-6, SIGMA)
    assert est.pairs == 0 and est.rejected == n * (n - 1) // 2
    assert not est.offsets_s.any() and np.allclose(est.offset_std_s, 1e-4)  # the a-priori
    est = tracker.update(0.5, d, np.arange(n) * 57.9e-6, SIGMA)  # and the next round runs
    assert est.pairs == 0 and np.isfinite(est.offset_std_s).all()


def test_tracker_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="ClockTracker gate_sigma must be a finite number > 0; got"):
        ClockTracker(gate_sigma=0)
    with pytest.raises(ConfigError, match="slot_s must be 4 finite times"):
        ClockTracker().update(0.0, np.zeros((4, 4)), np.zeros(3), SIGMA)


def _dense_reference(rounds, gate=6.0):
    """The estimator as first written: dense inverses, the pairs scattered with np.add.at."""
    from localization.clocks import two_way_pairs

    x = C = None
    t_last = None
    out = []
    for t, d, slot in rounds:
        i, j, y, mid, s = two_way_pairs(d, slot, SIGMA)
        n = d.shape[0]
        if x is None:
            x, C = np.zeros((n, 2)), np.diag(np.r_[np.full(n, 1e5**2), np.full(n, 4.0)])
        else:
            a, dt = 1e3 * (t - t_last), t - t_last
            F = np.block([[np.eye(n), a * np.eye(n)], [np.zeros((n, n)), np.eye(n)]])
            q = np.array([[1e-2 * dt + 1e-8 * a * a * dt / 3, 1e-8 * a * dt / 2], [1e-8 * a * dt / 2, 1e-8 * dt]])
            C = F @ C @ F.T + np.kron(q, np.eye(n))
            x = x @ np.array([[1.0, 0.0], [a, 1.0]])
        t_last = t
        keep = np.ones(len(y), dtype=bool)
        for _ in range(2):
            seen = np.zeros(n, dtype=bool)
            seen[i[keep]] = seen[j[keep]] = True
            x0 = x - x[seen].mean(axis=0)
            H = np.zeros((keep.sum(), 2 * n))
            k = np.arange(keep.sum())
            H[k, i[keep]], H[k, j[keep]] = 1.0, -1.0
            H[k, n + i[keep]], H[k, n + j[keep]] = mid[keep], -mid[keep]
            W = np.diag(1.0 / s[keep] ** 2)
            lam = np.linalg.inv(C) + H.T @ W @ H
            eta = np.linalg.inv(C) @ np.r_[x0[:, 0], x0[:, 1]] + H.T @ W @ y[keep]
            g = np.zeros((2, 2 * n))
            g[0, :n][seen] = g[1, n:][seen] = 1.0 / seen.sum()
            lam += lam.diagonal().max() * seen.sum() * (g.T @ g)
            Cn = np.linalg.inv(lam)
            sol = Cn @ eta
            sol[:n] -= sol[:n][seen].mean()
            sol[n:] -= sol[n:][seen].mean()
            xn = np.stack([sol[:n], sol[n:]], axis=1)
            r = (y - (xn[i, 0] - xn[j, 0]) - (xn[i, 1] - xn[j, 1]) * mid) / s
            new = keep & (np.abs(r) <= gate)
            if new.sum() == keep.sum():
                break
            keep = new
        x, C = xn, Cn
        out.append((x.copy(), np.sqrt(np.diag(C)), int(keep.sum())))
    return out


@pytest.mark.parametrize("fault", ["none", "one report", "a liar"])
def test_the_cholesky_filter_is_the_dense_one(fault, monkeypatch) -> None:
    """Cholesky, sparse HᵀWH and the gate's downdate give the plain dense filter's numbers.

    One bad report of a well-linked UAV is gated by a downdate of the first solve's
    factor (one factorization in the round); a UAV whose every pair is dropped by the
    refactored system."""
    import localization.clocks as clocks_mod

    n = 30
    sc = scenario_from_dict({
        "swarm": {"size": n}, "ranging": {"model": "gaussian", "sigma_m": SIGMA, "max_range_m": 350.0},
        "clocks": {"model": "tcxo"},
    })
    rng = np.random.default_rng(11)
    p, v = rng.uniform(0, 600, (n, 3)), np.zeros((n, 3))
    clocks, air = ClockModel.from_scenario(sc), sc.rng("air")
    rounds = []
    for r in range(5):
        clocks.advance(0.5 * r)
        slot = slot_times(r, n, 57.9e-6)
        d = poll_round(sc, p, v, air, slot_s=slot, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews).ranges
        heard = np.isfinite(d) & ~np.eye(n, dtype=bool)
        if r == 3 and fault != "none":
            d = d.copy()
            if fault == "one report":  # 10 m (33 ns, ~40 σ) on the best-linked UAV's first report
                k = int(np.argmax(heard.sum(axis=1)))
                d[k, np.flatnonzero(heard[k])[0]] += 10.0
            else:  # UAV 7's reports 40 m off: every pair of it goes
                d[7, heard[7]] += 40.0
        rounds.append((0.5 * r, d, slot))
    solves = []
    real_solve = clocks_mod._JointSolve.solve
    monkeypatch.setattr(clocks_mod._JointSolve, "solve", lambda self, keep: solves.append(1) or real_solve(self, keep))
    tracker = ClockTracker(offset_walk_s_per_sqrt_s=1e-10, skew_walk_ppm_per_sqrt_s=1e-4)
    rejected = []
    for (t, d, slot), (x, std, pairs) in zip(rounds, _dense_reference(rounds), strict=True):
        est = tracker.update(t, d, slot, SIGMA)
        np.testing.assert_allclose(est.offsets_s * 1e9, x[:, 0], atol=1e-6)
        np.testing.assert_allclose(est.skews * 1e6, x[:, 1], atol=1e-9)
        np.testing.assert_allclose(np.sqrt(np.diag(tracker.C)), std, rtol=1e-6)  # before the gauge
        assert est.pairs == pairs
        rejected.append(est.rejected)
    assert rejected[:3] == [0, 0, 0] and rejected[4] == 0
    assert (rejected[3] > 0) == (fault != "none")
    assert len(solves) == 5 + (fault == "a liar")  # the downdate refactors nothing


def test_the_predicted_clock_term_is_the_carried_estimates_and_correct_ranges_removes_it(rng) -> None:
    from localization.clocks import SPEED_OF_LIGHT, clock_bias_m, predicted_clock_bias_m

    n = 7
    theta, skew = rng.normal(0.0, 1e-6, n), rng.normal(0.0, 0.5e-6, n)
    slots = np.arange(n) * 57.9e-6
    bias = clock_bias_m(slots, theta, skew)
    i, j = 3, 5  # rx, tx: c·(θ_rx − θ_tx + (s_rx − s_tx)·t_tx)
    assert bias[i, j] == pytest.approx(SPEED_OF_LIGHT * (theta[i] - theta[j] + (skew[i] - skew[j]) * slots[j]), rel=1e-12)
    assert np.all(np.diag(bias) == 0.0)
    # an estimate made at t = 2 s carried to t = 3.5 s: the offsets moved by skew × 1.5 s
    pred = predicted_clock_bias_m(3.5, slots, 2.0, theta, skew)
    np.testing.assert_allclose(pred, clock_bias_m(slots, theta + 1.5 * skew, skew), rtol=0, atol=1e-9)
    # the same numbers give the same floats (the relay's and the station's)
    assert np.array_equal(pred, predicted_clock_bias_m(3.5, slots.copy(), 2.0, theta.copy(), skew.copy()))
    d = rng.uniform(10.0, 400.0, (n, n))
    np.fill_diagonal(d, 0.0)
    back = correct_ranges(d + pred, slots, theta + 1.5 * skew, skew)
    off = ~np.eye(n, dtype=bool)
    np.testing.assert_allclose(back[off], d[off], rtol=0, atol=1e-6)
    with pytest.raises(ConfigError, match="predicted_clock_bias_m needs slot_s, offsets_s, skews of one shape"):
        predicted_clock_bias_m(1.0, slots, 0.0, theta[:3], skew)
