"""A patch cold start that stalls is run again with other draws (pipeline.COLDSTART_RETRIES)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from localization import localize
from localization.procrustes import rigid_fit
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
    ranges, sigma = _round()
    opts = load_scenario("flat-knn").localization.options()  # the station's
    # seed 2's first patch start stalls at 53 of 200 UAVs (it did every time before the retry)
    stalled = localize(ranges, opts, range_sigma=sigma, random_state=2)
    assert any(c.get("retries") for c in stalled.info["coldstart"])
    assert stalled.localized.sum() >= 190
    clean = localize(ranges, opts, range_sigma=sigma, random_state=0)
    assert not any(c.get("retries") for c in clean.info["coldstart"])
    both = stalled.localized & clean.localized
    assert both.sum() >= 190
    tf = rigid_fit(stalled.positions[both], clean.positions[both])
    gap = np.linalg.norm(tf.apply(stalled.positions[both]) - clean.positions[both], axis=1)
    assert np.percentile(gap, 99) < 0.5  # the same map (the same minimum), not a fold of it
