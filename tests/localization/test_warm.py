"""Warm localization from a predicted map (issue 18): same map as cold, honest fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from localization import LocalizeOptions, WarmCache, WarmFallback, localize, warm_localize
from localization.metrics import localized_errors
from localization.synthetic import box_swarm, knn_graph, measured_ranges
from swarmloc.errors import ConfigError, RangeMatrixError

SIGMA = 0.4
OPTS = LocalizeOptions(method="patch-sync", loss="huber")


def _flat(rng: np.random.Generator, n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A flat k-nearest swarm (the station's large-swarm geometry, small) and its velocities."""
    p = box_swarm(n, size_m=(700.0, 700.0, 300.0), rng=rng)
    heading = rng.uniform(0, 2 * np.pi, n)
    v = 10.0 * np.column_stack([np.cos(heading), np.sin(heading), 0.1 * rng.normal(size=n)])
    return p, v


def _ranges(p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return measured_ranges(p, knn_graph(p, 12), sigma_m=SIGMA, rng=rng)


def _rmse(res, truth: np.ndarray) -> float:
    err = localized_errors(res.positions, truth, res.localized)
    return float(np.sqrt(np.nanmean(err[res.localized] ** 2)))


def _prediction(truth: np.ndarray, rng: np.random.Generator, std_m: float = 0.8) -> np.ndarray:
    """A track-like prediction: the truth in another frame, ~std_m off per axis."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return (truth + std_m * rng.normal(size=truth.shape)) @ q + rng.normal(scale=200.0, size=3)


def test_warm_rounds_of_a_moving_swarm_match_cold(rng: np.random.Generator) -> None:
    p, v = _flat(rng)
    cache = WarmCache()
    for r in range(3):
        truth = p + v * r
        d = _ranges(truth, rng)
        warm = warm_localize(d, _prediction(truth, rng), OPTS, range_sigma=SIGMA, cache=cache)
        cold = localize(d, OPTS, range_sigma=SIGMA)
        # the same objective on the same links, both at its minimum: the same map up to
        # the steps' tolerance (1e-3 σ), so the RMSEs agree to well under 2 %
        assert warm.localized.sum() == cold.localized.sum() >= 0.9 * len(p)
        assert _rmse(warm, truth) == pytest.approx(_rmse(cold, truth), rel=0.02)
        # and its predicted errors are cold's too (same Fisher information, same gauge)
        np.testing.assert_allclose(
            np.nanmean(warm.position_std_m**2), np.nanmean(cold.position_std_m**2), rtol=0.02
        )
        assert warm.info["warm"]["new"] == 0 and warm.frame == "relative"


def test_a_folded_prediction_falls_back_with_the_reason(rng: np.random.Generator) -> None:
    p, _ = _flat(rng)
    d = _ranges(p, rng)
    folded = p + 0.5 * rng.normal(size=p.shape)
    west = p[:, 0] < np.median(p[:, 0])
    folded[west, 2] = 2 * p[:, 2].mean() - folded[west, 2]  # half the swarm mirrored in height
    with pytest.raises(WarmFallback, match=r"misfit|chi-square|did not converge|contradict the prediction"):
        warm_localize(d, folded, OPTS, range_sigma=SIGMA)


def test_uavs_without_a_track_are_trilaterated_and_judged(rng: np.random.Generator) -> None:
    p, _ = _flat(rng)
    d = _ranges(p, rng)
    pred = _prediction(p, rng)
    pred[[3, 17]] = np.nan
    res = warm_localize(d, pred[:-1], OPTS, range_sigma=SIGMA)  # the last UAV: beyond the prediction
    assert res.info["warm"]["new"] == 3
    placed = np.isfinite(res.positions[:, 0])
    assert placed[[3, 17, len(p) - 1]].all()
    assert _rmse(res, p) < 3 * SIGMA


def test_a_wrong_track_is_placed_again_from_the_others(rng: np.random.Generator) -> None:
    p, _ = _flat(rng)
    d = _ranges(p, rng)
    pred = p + 0.5 * rng.normal(size=p.shape)
    pred[7] += np.array([40.0, -30.0, 25.0])  # a bad map node the tracker kept
    res = warm_localize(d, pred, OPTS, range_sigma=SIGMA)
    assert res.info["warm"]["replaced"] >= 1
    assert res.localized[7]
    err = localized_errors(res.positions, p, res.localized)
    assert err[7] < 3.0


def test_a_silent_uav_is_unplaced_not_guessed(rng: np.random.Generator) -> None:
    p, _ = _flat(rng)
    d = _ranges(p, rng)
    d[5, :] = d[:, 5] = np.inf
    d[5, 5] = 0.0
    res = warm_localize(d, p + 0.5 * rng.normal(size=p.shape), OPTS, range_sigma=SIGMA)
    assert res.status[5] == "unplaced" and 5 in res.unplaced and np.isnan(res.position_std_m[5])


def test_the_covariance_is_reused_on_a_large_swarm_and_stays_close(rng: np.random.Generator) -> None:
    p = box_swarm(300, size_m=(1700.0, 1700.0, 300.0), rng=rng)
    cache = WarmCache()
    first = warm_localize(_ranges(p, rng), p + 0.5 * rng.normal(size=p.shape), OPTS, range_sigma=SIGMA, cache=cache)
    moved = p + 0.5 * rng.normal(size=p.shape)  # the same links (knn of p), new noise
    second = warm_localize(
        measured_ranges(p, knn_graph(p, 12), sigma_m=SIGMA, rng=rng), moved, OPTS, range_sigma=SIGMA, cache=cache
    )
    assert first.info["warm"]["covariance"] == "computed" and second.info["warm"]["covariance"] == "reused"
    both = first.localized & second.localized
    np.testing.assert_allclose(second.position_std_m[both], first.position_std_m[both], rtol=0.05)


def test_a_malformed_prediction_is_one_clear_error(rng: np.random.Generator) -> None:
    p, _ = _flat(rng, 20)
    with pytest.raises(ConfigError, match="prediction must be"):
        warm_localize(_ranges(p, rng), p[:, :2], OPTS, range_sigma=SIGMA)
    with pytest.raises(WarmFallback, match="have a prediction"):
        warm_localize(_ranges(p, rng), np.full((20, 3), np.nan), OPTS, range_sigma=SIGMA)


@pytest.mark.parametrize("bad", [np.nan, -1.0, -np.inf])
def test_a_malformed_range_is_the_range_check_s_error(rng: np.random.Generator, bad: float) -> None:
    p, _ = _flat(rng, 20)
    d = _ranges(p, rng)
    d[3, 7] = bad
    with pytest.raises(RangeMatrixError):
        warm_localize(d, p, OPTS, range_sigma=SIGMA)


@pytest.mark.parametrize("bad", [np.nan, 0.0, -0.4, np.inf])
def test_a_malformed_sigma_is_one_clear_error(rng: np.random.Generator, bad: float) -> None:
    p, _ = _flat(rng, 20)
    sigma = np.full((20, 20), SIGMA)
    sigma[2, 5] = bad
    with pytest.raises(ConfigError, match="range_sigma must be finite metres > 0"):
        warm_localize(_ranges(p, rng), p, OPTS, range_sigma=sigma)
    with pytest.raises(ConfigError, match="range_sigma must be finite metres > 0"):
        warm_localize(_ranges(p, rng), p, OPTS, range_sigma=bad)


def test_the_round_links_are_symmetrized_as_the_cold_path_does(rng: np.random.Generator) -> None:
    from localization.ranges import as_range_matrix, symmetrized_sigma
    from localization.warm import _Links

    p, _ = _flat(rng, 30)
    d = _ranges(p, rng)
    d = d + np.triu(rng.normal(scale=0.3, size=d.shape), 1) * np.isfinite(d)  # two different directions
    one_way = np.argwhere(np.triu(np.isfinite(d), 1))[:5]
    d[one_way[:, 0], one_way[:, 1]] = np.inf  # measured by one side only
    sigma = rng.uniform(0.2, 0.6, size=d.shape)
    links = _Links(d, sigma)
    dense, sig = as_range_matrix(d), symmetrized_sigma(d, sigma)
    np.testing.assert_allclose(links.r, dense[links.i, links.j])
    np.testing.assert_allclose(links.s, sig[links.i, links.j])
    assert links.i.size == int(np.isfinite(dense[np.triu_indices(len(dense), 1)]).sum())
    got, got_sig = links.dense()
    np.testing.assert_array_equal(got, dense)
    links_mask = np.isfinite(dense) & ~np.eye(len(dense), dtype=bool)  # a diagonal σ means nothing
    np.testing.assert_allclose(got_sig[links_mask], sig[links_mask])


def test_nlos_links_are_trimmed_as_on_the_cold_path(rng: np.random.Generator) -> None:
    p, _ = _flat(rng)
    d = _ranges(p, rng)
    links = np.argwhere(np.triu(np.isfinite(d), 1))
    for a, b in links[rng.choice(len(links), size=4, replace=False)]:
        d[a, b] = d[b, a] = d[a, b] + rng.uniform(40.0, 120.0)  # excess paths
    warm = warm_localize(d, _prediction(p, rng), OPTS, range_sigma=SIGMA)
    cold = localize(d, OPTS, range_sigma=SIGMA)
    assert warm.info["warm"]["trimmed"] >= 4
    # the same objective, but the trimming rules differ (cold cuts in batches of the worst;
    # warm cuts every link beyond OUTLIER_Z σ of its Huber fit and takes back those that
    # fit the Gaussian one), so the kept links may differ: warm must not be worse
    assert warm.localized.sum() >= cold.localized.sum() - 1
    # on the UAVs both claim (the cold checks may claim fewer: the NLoS links leave UAVs
    # unplaced whose links contradict their neighbourhood)
    both = warm.localized & cold.localized
    assert both.sum() >= 10

    def rmse(res) -> float:
        return float(np.sqrt(np.mean(localized_errors(res.positions, p, both)[both] ** 2)))

    assert rmse(warm) <= 1.05 * rmse(cold)
    assert _rmse(warm, p) < 2 * SIGMA


def test_a_uav_whose_links_stay_wrong_does_not_send_the_round_cold(rng: np.random.Generator) -> None:
    p, _ = _flat(rng)
    d = _ranges(p, rng)
    bad = 7
    nb = np.flatnonzero(np.isfinite(d[bad]) & (np.arange(len(p)) != bad))
    # half of its links 25 m long, half 25 m short: no position explains them, wherever it is placed
    shift = np.where(np.arange(nb.size) % 2 == 0, 25.0, -25.0)
    d[bad, nb] += shift
    d[nb, bad] += shift
    res = warm_localize(d, _prediction(p, rng), OPTS, range_sigma=SIGMA)  # no WarmFallback
    cold = localize(d, OPTS, range_sigma=SIGMA)
    assert not res.localized[bad] and res.status[bad] != "unique"
    # the verdict is the cold path's: the UAV and the neighbours its links contradict
    np.testing.assert_array_equal(res.localized, cold.localized)
    assert res.localized.sum() >= len(p) // 2
    assert _rmse(res, p) < 3 * SIGMA


def _normal_matrix(x: np.ndarray, i: np.ndarray, j: np.ndarray, inv: np.ndarray, floor: float):
    """JᵀJ + floor·I of a range graph, assembled by scipy.sparse (the reference)."""
    import scipy.sparse

    n, m = len(x), i.size
    diff = x[i] - x[j]
    g = diff / np.linalg.norm(diff, axis=1, keepdims=True) * inv[:, None]
    cols = np.concatenate([3 * i[:, None] + np.arange(3), 3 * j[:, None] + np.arange(3)], axis=1).ravel()
    jac = scipy.sparse.csr_matrix((np.concatenate([g, -g], axis=1).ravel(), cols, np.arange(0, 6 * m + 1, 6)), shape=(m, 3 * n))
    return (jac.T @ jac + floor * scipy.sparse.identity(3 * n)).tocsc(), g


def test_the_banded_normal_factor_solves_the_sparse_normal_equations(rng: np.random.Generator) -> None:
    import scipy.sparse.linalg

    from localization.warm import _BandFactor, _normal_factor

    p = box_swarm(300, size_m=(1700.0, 1700.0, 300.0), rng=rng)
    i, j = np.nonzero(np.triu(np.isfinite(_ranges(p, rng)), 1))
    inv = 1.0 / rng.uniform(0.3, 0.6, i.size)
    factor, basis = _normal_factor(p, i, j, inv)
    assert isinstance(factor.solver, _BandFactor)  # a local graph: a narrow band
    h, _ = _normal_matrix(p, i, j, inv, 1e-6 * 2.0 * float((inv**2).sum()) / (3 * len(p)))
    b = rng.normal(size=3 * len(p))
    b -= basis @ (basis.T @ b)  # as the warm steps use it: no part along the gauge
    exact = scipy.sparse.linalg.spsolve(h, b)
    # a preconditioner in single precision: its solve to single precision's accuracy on the
    # normal matrix's condition (the conjugate gradients run on the exact double operator)
    assert factor.solver.cb.dtype == np.float32
    solved = factor.operator(basis).matvec(b)  # the gauge projected out of input and output
    assert np.linalg.norm(solved - exact) <= 1e-4 * np.linalg.norm(exact)


def test_a_wide_band_is_left_to_the_sparse_lu(rng: np.random.Generator) -> None:
    from localization.warm import _BandFactor

    p = box_swarm(200, size_m=(500.0, 500.0, 300.0), rng=rng)
    i, j = np.triu_indices(len(p), 1)  # every pair: no ordering gives a narrow band
    _, g = _normal_matrix(p, i, j, np.ones(i.size), 1.0)
    assert _BandFactor.build(len(p), i, j, g, 1e-6) is None


def test_the_next_round_reuses_the_factor_and_fits_the_same_map(rng: np.random.Generator) -> None:
    from localization import warm

    p = box_swarm(300, size_m=(1700.0, 1700.0, 300.0), rng=rng)
    v = 10.0 * rng.normal(size=p.shape) * np.array([1.0, 1.0, 0.1])
    cache = WarmCache()
    warm_localize(_ranges(p, rng), p + 0.5 * rng.normal(size=p.shape), OPTS, range_sigma=SIGMA, cache=cache)
    assert cache.factors == 1
    moved = p + v  # a second later: new positions, new k-nearest links
    d, pred = _ranges(moved, rng), moved + 0.5 * rng.normal(size=p.shape)
    again = warm_localize(d, pred, OPTS, range_sigma=SIGMA, cache=cache)
    assert cache.factors == 1 and cache.factor.uses == 1  # last round's factor preconditioned it
    fresh = warm_localize(d, pred, OPTS, range_sigma=SIGMA, cache=WarmCache())
    # the preconditioner changes the CG iterations, not the minimum: the same map to the
    # steps' tolerance (1e-3 of the median sigma)
    np.testing.assert_allclose(again.positions, fresh.positions, atol=warm.STEP_TOL * SIGMA * 10)
    np.testing.assert_array_equal(again.localized, fresh.localized)
    warm_localize(_ranges(moved + v, rng), moved + v, OPTS, range_sigma=SIGMA, cache=cache)
    assert cache.factors == 2  # used FACTOR_MAX_USES times: factored anew


def test_a_cached_covariance_is_recomputed_when_the_links_sigma_changes(rng: np.random.Generator) -> None:
    # the station's first rounds widen every link's sigma for the motion not yet tracked:
    # a covariance of those rounds is too wide once the tracks have velocities
    p = box_swarm(300, size_m=(1700.0, 1700.0, 300.0), rng=rng)
    graph = knn_graph(p, 12)
    cache = WarmCache()
    wide = 1.5 * SIGMA
    first = warm_localize(measured_ranges(p, graph, sigma_m=SIGMA, rng=rng), p, OPTS, range_sigma=wide, cache=cache)
    same = warm_localize(measured_ranges(p, graph, sigma_m=SIGMA, rng=rng), p, OPTS, range_sigma=wide, cache=cache)
    narrow = warm_localize(measured_ranges(p, graph, sigma_m=SIGMA, rng=rng), p, OPTS, range_sigma=SIGMA, cache=cache)
    assert [r.info["warm"]["covariance"] for r in (first, same, narrow)] == ["computed", "reused", "computed"]
    both = first.localized & narrow.localized
    ratio = np.median(narrow.position_std_m[both] / first.position_std_m[both])
    assert ratio == pytest.approx(SIGMA / wide, rel=0.02)  # std scales with sigma: the new one is honest


def _dense_round(rng: np.random.Generator, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A compact swarm ranging every pair (mean leverage (3L − 6)/links ≈ 0.15: the small
    fit takes the Gaussian fit first) and its measured ranges."""
    p = box_swarm(n, size_m=(600.0, 600.0, 300.0), rng=rng)
    return p, measured_ranges(p, np.ones((n, n), dtype=bool), sigma_m=SIGMA, rng=rng)


def _huber_always(monkeypatch: pytest.MonkeyPatch) -> None:
    from localization import warm

    monkeypatch.setattr(warm, "GAUSSIAN_FIRST_LEVERAGE", 0.0)


def test_a_clean_dense_round_skips_the_huber_stage_for_the_same_map(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    p, d = _dense_round(rng)
    pred = _prediction(p, rng)
    fast = warm_localize(d, pred, OPTS, range_sigma=SIGMA)
    _huber_always(monkeypatch)
    slow = warm_localize(d, pred, OPTS, range_sigma=SIGMA)
    # the Huber stage (3 steps) and the Gaussian fit from its point (2) against the
    # Gaussian fit alone: fewer steps, the same minimum to the steps' tolerance (1e-3 σ)
    assert fast.info["warm"]["steps"] < slow.info["warm"]["steps"]
    assert fast.info["warm"]["trimmed"] == slow.info["warm"]["trimmed"] == 0
    assert np.abs(fast.positions - slow.positions).max() < 1e-2 * SIGMA
    np.testing.assert_array_equal(fast.status, slow.status)


@pytest.mark.parametrize("excess", [4.0, 6.0, 20.0])
def test_outliers_in_a_dense_round_are_trimmed_as_by_the_huber_stage(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch, excess: float
) -> None:
    p, d = _dense_round(rng)
    links = np.argwhere(np.triu(np.isfinite(d), 1))
    for a, b in links[rng.choice(len(links), size=3, replace=False)]:
        d[a, b] = d[b, a] = d[a, b] + excess * SIGMA
    pred = _prediction(p, rng)
    fast = warm_localize(d, pred, OPTS, range_sigma=SIGMA)
    _huber_always(monkeypatch)
    slow = warm_localize(d, pred, OPTS, range_sigma=SIGMA)
    assert fast.info["warm"]["trimmed"] == slow.info["warm"]["trimmed"]
    if excess >= 6.0:
        assert slow.info["warm"]["trimmed"] >= 3  # the case the test is about
    assert np.abs(fast.positions - slow.positions).max() < 1e-2 * SIGMA


def test_the_leverage_predicts_the_huber_residual_of_one_outlier(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    from localization import warm
    from localization.warm import (
        STEP_TOL,
        _DenseFactor,
        _gauss_newton,
        _huber_would_trim,
        _NormalInverse,
    )

    p, _ = _dense_round(rng, n=12)
    i, j = np.triu_indices(len(p), 1)
    s = np.full(i.size, SIGMA)
    r = np.linalg.norm(p[i] - p[j], axis=1) + SIGMA * rng.normal(size=i.size)
    r[0] += 4.2 * SIGMA  # one outlier, in the band the prediction decides
    keep = np.ones(i.size, dtype=bool)
    factor = (_DenseFactor(1e-6 * 2.0 * i.size / SIGMA**2 / (3 * len(p))), None)
    start = p + rng.normal(scale=0.3, size=p.shape)
    last: list = []
    xg, _, ok = _gauss_newton(start, i, j, r, s, keep, factor, None, STEP_TOL * SIGMA, factor_out=last)
    xh, _, _ = _gauss_newton(start, i, j, r, s, keep, factor, 1.345, 1e-6, max_steps=200)
    assert ok
    inverse = _NormalInverse.of(*last, factor[0].floor)
    z_g = abs(np.linalg.norm(xg[i[0]] - xg[j[0]]) - r[0]) / SIGMA
    z_h = abs(np.linalg.norm(xh[i[0]] - xh[j[0]]) - r[0]) / SIGMA
    assert z_h > z_g + 0.1  # the Huber fit leaves the outlier further out than the Gaussian one
    # the leverage formula's prediction (what the screen tests) is within 0.2 σ of it: the
    # screen says "may trim" for a trimming threshold just under it, not for one just above
    monkeypatch.setattr(warm, "OUTLIER_Z", z_h + warm.TRIM_MARGIN - 0.2)
    assert _huber_would_trim(xg, i, j, r, s, inverse, 1.345)
    monkeypatch.setattr(warm, "OUTLIER_Z", z_h + warm.TRIM_MARGIN + 0.2)
    assert not _huber_would_trim(xg, i, j, r, s, inverse, 1.345)
