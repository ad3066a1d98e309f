"""A patch cold start that stalls is run again with other draws (pipeline.COLDSTART_RETRIES)."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from localization import localize
from localization.metrics import localized_errors, silent_errors
from localization.procrustes import rigid_fit
from localization.synthetic import geometry_case
from scenarios.model import load_scenario

DATA = Path(__file__).parent / "data" / "flatknn-station-round2.npz"


def _round() -> tuple[np.ndarray, np.ndarray]:
    """Round 2 of `flat-knn` as the station localized it (200 UAVs, 10 nearest, the
    ranges brought to the round's start and their σ widened by the tracks' motion)."""
    z = np.load(DATA)
    n = int(z["n"])
    ranges, sigma = np.full((n, n), np.inf), np.full((n, n), 0.5)
    ranges[z["rx"], z["tx"]] = z["range_m"]
    sigma[z["rx"], z["tx"]] = z["sigma_m"]
    np.fill_diagonal(ranges, 0.0)
    return ranges, sigma


def test_a_stalled_patch_start_is_retried_and_agrees_with_one_that_did_not_stall() -> None:
    # flat-knn-200 seed 35 (the bench's draw): with random_state 1 the first patch start
    # stalls at 123 of 200 UAVs (after three region maps), the retry places all of them
    truth, ranges = geometry_case("flat-knn-200", sigma_m=1.0, rng=np.random.default_rng([zlib.crc32(b"flat-knn-200"), 35]))
    stalled = localize(ranges, method="patch-sync", range_sigma=1.0, random_state=1)
    assert any(c.get("retries") for c in stalled.info["coldstart"])
    assert stalled.localized.sum() >= 190
    loc = stalled.localized
    assert silent_errors(localized_errors(stalled.positions, truth, loc), stalled.position_std_m) == 0
    clean = localize(ranges, method="patch-sync", range_sigma=1.0, random_state=0)
    assert not any(c.get("retries") for c in clean.info["coldstart"])
    both = stalled.localized & clean.localized
    assert both.sum() >= 190
    tf = rigid_fit(stalled.positions[both], clean.positions[both])
    gap = np.linalg.norm(tf.apply(stalled.positions[both]) - clean.positions[both], axis=1)
    assert np.percentile(gap, 99) < 0.5  # the same map (the same minimum), not a fold of it


def test_the_station_round_that_stalled_no_longer_does() -> None:
    # its seed 2 and 3 first patch starts stalled (53 of 200 UAVs) and were retried: a
    # whole cold start more each. The growth's stalls were the local settles' bends (UAVs
    # with >= 4 links to the map that no position fitted); refitting the whole map before
    # calling the growth stuck places them
    ranges, sigma = _round()
    opts = load_scenario("flat-knn").localization.options()  # the station's
    for seed in (2, 3):
        res = localize(ranges, opts, range_sigma=sigma, random_state=seed)
        assert not any(c.get("retries") for c in res.info["coldstart"])
        assert res.localized.sum() >= 190
