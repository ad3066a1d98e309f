"""The reporting study on a small round: its numbers are consistent with the policies'."""

from __future__ import annotations

import numpy as np

from scenarios.reporting_study import study_round, study_scenario


def test_the_study_scores_each_policy_on_the_same_round():
    scn = study_scenario(60, 0, box_m=(700.0, 700.0, 200.0), radio_m=400.0)
    rows = study_round(scn, [
        ("all / full", "all", 8, 10**5, "full"),
        ("all / compact", "all", 8, 10**5, "compact"),
        ("nearest k=6", "nearest", 6, 10**5, "compact"),
        ("budget", "budget", 8, 5_000, "compact"),
    ])
    full, compact, nearest, budget = rows
    assert full.links_per_uav == compact.links_per_uav and compact.bytes < 0.5 * full.bytes
    assert nearest.links_per_uav == 6.0 and budget.bytes <= 5_000
    assert full.localized == 1.0 and full.unique == 1.0 and full.components == 1
    assert np.isfinite(full.rmse_m) and 0 < full.rmse_m < 3 * full.crlb_m
    assert full.rmse_m == compact.rmse_m  # the same links, the same (unquantized) ranges
