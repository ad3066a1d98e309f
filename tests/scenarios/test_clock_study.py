"""``swarmloc experiment clocks`` at CI size: the estimator meets issue 15's targets."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scenarios.clock_study import clock_study, clock_table
from scenarios.studies import STUDIES
from swarmapp.cli import build_parser


def test_clock_study_quick_meets_the_targets(tmp_path: Path) -> None:
    out = clock_study(tmp_path, quick=True, n_jobs=1)
    rows = {r["variant"]: r for r in out.rows}
    assert set(rows) == {"ideal", "two-way", "estimated"} and rows["ideal"]["L"] == 50
    ideal, plain, est = rows["ideal"], rows["two-way"], rows["estimated"]
    # drift survives the two-way average; the estimator's ranges are the ideal ones' to 2 %
    assert plain["range_err_rms_m"] > 1.02 * ideal["range_err_rms_m"]
    assert est["range_err_rms_m"] < 1.02 * ideal["range_err_rms_m"]
    assert est["rmse_m"] <= 1.1 * ideal["rmse_m"]
    assert ideal["offset_rms_ns"] <= 1.0 and ideal["skew_rms_ppm"] <= 0.01
    assert out.csv_path.exists() and out.png_path.read_bytes()[:4] == b"\x89PNG"
    assert out.extra[0].read_text().startswith("| L | round |") and np.isnan(est["range_rate_rms_mps"])
    assert "| 50 |" in clock_table(out.rows)


def test_clock_study_is_an_experiment() -> None:
    assert STUDIES["clocks"] is clock_study
    assert build_parser().parse_args(["experiment", "clocks", "--quick"]).name == "clocks"


def test_clock_study_ranging_is_checked(tmp_path: Path) -> None:
    import pytest

    from swarmloc.errors import ConfigError

    with pytest.raises(ConfigError, match="clock study ranging must be one of 'gaussian', 'otfs'; got 'gps'"):
        clock_study(tmp_path, quick=True, ranging="gps")


def test_range_rate_table_reads_the_three_variants() -> None:
    from scenarios.clock_study import range_rate_table

    rows = [
        {"L": 50, "variant": v, "range_rate_rms_mps": x, "skew_rms_ppm": 1e-4, "ranging": "otfs"}
        for v, x in (("ideal", 27.7), ("two-way", 206.9), ("estimated", 26.6))
    ]
    assert "| 50 | otfs | 27.7 m/s | 206.9 m/s | 26.6 m/s | 0.00010 ppm |" in range_rate_table(rows)
