"""The paper's experiments at CI size: CSV columns, curves, figures, determinism."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scenarios.studies import (
    ABLATION_CURVES,
    ISAC_RECEIVERS,
    OURS,
    PAPER,
    PROPOSED,
    RETENTION_CURVES,
    ablation_study,
    clusters_study,
    isac_study,
    retention_study,
    size_study,
    start_counts,
    timing_study,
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
    for col in ("rmse_gauge_free_m", "rmse_anchor4_m", "crlb_m", "rmse_over_crlb", "latency_s",
                "localize_method", "refine", "refine_start", "range_sigma_m"):
        assert col in rows[0]
    # every label says what it is; the code names stay in their own column
    by_label = {r["method"]: r["localize_method"] for r in rows}
    assert by_label[PAPER] == "paper" and by_label[PROPOSED] == "proposed" and by_label[OURS] == "proposed"
    assert not any("faithful" in label for label in by_label)
    # attribution: the refined curves name the start the refinement kept, the others none
    for r in rows:
        assert (r["refine_start"] != "") == (r["refine"] == "True"), r["method"]
    (starts,) = a.extra
    counts = _rows(starts)
    n_refined = sum(1 for r in rows if r["refine"] == "True")
    assert sum(int(c["trials"]) for c in counts) >= n_refined
    assert {c["method"] for c in counts} == {"paper + refinement", OURS}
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
    full = [r for r in rows if r["method"] == OURS and float(r["retention"]) == 1.0]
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


def test_start_counts_count_each_component_once() -> None:
    rows = [
        {"method": "a", "retention": 0.3, "refine_start": "edm"},
        {"method": "a", "retention": 0.3, "refine_start": "method;mds-map"},
        {"method": "a", "retention": 0.3, "refine_start": "edm"},
        {"method": "b", "retention": 0.3, "refine_start": ""},
    ]
    got = {(c["method"], c["start"]): c["trials"] for c in start_counts(rows, ["retention"])}
    assert got == {("a", "edm"): 2, ("a", "method"): 1, ("a", "mds-map"): 1}


def test_ablation_quick_has_one_row_per_deviation(tmp_path: Path) -> None:
    out = ablation_study(tmp_path, quick=True, trials=1, n_jobs=1, progress=False)
    rows = _rows(out.csv_path)
    assert {r["method"] for r in rows} == set(ABLATION_CURVES)
    assert {float(r["retention"]) for r in rows} == {0.5, 0.8}
    assert {r["localize_method"] for r in rows} == {"paper", "proposed"}
    _png_ok(out.png_path)


def test_timing_quick_measures_lock_and_long_links(tmp_path: Path) -> None:
    out = timing_study(tmp_path, quick=True, trials=300, n_jobs=1, progress=False)
    rows = _rows(out.csv_path)
    assert {r["timing"] for r in rows} == {"waveform", "fast"}
    by = {(r["timing"], float(r["pilot_snr_db"])): r for r in rows}
    for model in ("waveform", "fast"):
        assert float(by[(model, 0.0)]["lock_probability"]) < 0.01
        assert float(by[(model, 25.0)]["lock_probability"]) == 1.0
        assert all(int(r["far_aliased"]) == 0 for r in rows)
    assert float(by[("waveform", 25.0)]["far_rmse_over_crlb"]) < 1.5
    _png_ok(out.png_path)


def test_clusters_snapshot_writes_png_csv_and_a_valid_rrd(tmp_path: Path) -> None:
    out = clusters_study(tmp_path, quick=True, progress=False)
    rows = _rows(out.csv_path)
    for pipeline in (PAPER, PROPOSED):
        sizes = [int(r["size"]) for r in rows if r["pipeline"] == pipeline and r["cluster"] != "merged"]
        assert sum(sizes) == 50 and min(sizes) >= 4
    _png_ok(out.png_path)
    proposed_png, rrd = out.extra
    _png_ok(proposed_png)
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
