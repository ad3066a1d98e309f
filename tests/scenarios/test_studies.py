"""The paper's experiments at CI size: CSV columns, curves, figures, determinism."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scenarios.studies import (
    ISAC_RECEIVERS,
    RETENTION_CURVES,
    clusters_study,
    isac_study,
    retention_study,
    size_study,
)
from viz.rrd import summarize_rrd, verify_rrd


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _png_ok(path: Path) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_retention_quick_has_every_curve_and_is_deterministic(tmp_path: Path) -> None:
    a = retention_study(tmp_path / "a", quick=True, trials=2, seed=5, n_jobs=1, progress=False)
    b = retention_study(tmp_path / "b", quick=True, trials=2, seed=5, n_jobs=2, progress=False)
    rows = _rows(a.csv_path)
    assert {r["method"] for r in rows} == set(RETENTION_CURVES)
    assert {float(r["retention"]) for r in rows} == {0.2, 0.5, 1.0}
    for col in ("rmse_gauge_free_m", "rmse_anchor4_m", "crlb_m", "rmse_over_crlb", "latency_s"):
        assert col in rows[0]
    _png_ok(a.png_path)
    # the same numbers whatever the number of workers (latency aside)
    other = _rows(b.csv_path)
    assert len(other) == len(rows)
    for x, y in zip(rows, other, strict=True):
        for k in x:
            if k == "latency_s":
                continue
            try:
                assert float(x[k]) == pytest.approx(float(y[k]), rel=1e-9, nan_ok=True), k
            except ValueError:
                assert x[k] == y[k], k
    # complete ranges: the refined map sits at the bound, as the CRLB says it can
    full = [r for r in rows if r["method"] == "proposed+refine" and float(r["retention"]) == 1.0]
    assert all(0.7 < float(r["rmse_over_crlb"]) < 1.5 for r in full)


def test_size_quick_writes_heatmaps(tmp_path: Path) -> None:
    out = size_study(tmp_path, quick=True, trials=1, n_jobs=1, progress=False)
    rows = _rows(out.csv_path)
    assert {int(r["L"]) for r in rows} == {20, 50}
    assert {r["method"] for r in rows} == set(RETENTION_CURVES)
    _png_ok(out.png_path)


def test_isac_quick_compares_both_receivers_with_theory(tmp_path: Path) -> None:
    out = isac_study(tmp_path, quick=True, trials=600, n_jobs=1, progress=False)
    rows = _rows(out.csv_path)
    assert {r["receiver"] for r in rows} == set(ISAC_RECEIVERS)
    paper = {float(r["data_to_pilot_db"]): r for r in rows if r["receiver"] == "pilot-only (paper)"}
    assert set(paper) == {-20.0, -10.0, -5.0, 0.0}
    # at -20 dB the BER is the theory's (many errors even in 600 frames)
    low = paper[-20.0]
    assert float(low["ber"]) == pytest.approx(float(low["ber_theory"]), rel=0.25)
    # the knee: pilot-only ranging degrades with data power
    assert float(paper[0.0]["range_rmse_m"]) > 1.5 * float(paper[-20.0]["range_rmse_m"])
    _png_ok(out.png_path)


def test_clusters_snapshot_writes_png_csv_and_a_valid_rrd(tmp_path: Path) -> None:
    out = clusters_study(tmp_path, quick=True, progress=False)
    rows = _rows(out.csv_path)
    sizes = [int(r["size"]) for r in rows if r["cluster"] not in ("merged", "refined")]
    assert sum(sizes) == 50 and min(sizes) >= 4
    _png_ok(out.png_path)
    (rrd,) = out.extra
    verify_rrd(rrd)
    assert {"world/estimate", "world/truth"} <= set(summarize_rrd(rrd).entities)
    refined = next(float(r["local_map_rmse_m"]) for r in rows if r["cluster"] == "refined")
    assert np.isfinite(refined) and refined < 5.0


def test_cli_runs_an_experiment(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarmapp", "experiment", "isac", "--quick",
         "--trials", "200", "--jobs", "1", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "isac.csv").is_file() and (tmp_path / "isac.png").is_file()
