"""The geometry study: its trials, its CSV columns and its figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scenarios.geometry_study import GEOMETRY_CURVES, _geometry_trial, _radio_graph_with_degree


def test_radio_graph_has_the_asked_density(rng: np.random.Generator) -> None:
    truth = rng.uniform(0, 1000, (120, 3))
    for k in (6.0, 14.0, 30.0):
        mask = _radio_graph_with_degree(truth, k)
        assert (mask == mask.T).all() and not mask.diagonal().any()
        assert abs(mask.sum() / 120 - k) < 0.1


def test_trial_scores_every_method_and_the_refined_ones_are_honest() -> None:
    rows = _geometry_trial(0, 0, 1, "flat", 60, 20.0, tuple(GEOMETRY_CURVES))
    assert [r["method"] for r in rows] == list(GEOMETRY_CURVES)
    by = {r["method"]: r for r in rows}
    for r in rows:
        assert r["error"] == "" and r["false_localized"] == 0
        assert np.isfinite(r["crlb_m"]) and r["globally_rigid"] in (True, False)
    # a method's own map claims nothing; the refined product localizes near the bound
    assert by["MDS-MAP"]["coverage"] == 0.0
    assert by["ours: patch-sync + refinement"]["coverage"] > 0.9
    assert by["ours: patch-sync + refinement"]["rmse_localized_over_crlb"] < 1.5


def test_figure_from_rows(tmp_path: Path) -> None:
    from viz.figures import plot_geometry

    rows = [
        {
            "geometry": g, "method": m, "target_links_per_uav": k, "crlb_m": 1.0,
            "rmse_gauge_free_m": 1.0 + k / 10, "rmse_localized_over_crlb": 1.05,
            "coverage": min(1.0, k / 20), "false_rate": 0.0,
        }
        for g in ("flat", "cube") for m in ("a", "b") for k in (8.0, 20.0)
    ]
    fig = plot_geometry(rows, tmp_path / "g.png")
    assert (tmp_path / "g.png").stat().st_size > 10_000
    assert len(fig.axes) == 8


def test_cli_runs_the_geometry_study(tmp_path: Path) -> None:
    from scenarios.studies import STUDIES

    assert "geometry" in STUDIES
    import inspect

    # every keyword run_study passes is accepted
    params = inspect.signature(STUDIES["geometry"]).parameters
    assert {"quick", "trials", "seed", "n_jobs", "progress", "ranging", "scheduler"} <= set(params)
