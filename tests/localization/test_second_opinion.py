"""The second cold start: where it is asked, and that it still catches folds."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

import localization.pipeline as pipeline
import localization.verify as verify
from localization import localize
from localization.metrics import localized_errors, silent_errors
from localization.pipeline import _neighbourhood, _second_opinion
from localization.ranges import as_range_matrix
from localization.refine import refine_positions
from localization.synthetic import box_swarm, geometry_case, knn_graph, measured_ranges


def _disc(truth: np.ndarray, links_per_uav: float) -> np.ndarray:
    dist = np.linalg.norm(truth[:, None] - truth[None], axis=2)
    pairs = np.sort(dist[np.triu_indices(len(truth), k=1)])
    mask = dist <= pairs[round(links_per_uav * len(truth) / 2) - 1]
    np.fill_diagonal(mask, False)
    return mask


def test_neighbourhood_counts_hops() -> None:
    # a path 0-1-2-3-4
    d = np.full((5, 5), np.inf)
    for a in range(4):
        d[a, a + 1] = d[a + 1, a] = 1.0
    seeds = np.zeros(5, dtype=bool)
    seeds[0] = True
    assert _neighbourhood(d, seeds, 0).tolist() == [0]
    assert _neighbourhood(d, seeds, 2).tolist() == [0, 1, 2]


def test_local_second_opinion_finds_a_folded_uav() -> None:
    # A refined k-nearest flat swarm with one UAV moved to its mirror image through its
    # neighbours' plane: a second cold start asked about that UAV's 2-hop neighbourhood
    # places it where the ranges put it, far from the folded map, and agrees with the
    # map elsewhere (in the map's frame).
    rng = np.random.default_rng(5)
    truth = box_swarm(120, size_m=(1000.0, 1000.0, 200.0), rng=rng)
    d = as_range_matrix(measured_ranges(truth, knn_graph(truth, 10), sigma_m=1.0, rng=rng))
    i, j = np.nonzero(np.triu(np.isfinite(d), k=1))
    x, _ = refine_positions(truth, i, j, d[i, j], sigma=np.ones(i.size))
    v = 60
    nb = np.flatnonzero(np.isfinite(d[v]) & (np.arange(120) != v))
    c = x[nb].mean(axis=0)
    normal = np.linalg.svd(x[nb] - c)[2][2]
    folded = x.copy()
    folded[v] = x[v] - 2.0 * ((x[v] - c) @ normal) * normal
    assert np.linalg.norm(folded[v] - x[v]) > 20.0
    seeds = np.zeros(120, dtype=bool)
    seeds[v] = True
    nodes = _neighbourhood(d, seeds, 2)
    assert 10 < nodes.size < 120
    second = _second_opinion(d, np.array(1.0), folded, nodes, loss="gaussian", huber_cost=lambda *a: 0.0)
    assert np.isnan(second[np.setdiff1d(np.arange(120), nodes), 0]).all()  # asked about nodes only
    placed = np.flatnonzero(np.isfinite(second[:, 0]))
    assert v in placed and placed.size >= 0.8 * nodes.size
    moved = np.linalg.norm(second - folded, axis=1)
    assert moved[v] > 20.0  # beyond max(4 sigma, 5 std): the checks will not claim it
    others = placed[placed != v]
    assert np.median(moved[others]) < 1.0


def test_a_fold_the_patch_start_grows_is_caught_by_the_second_opinion(monkeypatch: pytest.MonkeyPatch) -> None:
    # A seeded sparse flat swarm (200 UAVs, 2 km x 2 km x 300 m, 8 links per UAV) whose
    # patch start needs bridges or regions: its refined map fits the ranges, yet 22 UAVs
    # it would claim are folded away from the truth. The second cold start, asked about
    # the whole component, is what catches them. (At 8 links per UAV this outcome is
    # fragile: a 5e-13 m change in the trilateration's rounding made the second start
    # miss 21 of them. The test pins the case; it does not show the check is robust.)
    rng = np.random.default_rng([zlib.crc32(b"sparse"), 8, 6])
    truth = box_swarm(200, size_m=(2000.0, 2000.0, 300.0), rng=rng)
    ranges = measured_ranges(truth, _disc(truth, 8), sigma_m=1.0, rng=rng)

    def silent(res) -> int:
        loc = res.localized
        return silent_errors(localized_errors(res.positions, truth, loc), res.position_std_m)

    res = localize(ranges, range_sigma=1.0, random_state=6)
    main = res.info["refine"][0]
    assert main["second_opinion_nodes"] == res.components[0].size  # the whole component
    assert res.localized.any() and silent(res) == 0
    monkeypatch.setattr(pipeline, "_second_opinion", lambda sub, *a, **k: np.full((sub.shape[0], 3), np.nan))
    blind = localize(ranges, range_sigma=1.0, random_state=6)
    # without it the check that the claimed UAVs hold by their own links catches the fold too
    assert silent(blind) == 0
    monkeypatch.setattr(verify, "held_by_own_links", lambda *a: None)
    blinder = localize(ranges, range_sigma=1.0, random_state=6)
    assert silent(blinder) > 0


def test_a_few_uavs_left_out_ask_a_local_second_opinion() -> None:
    # k-nearest flat swarm whose patch start gets stuck with six UAVs that only a bridge
    # (a joint placement, no region map) places: the second cold start is asked about
    # their neighbourhood only, and the result stays right and complete.
    truth, ranges = geometry_case("flat-knn-200", sigma_m=1.0, rng=np.random.default_rng([zlib.crc32(b"flat-knn-200"), 47]))
    res = localize(ranges, range_sigma=1.0, random_state=47)
    asked = res.info["refine"][0]["second_opinion_nodes"]
    assert 4 <= asked < 100
    loc = res.localized
    assert loc.mean() >= 0.95
    assert silent_errors(localized_errors(res.positions, truth, loc), res.position_std_m) == 0
