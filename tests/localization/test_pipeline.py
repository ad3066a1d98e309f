from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from localization import LocalizationResult, localize
from localization.metrics import align, gauge_free_rmse, rmse
from localization.ranges import symmetrized_sigma
from localization.synthetic import noisy_ranges, random_swarm, true_ranges
from swarmloc.errors import ConfigError

METHODS = ("proposed", "proposed-fix", "mds-map", "mds-map-p", "patch-sync")


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("refine", [False, True])
def test_exact_recovery_complete_noiseless(method, refine, rng):
    p = random_swarm(40, rng=rng)
    res = localize(true_ranges(p), method=method, refine=refine)
    assert res.method == method
    assert res.unplaced.size == 0
    assert gauge_free_rmse(res.positions, p) < 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_refined_exact_on_incomplete_noiseless(method, rng):
    p = random_swarm(30, rng=rng)
    d = noisy_ranges(p, sigma_m=0.0, retention=0.6, rng=rng)
    assert gauge_free_rmse(localize(d, method=method).positions, p) < 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_invariance_to_rigid_motion_and_reflection_of_truth(method, rng):
    p = random_swarm(30, rng=rng)
    rot = Rotation.random(random_state=11).as_matrix() @ np.diag([1.0, 1.0, -1.0])
    q = p @ rot.T + np.array([1e3, -2e3, 5e2])
    kept = noisy_ranges(p, sigma_m=0.0, retention=0.7, rng=rng)
    noise = np.triu(rng.normal(scale=1.0, size=kept.shape), 1)
    noise = noise + noise.T
    d_p = np.where(np.isfinite(kept), true_ranges(p) + noise, np.inf)
    d_q = np.where(np.isfinite(kept), true_ranges(q) + noise, np.inf)
    for refine in (False, True):
        a = align(localize(d_p, method=method, refine=refine).positions, p)
        b = align(localize(d_q, method=method, refine=refine).positions, q)
        # the aligned estimates are the same map, carried by the same motion
        np.testing.assert_allclose((b - q) @ rot, a - p, atol=1e-4)


def test_asymmetric_matrix_equals_its_symmetrization(rng):
    p = random_swarm(25, rng=rng)
    d = noisy_ranges(p, sigma_m=1.0, retention=0.8, rng=rng)
    one_way = d.copy()
    drop = np.triu(rng.random(d.shape) < 0.5, 1)
    one_way[drop] = np.inf  # only the lower direction was heard for these links
    a = localize(d)
    b = localize(one_way)
    np.testing.assert_allclose(align(b.positions, a.positions), a.positions, atol=1e-6)
    # both directions heard with different values: their mean is used
    two = d.copy()
    two[np.triu_indices(25, 1)] += 0.5
    lower = np.tril(two, -1)
    two[np.tril_indices(25, -1)] = lower[np.tril_indices(25, -1)] - 0.5
    c = localize(two)
    # σ/√2 on every pair can send the refinement from another start to the same optimum:
    # equal to the solver's tolerance (µm), not bit for bit
    np.testing.assert_allclose(align(c.positions, a.positions), a.positions, atol=1e-4)


def test_two_way_pairs_weigh_twice_a_one_way_pair(rng):
    # the mean of two directed ranges has half the variance of one
    p = random_swarm(30, rng=rng)
    d = true_ranges(p) + rng.normal(size=(30, 30))  # each direction its own measurement
    np.fill_diagonal(d, 0.0)
    one_way = d.copy()
    one_way[np.triu(rng.random(d.shape) < 0.5, 1)] = np.inf
    sig = symmetrized_sigma(one_way, 1.0)
    both = np.isfinite(one_way) & np.isfinite(one_way.T)
    np.fill_diagonal(both, False)
    np.testing.assert_allclose(sig[both], 1.0 / np.sqrt(2.0))
    once = np.isfinite(one_way) ^ np.isfinite(one_way.T)
    assert once.any()
    np.testing.assert_allclose(sig[once], 1.0)
    np.testing.assert_allclose(sig, sig.T)
    # an already symmetric matrix is one measurement per pair, written twice
    sym = noisy_ranges(p, sigma_m=1.0, retention=1.0, rng=rng)
    np.testing.assert_allclose(symmetrized_sigma(sym, 1.0), 1.0)
    # and the weights matter: equal weights on every pair give another map
    a = localize(one_way)
    np.testing.assert_allclose(a.positions, localize(one_way, range_sigma=np.ones(d.shape)).positions)
    equal = localize(one_way, range_sigma=np.where(both, np.sqrt(2.0), 1.0))
    assert np.abs(align(a.positions, equal.positions) - equal.positions).max() > 1e-6


