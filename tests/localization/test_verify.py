"""What localize claims about each UAV: status, reasons, predicted error."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from localization import LocalizationResult, localize
from localization.crlb import position_covariance, relative_rmse_bound
from localization.metrics import localized_errors, silent_errors
from localization.synthetic import noisy_ranges, random_swarm, true_ranges
from localization.verify import mirror_test


def test_complete_swarm_is_all_unique_with_small_std(rng: np.random.Generator) -> None:
    p = random_swarm(20, rng=rng)
    res = localize(noisy_ranges(p, sigma_m=1.0, retention=1.0, rng=rng), range_sigma=1.0)
    assert res.localized.all() and (res.status == "unique").all()
    assert np.all(np.isfinite(res.position_std_m)) and res.position_std_m.max() < 2.0
    assert res.info["status_reason"][0] == "globally rigid"


def test_uav_on_three_links_is_placed_but_not_localized(rng: np.random.Generator) -> None:
    p = random_swarm(16, rng=rng)
    d = noisy_ranges(p, sigma_m=0.5, retention=1.0, rng=rng)
    d[15, 3:] = d[3:, 15] = np.inf
    d[15, 15] = 0.0
    res = localize(d, range_sigma=0.5)
    assert res.status[15] == "ambiguous" and not res.localized[15]
    assert np.isfinite(res.positions[15]).all()  # a best guess stays
    assert np.isnan(res.position_std_m[15])
    assert res.localized[:15].all()


def test_mirror_test_tells_coplanar_neighbours_from_spread_ones() -> None:
    ring = np.array([[100.0, 0, 0], [0, 100, 0], [-100, 0, 0], [0, -100, 0], [70, 70, 0.5]])
    node = np.array([[10.0, 5.0, 60.0]])
    pos = np.vstack([ring, node])
    i = np.full(5, 5)
    j = np.arange(5)
    r = np.linalg.norm(pos[i] - pos[j], axis=1)
    here, there, mirror = mirror_test(pos, i, j, r, np.ones(5), np.array([5]))
    assert here[0] < 1e-12 and there[0] < 1.0  # its mirror (z ≈ −60) fits as well
    assert mirror[0, 2] < -50
    spread = pos.copy()
    spread[:5, 2] = [0.0, 80.0, -40.0, 30.0, -90.0]
    r2 = np.linalg.norm(spread[i] - spread[j], axis=1)
    _, there2, _ = mirror_test(spread, i, j, r2, np.ones(5), np.array([5]))
    assert there2[0] > 100.0


def test_folded_map_localizes_nothing(rng: np.random.Generator) -> None:
    # retention 0.15 at L = 50: no estimator finds the map; the result must say so
    p = random_swarm(50, rng=np.random.default_rng(7))
    d = noisy_ranges(p, sigma_m=1.0, retention=0.15, rng=np.random.default_rng(8))
    res = localize(d, range_sigma=1.0)
    err = localized_errors(res.positions, p, res.localized)
    assert silent_errors(err, res.position_std_m) == 0


def test_predicted_std_is_honest_over_trials() -> None:
    ratios = []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        p = random_swarm(30, rng=rng)
        d = noisy_ranges(p, sigma_m=1.0, retention=0.5, rng=rng)
        res = localize(d, range_sigma=1.0, random_state=seed)
        err = localized_errors(res.positions, p, res.localized)
        ratios.append(np.nanmean((err / res.position_std_m) ** 2))
    assert 0.6 < np.mean(ratios) < 1.6


def test_position_covariance_sums_to_the_crlb(rng: np.random.Generator) -> None:
    p = random_swarm(25, rng=rng)
    d = noisy_ranges(p, sigma_m=1.0, retention=0.6, rng=rng)
    cov = position_covariance(p, d, 1.0)
    assert np.isclose(np.sqrt(np.trace(cov.sum(axis=0)) / 25), relative_rmse_bound(p, d, 1.0))
    # a fit on fewer nodes moves the gauge: those nodes' errors shrink, the others grow
    g = np.arange(25) < 12
    sub = position_covariance(p, d, 1.0, gauge=g)
    tr, tr_sub = np.trace(cov, axis1=1, axis2=2), np.trace(sub, axis1=1, axis2=2)
    assert tr_sub[g].sum() < tr[g].sum() and tr_sub[~g].sum() > tr[~g].sum()


def test_result_status_is_checked() -> None:
    import pytest

    from swarmloc.errors import ConfigError

    p = np.zeros((4, 3))
    with pytest.raises(ConfigError, match="status must be"):
        LocalizationResult(
            positions=p, clusters=[], public_nodes=[], components=[], unplaced=np.arange(0),
            timings={}, method="proposed", status=np.array(["sure"] * 4),
        )
    ok = localize(true_ranges(np.random.default_rng(0).uniform(size=(6, 3)) * 100))
    assert ok.localized.dtype == bool and ok.position_std_m.shape == (6,)


def test_banded_covariance_equals_the_dense_one() -> None:
    import localization.crlb as crlb
    from localization.synthetic import geometry_case

    p, d = geometry_case("flat-knn-200", sigma_m=1.0, rng=np.random.default_rng(5))
    gauge = np.ones(len(p), dtype=bool)
    gauge[:9] = False
    dense = crlb.position_covariance(p, d, 1.0, gauge=gauge)
    old = crlb.BANDED_ABOVE
    try:
        crlb.BANDED_ABOVE = 50  # force the banded route at L = 200
        band = crlb.position_covariance(p, d, 1.0, gauge=gauge)
    finally:
        crlb.BANDED_ABOVE = old
    np.testing.assert_allclose(band, dense, rtol=0, atol=1e-9 * np.abs(dense).max())


def test_sparse_flat_swarm_claims_no_badly_conditioned_uav() -> None:
    # A seeded flat swarm (200 UAVs over 2 km x 2 km x 300 m, 10 links per UAV) whose
    # refined map passes every range test yet put 85 "localized" UAVs 90–400 m from the
    # truth: the UAVs at its wing had predicted stds beyond 5 % of their link lengths.
    from localization.synthetic import box_swarm, measured_ranges
    from scenarios.geometry_study import _radio_graph_with_degree
    from scenarios.trials import trial_rng

    rng = trial_rng(0, 2, 2)
    truth = box_swarm(200, size_m=(2000.0, 2000.0, 300.0), rng=rng)
    mask = _radio_graph_with_degree(truth, 10.0)
    res = localize(measured_ranges(truth, mask, sigma_m=1.0, rng=rng), range_sigma=1.0, random_state=2)
    loc = res.localized
    assert loc.sum() >= 50
    assert silent_errors(localized_errors(res.positions, truth, loc), res.position_std_m) == 0
    weak = res.info["status_reason"] == "std over 5 % of its link lengths: the linear error bound does not hold"
    assert weak.any() and not loc[weak].any()


def test_uavs_held_only_through_set_aside_ones_are_not_localized() -> None:
    """Two 6-cliques joined only through a 4-UAV hub: globally rigid together, but once the
    hub is set aside the smaller side is held by nothing localized."""
    from localization.verify import held_by_own_links

    a, hub, b = np.arange(6), np.arange(6, 10), np.arange(10, 15)
    adj = np.zeros((15, 15), dtype=bool)
    for block in (a, b, hub):
        adj[np.ix_(block, block)] = True
    adj[np.ix_(hub, np.r_[a, b])] = adj[np.ix_(np.r_[a, b], hub)] = True
    np.fill_diagonal(adj, False)
    edges = np.nonzero(np.triu(adj, 1))
    main = np.arange(15)
    status = np.full(15, "unique", dtype="<U9")
    reason = np.full(15, "globally rigid", dtype="<U80")
    held_by_own_links(*edges, status, reason, main, np.random.default_rng(0))
    assert (status == "unique").all()  # nothing set aside: nothing changes
    status[hub] = "ambiguous"
    held_by_own_links(*edges, status, reason, main, np.random.default_rng(0))
    assert (status[a] == "unique").all()
    assert (status[b] == "ambiguous").all()
    assert all("own links do not determine it" in r for r in reason[b])


def test_a_flat_sparse_map_claims_nothing_held_through_set_aside_uavs(monkeypatch) -> None:
    """A flat 8-links swarm (geobench's baro trial, seed 3) as `check_solution` receives
    it: 32 UAVs passed every check but were rigid only through 11 set aside, and sat
    7-130 m off with a predicted std of 1-3 m."""
    import localization.verify as verify

    z = np.load(Path(__file__).parent / "data" / "flat8-held-through-set-aside.npz")
    n = len(z["positions"])
    d = np.full((n, n), np.inf)
    np.fill_diagonal(d, 0.0)
    d[z["i"], z["j"]] = d[z["j"], z["i"]] = z["r"]
    sigma = np.ones((n, n))
    kwargs = dict(robust=False, refined=True, dependent=z["dependent"], alternative=z["alternative"])

    def wrong(verdict) -> int:
        loc = verdict.status == "unique"
        std = np.sqrt(np.trace(np.nan_to_num(verdict.position_cov), axis1=1, axis2=2))
        return silent_errors(localized_errors(z["positions"], z["truth"], loc), std)

    v = verify.check_solution(d, sigma, z["positions"], rng=np.random.default_rng(0), **kwargs)
    assert (v.status == "unique").sum() >= 20
    assert wrong(v) == 0
    monkeypatch.setattr(verify, "held_by_own_links", lambda *a: None)  # the check before it
    old = verify.check_solution(d, sigma, z["positions"], rng=np.random.default_rng(0), **kwargs)
    assert wrong(old) >= 10


def test_the_repair_pass_hands_its_mirror_scan_to_the_twin_search(rng: np.random.Generator) -> None:
    from localization import pipeline
    from localization.options import LocalizeOptions
    from localization.verify import mirror_scan, mirror_twins_at

    p = random_swarm(24, rng=rng)
    p[:, 2] *= 0.02  # nearly flat: some UAVs have mirror twins
    d = noisy_ranges(p, sigma_m=0.5, retention=0.45, rng=rng)
    d = np.minimum(d, d.T)
    sigma = np.full(d.shape, 0.5)
    positions = localize(d, range_sigma=0.5).positions.copy()
    comps = [np.arange(len(p))]
    _, scan = pipeline._repair_mirrors(positions, d, sigma, comps, LocalizeOptions())
    assert scan is not None  # its last pass moved nothing: the scan is of these positions
    fresh = mirror_scan(positions, d, sigma)
    for field in ("nodes", "here", "there", "mirror"):
        np.testing.assert_array_equal(getattr(scan, field), getattr(fresh, field))
    got, expected = mirror_twins_at(positions, d, sigma, scan=scan), mirror_twins_at(positions, d, sigma)
    np.testing.assert_array_equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    assert fresh.nodes.size > 0
