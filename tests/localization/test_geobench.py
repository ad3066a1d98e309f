"""``swarmloc bench geometry --case``: one case's rows, and a clear error for a bad name."""

from __future__ import annotations

import io

import pytest

from localization import geobench
from swarmapp.cli import main
from swarmloc.errors import ConfigError


def test_a_case_subset_prints_only_its_row_and_no_baro_table() -> None:
    buf = io.StringIO()
    trials = geobench.run(quick=False, out=buf, seeds=2, cases=["cube-50-r0.3"])
    assert [(t.case, t.seed) for t in trials] == [("cube-50-r0.3", 0), ("cube-50-r0.3", 1)]
    text = buf.getvalue()
    rows = [line for line in text.splitlines() if line.startswith("| cube-")]
    assert len(rows) == 1 and rows[0].startswith("| cube-50-r0.3 | 2 |")
    assert "baro" not in text
    # the same seeded trials as the whole bench's (timings aside)
    again = geobench.trial("cube-50-r0.3", 1)
    assert (again.coverage, again.rmse_m, again.crlb_m, again.silent) == (
        trials[1].coverage, trials[1].rmse_m, trials[1].crlb_m, trials[1].silent
    )
    assert all(t.silent == 0 and t.coverage == 1.0 for t in trials)


def test_an_unknown_case_is_one_clear_error() -> None:
    with pytest.raises(ConfigError, match=r"geometry bench case must be one of .*flat-knn-200.*; got .flat-knn-2000."):
        geobench.run(quick=False, out=io.StringIO(), cases=["flat-knn-2000"])


def test_case_is_for_the_geometry_bench_only(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "otfs", "--case", "flat-knn-200"]) == 1
    assert "--case applies to bench geometry only" in capsys.readouterr().err