def test_disconnected_graph_gives_components_each_in_own_frame(rng):
    p = np.vstack([random_swarm(12, rng=rng), random_swarm(8, rng=rng) + 5e3])
    d = true_ranges(p)
    d[:12, 12:] = d[12:, :12] = np.inf
    for method in METHODS:
        res = localize(d, method=method)
        assert [c.tolist() for c in res.components] == [list(range(12)), list(range(12, 20))]
        assert res.unplaced.size == 0
        assert gauge_free_rmse(res.positions, p, components=res.components) < 1e-6


def test_flexible_graph_leaves_nodes_unplaced(rng):
    p = random_swarm(14, rng=rng)
    d = true_ranges(p)
    d[13, 2:] = d[2:, 13] = np.inf  # node 13 hears only nodes 0 and 1: it can swing
    d[12, :] = d[:, 12] = np.inf  # node 12 hears nobody
    np.fill_diagonal(d, 0.0)
    for method in METHODS:
        res = localize(d, method=method)
        assert res.unplaced.tolist() == [12, 13]
        assert np.isnan(res.positions[[12, 13]]).all()
        assert np.isfinite(res.positions[:12]).all()
        assert gauge_free_rmse(res.positions, p) < 1e-6


def test_four_methods_on_one_seeded_input(rng):
    p = random_swarm(50, rng=rng)
    d = noisy_ranges(p, sigma_m=1.0, retention=0.8, rng=rng)
    unrefined = {m: localize(d, method=m, refine=False, random_state=3) for m in METHODS}
    refined = {m: localize(d, method=m, refine=True, random_state=3) for m in METHODS}
    for m in METHODS:
        assert np.isfinite(unrefined[m].positions).all()
        # (patch-sync's own map is already a least-squares fit: equal to 1 µm)
        assert gauge_free_rmse(refined[m].positions, p) <= gauge_free_rmse(unrefined[m].positions, p) + 1e-6
    # every start converges to the same maximum-likelihood map
    ref = refined["proposed"].positions
    for m in METHODS[1:]:
        np.testing.assert_allclose(align(refined[m].positions, ref), ref, atol=1e-3)
    assert refined["proposed"].info["refine"][0]["result"].plausible
    # cluster bookkeeping
    assert len(unrefined["mds-map"].clusters) == 1 and unrefined["mds-map"].clusters[0].size == 50
    own = np.concatenate(unrefined["proposed-fix"].clusters)
    assert sorted(own.tolist()) == list(range(50)), "clusters partition the nodes"
    assert all(len(c) >= 4 for c in unrefined["proposed-fix"].clusters)
    assert unrefined["proposed-fix"].info["k"] == [6]
    assert len(unrefined["proposed-fix"].public_nodes) == len(unrefined["proposed-fix"].clusters) - 1
    assert all(len(s) >= 4 for s in unrefined["proposed-fix"].public_nodes)
    assert {"check", "clustering", "completion", "mds", "merge", "refine", "total"} <= set(
        refined["proposed"].timings
    )
    # same seed, same answer
    again = localize(d, method="proposed", refine=False, random_state=3)
    np.testing.assert_array_equal(again.positions, unrefined["proposed"].positions)


def test_huber_resists_nlos_outliers(rng):
    p = random_swarm(30, rng=rng)
    d = noisy_ranges(p, sigma_m=1.0, retention=1.0, rng=rng)
    for a, b in [(0, 1), (2, 3), (4, 5), (6, 7), (8, 9), (10, 11)]:
        d[a, b] = d[b, a] = d[a, b] + 150.0  # NLoS: a long detour
    lin = gauge_free_rmse(localize(d, loss="linear").positions, p)
    hub = gauge_free_rmse(localize(d, loss="huber").positions, p)
    assert hub < 0.5 * lin
    assert hub < 1.5


def test_per_link_sigma_weights(rng):
    p = random_swarm(20, rng=rng)
    d = noisy_ranges(p, sigma_m=0.5, retention=1.0, rng=rng)
    bad = np.zeros_like(d, dtype=bool)
    bad[0, 1:] = bad[1:, 0] = True
    d[bad] += rng.normal(scale=30.0, size=bad.sum())
    d = np.abs((d + d.T) / 2)
    np.fill_diagonal(d, 0.0)
    sig = np.where(bad, 30.0, 0.5)
    flat = rmse(align(localize(d).positions, p), p)
    weighted = rmse(align(localize(d, range_sigma=sig).positions, p), p)
    assert weighted < flat


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "sdp"}, r"method must be one of \('paper', 'proposed', 'proposed-fix', 'mds-map', 'mds-map-p', 'patch-sync'\); got 'sdp'"),
        ({"clusters": 0}, r"clusters must be 'auto' or an int >= 1; got 0"),
        ({"clusters": "many"}, r"clusters must be 'auto' or an int >= 1; got 'many'"),
        ({"min_cluster_size": 3}, r"min_cluster_size must be an int >= 4"),
        ({"completion": "svt"}, r"completion must be one of"),
        ({"loss": "cauchy"}, r"loss must be one of \('linear', 'huber'\); got 'cauchy'"),
        ({"range_sigma": np.ones((3, 3))}, r"range_sigma must be a float or an \(6, 6\) array"),
        ({"random_state": "x"}, r"random_state must be an int, a Generator or None"),
        ({"blas_threads": 0}, r"blas_threads must be None or an int >= 1; got 0"),
    ],
)
def test_option_errors(kwargs, match):
    d = true_ranges(np.random.default_rng(0).uniform(size=(6, 3)))
    with pytest.raises(ConfigError, match=match):
        localize(d, **kwargs)


def test_result_checks_its_own_invariants():
    with pytest.raises(ConfigError, match="unplaced must list exactly the NaN rows"):
        LocalizationResult(
            positions=np.full((4, 3), np.nan),
            clusters=[],
            public_nodes=[],
            components=[],
            unplaced=np.array([], dtype=int),
            timings={},
            method="proposed",
        )


def test_generator_random_state_accepted(rng):
    p = random_swarm(20, rng=rng)
    res = localize(true_ranges(p), random_state=np.random.default_rng(1))
    assert gauge_free_rmse(res.positions, p) < 1e-6


def test_so3_only_merge_is_selectable_and_worse(rng):
    # §6.5: per-cluster MDS maps are mirrored at random; an SO(3)-only merge cannot undo it.
    errs = {True: [], False: []}
    for _ in range(3):
        p = random_swarm(60, rng=rng)
        d = true_ranges(p)
        for allow in errs:
            res = localize(d, method="proposed-fix", refine=False, allow_reflection=allow)
            errs[allow].append(gauge_free_rmse(res.positions, p))
    assert max(errs[True]) < 1e-6
    assert max(errs[False]) > 10.0


def test_options_object_and_overrides_agree() -> None:
    from localization import LocalizeOptions

    p = np.random.default_rng(4).uniform(0, 500, size=(12, 3))
    d = true_ranges(p)
    opts = LocalizeOptions(method="mds-map", refine=False)
    a = localize(d, opts)
    b = localize(d, method="mds-map", refine=False)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.method == "mds-map"
    # an override on top of an options object wins, and is validated like the object
    assert localize(d, opts, method="proposed").method == "proposed"
    with pytest.raises(ConfigError, match=r"unknown option\(s\) \['sigmaa'\]"):
        localize(d, opts, sigmaa=3.0)
    with pytest.raises(ConfigError, match="options must be a LocalizeOptions"):
        localize(d, {"method": "mds-map"})


def test_a_rejected_alternative_is_rejected_without_the_refit_of_the_map_as_it_is() -> None:
    # _mirror_alternative skips the refit of the current map when the alternative ends
    # above the current χ² + 25: that relies on the neighbourhood refit never ending above
    # the χ² it starts from, and must reach the decision the full comparison reaches
    from localization.geobench import _case
    from localization.options import LocalizeOptions
    from localization.pipeline import _local_problem, _local_refit
    from localization.ranges import as_range_matrix
    from localization.verify import DECISIVE_CHI2

    _, ranges = _case("flat-knn-200", 4)
    d = as_range_matrix(ranges)
    sig = np.ones_like(d)
    x = localize(ranges, range_sigma=1.0, random_state=4).positions
    ok, opts = np.arange(200), LocalizeOptions()
    for v in (3, 50, 120):
        nodes = np.array([v])
        pb = _local_problem(d, sig, ok, nodes)
        for start in (x, x + np.random.default_rng(v).normal(0.0, 2.0, x.shape)):
            assert _local_refit(start, d, sig, ok, nodes, opts, problem=pb)[2] <= pb.chi2(start[pb.idx], opts)
        alt = x.copy()
        alt[pb.idx[pb.free]] = x[pb.idx[pb.free]][:, [1, 0, 2]]  # the freed UAVs reflected through x = y: the ring rejects it
        now = pb.chi2(x[pb.idx], opts) * (1.0 + 1e-9) + 1e-9
        quick = _local_refit(alt, d, sig, ok, nodes, opts, reject_above=now + DECISIVE_CHI2, problem=pb)[2]
        cost_a = _local_refit(x, d, sig, ok, nodes, opts, problem=pb)[2]
        full = _local_refit(alt, d, sig, ok, nodes, opts, reject_above=cost_a + DECISIVE_CHI2, problem=pb)[2]
        assert quick > now + DECISIVE_CHI2 and full > cost_a + DECISIVE_CHI2
        # and the shared problem is the one _local_refit builds on its own
        assert _local_refit(alt, d, sig, ok, nodes, opts)[2] == _local_refit(alt, d, sig, ok, nodes, opts, problem=pb)[2]
